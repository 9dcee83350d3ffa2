"""The fixed-layout CDR codec of the nodes (flexarm_msgs_cfg.cdr) against rclpy's own
(de)serialization, byte for byte, and its refusal of messages it cannot use."""
from __future__ import annotations

import random
import struct
import time

import numpy as np
import pytest

from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.robot import COORD_NAMES, JOINT_NAMES, MODE_NAMES

rclpy = pytest.importorskip("rclpy")
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

LAYOUTS = [(contract.TOPICS[k].names, contract.TOPICS[k].fields)
           for k in ("joint_states", "elastic_states", "effort_command", "desired_state")]
STAMPS = [0, 1, 999_999_999, 1_000_000_000, 123_456_789_012, 1_797_065_755_861_329_766]


def _msg(stamp_ns, names, values: dict, frame_id=""):
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.header.frame_id = frame_id
    m.name = list(names)
    for f in cdr.JOINT_STATE_FIELDS:
        setattr(m, f, [float(x) for x in values.get(f, [])])
    return m


def _values(names, fields, rng):
    return {f: rng.normal(size=len(names)) * 10.0 ** rng.integers(-8, 8) for f in fields}


def _masked(buf: bytes, padding) -> bytes:
    b = bytearray(buf)
    for a, e in padding:
        b[a:e] = b"\0" * (e - a)
    return bytes(b)


@pytest.mark.parametrize("names,fields", LAYOUTS)
@pytest.mark.parametrize("stamp", STAMPS)
def test_encode_equals_rclpy(names, fields, stamp):
    rng = np.random.default_rng(stamp % 1000)
    codec = cdr.JointStateCodec(names, fields)
    vals = _values(names, fields, rng)
    mine = codec.encode(stamp, **vals)
    ref = _msg(stamp, names, vals)
    # rclpy reads our bytes as the message ...
    assert deserialize_message(mine, JointState) == ref
    # ... and writes the same bytes (up to alignment padding, which Fast DDS leaves
    # uninitialised, and trailing bytes serialize_message may append)
    theirs = serialize_message(ref)
    assert len(theirs) >= len(mine)
    assert _masked(theirs[:len(mine)], codec.padding) == _masked(mine, codec.padding)
    # and we read rclpy's bytes back (fast path for the exact length, general otherwise)
    stamp2, got = codec.decode(theirs[:len(mine)])
    assert stamp2 == stamp
    assert codec.is_own_layout(theirs[:len(mine)])
    for f in fields:
        np.testing.assert_array_equal(got[f], vals[f])
    stamp3, got3 = codec.decode(theirs)
    assert stamp3 == stamp
    for f in fields:
        np.testing.assert_array_equal(got3[f], vals[f])


def test_general_parser_accepts_other_layouts():
    """frame_id, other name order, extra joints, empty unrequired fields: all read by name."""
    codec = cdr.JointStateCodec(JOINT_NAMES, ("position", "velocity", "effort"),
                                required=("position", "velocity"))
    m = _msg(5_000_000_123, ["gripper", "joint2", "joint1"],
             {"position": [9.0, 2.0, 1.0], "velocity": [8.0, 4.0, 3.0]}, frame_id="base_link")
    stamp, got = codec.decode(serialize_message(m))
    assert stamp == 5_000_000_123
    np.testing.assert_array_equal(got["position"], [1.0, 2.0])
    np.testing.assert_array_equal(got["velocity"], [3.0, 4.0])
    rec = cdr.decode_joint_state(serialize_message(m))
    assert rec.frame_id == "base_link" and rec.names == ("gripper", "joint2", "joint1")
    assert len(rec.effort) == 0


def _be_joint_state(sec, nsec, names, arrays):
    """A big-endian (CDR_BE) JointState, written by hand."""
    out = bytearray(b"\x00\x00\x00\x00")

    def align(n):
        out.extend(b"\0" * ((-(len(out) - 4)) % n))

    def u32(v):
        align(4)
        out.extend(struct.pack(">I", v))

    def string(s):
        u32(len(s) + 1)
        out.extend(s.encode() + b"\0")
    align(4)
    out.extend(struct.pack(">iI", sec, nsec))
    string("")
    u32(len(names))
    for n in names:
        string(n)
    for a in arrays:
        u32(len(a))
        if a:
            align(8)
            out.extend(struct.pack(f">{len(a)}d", *a))
    return bytes(out)


def test_big_endian_is_read():
    b = _be_joint_state(3, 7, ["joint1", "joint2"], [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    stamp, got = cdr.JointStateCodec(JOINT_NAMES).decode(b)
    assert stamp == 3_000_000_007
    np.testing.assert_array_equal(got["effort"], [5.0, 6.0])


@pytest.mark.parametrize("names,values,why", [
    (["joint1", "jointX"], {"position": [1, 2], "velocity": [1, 2], "effort": [1, 2]}, "lack"),
    (["joint1"], {"position": [1], "velocity": [1], "effort": [1]}, "lack"),
    (["joint1", "joint2"], {"position": [1, 2], "velocity": [], "effort": [1, 2]}, "velocity"),
    (["joint1", "joint2"], {"position": [1, 2, 3], "velocity": [1, 2], "effort": [1, 2]},
     "position"),
    (["joint1", "joint1"], {"position": [1, 2], "velocity": [1, 2], "effort": [1, 2]},
     "duplicate"),
])
def test_wrong_messages_rejected_with_reason(names, values, why):
    codec = cdr.JointStateCodec(JOINT_NAMES)
    b = serialize_message(_msg(1, names, values))
    with pytest.raises(cdr.CdrError, match=why):
        codec.decode(b)


@pytest.mark.parametrize("names,fields", LAYOUTS)
def test_own_layout_is_every_structural_byte_and_no_padding(names, fields):
    """The fast path takes a message only when every byte but the stamp, the values and the
    alignment padding (any bytes from other writers) is our template's, and reads it as the
    general parser does."""
    codec = cdr.JointStateCodec(names, fields)
    good = codec.encode(1_234_567_890_123, **_values(names, fields, np.random.default_rng(3)))
    free = set(range(cdr._HDR, cdr._HDR + 8))          # the stamp
    for f, off in codec.offsets.items():
        free |= set(range(off, off + 8 * len(names)))  # the values
    padding = {i for a, b in codec.padding for i in range(a, b)}
    free |= padding | {2, 3}                           # encapsulation options: not compared
    for i in range(len(good)):
        b = bytearray(good)
        b[i] ^= 0x5A
        assert codec.is_own_layout(bytes(b)) == (i in free), i
    noisy = bytearray(good)
    for i in padding:
        noisy[i] = 0xEE
    assert codec.is_own_layout(bytes(noisy))
    assert not codec.is_own_layout(good + b"\0") and not codec.is_own_layout(good[:-1])
    stamp, got = codec.decode(bytes(noisy))
    rec = cdr.decode_joint_state(bytes(noisy))
    stamp_own, values = codec.decode_own(bytes(noisy))
    assert stamp_own == stamp == rec.stamp_ns
    want = [v for f in codec.required for v in getattr(rec, f).tolist()]
    assert [struct.pack("<d", v) for v in values] == [struct.pack("<d", v) for v in want]
    assert all(type(v) is float for v in values)


def test_truncated_and_garbage_never_crash():
    codec = cdr.JointStateCodec(MODE_NAMES, ("position", "velocity"))
    good = codec.encode(42, position=[1, 2, 3, 4], velocity=[5, 6, 7, 8])
    for n in range(len(good)):
        with pytest.raises(cdr.CdrError):
            codec.decode(good[:n])
    rng = random.Random(1)
    ok = 0
    for _ in range(3000):
        b = bytearray(good)
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        try:
            codec.decode(bytes(b))
            ok += 1
        except cdr.CdrError:
            pass
    for _ in range(500):
        try:
            codec.decode(bytes(rng.randrange(256) for _ in range(rng.randint(0, 300))))
        except cdr.CdrError:
            pass
    assert ok > 0   # value bytes flipped: still a valid message
    with pytest.raises(cdr.CdrError, match="encapsulation"):
        codec.decode(b"\x00\x07\x00\x00" + good[4:])


def test_clock_and_float64_multiarray():
    for stamp in STAMPS:
        b = cdr.encode_clock(stamp)
        m = deserialize_message(b, Clock)
        assert m.clock.sec * 1_000_000_000 + m.clock.nanosec == stamp
        assert cdr.decode_clock(b) == stamp
        assert serialize_message(m)[:len(b)] == b
    c = cdr.Float64ArrayCodec(2)
    b = c.encode([1.5, -2.25])
    m = deserialize_message(b, Float64MultiArray)
    assert list(m.data) == [1.5, -2.25] and m.layout.dim == [] and m.layout.data_offset == 0
    dims, off, data = cdr.decode_float64_multiarray(serialize_message(m))
    assert dims == [] and off == 0 and list(data) == [1.5, -2.25]
    with pytest.raises(cdr.CdrError):
        cdr.split_stamp(2 ** 31 * 1_000_000_000)


def test_desired_state_layout_has_six_names():
    assert contract.TOPICS["desired_state"].names == COORD_NAMES
