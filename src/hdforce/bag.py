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
    :func:`repair_bag` salvages every complete record of the storage file (a truncated last
    record or chunk is cut off; the messages of a partly written uncompressed chunk are kept up
    to the last complete one), and rewrites a proper bag with rosbags' writer: index, summary,
    footer and ``metadata.yaml``. The damaged original is kept as ``<BAG>.damaged``.

Errors
    Every failure is a :class:`hdforce.errors.BagError` with a one-line message naming the bag.
"""

from __future__ import annotations

import base64
import contextlib
import os
import shutil
import sqlite3
import struct
import time
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path
from typing import Any

from hdforce.errors import BagError

#: Storage plugins a bag can use.
STORAGES: tuple[str, ...] = ("mcap", "sqlite3")

#: ``custom_data`` key marking a provisional ``metadata.yaml`` (the bag is still being written).
RECORDING_KEY = "hdforce.recording"

#: Default time between two flushes of a :class:`BagWriter` (s).
DEFAULT_FLUSH_INTERVAL = 0.25

_MCAP_MAGIC = b"\x89MCAP0\r\n"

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


def default_qos() -> list[Any]:
    """The project's topic QoS (reliable, keep last 10, volatile) as rosbags ``Qos``."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)
    return [Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE,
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

    def _add_raw(self, topic: str, msgtype: str, qos: Sequence[Any], msgdef: str,
                 rihs01: str) -> None:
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
            w = self._writer
            cid = t.connection.id
            self._pending.append((cid, timestamp_ns, bytes(data)))
            w.counts[cid] += 1
            w.min_timestamp = min(timestamp_ns, w.min_timestamp)
            w.max_timestamp = max(timestamp_ns, w.max_timestamp)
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
        storage: Any = self._writer.storage
        if self.storage == "mcap":
            if storage.chunk.msgs:
                storage.close_chunk()
            elif storage.chunk.bio.tell():
                # Only schema and channel records pending: write them outside a chunk (valid
                # mcap), so that a bag killed before its first message still names its topics.
                storage.bio.write(storage.chunk.bio.getvalue())
                storage.chunk.bio.seek(0)
                storage.chunk.bio.truncate()
            storage.bio.flush()
        else:
            if self._pending:
                storage.cursor.executemany(
                    "INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)",
                    self._pending)
                self._pending = []
            storage.conn.commit()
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
        tmp = meta.with_suffix(".yaml.tmp")
        tmp.write_text(buf.getvalue(), "utf8")
        os.replace(tmp, meta)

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


def _check_dir(path: Path) -> None:
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if not path.is_dir():
        raise BagError(f"{path}: not a rosbag2 bag (a bag is a directory with metadata.yaml)")


def _storage_files(path: Path) -> list[Path]:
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
        _check_dir(self.path)
        meta = self.path / "metadata.yaml"
        if not meta.exists():
            hint = (f"; if its recorder was killed, `hdforce bag repair {self.path}` "
                    f"recovers it") if _storage_files(self.path) else ""
            raise BagError(f"{self.path}: not a rosbag2 bag: no metadata.yaml{hint}")
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except ReaderError as exc:
            custom = _read_custom_data(meta)
            if custom.get(RECORDING_KEY) == "open":
                raise BagError(f"{self.path}: the recording was not closed (recorder killed?); "
                               f"`hdforce bag repair {self.path}` recovers it") from None
            raise BagError(f"{self.path}: unreadable or truncated bag: {exc}") from None
        except Exception as exc:  # rosbags raises plain errors for some malformed files
            raise BagError(f"{self.path}: unreadable bag: {type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
        self.custom_data: dict[str, str] = _read_custom_data(meta)
        if self.custom_data.get(RECORDING_KEY) == "open":
            self._reader.close()
            raise BagError(f"{self.path}: the recording was not closed (recorder killed?); "
                           f"`hdforce bag repair {self.path}` recovers it")
        files = _storage_files(self.path)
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


def _read_custom_data(meta: Path) -> dict[str, str]:
    from ruamel.yaml import YAML

    try:
        data = YAML(typ="safe").load(meta.read_text("utf8"))
        custom = data["rosbag2_bagfile_information"].get("custom_data") or {}
        return {str(k): str(v) for k, v in custom.items()}
    except Exception:
        return {}


def _read_topic_metadata(meta: Path) -> dict[str, dict[str, Any]]:
    from ruamel.yaml import YAML

    try:
        data = YAML(typ="safe").load(meta.read_text("utf8"))
        topics = data["rosbag2_bagfile_information"].get("topics_with_message_count") or []
        return {t["topic_metadata"]["name"]: dict(t["topic_metadata"]) for t in topics}
    except Exception:
        return {}


# ---------------------------------------------------------------------------------------------
# Salvage and repair


@dataclass
class _Salvaged:
    #: topic -> (msgtype, qos list, msgdef text or None, rihs01 or None)
    topics: dict[str, tuple[str, list[Any], str | None, str | None]]
    messages: list[tuple[str, int, bytes]]
    note: str = ""


def _u16(b: bytes, o: int) -> int:
    return int.from_bytes(b[o:o + 2], "little")


def _u32(b: bytes, o: int) -> int:
    return int.from_bytes(b[o:o + 4], "little")


def _u64(b: bytes, o: int) -> int:
    return int.from_bytes(b[o:o + 8], "little")


def _string(b: bytes, o: int) -> tuple[str, int]:
    n = _u32(b, o)
    if o + 4 + n > len(b):
        raise IndexError("string past the end of its record")
    return b[o + 4:o + 4 + n].decode("utf8"), o + 4 + n


def _salvage_mcap(file: Path) -> _Salvaged:
    from rosbags.rosbag2.metadata import parse_qos

    data = file.read_bytes()
    if not data.startswith(_MCAP_MAGIC):
        raise BagError(f"{file}: not an mcap file (bad magic)")
    schemas: dict[int, tuple[str, str]] = {}
    channels: dict[int, tuple[str, str, list[Any]]] = {}
    messages: list[tuple[int, int, bytes]] = []
    note = ""

    def records(buf: bytes, pos: int, end: int, top: bool) -> tuple[int, bool]:
        """Parse records of buf[pos:end]; (position reached, stopped at a data end)."""
        nonlocal note
        while pos + 9 <= end:
            op = buf[pos]
            length = _u64(buf, pos + 1)
            body = pos + 9
            stop = body + length
            if stop > end:
                if top and op == 0x06:
                    _chunk(buf, body, end, partial=True)
                note = f"cut a truncated record (op 0x{op:02x}) at byte {pos}"
                return pos, False
            if op == 0x03:
                sid = _u16(buf, body)
                name, o = _string(buf, body + 2)
                _enc, o = _string(buf, o)
                n = _u32(buf, o)
                schemas[sid] = (name, buf[o + 4:o + 4 + n].decode("utf8"))
            elif op == 0x04:
                cid = _u16(buf, body)
                sid = _u16(buf, body + 2)
                topic, o = _string(buf, body + 4)
                _enc, o = _string(buf, o)
                map_end = o + 4 + _u32(buf, o)
                o += 4
                qos: list[Any] = []
                while o < min(map_end, stop):
                    key, o = _string(buf, o)
                    value, o = _string(buf, o)
                    if key == "offered_qos_profiles":
                        try:
                            qos = parse_qos(value)
                        except Exception:
                            qos = []
                msgtype = schemas.get(sid, ("", ""))[0]
                channels[cid] = (topic, msgtype, qos)
            elif op == 0x05:
                cid = _u16(buf, body)
                log_time = _u64(buf, body + 6)
                messages.append((cid, log_time, bytes(buf[body + 22:stop])))
            elif op == 0x06 and top:
                _chunk(buf, body, stop, partial=False)
            elif op in (0x0F, 0x02) and top:
                return stop, True
            pos = stop
        if pos != end and top:
            note = f"cut a truncated record header at byte {pos}"
        return pos, False

    def _chunk(buf: bytes, body: int, end: int, partial: bool) -> None:
        nonlocal note
        if body + 32 > end:
            return
        crc = _u32(buf, body + 24)
        try:
            compression, o = _string(buf, body + 28)
        except (IndexError, UnicodeDecodeError):
            return
        if o + 8 > end:
            return
        size = _u64(buf, o)
        o += 8
        payload = buf[o:min(o + size, end)]
        if compression == "":
            if not partial and crc and zlib.crc32(payload) != crc:
                note = "a chunk failed its CRC; its messages were dropped"
                return
            inner = bytes(payload)
        elif partial:
            return
        else:
            from rosbags.rosbag2.storage_mcap import decompress

            try:
                inner = decompress(bytes(payload), compression, _u64(buf, body + 16), crc)
            except Exception:
                note = "a compressed chunk could not be decompressed; its messages were dropped"
                return
        records(inner, 0, len(inner), top=False)

    try:
        records(data, len(_MCAP_MAGIC), len(data), top=True)
    except (IndexError, UnicodeDecodeError) as exc:
        raise BagError(f"{file}: malformed mcap record: {exc}") from None
    topics: dict[str, tuple[str, list[Any], str | None, str | None]] = {}
    names: dict[int, str] = {}
    msgdefs = {name: text for name, text in schemas.values()}
    for cid, (topic, msgtype, qos) in channels.items():
        names[cid] = topic
        topics.setdefault(topic, (msgtype, qos, msgdefs.get(msgtype), None))
    out = [(names[cid], ts, d) for cid, ts, d in messages if cid in names]
    return _Salvaged(topics, out, note)


def _salvage_sqlite(file: Path) -> _Salvaged:
    from rosbags.rosbag2.metadata import parse_qos

    try:
        conn = sqlite3.connect(f"file:{file}", uri=True)
        try:
            defs = {row[0]: (row[1], row[2]) for row in conn.execute(
                "SELECT topic_type, encoded_message_definition, type_description_hash "
                "FROM message_definitions")}
            topics: dict[str, tuple[str, list[Any], str | None, str | None]] = {}
            names: dict[int, str] = {}
            for tid, name, msgtype, qos_text, rihs in conn.execute(
                    "SELECT id, name, type, offered_qos_profiles, type_description_hash "
                    "FROM topics"):
                try:
                    qos = parse_qos(qos_text)
                except Exception:
                    qos = []
                msgdef = defs.get(msgtype, (None, None))[0]
                topics[name] = (msgtype, qos, msgdef, rihs or None)
                names[tid] = name
            messages = [(names[tid], int(ts), bytes(d)) for tid, ts, d in conn.execute(
                "SELECT topic_id, timestamp, data FROM messages ORDER BY id") if tid in names]
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        raise BagError(f"{file}: not a readable rosbag2 sqlite3 database: {exc}") from None
    return _Salvaged(topics, messages)


@dataclass(frozen=True)
class RepairReport:
    """What :func:`repair_bag` did."""

    path: Path
    damaged: Path | None
    messages: int
    topics: int
    note: str
    repaired: bool


def bag_is_sound(path: Path) -> bool:
    """Whether rosbags opens the bag and reads every message (and it is not provisional)."""
    try:
        with BagReader(path) as r:
            for _ in r.messages():
                pass
    except BagError:
        return False
    return True


def repair_bag(path: Path | str, *, force: bool = False) -> RepairReport:
    """Turn what a killed recorder left in ``path`` into a bag rosbags opens.

    The damaged original is moved to ``<path>.damaged`` (which must not exist). A bag that is
    already sound is left alone unless ``force``.

    Raises
    ------
    BagError
        Missing directory, no storage file, a foreign file, or a type unknown to the typestore.
    """
    from rosbags.rosbag2.errors import WriterError

    path = Path(path)
    _check_dir(path)
    if not force and bag_is_sound(path):
        with BagReader(path) as r:
            count, ntopics = r.message_count, len(r.topics)
        return RepairReport(path, None, count, ntopics, "the bag is sound; nothing to repair",
                            False)
    meta = path / "metadata.yaml"
    custom = _read_custom_data(meta) if meta.exists() else {}
    meta_topics = _read_topic_metadata(meta) if meta.exists() else {}
    files = _storage_files(path)
    if not files:
        raise BagError(f"{path}: no .mcap or .db3 storage file in the bag directory")
    if len(files) > 1:
        raise BagError(f"{path}: several storage files ({', '.join(f.name for f in files)}); "
                       f"repair handles single-file bags")
    file = files[0]
    storage = "mcap" if file.suffix == ".mcap" else "sqlite3"
    salvaged = _salvage_mcap(file) if storage == "mcap" else _salvage_sqlite(file)
    damaged = path.with_name(path.name + ".damaged")
    if damaged.exists():
        raise BagError(f"{damaged}: exists already (an earlier repair?); move it away first")
    # Written under a temporary parent with the bag's own name (rosbags names its file after
    # the directory), then moved into place.
    tmp_parent = path.with_name(f".{path.name}.repair-{os.getpid()}")
    if tmp_parent.exists():
        shutil.rmtree(tmp_parent)
    tmp_parent.mkdir()
    tmp = tmp_parent / path.name
    store = typestore()
    try:
        writer = BagWriter(tmp, storage, flush_interval=1e9)
        for topic, (msgtype, qos, msgdef, rihs) in salvaged.topics.items():
            if not msgtype:
                raise BagError(f"{file}: topic {topic} has no message type")
            known = known_type(msgtype)
            if rihs is None:
                rihs = meta_topics.get(topic, {}).get("type_description_hash") or None
            if rihs is None and known:
                rihs = store.hash_rihs01(msgtype)
            if msgdef is None and known:
                msgdef = store.generate_msgdef(msgtype, ros_version=2)[0]
            if msgdef is None or rihs is None:
                raise BagError(f"{file}: topic {topic}: type {msgtype!r} is unknown to the "
                               f"ROS 2 Jazzy typestore and the bag lacks its definition")
            writer._add_raw(topic, msgtype, qos, msgdef, rihs)
        for topic, ts, data in salvaged.messages:
            writer.write(topic, data, ts)
        custom.pop(RECORDING_KEY, None)
        for k, v in custom.items():
            writer.set_custom_data(k, v)
        note = salvaged.note or "storage file complete up to its last record"
        writer.set_custom_data("hdforce.repaired",
                               f"{len(salvaged.messages)} messages salvaged; {note}")
        writer.close()
    except (WriterError, OSError) as exc:
        shutil.rmtree(tmp_parent, ignore_errors=True)
        raise BagError(f"{path}: repair failed: {exc}") from None
    except BaseException:
        shutil.rmtree(tmp_parent, ignore_errors=True)
        raise
    os.replace(path, damaged)
    os.replace(tmp, path)
    tmp_parent.rmdir()
    return RepairReport(path, damaged, len(salvaged.messages), len(salvaged.topics),
                        salvaged.note, True)
