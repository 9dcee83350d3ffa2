"""The wire format of the feedback command (flexarm_msgs/msg/FeedbackCommand, issue 8): the
project's codec (cdr.encode_feedback / decode_feedback) against rclpy's serialization of the
type colcon generated, byte for byte, and its refusal of messages it cannot use."""
from __future__ import annotations

import random

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.feedback import N_STATE, STATE_NAMES, FeedbackCommand
from flexarm_msgs_cfg.robot import JOINT_NAMES

# The generated type (ros_ws/install/flexarm_msgs, built by scripts/setup): no skip, a missing
# build is a failure.
from flexarm_msgs.msg import FeedbackCommand as FeedbackMsg

STAMPS = [0, 1, 999_999_999, 1_000_000_000, 123_456_789_012, 1_797_065_755_861_329_766]


def _command(rng, stamp_ns=0) -> FeedbackCommand:
    scale = 10.0 ** rng.integers(-8, 8)
    return FeedbackCommand(int(stamp_ns), rng.normal(size=2) * scale, rng.normal(size=N_STATE),
                           rng.normal(size=(2, N_STATE)) * scale, rng.normal(size=2))


def _msg(cmd: FeedbackCommand, joints=JOINT_NAMES, states=STATE_NAMES) -> FeedbackMsg:
    """The same command as the generated message, built field by field from the .msg's names."""
    m = FeedbackMsg()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(cmd.stamp_ns, 1_000_000_000)
    m.joint_names, m.state_names = list(joints), list(states)
    ji = [JOINT_NAMES.index(j) for j in joints]
    si = [STATE_NAMES.index(s) for s in states]
    m.tau0 = [float(v) for v in cmd.tau0[ji]]
    m.x0 = [float(v) for v in cmd.x0[si]]
    m.k = [float(v) for v in cmd.K[np.ix_(ji, si)].ravel()]      # row-major, joints x states
    m.tau_t = [float(v) for v in cmd.tau_t[ji]]
    return m


def _same(a: FeedbackCommand, b: FeedbackCommand) -> None:
    assert a.stamp_ns == b.stamp_ns
    for f in ("tau0", "x0", "K", "tau_t"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), f   # to the bit


def test_contract_names_the_generated_type():
    t = contract.TOPICS["feedback_command"]
    assert t.name == contract.FEEDBACK_COMMAND == "flexarm/feedback_command"
    assert contract.msg_class("feedback_command") is FeedbackMsg
    assert list(FeedbackMsg.get_fields_and_field_types()) == [
        "header", "joint_names", "state_names", "tau0", "x0", "k", "tau_t"]


@pytest.mark.parametrize("stamp", STAMPS)
def test_encode_equals_rclpy(stamp):
    rng = np.random.default_rng(stamp % 1000)
    cmd = _command(rng, stamp)
    mine = cdr.encode_feedback(cmd)
    ref = _msg(cmd)
    assert deserialize_message(mine, FeedbackMsg) == ref
    theirs = serialize_message(ref)
    assert len(theirs) >= len(mine)
    masked = bytearray(theirs[:len(mine)])
    for a, b in cdr._feedback_codec().padding:      # padding: any bytes from other writers
        masked[a:b] = mine[a:b]
    assert bytes(masked) == mine


@pytest.mark.parametrize("stamp", STAMPS)
def test_round_trip_bit_exact_and_same_torque(stamp):
    rng = np.random.default_rng(1 + stamp % 997)
    cmd = _command(rng, stamp)
    back = cdr.decode_feedback(cdr.encode_feedback(cmd))
    _same(back, cmd)
    back_rclpy = cdr.decode_feedback(serialize_message(_msg(cmd)))
    _same(back_rclpy, cmd)
    x, t = rng.normal(size=N_STATE), stamp + 250_000
    assert np.array_equal(back.torque(x, t), cmd.torque(x, t))
    # the decoded arrays are the command's own (not views of the received buffer)
    assert back.K.flags.writeable and back.K.flags.c_contiguous


def test_other_name_orders_are_reordered_by_name():
    rng = np.random.default_rng(7)
    cmd = _command(rng, 42)
    states = list(STATE_NAMES)
    random.Random(3).shuffle(states)
    m = _msg(cmd, joints=JOINT_NAMES[::-1], states=states)
    m.header.frame_id = "base_link"          # another layout: the general parser
    _same(cdr.decode_feedback(serialize_message(m)), cmd)


def _bad(**change) -> bytes:
    m = _msg(_command(np.random.default_rng(0), 5))
    for k, v in change.items():
        setattr(m, k, v)
    return serialize_message(m)


@pytest.mark.parametrize("change, error, why", [
    ({"tau0": [1.0]}, cdr.LengthError, "tau0 has 1 values"),
    ({"x0": [0.0] * 11}, cdr.LengthError, "x0 has 11 values"),
    ({"k": [0.0] * 12}, cdr.LengthError, "k has 12 values"),
    ({"tau_t": []}, cdr.LengthError, "tau_t has 0 values"),
    ({"joint_names": ["joint1", "joint3"]}, cdr.NamesError, "lack"),
    ({"joint_names": ["joint1", "joint1"]}, cdr.NamesError, "duplicate"),
    ({"joint_names": ["joint1", "joint2", "joint3"]}, cdr.NamesError, "exactly"),
    ({"state_names": list(STATE_NAMES[:-1])}, cdr.NamesError, "lack"),
])
def test_wrong_messages_rejected_with_reason(change, error, why):
    with pytest.raises(error, match=why):
        cdr.decode_feedback(_bad(**change))


@pytest.mark.parametrize("change, reason", [
    ({"joint_names": ["shoulder", "elbow"]}, "names"),
    ({"joint_names": ["joint1", "joint1"]}, "names"),
    ({"joint_names": ["joint1"], "tau0": [1.0], "tau_t": [0.0]}, "names"),
    ({"joint_names": ["joint1", "joint2", "joint3"]}, "names"),
    ({"state_names": list(STATE_NAMES[:-1])}, "names"),
    ({"tau0": [1.0]}, "length"), ({"x0": [0.0] * 13}, "length"),
    ({"tau0": [float("nan"), 0.0]}, "nonfinite"),
    ({"tau0": [float("nan"), 0.0], "x0": [0.0] * 13}, "length"),     # length before finiteness
    ({"tau_t": [0.0, float("inf")]}, "nonfinite"),
])
def test_the_plant_intake_counts_a_bad_feedback_command_once(change, reason):
    # the same rule as the effort path (names, length, nonfinite; one reason per command)
    from flexarm_plant.command_guard import CommandGuard, PlantInput
    from flexarm_plant.driver import DriverTick
    g = CommandGuard(JOINT_NAMES, (20.0, 10.0), 10_000_000, track_samples=True)
    inp = PlantInput(g, DriverTick((20.0, 10.0)), lockstep=False)
    ok, why, _ = inp.take_message("feedback_command", _bad(**change), 1_000_000)
    assert not ok and why.reason == reason, why
    assert {k: v for k, v in g.rejected.items() if v} == {reason: 1} and g.accepted == 0


def test_check_judges_every_shape_before_finiteness():
    cmd = _command(np.random.default_rng(2), 7)
    cmd.tau0[0] = np.nan
    bad = cmd.check()
    assert bad.reason is contract.Reject.NONFINITE and str(bad).startswith("nonfinite: tau0")
    cmd.x0 = np.zeros(N_STATE + 1)          # a later array of the wrong length: length first
    bad = cmd.check()
    assert bad.reason is contract.Reject.LENGTH and str(bad).startswith("length: x0")


def test_truncated_and_garbage_never_crash():
    good = cdr.encode_feedback(_command(np.random.default_rng(1), 9))
    for n in range(len(good)):
        with pytest.raises(cdr.CdrError):
            cdr.decode_feedback(good[:n])
    rng = random.Random(5)
    for _ in range(300):
        junk = bytearray(good)
        for _ in range(rng.randint(1, 6)):
            junk[rng.randrange(len(junk))] = rng.randrange(256)
        try:
            cdr.decode_feedback(bytes(junk))
        except cdr.CdrError:
            pass


def test_recordings_carry_the_installed_definition():
    """A recording's ros2msg schema is the installed .msg (mcap_io.message_definition, as
    rosbag2 writes it); an independent reader (rosbags) built from that text alone reads our
    bytes back to the same values."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    from flexarm_tools.recording import mcap_io
    text = mcap_io.message_definition("flexarm_msgs/msg/FeedbackCommand")
    assert "float64[] tau_t" in text and "MSG: std_msgs/Header" in text
    assert mcap_io.type_hash("flexarm_msgs/msg/FeedbackCommand").startswith("RIHS01_")
    store = get_typestore(Stores.EMPTY)
    head, *deps = text.split("=" * 80 + "\n")
    types = get_types_from_msg(head, "flexarm_msgs/msg/FeedbackCommand")
    for dep in deps:
        first, _, body = dep.partition("\n")
        types.update(get_types_from_msg(body, first.removeprefix("MSG: ").strip()))
    store.register(types)
    cmd = _command(np.random.default_rng(11), 1_234_567_890)
    m = store.deserialize_cdr(cdr.encode_feedback(cmd), "flexarm_msgs/msg/FeedbackCommand")
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1, 234_567_890)
    assert tuple(m.joint_names) == JOINT_NAMES and tuple(m.state_names) == STATE_NAMES
    assert np.array_equal(np.asarray(m.k).reshape(2, N_STATE), cmd.K)
    assert np.array_equal(m.tau0, cmd.tau0) and np.array_equal(m.tau_t, cmd.tau_t)
