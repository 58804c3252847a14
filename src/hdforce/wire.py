"""The CDR wire form of sensor_msgs/JointState, read and written without rclpy's message objects.

The 1 kHz loop moves small JointState messages (an encoder reading, a command). Through rclpy
each one is converted between its CDR bytes and a Python message object (``JointState.__init__``,
a ``Header`` and a ``Time`` per message, every field through a checked property): measured on
this project's 2-core machine, ``deserialize_message`` of an encoder reading takes 35 µs and a
``take`` with it 95 µs against 35 µs raw, and ``publish`` of the object 26 µs against 8 µs for
the same bytes. The nodes of the loop therefore subscribe with ``raw=True`` and publish bytes:

* :func:`decode_joint_state` reads any JointState's CDR bytes (little- or big-endian
  encapsulation, any field lengths) into a :class:`JointStateFields`, and raises
  :class:`WireError` (one line: what and where) on bytes that are not one;
* :class:`JointStateTemplate` is a message of a fixed shape (names, field lengths, tag or not)
  encoded once; :meth:`JointStateTemplate.fill` writes the stamp, the values and the tag into
  that buffer in place (``struct.pack_into``) and returns the bytes to publish;
* :func:`encode_joint_state` writes any :class:`JointStateFields` (tests, foreign traffic).

Layout (OMG XCDR1, what rmw_fastrtps writes): a 4-byte encapsulation header (``00 01 00 00``
little-endian, ``00 00 00 00`` big-endian), then ``header.stamp.sec`` (int32),
``header.stamp.nanosec`` (uint32), ``header.frame_id`` (uint32 length including the NUL, the
bytes, the NUL), ``name`` (uint32 count, then each string as above, each length aligned to 4),
and ``position``, ``velocity``, ``effort`` (uint32 count, then float64 values aligned to 8).
Alignment is relative to the first byte after the encapsulation header. Bytes after the last
field are ignored (rmw_fastrtps hands out a buffer padded past the message).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from hdforce.errors import HdforceError

#: Nanoseconds per second (the stamps are integer nanoseconds).
NS_PER_S = 1_000_000_000
#: Encapsulation header of little-endian plain CDR.
CDR_LE = b"\x00\x01\x00\x00"
_BODY = 4                               # the first byte after the encapsulation header
_U32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_STAMP = {"<": struct.Struct("<iII"), ">": struct.Struct(">iII")}
_STAMP_LE = struct.Struct("<iI")


class WireError(HdforceError):
    """Bytes that are not a CDR-encoded sensor_msgs/JointState."""


@dataclass(frozen=True, slots=True)
class JointStateFields:
    """The fields of one sensor_msgs/JointState.

    Attributes
    ----------
    sec, nanosec : int
        ``header.stamp``.
    frame_id : str
        ``header.frame_id`` (the link tag of :mod:`hdforce.link_auth`, or empty).
    names : tuple of str
        Joint names.
    position, velocity, effort : tuple of float
        rad, rad/s, N·m; each of any length (an encoder reading has no effort, a command only
        effort).
    """

    sec: int
    nanosec: int
    frame_id: str
    names: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]

    @property
    def stamp_ns(self) -> int:
        """``header.stamp`` in integer nanoseconds."""
        return self.sec * NS_PER_S + self.nanosec

    @classmethod
    def of(cls, msg: bytes | bytearray | memoryview | Any) -> JointStateFields:
        """The fields of a JointState given as CDR bytes or as an rclpy message object."""
        if isinstance(msg, (bytes, bytearray, memoryview)):
            return decode_joint_state(msg)
        s = msg.header.stamp
        return cls(int(s.sec), int(s.nanosec), str(msg.header.frame_id), tuple(msg.name),
                   tuple(msg.position), tuple(msg.velocity), tuple(msg.effort))


def _align(offset: int, to: int) -> int:
    rel = offset - _BODY
    return _BODY + (rel + to - 1) // to * to


def decode_joint_state(data: bytes | bytearray | memoryview) -> JointStateFields:
    """Read the CDR bytes of a sensor_msgs/JointState.

    Raises
    ------
    WireError
        Too short, a length past the end, an unknown encapsulation or a name that is not UTF-8.
    """
    n_bytes = len(data)
    if n_bytes < 16:
        raise WireError(f"JointState CDR: {n_bytes} bytes, at least 16 needed")
    if data[0] != 0 or data[1] not in (0, 1):
        raise WireError(f"JointState CDR: unknown encapsulation {bytes(data[:2]).hex()}")
    e = "<" if data[1] == 1 else ">"
    u32 = _U32[e]
    try:
        sec, nanosec, length = _STAMP[e].unpack_from(data, _BODY)
        if nanosec >= NS_PER_S:
            raise WireError(f"JointState CDR: header.stamp.nanosec {nanosec} is not below 1e9")
        off = _BODY + 12
        frame_id = _string(data, off, length)
        off = _align(off + length, 4)
        (count,) = u32.unpack_from(data, off)
        off += 4
        if count > (n_bytes - off) // 4:        # each name takes at least its length word
            raise WireError(f"JointState CDR: {count} names in {n_bytes} bytes")
        names = []
        for _ in range(count):
            (length,) = u32.unpack_from(data, off)
            names.append(_string(data, off + 4, length))
            off = _align(off + 4 + length, 4)
        arrays = []
        for field in ("position", "velocity", "effort"):
            (count,) = u32.unpack_from(data, off)
            off += 4
            if count:
                off = _align(off, 8)
                if off + 8 * count > n_bytes:
                    raise WireError(f"JointState CDR: {field} of {count} values runs past the "
                                    f"end ({n_bytes} bytes)")
                arrays.append(struct.unpack_from(f"{e}{count}d", data, off))
                off += 8 * count
            else:
                arrays.append(())
    except struct.error:
        raise WireError(f"JointState CDR: truncated ({n_bytes} bytes)") from None
    return JointStateFields(sec, nanosec, frame_id, tuple(names), *arrays)


def _string(data: bytes | bytearray | memoryview, off: int, length: int) -> str:
    if length == 0:
        return ""
    end = off + length
    if end > len(data):
        raise WireError(f"JointState CDR: a string of {length} bytes runs past the end "
                        f"({len(data)} bytes)")
    try:
        return bytes(data[off:end - 1]).decode("utf-8")
    except UnicodeDecodeError:
        raise WireError("JointState CDR: a string that is not UTF-8") from None


def encode_joint_state(fields: JointStateFields) -> bytes:
    """The little-endian CDR bytes of ``fields`` (what rmw_fastrtps writes, padding zeroed)."""
    out = bytearray(CDR_LE)
    _put_stamp(out, fields.sec, fields.nanosec)
    _put_string(out, fields.frame_id)
    _pad(out, 4)
    out += _U32["<"].pack(len(fields.names))
    for name in fields.names:
        _put_string(out, name)
        _pad(out, 4)
    for values in (fields.position, fields.velocity, fields.effort):
        _pad(out, 4)
        out += _U32["<"].pack(len(values))
        if values:
            _pad(out, 8)
            out += struct.pack(f"<{len(values)}d", *values)
    return bytes(out)


def _put_stamp(out: bytearray, sec: int, nanosec: int) -> None:
    out += _STAMP_LE.pack(sec, nanosec)


def _put_string(out: bytearray, text: str) -> None:
    raw = text.encode("utf-8") + b"\x00"
    out += _U32["<"].pack(len(raw)) + raw


def _pad(out: bytearray, to: int) -> None:
    out += bytes(_align(len(out), to) - len(out))


class JointStateTemplate:
    """A JointState of a fixed shape, encoded once and rewritten in place each sample.

    Parameters
    ----------
    names : sequence of str
        The joint names (fixed).
    n_position, n_velocity, n_effort : int
        Lengths of the three value fields (fixed).
    tagged : bool
        Reserve a 32-character ``header.frame_id`` for the link tag; else it is empty.

    Notes
    -----
    :meth:`fill` costs a few ``pack_into`` calls and one copy of ~100 bytes; the message it
    returns is identical, byte for byte, to :func:`encode_joint_state` of the same fields.
    """

    #: Characters of the tag in ``header.frame_id`` (hdforce.link_auth.TAG_CHARS).
    TAG_CHARS = 32

    def __init__(self, names: Sequence[str], n_position: int = 0, n_velocity: int = 0,
                 n_effort: int = 0, *, tagged: bool = False) -> None:
        self.names = tuple(names)
        self.shape = (n_position, n_velocity, n_effort)
        frame = "0" * self.TAG_CHARS if tagged else ""
        fields = JointStateFields(0, 0, frame, self.names, (0.0,) * n_position,
                                  (0.0,) * n_velocity, (0.0,) * n_effort)
        self._buf = bytearray(encode_joint_state(fields))
        self.tagged = tagged
        # where the variable parts sit, found by walking the layout once
        off = _align(_BODY + 12 + (len(frame) + 1), 4)
        self._tag_offset = _BODY + 12     # the first character of header.frame_id
        off += 4
        for name in self.names:
            off = _align(off + 4 + len(name.encode("utf-8")) + 1, 4)
        self._value_offsets: list[int] = []
        self._packers: list[struct.Struct] = []
        for count in self.shape:
            off += 4
            if count:
                off = _align(off, 8)
            self._value_offsets.append(off)
            self._packers.append(struct.Struct(f"<{count}d"))
            off += 8 * count
        if off != len(self._buf):       # the walk and the encoder must agree
            raise AssertionError(f"JointStateTemplate: layout walk ended at {off}, the "
                                 f"encoding has {len(self._buf)} bytes")

    def fill(self, ns: int, position: Sequence[float] = (), velocity: Sequence[float] = (),
             effort: Sequence[float] = (), tag: str | None = None) -> bytes:
        """The message bytes with stamp ``ns`` (integer nanoseconds) and these values.

        Raises
        ------
        ValueError
            A value field of another length than the template's, a tag given to an untagged
            template (or of the wrong length), or none given to a tagged one (the previous
            sample's tag must never go out with new values).
        """
        if self.tagged and tag is None:
            raise ValueError("JointStateTemplate: a tagged template needs the tag of every "
                             "sample it fills")
        buf = self._buf
        sec, nanosec = divmod(ns, NS_PER_S)
        _STAMP_LE.pack_into(buf, _BODY, sec, nanosec)
        for values, off, packer, count in zip((position, velocity, effort),
                                               self._value_offsets, self._packers, self.shape,
                                               strict=True):
            if len(values) != count:
                raise ValueError(f"JointStateTemplate: {len(values)} values for a field of "
                                 f"{count}")
            if count:
                packer.pack_into(buf, off, *values)
        if tag is not None:
            self.set_tag(tag)
        return bytes(buf)

    def set_tag(self, tag: str) -> None:
        """Write the 32-character tag into ``header.frame_id`` of the buffer."""
        if not self.tagged or len(tag) != self.TAG_CHARS:
            raise ValueError(f"JointStateTemplate: a tag of {self.TAG_CHARS} characters needs "
                             f"a tagged template (got {len(tag)} characters)")
        off = self._tag_offset
        self._buf[off:off + self.TAG_CHARS] = tag.encode("ascii")

    def current(self) -> bytes:
        """The bytes as last filled."""
        return bytes(self._buf)

