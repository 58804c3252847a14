"""The one place that touches rosbags' private writer state: flushing an open bag.

rosbags (pinned in pyproject.toml) has no public flush: its mcap writer keeps the pending chunk
in memory until ``close`` and its sqlite3 writer commits one transaction at ``close``.
:class:`hdforce.bag.BagWriter` needs both on disk every ``flush_interval`` (crash safety), and
batches sqlite3 inserts, so it reaches into the storage objects through this module only. The
attributes used are listed in :data:`INTERNALS`; :func:`check_internals` verifies them on every
new writer (a rosbags that changed them fails at open with one line, not at the first flush),
and ``tests/test_bag_io.py`` checks them against the pinned version.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from hdforce.errors import BagError

#: Per storage: the dotted attributes of ``Writer`` this module uses.
INTERNALS: dict[str, tuple[str, ...]] = {
    "mcap": ("storage", "storage.chunk.msgs", "storage.chunk.bio", "storage.close_chunk",
             "storage.bio"),
    "sqlite3": ("storage", "storage.cursor", "storage.conn", "counts", "min_timestamp",
                "max_timestamp"),
}


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def check_internals(writer: Any, storage: str, where: str) -> None:
    """Raise :class:`~hdforce.errors.BagError` (one line) if an open rosbags ``Writer`` lacks
    an attribute of :data:`INTERNALS` for ``storage``."""
    for dotted in INTERNALS[storage]:
        try:
            _get(writer, dotted)
        except AttributeError:
            import rosbags

            version = getattr(rosbags, "__version__", "?")
            raise BagError(f"{where}: rosbags {version} has no Writer.{dotted} ({storage} "
                           f"flush); hdforce needs the version pinned in pyproject.toml"
                           ) from None


def record_sqlite(writer: Any, connection_id: int, timestamp_ns: int) -> None:
    """Account one message held back for :func:`flush_sqlite` in the writer's counters and
    time range (what rosbags' ``Writer.write`` does for each message it inserts)."""
    writer.counts[connection_id] += 1
    writer.min_timestamp = min(timestamp_ns, writer.min_timestamp)
    writer.max_timestamp = max(timestamp_ns, writer.max_timestamp)


def flush_sqlite(writer: Any, rows: Sequence[tuple[int, int, bytes]]) -> None:
    """Insert ``rows`` (connection id, timestamp ns, CDR bytes) in one ``executemany`` and
    commit the transaction."""
    storage = writer.storage
    if rows:
        storage.cursor.executemany(
            "INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)", rows)
    storage.conn.commit()


def flush_mcap(writer: Any) -> None:
    """Close the pending chunk (or write pending schema and channel records outside a chunk)
    and hand the file buffer to the operating system."""
    storage = writer.storage
    if storage.chunk.msgs:
        storage.close_chunk()
    elif storage.chunk.bio.tell():
        # Only schema and channel records pending: write them outside a chunk (valid mcap), so
        # that a bag killed before its first message still names its topics.
        storage.bio.write(storage.chunk.bio.getvalue())
        storage.chunk.bio.seek(0)
        storage.chunk.bio.truncate()
    storage.bio.flush()
