"""Repair of a bag a killed recorder left behind (see :mod:`hdforce.bag`, "Repair").

:func:`repair_bag` salvages every complete record of the storage file (a truncated last record
or chunk is cut off; the messages of a partly written uncompressed chunk are kept up to the last
complete one), and rewrites a proper bag with rosbags' writer: index, summary, footer and
``metadata.yaml``. The damaged original is kept as ``<BAG>.damaged``.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hdforce.bag import (
    MCAP_MAGIC,
    RECORDING_KEY,
    BagReader,
    BagWriter,
    check_bag_dir,
    known_type,
    read_custom_data,
    read_topic_metadata,
    storage_files,
    typestore,
)
from hdforce.errors import BagError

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
    if not data.startswith(MCAP_MAGIC):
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
        records(data, len(MCAP_MAGIC), len(data), top=True)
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
    check_bag_dir(path)
    if not force and bag_is_sound(path):
        with BagReader(path) as r:
            count, ntopics = r.message_count, len(r.topics)
        return RepairReport(path, None, count, ntopics, "the bag is sound; nothing to repair",
                            False)
    meta = path / "metadata.yaml"
    custom = read_custom_data(meta) if meta.exists() else {}
    meta_topics = read_topic_metadata(meta) if meta.exists() else {}
    files = storage_files(path)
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
            writer.add_raw_topic(topic, msgtype, qos, msgdef, rihs)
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
