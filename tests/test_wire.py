"""hdforce.wire against rclpy's own CDR (de)serialization, the independent reference."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from hdforce.link_auth import LinkAuth
from hdforce.wire import (
    JointStateFields,
    JointStateTemplate,
    WireError,
    decode_joint_state,
    encode_joint_state,
)

names_st = st.lists(st.text(st.characters(codec="utf-8", exclude_characters="\x00"),
                            max_size=12), max_size=4)
floats_st = st.lists(st.floats(allow_nan=False, width=64), max_size=5)


def _message(sec: int, nanosec: int, frame: str, names: list[str], pos: list[float],
             vel: list[float], eff: list[float]) -> JointState:
    msg = JointState()
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = frame
    msg.name = names
    msg.position = pos
    msg.velocity = vel
    msg.effort = eff
    return msg


def _same(fields: JointStateFields, msg: JointState) -> None:
    assert fields == JointStateFields.of(msg)


@settings(max_examples=150, deadline=None)
@given(st.integers(-2**31, 2**31 - 1), st.integers(0, 10**9 - 1), st.text(max_size=40).filter(
    lambda s: "\x00" not in s), names_st, floats_st, floats_st, floats_st)
@example(3, 5, "a" * 32, ["joint1"], [], [], [1.5])
@example(0, 0, "", [], [], [], [])
def test_decode_reads_what_rclpy_writes(sec: int, nanosec: int, frame: str, names: list[str],
                                        pos: list[float], vel: list[float],
                                        eff: list[float]) -> None:
    msg = _message(sec, nanosec, frame, names, pos, vel, eff)
    fields = decode_joint_state(serialize_message(msg))
    _same(fields, msg)
    # ... and rclpy reads what encode writes
    back = deserialize_message(encode_joint_state(fields), JointState)
    _same(fields, back)


def test_non_finite_values_survive_the_round_trip() -> None:
    msg = _message(1, 2, "", ["j"], [math.nan], [math.inf], [-math.inf])
    f = decode_joint_state(serialize_message(msg))
    assert math.isnan(f.position[0]) and f.velocity == (math.inf,) and f.effort == (-math.inf,)


@pytest.mark.parametrize("shape", [(1, 0, 0), (1, 1, 0), (0, 0, 1), (5, 0, 0), (2, 3, 1)])
@pytest.mark.parametrize("tagged", [False, True])
def test_template_fill_is_the_encoding_of_its_fields(shape: tuple[int, int, int],
                                                     tagged: bool) -> None:
    names = ["joint1", "j2x"]
    tpl = JointStateTemplate(names, *shape, tagged=tagged)
    for k, ns in enumerate((0, 999_999_999, 1_000_000_000, 12_345_678_901)):
        pos = tuple(0.1 * k + i for i in range(shape[0]))
        vel = tuple(-0.2 * k - i for i in range(shape[1]))
        eff = tuple(3.0 + k + i for i in range(shape[2]))
        tag = f"{k:032x}" if tagged else None
        data = tpl.fill(ns, pos, vel, eff, tag=tag)
        sec, nanosec = divmod(ns, 1_000_000_000)
        want = JointStateFields(sec, nanosec, tag or "", tuple(names), pos, vel, eff)
        assert data == encode_joint_state(want)
        _same(want, deserialize_message(data, JointState))


def test_template_refuses_a_wrong_length_or_tag() -> None:
    tpl = JointStateTemplate(["j"], 1)
    with pytest.raises(ValueError, match="1 values for a field of 0"):
        tpl.fill(0, (1.0,), (2.0,))
    with pytest.raises(ValueError, match="tagged template"):
        tpl.fill(0, (1.0,), tag="0" * 32)


def test_big_endian_encapsulation() -> None:
    # written by hand from the XCDR1 rules (big-endian): stamp, frame_id "", one name "ab",
    # position [1.5], no velocity, effort [-2.0]
    body = struct.pack(">iII", 7, 9, 1) + b"\x00" + b"\x00" * 3
    body += struct.pack(">II", 1, 3) + b"ab\x00" + b"\x00"
    body += struct.pack(">I", 1) + struct.pack(">d", 1.5)     # at offset 32: aligned
    body += struct.pack(">I", 0) + struct.pack(">I", 1) + struct.pack(">d", -2.0)
    f = decode_joint_state(b"\x00\x00\x00\x00" + body)
    assert f == JointStateFields(7, 9, "", ("ab",), (1.5,), (), (-2.0,))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=120), st.integers(0, 100))
def test_any_bytes_decode_or_raise_wire_error(junk: bytes, cut: int) -> None:
    valid = serialize_message(_message(1, 2, "x" * 32, ["joint1"], [0.5], [], []))
    for data in (junk, valid[:cut], b"\x00\x01\x00\x00" + junk, valid[:16] + junk):
        try:
            decode_joint_state(data)
        except WireError as exc:
            assert str(exc).startswith("JointState CDR:")


def test_a_truncated_message_is_a_wire_error() -> None:
    valid = serialize_message(_message(1, 2, "", ["joint1"], [0.5], [], []))
    with pytest.raises(WireError, match=r"truncated|past the end"):
        decode_joint_state(valid[:40])
    with pytest.raises(WireError, match="encapsulation"):
        decode_joint_state(b"\x07" + valid[1:])


def test_tag_of_fields_is_the_tag_of_the_message() -> None:
    auth = LinkAuth(bytes(range(32)))
    msg = _message(4, 5, "", ["joint2"], [0.25], [], [])
    auth.sign(msg, "/joint2/link_encoder")
    fields = decode_joint_state(serialize_message(msg))
    assert auth.verify_fields(fields, "/joint2/link_encoder")
    assert not auth.verify_fields(fields, "/joint1/link_encoder")
    tampered = JointStateFields(4, 5, fields.frame_id, ("joint2",), (0.26,), (), ())
    assert not auth.verify_fields(tampered, "/joint2/link_encoder")


def test_a_stamp_past_a_second_of_nanoseconds_is_a_wire_error() -> None:
    good = encode_joint_state(JointStateFields(2**31 - 1, 999_999_999, "", ("j",), (), (), ()))
    assert decode_joint_state(good).nanosec == 999_999_999
    bad = bytearray(good)
    struct.pack_into("<I", bad, 8, 1_000_000_000)
    with pytest.raises(WireError, match="nanosec 1000000000 is not below 1e9"):
        decode_joint_state(bytes(bad))
    # rclpy writes such a stamp without complaint: the reader is where it is caught
    with pytest.raises(WireError, match="not below 1e9"):
        decode_joint_state(serialize_message(_message(0, 2**32 - 1, "", ["j"], [], [], [])))


def test_a_tagged_template_never_reuses_the_last_tag() -> None:
    tpl = JointStateTemplate(["j"], 1, tagged=True)
    tpl.fill(0, (1.0,), tag="a" * 32)
    with pytest.raises(ValueError, match="needs the tag of every sample"):
        tpl.fill(1_000_000, (2.0,))
