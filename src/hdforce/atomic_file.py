"""Files written aside and renamed into place, so that a reader never sees half of one.

Caches that two processes may fill at once (the gains YAML, the free-space baselines) and
outputs a user may read while they are written (calibration files, a bag's metadata) go
through :func:`replaced_atomically`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def replaced_atomically(target: str | Path) -> Iterator[Path]:
    """A temporary path next to ``target`` to write; renamed onto ``target`` on success.

    The temporary name is unique per process and keeps ``target``'s suffix (``np.savez``
    appends ``.npz`` to a name without it). On an exception the temporary file is removed and
    ``target`` is left as it was.
    """
    final = Path(target)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp{final.suffix}")
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
