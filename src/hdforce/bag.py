"""Bag IO: a crash-safe rosbag2 writer, a checked reader, and the repair of a killed recording.

Bags are rosbag2 directories (metadata version 9) written and read with the ``rosbags``
library and the ROS 2 Jazzy typestore; the storage is mcap (default) or sqlite3. Messages are
stored as the CDR bytes that came off the wire; nothing here imports rclpy.

Crash safety
    rosbags' writers keep what they write in memory until ``close``: the mcap writer keeps the
    pending chunk (up to ~1 MiB) in a buffer and writes the footer and summary at close; the
    sqlite3 writer commits one transaction at close. A recorder killed with SIGKILL therefore
    loses everything (sqlite3) or the last ~1 MiB (mcap). :class:`BagWriter` flushes by *time*:
    at most every ``flush_interval`` seconds (default 0.25 s) the pending mcap chunk is closed
    and the file buffer handed to the operating system, or the sqlite3 transaction committed.
    What the OS holds survives the death of the process, so a killed recorder loses at most the
    messages of the last ``flush_interval`` (plus what was still queued in the middleware).
    While a bag is open, ``metadata.yaml`` is a *provisional* one (topics, types, QoS and custom
    data, marked ``hdforce.recording: open``); ``close`` replaces it with rosbags' final one.

Repair
    :mod:`hdforce.bag_repair` turns what a killed recorder left into a proper bag.

Errors
    Every failure is a :class:`hdforce.errors.BagError` with a one-line message naming the bag.
"""

from __future__ import annotations

import base64
import contextlib
import sqlite3
import struct
import time
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path
from typing import Any

from hdforce import rosbags_flush
from hdforce.atomic_file import replaced_atomically
from hdforce.errors import BagError

#: Storage plugins a bag can use.
STORAGES: tuple[str, ...] = ("mcap", "sqlite3")

#: ``custom_data`` key marking a provisional ``metadata.yaml`` (the bag is still being written).
RECORDING_KEY = "hdforce.recording"

#: Default time between two flushes of a :class:`BagWriter` (s).
DEFAULT_FLUSH_INTERVAL = 0.25

MCAP_MAGIC = b"\x89MCAP0\r\n"

_typestore: Any = None


def typestore() -> Any:
    """The ROS 2 Jazzy typestore of rosbags (created once)."""
    global _typestore
    if _typestore is None:
        from rosbags.typesys import Stores, get_typestore

        _typestore = get_typestore(Stores.ROS2_JAZZY)
    return _typestore


def known_type(msgtype: str) -> bool:
    """Whether the Jazzy typestore knows ``msgtype`` (e.g. ``sensor_msgs/msg/JointState``)."""
    return msgtype in typestore().fielddefs


def _storage_plugin(storage: str) -> Any:
    from rosbags.rosbag2 import StoragePlugin

    if storage == "mcap":
        return StoragePlugin.MCAP
    if storage == "sqlite3":
        return StoragePlugin.SQLITE3
    raise BagError(f"unknown bag storage {storage!r}; use one of {', '.join(STORAGES)}")


#: History depth of every writer of the project (reliable, keep last, volatile): a reliable
#: keep-last writer overwrites what a stalled reader has not acknowledged once ``WRITER_DEPTH``
#: newer samples follow, so this bounds a recorder's stall without loss (1 s at 1 kHz).
WRITER_DEPTH = 1000


def default_qos() -> list[Any]:
    """The project's writer QoS (reliable, keep last :data:`WRITER_DEPTH`) as rosbags ``Qos``."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)
    return [Qos(QosHistory.KEEP_LAST, WRITER_DEPTH, QosReliability.RELIABLE, QosDurability.VOLATILE,
                zero, zero, QosLiveliness.AUTOMATIC, zero, False)]


def encode_blob(data: bytes) -> str:
    """``data`` as a zlib-compressed base64 string (for ``custom_data``, which holds strings)."""
    return base64.b64encode(zlib.compress(data, 9)).decode("ascii")


def decode_blob(text: str) -> bytes:
    """Inverse of :func:`encode_blob`."""
    return zlib.decompress(base64.b64decode(text.encode("ascii")))


# ---------------------------------------------------------------------------------------------
# Writer


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: list[Any]
    connection: Any
    count: int = 0


class BagWriter:
    """A rosbag2 writer (rosbags, metadata v9) that survives SIGKILL (see the module docstring).

    Parameters
    ----------
    path : Path
        Bag directory to create (must not exist).
    storage : {"mcap", "sqlite3"}
    custom_data : mapping of str to str, optional
        Written to ``metadata.yaml`` (``custom_data``) from the start.
    flush_interval : float
        Longest time (s) written messages stay in this process's memory.
    """

    def __init__(self, path: Path | str, storage: str = "mcap", *,
                 custom_data: Mapping[str, str] | None = None,
                 flush_interval: float = DEFAULT_FLUSH_INTERVAL) -> None:
        from rosbags.rosbag2 import Writer
        from rosbags.rosbag2.errors import WriterError

        self.path = Path(path)
        self.storage = storage
        plugin = _storage_plugin(storage)
        if self.path.exists():
            raise BagError(f"{self.path}: exists already; a bag is never overwritten")
        self.flush_interval = float(flush_interval)
        self.topics: dict[str, _Topic] = {}
        self.count = 0
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self._custom: dict[str, str] = dict(custom_data or {})
        self._writer = Writer(self.path, version=9, storage_plugin=plugin)
        try:
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise BagError(f"{self.path}: cannot create bag: {exc}") from None
        rosbags_flush.check_internals(self._writer, storage, str(self.path))
        self._last_flush = time.monotonic()
        self._dirty = False
        self._closed = False
        self._pending: list[tuple[int, int, bytes]] = []
        self._defer_metadata = False
        self._write_provisional()

    # -- topics

    def add_topic(self, topic: str, msgtype: str, qos: Sequence[Any] | None = None) -> None:
        """Register ``topic`` of type ``msgtype`` with its offered QoS (rosbags ``Qos`` list)."""
        if topic in self.topics:
            return
        if not known_type(msgtype):
            raise BagError(f"{self.path}: topic {topic}: type {msgtype!r} is unknown to the "
                           f"ROS 2 Jazzy typestore")
        profiles = list(qos) if qos else default_qos()
        conn = self._writer.add_connection(topic, msgtype, typestore=typestore(),
                                           offered_qos_profiles=profiles)
        self.topics[topic] = _Topic(topic, msgtype, profiles, conn)
        if not self._defer_metadata:
            self._write_provisional()
        self._dirty = True
        self.flush()

    @contextlib.contextmanager
    def deferred_metadata(self) -> Iterator[None]:
        """Within the block, topics added do not rewrite the provisional ``metadata.yaml``;
        it is rewritten once at the end.

        (Each rewrite dumps the whole custom_data, which for a run holds the configuration,
        the gains and the baseline: rewriting it per topic cost ~3 s at the start of a run.)
        """
        self._defer_metadata = True
        try:
            yield
        finally:
            self._defer_metadata = False
            if not self._closed:
                self._write_provisional()

    def add_raw_topic(self, topic: str, msgtype: str, qos: Sequence[Any], msgdef: str,
                 rihs01: str) -> None:
        """Register ``topic`` with its message definition and type hash as found in a bag
        (for types the typestore may not know; used by :func:`hdforce.bag_repair.repair_bag`)."""
        conn = self._writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=rihs01,
                                           offered_qos_profiles=list(qos))
        self.topics[topic] = _Topic(topic, msgtype, list(qos), conn)

    # -- data

    def write(self, topic: str, data: bytes | memoryview, timestamp_ns: int) -> None:
        """Write one serialized (CDR) message received at ``timestamp_ns`` (ns since epoch)."""
        t = self.topics.get(topic)
        if t is None:
            raise BagError(f"{self.path}: topic {topic} was not added to the bag")
        if self.storage == "sqlite3":
            # Batched: one executemany per flush instead of one INSERT per message (what
            # rosbags' Writer.write does, with its counters and time range kept the same).
            cid = t.connection.id
            self._pending.append((cid, timestamp_ns, bytes(data)))
            rosbags_flush.record_sqlite(self._writer, cid, timestamp_ns)
        else:
            self._writer.write(t.connection, timestamp_ns, data)
        t.count += 1
        self.count += 1
        if self.first_ns is None:
            self.first_ns = timestamp_ns
        self.last_ns = timestamp_ns
        self._dirty = True
        if time.monotonic() - self._last_flush >= self.flush_interval:
            self.flush()

    def maybe_flush(self) -> None:
        """Flush when the last flush is older than ``flush_interval`` (call from a timer)."""
        if self._dirty and time.monotonic() - self._last_flush >= self.flush_interval:
            self.flush()

    def flush(self) -> None:
        """Hand everything written so far to the operating system (survives SIGKILL)."""
        self._last_flush = time.monotonic()
        if self._closed or not self._dirty:
            return
        if self.storage == "mcap":
            rosbags_flush.flush_mcap(self._writer)
        else:
            rosbags_flush.flush_sqlite(self._writer, self._pending)
            self._pending = []
        self._dirty = False

    # -- metadata

    def set_custom_data(self, key: str, value: str) -> None:
        """Set ``custom_data[key]`` (a string) of ``metadata.yaml``."""
        self._custom[key] = str(value)
        if not self._closed:
            self._write_provisional()

    @property
    def custom_data(self) -> dict[str, str]:
        return dict(self._custom)

    def _write_provisional(self) -> None:
        from rosbags.rosbag2.metadata import dump_qos_v9
        from ruamel.yaml import YAML

        name = f"{self.path.name}.{'mcap' if self.storage == 'mcap' else 'db3'}"
        info = {
            "version": 9,
            "storage_identifier": self.storage,
            "relative_file_paths": [name],
            "duration": {"nanoseconds": 0},
            "starting_time": {"nanoseconds_since_epoch": 0},
            "message_count": 0,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.msgtype,
                                    "serialization_format": "cdr",
                                    "offered_qos_profiles": dump_qos_v9(t.qos),
                                    "type_description_hash":
                                        typestore().hash_rihs01(t.msgtype)},
                 "message_count": 0}
                for t in self.topics.values()],
            "compression_format": "",
            "compression_mode": "",
            "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": 0},
                       "duration": {"nanoseconds": 0}, "message_count": 0}],
            "custom_data": {**self._custom, RECORDING_KEY: "open"},
            "ros_distro": "rosbags",
        }
        yaml = YAML(typ="safe")
        yaml.default_flow_style = False
        buf = StringIO()
        yaml.dump({"rosbag2_bagfile_information": info}, buf)
        meta = self.path / "metadata.yaml"
        with replaced_atomically(meta) as tmp:
            tmp.write_text(buf.getvalue(), "utf8")

    def close(self) -> None:
        """Finish the bag: index, summary, footer and the final ``metadata.yaml``."""
        if self._closed:
            return
        if self._pending:
            self._dirty = True
            self.flush()
        self._closed = True
        for k, v in self._custom.items():
            self._writer.set_custom_data(k, v)
        self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# Reader


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag."""

    name: str
    msgtype: str
    count: int
    qos: list[Any] = field(default_factory=list)


def check_bag_dir(path: Path) -> None:
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if not path.is_dir():
        raise BagError(f"{path}: not a rosbag2 bag (a bag is a directory with metadata.yaml)")


def storage_files(path: Path) -> list[Path]:
    return sorted([*path.glob("*.mcap"), *path.glob("*.db3")])


class BagReader:
    """A checked rosbags reader over one bag directory.

    Raises :class:`BagError` (one line) for a missing, truncated, unfinished or foreign bag.
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, path: Path | str) -> None:
        from rosbags.rosbag2 import Reader
        from rosbags.rosbag2.errors import ReaderError

        self.path = Path(path)
        check_bag_dir(self.path)
        meta = self.path / "metadata.yaml"
        if not meta.exists():
            hint = (f"; if its recorder was killed, `hdforce bag repair {self.path}` "
                    f"recovers it") if storage_files(self.path) else ""
            raise BagError(f"{self.path}: not a rosbag2 bag: no metadata.yaml{hint}")
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except ReaderError as exc:
            custom = read_custom_data(meta)
            if custom.get(RECORDING_KEY) == "open":
                raise BagError(f"{self.path}: the recording was not closed (recorder killed?); "
                               f"`hdforce bag repair {self.path}` recovers it") from None
            raise BagError(f"{self.path}: unreadable or truncated bag: {exc}") from None
        except Exception as exc:  # rosbags raises plain errors for some malformed files
            raise BagError(f"{self.path}: unreadable bag: {type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
        self.custom_data: dict[str, str] = read_custom_data(meta)
        if self.custom_data.get(RECORDING_KEY) == "open":
            self._reader.close()
            raise BagError(f"{self.path}: the recording was not closed (recorder killed?); "
                           f"`hdforce bag repair {self.path}` recovers it")
        files = storage_files(self.path)
        self.storage = "sqlite3" if files and files[0].suffix == ".db3" else "mcap"
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        qos: dict[str, list[Any]] = {}
        for c in self._reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
            types[c.topic] = c.msgtype
            qos[c.topic] = list(getattr(c.ext, "offered_qos_profiles", []) or [])
        self.topics: dict[str, TopicInfo] = {
            t: TopicInfo(t, types[t], counts[t], qos[t]) for t in types}

    @property
    def message_count(self) -> int:
        return int(self._reader.message_count)

    @property
    def start_ns(self) -> int:
        return int(self._reader.start_time)

    @property
    def end_ns(self) -> int:
        return int(self._reader.end_time)

    def check_topics(self, topics: Iterable[str]) -> list[str]:
        """``topics`` if all are in the bag, else BagError naming the first unknown one."""
        out = list(topics)
        for t in out:
            if t not in self.topics:
                raise BagError(f"{self.path}: no topic {t} in the bag (topics: "
                               f"{', '.join(sorted(self.topics))})")
        return out

    def check_types(self, topics: Iterable[str] | None = None) -> None:
        """BagError when a topic's type is unknown to the Jazzy typestore."""
        for t in (self.topics if topics is None else topics):
            info = self.topics[t]
            if not known_type(info.msgtype):
                raise BagError(f"{self.path}: topic {t}: type {info.msgtype!r} is unknown to "
                               f"the ROS 2 Jazzy typestore")

    def messages(self, topics: Iterable[str] | None = None
                 ) -> Iterator[tuple[str, int, bytes]]:
        """``(topic, timestamp_ns, cdr_bytes)`` in timestamp order."""
        from rosbags.rosbag2.errors import ReaderError

        wanted = None if topics is None else set(self.check_topics(topics))
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        try:
            for conn, ts, data in self._reader.messages(connections=conns):
                yield conn.topic, int(ts), bytes(data)
        except ReaderError as exc:
            raise BagError(f"{self.path}: truncated or corrupt bag: {exc}") from None
        except (struct.error, ValueError, IndexError, sqlite3.DatabaseError) as exc:
            raise BagError(f"{self.path}: truncated or corrupt bag: {type(exc).__name__}: "
                           f"{exc}") from None

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_custom_data(meta: Path) -> dict[str, str]:
    from ruamel.yaml import YAML

    try:
        data = YAML(typ="safe").load(meta.read_text("utf8"))
        custom = data["rosbag2_bagfile_information"].get("custom_data") or {}
        return {str(k): str(v) for k, v in custom.items()}
    except Exception:
        return {}


def read_topic_metadata(meta: Path) -> dict[str, dict[str, Any]]:
    from ruamel.yaml import YAML

    try:
        data = YAML(typ="safe").load(meta.read_text("utf8"))
        topics = data["rosbag2_bagfile_information"].get("topics_with_message_count") or []
        return {t["topic_metadata"]["name"]: dict(t["topic_metadata"]) for t in topics}
    except Exception:
        return {}
