"""hdforce.atomic_file: a file is replaced whole or not at all."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hdforce.atomic_file import replaced_atomically


def test_success_replaces_the_target_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "g.yaml"
    target.write_text("old")
    with replaced_atomically(target) as tmp:
        assert tmp.parent == tmp_path and tmp != target and tmp.suffix == ".yaml"
        tmp.write_text("new")
        assert target.read_text() == "old"          # nothing visible before the rename
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.yaml"]


def test_failure_keeps_the_target_and_removes_the_temporary(tmp_path: Path) -> None:
    target = tmp_path / "b.npz"
    target.write_text("old")
    with pytest.raises(RuntimeError), replaced_atomically(target) as tmp:
        np.savez(tmp, x=np.arange(3))               # keeps the name: it ends in .npz
        assert tmp.exists()
        raise RuntimeError("writer failed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.npz"]
