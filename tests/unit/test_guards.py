"""The driver-side command guard and the controller's state supervisor (ROS-free cores)."""
import math

import pytest

from flexarm_controller.supervisor import StateSupervisor
from flexarm_msgs_cfg import cdr
from flexarm_plant.command_guard import CommandGuard, PlantInput
from flexarm_plant.driver import DriverTick

MS = 1_000_000
J = ("joint1", "joint2")


def guard():
    return CommandGuard(J, (20.0, 10.0), 10 * MS)


def test_accepts_clamps_and_times_out():
    g = guard()
    assert g.torque(0) == ([0.0, 0.0], False)          # nothing yet: zero
    assert g.offer(J, [5.0, -30.0], 0, 0)[0]
    assert g.torque(1 * MS) == ([5.0, -10.0], True) and g.clamped == 1
    assert g.torque(11 * MS) == ([0.0, 0.0], False) and g.timeouts == 1
    assert g.torque(12 * MS)[1] is False and g.timeouts == 1   # one timeout, not one per call
    assert g.offer(J, [1.0, 1.0], 12 * MS, 12 * MS)[0]
    assert g.torque(13 * MS) == ([1.0, 1.0], True)


@pytest.mark.parametrize("names, effort, reason", [
    (J, [math.nan, 0.0], "nonfinite"), (J, [0.0, math.inf], "nonfinite"),
    (J, [1.0], "length"), (J, [], "length"), (J, [1.0, 2.0, 3.0], "length"),
    (("joint1", "elbow"), [1.0, 2.0], "names"), (("joint1",), [1.0], "names"),
])
def test_rejects_bad_commands_and_never_applies_them(names, effort, reason):
    g = guard()
    g.offer(J, [3.0, 4.0], 0, 0)
    ok, why = g.offer(names, effort, 1 * MS, 1 * MS)
    assert not ok and why.reason == reason and g.rejected[reason] == 1
    assert g.torque(2 * MS) == ([3.0, 4.0], True)      # the last good command stays


BAD_COMMANDS = [     # tests/ros/test_faults.py's garbage on effort_command, and the reason
    (J, [math.nan, 0.0], "nonfinite"), (J, [0.0, math.inf], "nonfinite"),
    (J, [-math.inf, math.nan], "nonfinite"), (J, [], "length"), (J, [1.0], "length"),
    (J, [1.0, 2.0, 3.0], "length"), (("shoulder", "elbow"), [1.0, 2.0], "names"),
    (("joint1", "joint1"), [1.0, 2.0], "names"), (("joint1",), [1.0], "names"),
    (("joint1", "joint2", "joint3"), [1.0, 2.0, 3.0], "names"),
    (("joint2", "joint1"), [1.0], "length"), (("joint2", "joint1"), [1.0, math.nan], "nonfinite"),
]


@pytest.mark.parametrize("lockstep", [False, True])
def test_the_plant_intake_counts_each_bad_command_once_with_the_guards_reason(lockstep):
    # the node's path (serialized JointState -> PlantInput.take_message: fast own-layout
    # decode or the general parser, reorder by name, CommandGuard) against validate alone
    g = CommandGuard(J, (20.0, 10.0), 10 * MS, track_samples=not lockstep)
    inp = PlantInput(g, DriverTick((20.0, 10.0), hold_timeout_ns=100 * MS, ramp_time_ns=500 * MS,
                                   lockstep=lockstep), lockstep=lockstep)
    offline = guard()
    for i, (names, effort, reason) in enumerate(BAD_COMMANDS):
        assert offline.validate(names, effort)[1].reason == reason
        before = dict(g.rejected)
        ok, why, _ = inp.take_message("effort_command",
                                      cdr.encode_joint_state(i + 1, names, effort=effort), 5 * MS)
        assert not ok and why.reason == reason, (names, effort, why)
        assert {k: g.rejected[k] - before[k] for k in g.rejected if g.rejected[k] != before[k]} \
            == {reason: 1}
    assert g.rejected == offline.rejected and g.accepted == 0
    assert inp.counters(realtime=not lockstep)["commands_received"] == len(BAD_COMMANDS)


def test_stale_commands_are_rejected():
    g = guard()
    assert g.offer(J, [1.0, 1.0], 50 * MS, 50 * MS)[0]
    assert not g.offer(J, [9.0, 9.0], 40 * MS, 51 * MS)[0]            # older than the last
    assert not g.offer(J, [9.0, 9.0], 51 * MS, 80 * MS, state_stamp_ns=80 * MS)[0]   # too old
    assert g.rejected["stale"] == 2 and g.torque(52 * MS)[0] == [1.0, 1.0]


def test_names_in_another_order_are_mapped():
    g = guard()
    assert g.offer(("joint2", "joint1"), [2.0, 1.0], 0, 0)[0]
    assert g.torque(0)[0] == [1.0, 2.0]
    assert g.offer(None, [3.0, 4.0], 1, 1)[0]          # Float64MultiArray: joint order
    assert g.torque(1)[0] == [3.0, 4.0]


def test_guard_refuses_bad_configuration():
    with pytest.raises(ValueError, match=r"effort_limit\[1\]"):
        CommandGuard(J, (1.0, 0.0), MS)
    with pytest.raises(ValueError, match="command_timeout"):
        CommandGuard(J, (1.0, 1.0), 0)


Q = [-1.5, 0.0, 0.01, 0.0, 0.0, 0.0]
QD = [0.0] * 6


def sup():
    return StateSupervisor(period_ns=MS, stale_periods=5, v_max=3.0, delta_bound=0.2,
                           resume_samples=3)


def test_stale_states_stop_and_valid_ones_resume():
    s = sup()
    assert s.observe(0, Q, QD, 0) == "command"
    assert s.tick(4 * MS) == ""
    assert s.tick(6 * MS) == "stop" and s.fault == "stale" and not s.active
    assert s.tick(7 * MS) == ""                        # stops once
    assert [s.observe(k * MS, Q, QD, k * MS) for k in (7, 8, 9, 10)] == \
        ["hold", "hold", "resume", "command"]
    assert s.stops == 1 and s.resumes == 1


def test_with_feedback_commands_a_stale_stop_resumes_at_the_next_valid_state():
    """The driver holds the last local law through the gap (the stale zero does not replace
    it), so the first valid state after a stall is answered, without re-initializing the law
    ("continue"); any other fault still waits for resume_samples valid states and resumes."""
    s = StateSupervisor(period_ns=MS, stale_periods=5, v_max=3.0, delta_bound=0.2,
                        resume_samples=3, stale_resumes_at_once=True)
    assert s.observe(0, Q, QD, 0) == "command"
    assert s.tick(6 * MS) == "stop" and s.fault == "stale"
    assert [s.observe(k * MS, Q, QD, k * MS) for k in (7, 8)] == ["continue", "command"]
    assert s.observe(9 * MS, Q[:2] + [math.nan, 0, 0, 0], QD, 9 * MS) == "stop"
    assert [s.observe(k * MS, Q, QD, k * MS) for k in (10, 11, 12, 13)] == \
        ["hold", "hold", "resume", "command"]
    assert s.stops == 2 and s.resumes == 2
    # a gap longer than a driver holds (a restarted driver): re-initialized, after 3 states
    assert s.tick(20 * MS) == "stop"
    t = 14 * MS + s.stale_continue_ns
    assert [s.observe(t + k * MS, Q, QD, t + k * MS) for k in (1, 2, 3)] == \
        ["hold", "hold", "resume"]


@pytest.mark.parametrize("q, q_dot, reason", [
    (Q[:2] + [math.nan, 0, 0, 0], QD, "nonfinite"),
    (Q, [0, math.inf, 0, 0, 0, 0], "nonfinite"),
])
def test_nonfinite_state_stops(q, q_dot, reason):
    s = sup()
    s.observe(0, Q, QD, 0)
    assert s.observe(MS, q, q_dot, MS) == "stop" and s.fault == reason and not s.latched


def test_stamps_backwards_and_duplicates():
    s = sup()
    s.observe(5 * MS, Q, QD, 0)
    assert s.observe(5 * MS, Q, QD, 0) == "duplicate"
    assert s.observe(4 * MS, Q, QD, 0) == "stop" and s.fault == "stamp_backwards"


@pytest.mark.parametrize("q, q_dot, reason", [
    (Q, [3.5, 0, 0, 0, 0, 0], "overspeed"),
    (Q[:2] + [0.25, 0, 0, 0], QD, "deflection"),
])
def test_latched_faults_need_a_reset(q, q_dot, reason):
    s = sup()
    s.observe(0, Q, QD, 0)
    assert s.observe(MS, q, q_dot, MS) == "stop" and s.latched and s.fault == reason
    assert all(s.observe(k * MS, Q, QD, k * MS) == "hold" for k in range(2, 20))
    s.reset()
    assert s.observe(20 * MS, Q, QD, 20 * MS) == "resume" and s.active


def test_deactivate_holds_until_reset():
    s = sup()
    s.observe(0, Q, QD, 0)
    s.deactivate()
    assert all(s.observe(k * MS, Q, QD, k * MS) == "hold" for k in range(1, 10))
    assert s.tick(100 * MS) == ""
    s.reset()
    assert s.observe(11 * MS, Q, QD, 11 * MS) == "resume"


@pytest.mark.parametrize("seed", range(4))
def test_what_the_guard_takes_the_driver_buffers(seed):
    """`PlantInput.take` / `take_feedback` hand the `DriverTick` only what the `CommandGuard`
    accepted and do not look at the driver's answer. That is sound because the driver's checks
    are the guard's or weaker: the same kind rule (`accept`), the same `FeedbackCommand.check`,
    an effort the guard validated (2 finite values) and a stamp the guard found no older than
    the newest it accepted, which bounds every stamp the driver was offered (its reset after
    set_active only forgets). Random real-time traffic (stamps going back and repeating, both
    kinds, unstamped arrays, torque toggled, ticks): every command the guard counts as taken
    is buffered by the driver, which rejects none of them."""
    import numpy as np
    from flexarm_msgs_cfg.feedback import FeedbackCommand
    rng = np.random.default_rng(seed)
    g = CommandGuard(J, (20.0, 10.0), 10 * MS)
    drv = DriverTick((20.0, 10.0), hold_timeout_ns=100 * MS, ramp_time_ns=50 * MS)
    inp = PlantInput(g, drv, lockstep=False)
    now, stamp, taken = 0, 0, 0
    for _ in range(3000):
        now += int(rng.integers(0, 2 * MS))
        stamp = max(0, stamp + int(rng.integers(-3, 5)) * MS)     # back, repeated, forward
        op = rng.choice(["effort", "array", "feedback", "tick", "toggle"],
                        p=[0.3, 0.1, 0.3, 0.27, 0.03])
        before = (dict(drv.rejected), sum(drv.accepted.values()), g.accepted)
        if op == "effort":
            ok, why = inp.take(J, rng.normal(0, 15, 2).tolist(), stamp, now)
        elif op == "array":      # unstamped: taken as answering the newest state published
            ok, why = inp.take(None, rng.normal(0, 15, 2).tolist(), None, now,
                               last_state_ns=stamp)
        elif op == "feedback":
            ok, why = inp.take_feedback(FeedbackCommand.from_arrays(
                stamp, rng.normal(0, 5, 2), rng.normal(0, 1, 12), rng.normal(0, 1, (2, 12)),
                rng.normal(0, 1, 2)), now)
        elif op == "tick":
            inp.tick(now, np.zeros(12), stamp)
            continue
        else:
            inp.set_active(not inp.active, now)
            continue
        assert drv.rejected == before[0], (op, stamp, drv.last_rejection)
        if ok:
            taken += 1
            assert sum(drv.accepted.values()) == before[1] + 1 and g.accepted == before[2] + 1
        else:
            assert sum(drv.accepted.values()) == before[1]
    assert taken > 300 and g.rejected["stale"] > 100          # both outcomes exercised
    assert g.accepted == sum(drv.accepted.values())
