"""The controller side of the loop without DDS (flexarm_controller.assembly): pairing joint and
elastic samples by stamp, the newest complete one, restarts, the delta' estimate, the time origin,
delay prediction and resuming, with made-up stamps and clocks."""
from __future__ import annotations

import numpy as np
import pytest

from flexarm_controller.assembly import ControlStep, SampleAssembler
from flexarm_controller.supervisor import StateSupervisor
from flexarm_msgs_cfg import cdr
from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_tools.sim.simulation import build

MS = 1_000_000
STALE = 50 * MS
THETA, THETA_DOT = np.array([-1.4, 0.3]), np.array([0.1, -0.2])
DELTA, DELTA_DOT = np.array([1e-3, -2e-3, 5e-4, 1e-4]), np.array([0.01, 0.02, -0.01, 0.0])


def add(a, stamp, delta=DELTA, delta_dot=DELTA_DOT, joint=True, elastic=True):
    if joint:
        a.add(stamp, 0, THETA, THETA_DOT)
    if elastic:
        a.add(stamp, 1, delta, delta_dot)


def test_pairs_by_stamp_and_answers_the_newest_complete():
    a = SampleAssembler(lockstep=False, stale_ns=STALE)
    add(a, 1 * MS, elastic=False)
    add(a, 2 * MS, joint=False)
    assert a.take() is None                        # two halves of different samples
    add(a, 3 * MS)
    add(a, 4 * MS)
    add(a, 5 * MS, elastic=False)                  # newer, but half
    s = a.take()
    assert s.stamp_ns == 4 * MS
    np.testing.assert_array_equal(s.q, np.r_[THETA, DELTA])
    np.testing.assert_array_equal(s.q_dot, np.r_[THETA_DOT, DELTA_DOT])
    assert a.superseded == 3                       # the halves at 1, 2 ms and the sample at 3 ms
    assert list(a.pending) == [5 * MS]             # the newer half waits for its other half
    add(a, 5 * MS, joint=False)
    assert a.take().stamp_ns == 5 * MS and a.take() is None


def test_a_stamp_that_went_back_is_seen_even_with_newer_samples():
    a = SampleAssembler(lockstep=False, stale_ns=STALE)
    add(a, 10 * MS)
    a.seen(a.take())
    add(a, 11 * MS)
    add(a, 3 * MS)                                 # a driver fault, in the same batch
    add(a, 12 * MS)
    s = a.take()
    assert s.stamp_ns == 3 * MS                    # first, alone
    a.seen(s)
    assert a.take().stamp_ns == 12 * MS and a.superseded == 1   # then the newest (11 unseen)


def test_bounded_buffer_drops_the_oldest():
    a = SampleAssembler(lockstep=False, stale_ns=STALE, max_pending=4)
    for k in range(10):
        add(a, k * MS, elastic=False)              # elastic never comes
    assert len(a.pending) == 4 and min(a.pending) == 6 * MS and a.superseded == 6


def test_delta_rate_estimated_by_backward_difference():
    a = SampleAssembler(lockstep=False, stale_ns=STALE)
    d0, d1 = DELTA, DELTA + np.array([1e-5, -2e-5, 0.0, 4e-5])
    add(a, 10 * MS, d0, None)
    s = a.take()
    np.testing.assert_array_equal(s.q_dot[2:], 0.0)          # first sample: no difference
    a.seen(s)
    add(a, 12 * MS, d1, None)
    s = a.take()
    np.testing.assert_allclose(s.q_dot[2:], (d1 - d0) / 2e-3, rtol=1e-12)
    a.seen(s)
    add(a, 12 * MS + STALE + 1, d0, None)                    # a gap beyond the stale limit
    s = a.take()
    np.testing.assert_array_equal(s.q_dot[2:], 0.0)
    a.seen(s)
    add(a, 5 * MS, d1, None)                                 # stamps went back
    np.testing.assert_array_equal(a.take().q_dot[2:], 0.0)
    assert a.estimated_rates == 4


def test_restart_only_in_lockstep():
    for lockstep in (True, False):
        a = SampleAssembler(lockstep=lockstep, stale_ns=STALE)
        add(a, 5 * MS)
        a.seen(a.take())
        add(a, 0)
        assert a.take().restarted is lockstep and a.restarts == int(lockstep)


def _js(names, stamp=7, position=(1.0, 2.0), velocity=(3.0, 4.0)):
    return cdr.encode_joint_state(stamp, names, position=position, velocity=velocity)


def test_messages_in_any_order_or_without_delta_rate():
    a = SampleAssembler(lockstep=False, stale_ns=STALE)
    assert a.add_message(0, _js(list(reversed(JOINT_NAMES)))) == 7
    es = cdr.encode_joint_state(7, MODE_NAMES, position=DELTA, velocity=())
    assert a.add_message(1, es) == 7
    s = a.take()
    np.testing.assert_array_equal(s.q[:2], [2.0, 1.0])       # reordered by name
    np.testing.assert_array_equal(s.q_dot[:2], [4.0, 3.0])
    np.testing.assert_array_equal(s.q[2:], DELTA)
    assert a.estimated_rates == 1
    assert a.add_message(0, _js(JOINT_NAMES), skip_stamp=7) == 7 and not a.pending


@pytest.mark.parametrize("data, cls, reason", [
    (_js(["joint1", "elbow"]), cdr.NamesError, "names"),
    (_js(["joint1", "joint1"]), cdr.NamesError, "names"),
    (_js(JOINT_NAMES, position=(1.0, 2.0, 3.0)), cdr.LengthError, "length"),
    (_js(JOINT_NAMES)[:-5], cdr.CdrError, "malformed"),
    (b"\x00\x07\x00\x00" + _js(JOINT_NAMES)[4:], cdr.CdrError, "malformed"),
])
def test_decoding_failures_are_typed(data, cls, reason):
    a = SampleAssembler(lockstep=False, stale_ns=STALE)
    with pytest.raises(cls) as err:
        a.add_message(0, data)
    assert err.value.reason == reason and not a.pending


# ---------------------------------------------------------------------------- ControlStep
def make_step(lockstep=True, predict_periods=0, scenario="paper-3.2-sine", **sup):
    scen = load_scenario(scenario).with_overrides(rate_hz=1000.0, discretization="sampled")
    _plant, ctrl = build(scen)
    _plant, twin = build(scen)                     # the reference, driven by hand
    period = 1 * MS
    s = StateSupervisor(period_ns=period, resume_samples=1 if lockstep else 3, **sup)
    a = SampleAssembler(lockstep=lockstep, stale_ns=s.stale_ns)
    return ControlStep(ctrl, s, a, lockstep, period, predict_periods), twin, scen


def x_at(k):
    return np.r_[THETA + 1e-3 * k, DELTA, THETA_DOT, DELTA_DOT]


def offer(step, stamp, x):
    step.assembler.add(stamp, 0, x[0:2], x[6:8])
    step.assembler.add(stamp, 1, x[2:6], x[8:12])


def test_lockstep_time_is_the_stamp_and_answers_equal_the_controller():
    step, twin, _ = make_step()
    for k in range(5):
        x = x_at(k)
        offer(step, k * MS, x)
        ans = step.update(0)
        step.sent(ans.stamp_ns, ans.tau)
        tau, _i, q_d, q_dot_d = twin.update(k * 1e-3, x[:6], x[6:])
        assert ans.kind == "command" and ans.stamp_ns == k * MS
        np.testing.assert_array_equal(ans.tau, tau)       # bit for bit: t = stamp * 1e-9
        np.testing.assert_array_equal(ans.q_d, q_d)
    offer(step, 4 * MS, x_at(4))                          # the plant re-published
    assert step.update(0).kind == "resend" and step.answered == 5


def test_lockstep_restart_restarts_the_controller():
    step, twin, _ = make_step()
    for k in range(3):
        offer(step, k * MS, x_at(k))
        step.sent(k * MS, step.update(0).tau)
    offer(step, 0, x_at(0))                               # stamps start again at 0
    ans = step.update(0)
    tau, *_ = twin.update(0.0, x_at(0)[:6], x_at(0)[6:])  # a fresh controller at t = 0
    assert ans.kind == "command" and step.assembler.restarts == 1
    assert any("restarted" in text for _lv, text in ans.log)
    np.testing.assert_array_equal(ans.tau, tau)


def test_realtime_origin_is_the_first_stamp_and_delta_d_starts_measured():
    step, twin, _ = make_step(lockstep=False)
    t0 = 1_700_000_000 * 10 ** 9
    x = x_at(0)
    offer(step, t0, x)
    ans = step.update(0, ros_now_ns=t0)
    twin.reset(0.0, x[2:6], x[8:12])                      # delta_d = measured at the start
    tau, *_ = twin.update(0.0, x[:6], x[6:])
    np.testing.assert_array_equal(ans.tau, tau)
    assert step.origin_ns == t0
    offer(step, t0 + 10 * STALE, x_at(1))                 # from the future: refused
    ans = step.update(0, ros_now_ns=t0)
    assert ans.kind == "reject" and "ahead" in ans.message and step.answered == 1


def test_prediction_answers_the_state_ahead():
    step, twin, _ = make_step(lockstep=False, predict_periods=2)
    t0 = 10 ** 12
    held = [np.array([1.0, -0.5]), np.array([2.0, 0.5])]
    step.in_flight.extend(held)
    x = x_at(0)
    offer(step, t0, x)
    ans = step.update(0, ros_now_ns=t0)
    q, q_dot = x[:6], x[6:]
    for tau_held in held:
        q, q_dot = twin.predict(q, q_dot, tau_held, 1e-3)
    twin.reset(2e-3, q[2:], q_dot[2:])
    tau, *_ = twin.update(2e-3, q, q_dot)
    np.testing.assert_array_equal(ans.tau, tau)


def test_latched_stop_and_resume_after_reset():
    step, twin, _ = make_step(lockstep=False, v_max=1.0)
    t0 = 10 ** 12
    offer(step, t0, x_at(0))
    assert step.update(0, t0).kind == "command"
    fast = x_at(1)
    fast[6] = 5.0                                         # |q'| > v_max
    offer(step, t0 + MS, fast)
    ans = step.update(MS, t0)
    assert ans.kind == "stop" and ans.event == "stopped: overspeed"
    np.testing.assert_array_equal(ans.tau, [0.0, 0.0])
    assert step.status()[0] == 2 and "latched" in step.status()[1]
    offer(step, t0 + 2 * MS, x_at(2))
    assert step.update(2 * MS, t0).kind == "hold"         # latched: valid states do not resume
    step.supervisor.reset()                               # ~/set_active true
    offer(step, t0 + 3 * MS, x_at(3))
    ans = step.update(3 * MS, t0)
    assert ans.kind == "command" and ans.event == "resumed"
    x = x_at(3)
    twin.reset(3e-3, x[2:6], x[8:12])                     # delta_d, delta_d' = measured
    np.testing.assert_array_equal(ans.tau, twin.update(3e-3, x[:6], x[6:])[0])


def test_stale_states_stop_once():
    step, _twin, _ = make_step(lockstep=False)
    offer(step, 10 ** 12, x_at(0))
    step.update(0, 10 ** 12)
    stale = step.supervisor.stale_ns
    assert step.stale(stale) is None                      # exactly at the limit: not yet
    ans = step.stale(stale + 1)
    assert ans.kind == "stop" and not ans.from_state and ans.event == "stopped: stale"
    assert step.stale(stale + 2) is None                  # once


# ---------------------------------------------------------------------------- issue 8
def make_fb_step(lockstep=False, rate=1000.0, ramp_time_ns=0, **sup):
    scen = load_scenario("paper-3.2-sine").with_overrides(rate_hz=rate, discretization="sampled")
    _plant, ctrl = build(scen)
    _plant, twin = build(scen)
    period = int(round(1e9 / rate))
    s = StateSupervisor(period_ns=period, resume_samples=1 if lockstep else 3, **sup)
    a = SampleAssembler(lockstep=lockstep, stale_ns=s.stale_ns)
    return ControlStep(ctrl, s, a, lockstep, period, feedback=True,
                       ramp_time_ns=ramp_time_ns), twin


def test_feedback_command_answers_each_state_with_update_s_torque():
    step, twin = make_fb_step(lockstep=True)
    for k in range(4):
        x = x_at(k)
        offer(step, k * MS, x)
        ans = step.update(0)
        step.sent(ans.stamp_ns, ans.tau)
        tau, *_ = twin.update(k * 1e-3, x[:6], x[6:])
        fb = ans.feedback
        assert ans.kind == "command" and fb.stamp_ns == k * MS
        np.testing.assert_array_equal(ans.tau, tau)             # the plain effort, unchanged
        np.testing.assert_array_equal(fb.tau0, tau)
        np.testing.assert_array_equal(fb.x0, x)
        np.testing.assert_array_equal(fb.torque(x, k * MS), tau)   # at (x0, t0): tau0 exactly
        assert fb.K.shape == (2, 12) and np.isfinite(fb.K).all() and np.abs(fb.K).max() > 0


def test_multirate_answers_at_the_controller_s_own_period():
    """States at 1 kHz, the controller at 100 Hz: every 10th state answered, on its grid."""
    step, _twin = make_fb_step(rate=100.0)
    t0 = 10 ** 12
    kinds = []
    for k in range(45):
        offer(step, t0 + k * MS, x_at(0))
        a = step.update(k * MS, t0 + k * MS)
        kinds.append(a.kind)
        if a.tau is not None:
            step.sent(a.stamp_ns, a.tau)
    answered = [k for k, kind in enumerate(kinds) if kind == "command"]
    assert answered == [0, 10, 20, 30, 40] and step.skipped == 40
    assert step.controller.h == pytest.approx(0.01)             # the sampled law's own period


def test_multirate_grid_tolerates_jitter_and_gaps():
    step, _twin = make_fb_step(rate=250.0)
    t0 = 10 ** 12
    stamps = [t0 + k * MS + (150_000 if k % 3 == 0 else -150_000) for k in range(20)]
    del stamps[8]                                                # a lost sample (due at 8 ms)
    got = []
    for s in stamps:
        offer(step, s, x_at(0))
        a = step.update(0, s)
        if a.kind == "command":
            step.sent(s, a.tau)
            got.append(round((s - t0) / MS))
    assert got == [0, 4, 9, 12, 16]                              # 4 ms grid; 8 ms came late


def test_after_a_stale_gap_the_feedback_step_continues_the_law():
    """Feedback commands: the driver held the last local law through a stale gap, so the
    first state after it is answered at once, by the law as it was (delta_d integrated over
    the gap, no re-initialization): the same torque as a controller that never stopped."""
    step, twin = make_fb_step(stale_resumes_at_once=True)
    t0 = 10 ** 12
    offer(step, t0, x_at(0))
    assert step.update(0, t0).kind == "command"
    x = x_at(0)
    twin.reset(0.0, x[2:6], x[8:12])                      # real time: the first state's delta
    twin.feedback(0.0, x[:6], x[6:])
    gap = step.supervisor.stale_ns + 5 * MS
    assert step.stale(t0 + step.supervisor.stale_ns + MS).event == "stopped: stale"
    x = x_at(1)
    offer(step, t0 + gap, x)
    ans = step.update(gap, t0 + gap)
    assert ans.kind == "command" and ans.event == "resumed"
    assert any("continuing" in m for _, m in ans.log)
    tau, *_ = twin.feedback(gap * 1e-9, x[:6], x[6:])
    np.testing.assert_array_equal(ans.tau, tau)


def test_latched_stop_ramps_the_torque_to_zero():
    ramp = 100 * MS
    step, _twin = make_fb_step(ramp_time_ns=ramp, v_max=1.0)
    t0 = 10 ** 12
    offer(step, t0, x_at(0))
    a = step.update(0, t0)
    step.sent(a.stamp_ns, a.tau)
    tau_last = a.tau.copy()
    fast = x_at(1)
    fast[6] = 5.0                                                # overspeed: a latched stop
    offer(step, t0 + 10 * MS, fast)                              # stamped ahead of what follows
    a = step.update(MS, t0)
    assert a.kind == "ramp" and a.event == "stopped: overspeed"
    np.testing.assert_array_equal(a.tau, tau_last)               # no step at the stop
    step.sent(a.stamp_ns, a.tau)
    taus = [a.tau]
    for k in range(2, 130):                                      # live states, older stamps
        offer(step, t0 + k * MS, x_at(k))
        a = step.update(k * MS, t0 + k * MS)
        if a.kind in ("ramp", "stop"):
            step.sent(a.stamp_ns, a.tau)
            taus.append(a.tau)
            if a.kind == "ramp":
                np.testing.assert_array_equal(a.feedback.K, 0.0)   # a constant torque
                np.testing.assert_array_equal(a.feedback.tau0, a.tau)
        else:
            assert a.kind == "hold"
    taus = np.array(taus)
    steps = np.abs(np.diff(taus, axis=0)).max(axis=1)
    assert np.abs(taus).max() <= np.abs(tau_last).max() + 1e-12  # never above where it began
    assert steps.max() <= np.abs(tau_last).max() * 1.01 * MS / ramp + 1e-12
    np.testing.assert_array_equal(taus[-1], 0.0)
    assert len(taus) == 1 + 99 + 1 and step.ramped == 100        # ~ramp_time of states, a zero
    assert step.supervisor.latched


def test_deactivation_ramps_and_stale_stop_keeps_the_stamp():
    ramp = 10 * MS
    step, _twin = make_fb_step(ramp_time_ns=ramp)
    t0 = 10 ** 12
    offer(step, t0, x_at(0))
    a = step.update(0, t0)
    step.sent(a.stamp_ns, a.tau)
    assert step.supervisor.deactivate() and step.begin_ramp(0)
    kinds = []
    for k in range(1, 15):
        offer(step, t0 + k * MS, x_at(k))
        a = step.update(k * MS, t0 + k * MS)
        kinds.append(a.kind)
        if a.tau is not None:
            step.sent(a.stamp_ns, a.tau)
    assert kinds == ["ramp"] * 9 + ["stop"] + ["hold"] * 4
    step.supervisor.reset()
    offer(step, t0 + 20 * MS, x_at(20))
    a = step.update(20 * MS, t0 + 20 * MS)
    assert a.kind == "command"
    step.sent(a.stamp_ns, a.tau)
    a = step.stale(20 * MS + step.supervisor.stale_ns + 1)
    assert a.kind == "stop" and a.stamp_ns == t0 + 20 * MS       # the last answered stamp


# ---------------------------------------------------------------------------- the node's bytes
def test_own_layout_messages_give_the_samples_of_their_values():
    """The plant's own messages (the fast path: floats at fixed offsets) give the sample, bit
    for bit, that the general parser's arrays give, and a driver's message in another layout
    next to one of ours pairs with it."""
    from flexarm_msgs_cfg import contract
    js = cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields)
    es = cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields)
    rng = np.random.default_rng(8)
    fast = SampleAssembler(lockstep=False, stale_ns=STALE)
    slow = SampleAssembler(lockstep=False, stale_ns=STALE)
    for k in range(5):
        x = rng.normal(size=12) * 10.0 ** rng.integers(-6, 3, size=12)
        stamp = 10 ** 9 + k * MS
        a = js.encode(stamp, position=x[0:2], velocity=x[6:8], effort=rng.normal(size=2))
        b = es.encode(stamp, position=x[2:6], velocity=x[8:12])
        assert fast.add_message(0, a) == fast.add_message(1, b) == stamp
        for part, data in ((0, a), (1, b)):
            rec = cdr.decode_joint_state(data)
            slow.add(stamp, part, rec.position, rec.velocity)
        s, r = fast.take(), slow.take()
        assert s.stamp_ns == r.stamp_ns == stamp
        assert s.q.dtype == s.q_dot.dtype == np.float64 and s.q.shape == s.q_dot.shape == (6,)
        assert s.q.tobytes() + s.q_dot.tobytes() == x.tobytes()
        assert r.q.tobytes() + r.q_dot.tobytes() == x.tobytes()
        fast.seen(s)
        slow.seen(r)
    # mixed: joint_states from another writer (names reversed), elastic_states ours
    other = cdr.encode_joint_state(7, list(reversed(JOINT_NAMES)), position=(2.0, 1.0),
                                   velocity=(4.0, 3.0))
    fast.add_message(0, other)
    fast.add_message(1, es.encode(7, position=DELTA, velocity=DELTA_DOT))
    s = fast.take()
    np.testing.assert_array_equal(s.q, np.r_[1.0, 2.0, DELTA])
    np.testing.assert_array_equal(s.q_dot, np.r_[3.0, 4.0, DELTA_DOT])


def test_answer_bytes_are_the_codecs():
    """AnswerCodec's precomputed layouts write exactly the bytes of the cdr codecs (the topic
    contract's messages), for commands, ramps and zero stops."""
    from flexarm_controller.assembly import AnswerCodec
    from flexarm_msgs_cfg.feedback import FeedbackCommand
    from flexarm_msgs_cfg.robot import COORD_NAMES
    codec = AnswerCodec()
    cmd = cdr.JointStateCodec(JOINT_NAMES, ("effort",))
    des = cdr.JointStateCodec(COORD_NAMES, ("position", "velocity"))
    arr = cdr.Float64ArrayCodec(2)
    rng = np.random.default_rng(4)
    for stamp in (0, 999_999_999, 1_797_065_755_861_329_766):
        tau, q_d, q_dot_d = rng.normal(size=2), rng.normal(size=6), rng.normal(size=6)
        fb = FeedbackCommand(stamp, tau.copy(), rng.normal(size=12), rng.normal(size=(2, 12)),
                             rng.normal(size=2))
        got = codec.encode(stamp, tau, q_d, q_dot_d, fb)
        want = [("feedback_command", cdr.encode_feedback(fb)),
                ("effort_command", cmd.encode(stamp, effort=tau)),
                ("effort_controller_commands", arr.encode(tau)),
                ("desired_state", des.encode(stamp, position=q_d, velocity=q_dot_d))]
        assert got == want
        back = cdr.decode_feedback(got[0][1])
        assert back.K.tobytes() == fb.K.tobytes() and back.x0.tobytes() == fb.x0.tobytes()
    # a stop's zero (a tuple, no desired state, no feedback command)
    assert codec.encode(5, (0.0, 0.0)) == [("effort_command", cmd.encode(5, effort=(0.0, 0.0))),
                                           ("effort_controller_commands", arr.encode((0.0, 0.0)))]
    with pytest.raises(cdr.CdrError):
        codec.encode(2 ** 31 * 10 ** 9, (0.0, 0.0))       # beyond builtin_interfaces/Time
