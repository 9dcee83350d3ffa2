"""DriverTick: the apply rule, feedback evaluation, accepted kinds, hold, ramp and latched stops,
driven with made-up clocks (no DDS)."""
import math

import numpy as np
import pytest

from flexarm_msgs_cfg.contract import Reject, Rejection
from flexarm_msgs_cfg.feedback import STATE_NAMES, FeedbackCommand
from flexarm_plant.driver import DriverTick

MS = 1_000_000
X0 = np.linspace(-1.0, 1.0, 12)


def make(**kw):
    kw.setdefault("effort_limit", (20.0, 20.0))
    return DriverTick(**kw)


def fb(stamp_ns, tau0=(1.0, -2.0), K=None, tau_t=(0.5, -0.25), x0=X0):
    K = np.arange(24, dtype=float).reshape(2, 12) * 0.1 if K is None else K
    return FeedbackCommand.from_arrays(stamp_ns, tau0, x0, K, tau_t)


def test_state_names_are_the_twelve_interfaces():
    assert len(STATE_NAMES) == 12 and len(set(STATE_NAMES)) == 12
    assert STATE_NAMES[0] == "joint1/position" and STATE_NAMES[6] == "joint1/velocity"


def test_a_command_acts_from_the_first_tick_at_or_after_its_arrival():
    d = make()
    assert d.offer_effort([3.0, 4.0], arrival_ns=int(1.5 * MS), stamp_ns=0)[0]
    # offered before the ticks ran (the offline path sends ahead): still not retroactive
    np.testing.assert_array_equal(d.tick(1 * MS, X0, 1 * MS), [0.0, 0.0])
    assert d.state == "stopped"
    np.testing.assert_array_equal(d.tick(2 * MS, X0, 2 * MS), [3.0, 4.0])
    assert d.state == "running"
    d.offer_effort([5.0, 6.0], arrival_ns=3 * MS, stamp_ns=1 * MS)
    np.testing.assert_array_equal(d.tick(3 * MS, X0, 3 * MS), [5.0, 6.0])   # arrival == tick


def test_the_newest_answer_wins_and_a_late_older_one_is_never_applied():
    d = make()
    d.offer_effort([1.0, 0.0], arrival_ns=5 * MS, stamp_ns=0)       # late answer to sample 0
    d.offer_effort([2.0, 0.0], arrival_ns=2 * MS, stamp_ns=1 * MS)  # sample 1, on time
    assert d.tick(2 * MS, X0, 2 * MS)[0] == 2.0
    assert d.tick(5 * MS, X0, 5 * MS)[0] == 2.0                     # the old one: superseded
    assert d.superseded == 1
    ok, why = d.offer_effort([9.0, 0.0], arrival_ns=6 * MS, stamp_ns=0)   # offered after: stale
    assert not ok and why.reason is Reject.STALE and str(why).startswith("stale: ")
    # two arrivals before one tick: the newer stamp acts, the other is counted
    d.offer_effort([3.0, 0.0], arrival_ns=int(6.2 * MS), stamp_ns=2 * MS)
    d.offer_effort([4.0, 0.0], arrival_ns=int(6.4 * MS), stamp_ns=3 * MS)
    assert d.tick(7 * MS, X0, 7 * MS)[0] == 4.0
    assert d.superseded == 2


def test_feedback_is_evaluated_with_the_drivers_state_and_clock_and_clamped():
    d = make(effort_limit=(20.0, 3.0))
    c = fb(10 * MS)
    d.offer_feedback(c, arrival_ns=12 * MS)
    rng = np.random.default_rng(0)
    for k in range(12, 20):
        x = X0 + rng.normal(0, 0.01, 12)
        t_ns = k * MS + 7                         # the state clock may differ from the tick's
        tau = d.tick(k * MS, x, t_ns)
        expect = c.tau0 + c.K @ (x - c.x0) + c.tau_t * ((t_ns - c.stamp_ns) * 1e-9)
        np.testing.assert_allclose(tau, np.clip(expect, [-20, -3], [20, 3]), rtol=1e-14)
    # at x0, t0 the command is tau0 to the bit (lock-step stays identical to plain effort)
    np.testing.assert_array_equal(c.torque(c.x0, c.stamp_ns), c.tau0)
    big = fb(30 * MS, tau0=(0.0, 50.0), tau_t=(0.0, 0.0))
    d.offer_feedback(big, arrival_ns=30 * MS)
    assert d.tick(30 * MS, big.x0, 30 * MS)[1] == 3.0 and d.clamped_ticks >= 1


def test_accept_selects_the_command_kinds():
    d = make(accept="effort")
    ok, why = d.offer_feedback(fb(0), 0)
    assert not ok and why.reason is Reject.KIND and str(why).startswith("kind: ")
    assert d.rejected["kind"] == 1
    d = make(accept="feedback")
    assert not d.offer_effort([1.0, 1.0], 0, 0)[0]
    d = make(accept="both")
    d.offer_effort([7.0, 7.0], arrival_ns=1 * MS, stamp_ns=0)
    d.offer_feedback(fb(0), arrival_ns=int(1.5 * MS))
    assert d.tick(1 * MS, X0, 0)[0] == 7.0 and d.active_kind == "effort"
    # the feedback command for the same sample replaces the effort, not the other way round
    assert d.tick(2 * MS, X0, 0)[0] == pytest.approx(1.0) and d.active_kind == "feedback"
    d.offer_effort([7.0, 7.0], arrival_ns=3 * MS, stamp_ns=0)
    assert d.tick(3 * MS, X0, 0)[0] == pytest.approx(1.0)


def test_a_late_feedback_command_is_not_displaced_by_the_effort_of_a_newer_state():
    """accept both, in real time: a plain effort is held 10 ms at most (open loop), the local
    law of a feedback command closes the loop with fresh states for the whole hold. An effort
    answering a state within the clock horizon of the feedback command in force does not take
    over (it would time out where the local law keeps the arm); beyond the horizon the efforts
    take over (the feedback commands stopped coming)."""
    d = make(accept="both")
    c = fb(0)
    d.offer_feedback(c, arrival_ns=1 * MS)
    assert d.tick(1 * MS, X0, 0)[0] == pytest.approx(1.0)
    # the feedback commands of the states at 1 ... 15 ms are late; their efforts arrive
    for k in range(2, 17):
        d.offer_effort([7.0, 7.0], arrival_ns=k * MS, stamp_ns=(k - 1) * MS)
        tau = d.tick(k * MS, X0, 0)
        assert d.active_kind == "feedback" and tau[0] == pytest.approx(1.0), k
    assert d.state == "holding"      # past the effort's 10 ms hold, the local law still in force
    late = fb(15 * MS, tau0=(2.0, -2.0))
    d.offer_feedback(late, arrival_ns=17 * MS)
    assert d.tick(17 * MS, late.x0, 15 * MS)[0] == 2.0 and d.active_kind == "feedback"
    # no feedback command after it: the effort of a state beyond the horizon (20 ms) takes over
    d.offer_effort([7.0, 7.0], arrival_ns=30 * MS, stamp_ns=15 * MS + 20 * MS + 1)
    assert d.tick(30 * MS, X0, 0)[0] == 7.0 and d.active_kind == "effort"
    # lock-step: the awaited answer applies at its tick whatever its kind (bit-identity)
    d = make(accept="both", lockstep=True)
    d.offer_feedback(fb(0), arrival_ns=0)
    d.tick(0, X0, 0)
    d.offer_effort([7.0, 7.0], arrival_ns=1 * MS, stamp_ns=1 * MS)
    assert d.tick(1 * MS, X0, 1 * MS)[0] == 7.0 and d.active_kind == "effort"


def test_malformed_commands_are_rejected_whole():
    d = make()
    assert d.offer_effort([1.0, math.nan], 0, 0) == (False, d.last_rejection)
    assert d.last_rejection == Rejection(Reject.NONFINITE, "effort = [1.0, nan]")
    assert d.rejected["nonfinite"] == 1
    assert not d.offer_effort([1.0, 2.0, 3.0], 0, 0)[0] and d.rejected["length"] == 1
    bad = fb(0)
    bad.K[1, 3] = math.inf
    assert not d.offer_feedback(bad, 0)[0] and d.rejected["nonfinite"] == 2
    short = FeedbackCommand(0, np.zeros(2), np.zeros(11), np.zeros((2, 12)), np.zeros(2))
    assert not d.offer_feedback(short, 0)[0] and d.rejected["length"] == 2
    np.testing.assert_array_equal(d.tick(1 * MS, X0, 0), [0.0, 0.0])
    for kw in ({"accept": "all"}, {"effort_limit": (1.0, 0.0)}, {"hold_timeout_ns": -1}):
        with pytest.raises(ValueError):
            make(**kw)


def _run(d, until_ms, x=X0, t0=0):
    return np.array([d.tick(k * MS, x, t0 + k * MS) for k in range(until_ms)])


def test_hold_then_linear_ramp_then_zero():
    hold, ramp = 10, 40                       # ms
    d = make(hold_timeout_ns=hold * MS, ramp_time_ns=ramp * MS)
    d.offer_effort([8.0, -4.0], arrival_ns=0, stamp_ns=0)
    taus, states = [], []
    for k in range(80):
        taus.append(d.tick(k * MS, X0, k * MS))
        states.append(d.state)
    taus = np.array(taus)
    # held at full value while the command is at most hold_timeout old
    np.testing.assert_array_equal(taus[:hold + 1], [[8.0, -4.0]] * (hold + 1))
    assert set(states[1:hold + 1]) == {"holding"}
    # then down by effort * tick / ramp_time per tick, to exactly zero after ramp_time
    steps = np.diff(taus[hold:hold + ramp + 1, 0])
    np.testing.assert_allclose(steps, -8.0 / ramp, rtol=1e-9)
    assert states[hold + 1] == "ramping" and states[hold + ramp] == "stopped"
    np.testing.assert_array_equal(taus[hold + ramp:], 0.0)
    assert d.ramps == 1
    assert d.max_stop_step == pytest.approx(8.0 / ramp)
    assert d.max_stop_step <= d.step_bound(MS) + 1e-12
    # the dropped command never comes back
    assert d.active_kind == ""


def test_the_hold_keeps_closing_the_loop_and_the_ramp_freezes_the_clock_term():
    d = make(hold_timeout_ns=5 * MS, ramp_time_ns=10 * MS)
    c = fb(0, K=np.zeros((2, 12)), tau_t=(100.0, 0.0), tau0=(1.0, 0.0))
    c.K[0, 0] = -10.0
    d.offer_feedback(c, 0)
    x = X0.copy()
    out = []
    for k in range(20):
        x[0] = X0[0] + 0.01 * k               # the arm moves: the local law answers it
        out.append(d.tick(k * MS, x, k * MS)[0])
    raw = [1.0 - 10.0 * 0.01 * k + 100.0 * k * 1e-3 for k in range(20)]
    np.testing.assert_allclose(out[:6], raw[:6], rtol=1e-12)            # held: live feedback
    # ramping from tick 6: r falls 0.1 per tick, clock frozen at tick 6 (x still live)
    for k in range(6, 16):
        r = 1.0 - 0.1 * (k - 5)
        live_frozen = 1.0 - 10.0 * 0.01 * k + 100.0 * 6e-3
        assert out[k] == pytest.approx(max(r, 0.0) * live_frozen, abs=1e-12)


def test_a_fresh_command_after_a_timeout_resumes_without_a_step():
    d = make(hold_timeout_ns=2 * MS, ramp_time_ns=10 * MS)
    d.offer_effort([10.0, 0.0], 0, 0)
    _run(d, 8)                                # ramping since tick 3: r = 0.5 at tick 7
    assert d.scale == pytest.approx(0.5)
    taus = []
    for k in range(8, 16):                    # answers come again, one per tick
        d.offer_effort([10.0, 0.0], arrival_ns=k * MS, stamp_ns=k * MS)
        taus.append(d.tick(k * MS, X0, k * MS)[0])
    taus = np.array(taus)
    np.testing.assert_allclose(taus[:6], [6.0, 7.0, 8.0, 9.0, 10.0, 10.0], rtol=1e-9)
    assert d.max_stop_step == pytest.approx(1.0)


def test_latched_stop_ramps_and_stays_until_reset():
    d = make(hold_timeout_ns=100 * MS, ramp_time_ns=5 * MS)
    d.offer_effort([5.0, 5.0], 0, 0)
    d.tick(0, X0, 0)
    d.stop(1 * MS, "overspeed")
    taus = []
    for k in range(1, 12):
        d.offer_effort([5.0, 5.0], k * MS, k * MS)   # commands keep coming: ignored
        taus.append(d.tick(k * MS, X0, k * MS)[0])
    np.testing.assert_allclose(taus[:6], [4.0, 3.0, 2.0, 1.0, 0.0, 0.0], atol=1e-12)
    assert d.state == "stopped" and d.latched and d.stop_reason == "overspeed" and d.stops == 1
    d.reset()                                 # re-activation: the next command at full scale
    d.offer_effort([5.0, 5.0], 20 * MS, 20 * MS)
    assert d.tick(20 * MS, X0, 20 * MS)[0] == 5.0 and not d.latched


def test_lockstep_ignores_arrival_and_never_times_out():
    d = make(lockstep=True, hold_timeout_ns=1 * MS, effort_limit=(math.inf, math.inf))
    tau = np.array([0.1 + 0.2, -1e-17])
    d.offer_effort(tau, arrival_ns=10**12, stamp_ns=0)      # arrival in the far future
    out = d.tick(0, X0, 0)
    assert out.tobytes() == tau.tobytes()                   # bit for bit
    c = fb(1 * MS, tau0=(math.pi, -math.e))
    d.offer_feedback(c, arrival_ns=10**12)
    assert d.tick(1 * MS, c.x0, 1 * MS).tobytes() == c.tau0.tobytes()
    np.testing.assert_array_equal(d.tick(500 * MS, c.x0, 1 * MS), c.tau0)   # no hold timeout


def test_step_bound_and_counters():
    d = make(ramp_time_ns=500 * MS)
    assert d.step_bound(MS) == pytest.approx(20.0 / 500)
    assert make(ramp_time_ns=0).step_bound(MS) == math.inf
    c = d.counters()
    for key in ("driver_state", "torque_scale", "ramps", "latched_stops", "held_ticks",
                "accepted_effort", "accepted_feedback", "driver_rejected_stale"):
        assert key in c


def test_a_plain_effort_is_held_shorter_than_a_feedback_command():
    """A held effort is open loop: it ramps after effort_hold_timeout; a feedback command
    keeps closing the loop for the whole hold_timeout."""
    d = make(hold_timeout_ns=100 * MS, effort_hold_timeout_ns=10 * MS, ramp_time_ns=100 * MS)
    d.offer_effort([1.0, 1.0], 0, 0)
    _run(d, 12)
    assert d.state == "ramping"
    d = make(hold_timeout_ns=100 * MS, effort_hold_timeout_ns=10 * MS, ramp_time_ns=100 * MS)
    d.offer_feedback(fb(0), 0)
    _run(d, 12)
    assert d.state == "holding"


@pytest.mark.parametrize("tau0, K", [
    ((3.0, -2.0), None),                                  # inside the limits
    ((25.0, -25.0), None),                                # beyond both
    ((20.0, -3.0), None),                                 # exactly at them
    ((-0.0, 0.0), None),                                  # signed zeros kept
    # K (x - x0) overflows at x = 1e10 (the command itself is finite, `check` passes it)
    ((0.0, 0.0), np.vstack([np.full(12, 1e300), np.full(12, -1e300)])),  # +-inf, clamped
    ((0.0, 0.0), np.tile([1e300, -1e300] * 6, (2, 1))),   # inf - inf: NaN, kept (and counted)
])
def test_the_clamp_gives_numpys_bits(tau0, K):
    """The per-tick clamp on Python floats equals np.minimum(np.maximum(raw, -lim), lim) to
    the bit (signed zeros, infinities, NaN) and counts a clamp where numpy's differs from raw."""
    lim = np.array([20.0, 3.0])
    d = make(effort_limit=tuple(lim), clock_horizon_ns=None)
    cmd = fb(0, tau0=tau0, K=np.zeros((2, 12)) if K is None else K, tau_t=(0.0, 0.0),
             x0=np.zeros(12))
    x = np.full(12, 10.0 if K is None else 1e10)
    assert d.offer_feedback(cmd, arrival_ns=0)[0]
    with np.errstate(over="ignore", invalid="ignore"):
        raw = cmd.torque(x, 0)
        got = d.tick(0, x, 0)
    want = np.minimum(np.maximum(raw, -lim), lim)
    assert got.dtype == np.float64 and got.tobytes() == want.tobytes()
    assert d.clamped_ticks == (0 if np.array_equal(want, raw) else 1)
