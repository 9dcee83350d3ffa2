"""The driver side of the loop without DDS: tick deadlines, lateness, rebase after stalls, slip
(flexarm_plant.tick), the plant's command intake (command_guard.PlantInput) and the simulated
driver per tick (sim_driver), driven with made-up clocks."""
from __future__ import annotations

import numpy as np
import pytest

from flexarm_msgs_cfg import cdr
from flexarm_msgs_cfg.feedback import FeedbackCommand
from flexarm_msgs_cfg.robot import JOINT_NAMES
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_plant.command_guard import CommandGuard, PlantInput
from flexarm_plant.driver import DriverTick
from flexarm_plant.plant import Plant
from flexarm_plant.sim_driver import SimulatedDriver
from flexarm_plant.tick import LatencyTracker, TickClock, run_ticks

MS = 1_000_000
US = 1_000
T0 = 5_000 * MS


def test_deadlines_are_absolute():
    c = TickClock(MS, 2 * MS, T0)
    assert c.arrive(1, T0 + MS + 900 * US) == T0 + MS    # late, not a stall: deadline kept
    assert c.deadline(2) == T0 + 2 * MS                   # later ticks not shifted
    assert c.late == 0 and c.rebases == 0 and c.slipped_ns == 0
    c.arrive(2, T0 + 3 * MS + 500 * US)                   # 1.5 periods late: late, not a stall
    assert c.late == 1 and c.rebases == 0
    assert c.lateness.n == 2 and c.lateness.max == 1500 * US


def test_a_stall_rebases_and_slips():
    c = TickClock(MS, 2 * MS, T0)
    now = T0 + 3 * MS + 30 * MS                           # tick 3, 30 ms late
    assert c.arrive(3, now) == now                        # the tick happens now
    assert c.rebases == 1 and c.slipped_ns == 30 * MS
    assert c.deadline(4) == now + MS                      # no burst of catch-up ticks
    assert c.local(now + 5 * MS) == now + 5 * MS - 30 * MS   # commands do not age in a stall


def test_stamps_strictly_increase():
    c = TickClock(MS, 2 * MS, T0)
    ros = 1_700_000_000 * 10 ** 9
    s0 = c.stamp(T0, T0 + 20 * US, ros)
    assert s0 == ros - 20 * US                            # the instant of the deadline
    s1 = c.stamp(T0 + MS, T0 + MS, ros - 5 * MS)          # the ROS clock stepped back
    assert s1 == s0 + 1


def test_bad_configuration_refused():
    with pytest.raises(ValueError, match="period_ns"):
        TickClock(0, MS, 0)
    with pytest.raises(ValueError, match="max_lag_ns"):
        TickClock(MS, 0, 0)


class FakeTime:
    """A monotonic clock that sleeps exactly to the deadline, plus injected stalls."""

    def __init__(self, start, stalls=None):
        self.now = start
        self.stalls = dict(stalls or {})      # sleep index -> extra ns
        self.sleeps = 0

    def sleep_until(self, deadline):
        self.now = max(self.now, deadline) + self.stalls.get(self.sleeps, 0)
        self.sleeps += 1

    def mono(self):
        return self.now


def test_run_ticks_with_a_stall():
    ft = FakeTime(T0, stalls={4: 25 * MS})    # the wake-up of tick 5 is 25 ms late
    c = TickClock(MS, 2 * MS, T0)
    advanced, samples = [], []
    n = run_ticks(c, 10, sleep_until=ft.sleep_until, mono=ft.mono, ros_now=lambda: ft.now,
                  advance=lambda k, now: advanced.append((k, now)) or True,
                  sample=lambda k, stamp, deadline, m: samples.append((k, stamp, deadline)))
    assert n == 10 and [k for k, _ in advanced] == list(range(1, 10))
    stamps = [s for _, s, _ in samples]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    gaps = np.diff(stamps)
    # the stall is dropped from the simulated arm's time, and so from its stamps: every gap
    # one period (the stamps are sim time on the ROS axis, shifted by the 25 ms slipped)
    assert list(gaps) == [MS] * 9
    assert stamps[-1] == T0 + 9 * MS
    assert c.rebases == 1 and c.slipped_ns == 25 * MS
    assert ft.now == T0 + 10 * MS + 25 * MS                        # one period after the last


def test_run_ticks_stops():
    ft = FakeTime(T0)
    c = TickClock(MS, 2 * MS, T0)
    assert run_ticks(c, 10, sleep_until=ft.sleep_until, mono=ft.mono, ros_now=ft.mono,
                     advance=lambda k, now: k < 4, sample=lambda *a: None) == 4
    ft = FakeTime(T0)
    c = TickClock(MS, 2 * MS, T0)
    assert run_ticks(c, 10, sleep_until=ft.sleep_until, mono=ft.mono, ros_now=ft.mono,
                     advance=lambda k, now: True, sample=lambda *a: None,
                     stopped=lambda: ft.sleeps >= 3) == 3      # samples 0, 1, 2 taken


def test_latency_pairs_each_state_once():
    lt = LatencyTracker(ring=2)
    for k in range(3):
        lt.published(k, T0 + k * MS, T0 + k * MS + 50 * US)
    lt.answered(0, T0 + 5 * MS)               # fell out of the ring
    lt.answered(2, T0 + 2 * MS + 400 * US)
    lt.answered(2, T0 + 3 * MS)               # a repeat counts once
    assert lt.from_tick.n == 1 and lt.from_tick.max == 400 * US
    assert lt.from_publish.max == 350 * US


# ---------------------------------------------------------------------------- intake
def intake(lockstep, accept="both", **kw):
    g = CommandGuard(tuple(JOINT_NAMES), (30.0, 10.0), 10 * MS, track_samples=not lockstep)
    d = DriverTick((30.0, 10.0), accept=accept, hold_timeout_ns=20 * MS, ramp_time_ns=10 * MS,
                   effort_hold_timeout_ns=20 * MS, lockstep=lockstep)
    return PlantInput(g, d, lockstep=lockstep, created_ns=1000, **kw)


def cmd(stamp, effort, names=JOINT_NAMES):
    return cdr.encode_joint_state(stamp, names, effort=effort)


def fb(stamp, tau0=(1.0, -1.0), K=None, tau_t=(0.0, 0.0), x0=None):
    K = np.zeros((2, 12)) if K is None else K
    return FeedbackCommand.from_arrays(stamp, tau0, np.zeros(12) if x0 is None else x0, K, tau_t)


def test_lockstep_answer_is_the_command_of_the_awaited_stamp():
    inp = intake(lockstep=True)
    inp.await_stamp(3 * MS)
    assert inp.take_message("effort_command", cmd(2 * MS, [1.0, 1.0]), 0, 2000) == \
        (False, None, 2 * MS)                                        # an earlier state's
    assert inp.take_message("effort_command", cmd(3 * MS, [1.0, 50.0]), 0, 500)[0] is False
    assert inp.guard.rejected["stale"] == 1                        # published before we existed
    ok, why, _ = inp.take_message("effort_command", cmd(3 * MS, [2.0, 50.0], JOINT_NAMES[::-1]),
                                  0, 2000)
    assert ok and why is None
    np.testing.assert_array_equal(inp.answer, [30.0, 2.0])         # by name, clamped
    assert not inp.take_message("effort_command", cmd(3 * MS, [9.0, 9.0]), 0, 2000)[0]
    assert not inp.take_feedback(fb(3 * MS), 0, 2000)[0]           # the other kind, later
    np.testing.assert_array_equal(inp.answer, [30.0, 2.0])         # the first answer stays
    arr = cdr.Float64ArrayCodec(2).encode([1.0, 2.0])
    assert not inp.take_message("effort_controller_commands", arr, 0, 2000)[0]
    ok, why, _ = inp.take_message("effort_command", b"\x00\x01\x00\x00garbage", 0, 2000)
    assert not ok and why.reason == "malformed"
    c = inp.counters(realtime=False)
    assert c["ignored_commands"] == 4 and c["commands_received"] == 6
    assert c["rejected_malformed"] == 1
    np.testing.assert_array_equal(inp.tick(3 * MS, np.zeros(12), 3 * MS), [30.0, 2.0])


def test_accepted_kinds():
    inp = intake(lockstep=False, accept="effort")
    inp.guard.sample(5 * MS, 5 * MS)
    ok, why = inp.take_feedback(fb(5 * MS), 6 * MS)
    assert not ok and why.reason == "kind" and inp.guard.rejected["kind"] == 1
    inp = intake(lockstep=False, accept="feedback")
    inp.guard.sample(5 * MS, 5 * MS)
    assert not inp.take(JOINT_NAMES, [1.0, 1.0], 5 * MS, 6 * MS)[0]
    assert inp.take_feedback(fb(5 * MS), 6 * MS)[0]
    bad = fb(5 * MS)
    bad.tau0[0] = np.nan
    assert inp.take_feedback(bad, 6 * MS)[1].reason == "nonfinite"


def test_a_late_feedback_command_is_taken_while_it_could_be_held():
    """command_timeout (10 ms) bounds the age of a plain effort (open loop when held); a
    feedback command is a local law that stays valid for the hold, so one answering a state
    15 ms old is taken (hold_timeout 20 ms) where an effort that old is stale; beyond the
    hold both are stale, and an older one never replaces a newer one."""
    inp = intake(lockstep=False)
    for k in (4, 5, 6):
        inp.guard.sample(k * MS, k * MS)
    ok, why = inp.take(JOINT_NAMES, [1.0, 1.0], 5 * MS, 20 * MS)
    assert not ok and why.reason == "stale"
    assert inp.take_feedback(fb(5 * MS), 20 * MS)[0]
    assert not inp.take_feedback(fb(6 * MS), 27 * MS)[0]           # 21 ms: beyond the hold
    assert not inp.take_feedback(fb(4 * MS), 21 * MS)[0]           # older than the applied
    assert inp.guard.rejected["stale"] == 3


def test_realtime_hold_then_ramp_and_activation():
    inp = intake(lockstep=False)
    x = np.zeros(12)
    inp.guard.sample(5 * MS, 5 * MS)
    assert inp.take_message("effort_command", cmd(5 * MS, [1.0, 2.0]), 6 * MS)[0]
    np.testing.assert_array_equal(inp.tick(6 * MS, x, 6 * MS), [1.0, 2.0])
    np.testing.assert_array_equal(inp.tick(26 * MS, x, 26 * MS), [1.0, 2.0])   # within the hold
    assert not inp.in_timeout and inp.timeouts == 0
    tau = inp.tick(31 * MS, x, 31 * MS)                                         # ramping
    np.testing.assert_allclose(tau, [0.5, 1.0])
    assert inp.in_timeout and inp.entered_timeout and inp.timeouts == 1
    assert inp.status(True, 0.02, 0.01)[1].startswith("command timeout: ramping")
    np.testing.assert_array_equal(inp.tick(36 * MS, x, 36 * MS), [0.0, 0.0])
    assert not inp.entered_timeout and inp.timeouts == 1
    assert not inp.take_message("effort_command", cmd(6 * MS, [1.0, 2.0]), 37 * MS)[0]  # unknown
    assert inp.set_active(False, 37 * MS).startswith("inactive")
    inp.guard.sample(40 * MS, 40 * MS)
    assert inp.take_message("effort_command", cmd(40 * MS, [3.0, 3.0]), 40 * MS)[0] is False
    assert inp.ignored_inactive == 1
    np.testing.assert_array_equal(inp.tick(41 * MS, x, 41 * MS), [0.0, 0.0])
    assert inp.set_active(True).startswith("active")
    np.testing.assert_array_equal(inp.tick(42 * MS, x, 42 * MS), [0.0, 0.0])   # until fresh
    c = inp.counters(realtime=True)
    assert c["command_timeouts"] == 1 and c["deactivations"] == 1 and c["torque_enabled"]


# ---------------------------------------------------------------------------- driver
@pytest.fixture(scope="module")
def plant_and_x0():
    scen = load_scenario("paper-3.2-sine")
    return Plant(scen.plant_model(), scen.max_substep), np.asarray(scen.x0, float)


def rt_driver(plant, x0, **kw):
    return SimulatedDriver(plant, x0, MS, 100, JOINT_NAMES, (30.0, 10.0), 10 * MS, 2 * MS,
                           realtime=True, created_ns=0, start_ns=T0, **kw)


def test_a_command_acts_from_the_tick_after_its_arrival_never_before(plant_and_x0):
    plant, x0 = plant_and_x0
    d = rt_driver(plant, x0)
    d.sampled(0, 100 * MS, T0, T0)                               # x0 sampled; zero from here
    d.message("effort_command", cmd(100 * MS, [1.0, -1.0]), T0 + 300 * US)   # answer arrives
    assert d.advance(1, T0 + MS)                                 # [0, 1] ran with zero torque
    np.testing.assert_array_equal(d.x, plant.step(x0, [0.0, 0.0], 1e-3))
    assert d.latency.from_tick.n == 1
    d.sampled(1, 101 * MS, T0 + MS, T0 + MS)                     # from tick 1 on: the command
    assert d.missed == 0                                         # it answers sample 0: fresh
    x1 = d.x.copy()
    assert d.advance(2, T0 + 2 * MS)
    np.testing.assert_array_equal(d.x, plant.step(x1, [1.0, -1.0], 1e-3))
    np.testing.assert_array_equal(d.tau_applied, [1.0, -1.0])
    d.sampled(2, 102 * MS, T0 + 2 * MS, T0 + 2 * MS)
    assert d.missed == 1                                         # no answer to sample 1: held
    st = d.realtime_stats()
    assert st["missed_periods"] == 1 and st["latency_ms"]["n"] == 1


def test_a_slower_controller_misses_only_the_samples_it_answers_late(plant_and_x0):
    """Multi-rate: a controller answering every 2nd sample. A tick whose command in force
    answers the newest due sample (k - 1 or k - 2) is fresh; only an answer that did not come
    in time counts as a missed period (the not-due samples are not)."""
    plant, x0 = plant_and_x0
    d = rt_driver(plant, x0)
    answered_late = {6}                        # the answer to sample 6 comes after tick 8
    for k in range(12):
        if k:
            assert d.advance(k, T0 + k * MS)
        d.sampled(k, 100 * MS + k * MS, T0 + k * MS, T0 + k * MS)
        if k % 2 == 0 and k not in answered_late:   # answers within the period
            d.message("effort_command", cmd(100 * MS + k * MS, [0.1, 0.0]),
                      T0 + k * MS + 300 * US)
        if k == 8:
            d.message("effort_command", cmd(106 * MS, [0.1, 0.0]), T0 + 8 * MS + 400 * US)
    # ticks 1 ... 11: ticks 7 and 8 hold the answer to sample 4 where 6 was due; tick 2 is
    # counted too: before two answers were in force the controller's spacing is not known
    # (m = 1, as a single-rate one). The other 8 ticks are fresh (counting every tick whose
    # command does not answer sample k - 1 gave 6: the not-due samples too)
    assert d.missed == 3


def test_feedback_is_evaluated_with_the_fresh_state_at_every_tick(plant_and_x0):
    plant, x0 = plant_and_x0
    d = rt_driver(plant, x0, accept="feedback")
    K = np.zeros((2, 12))
    K[0, 0], K[1, 6] = -20.0, -3.0                               # on theta1 and theta1'
    c = fb(100 * MS, tau0=(1.0, 0.5), K=K, tau_t=(2.0, 0.0), x0=x0)
    d.sampled(0, 100 * MS, T0, T0)
    d.input.take_feedback(c, d.ticks.local(T0 + 200 * US))
    for k in range(1, 30):
        assert d.advance(k, T0 + k * MS)
        x_k = d.x.copy()
        d.sampled(k, 100 * MS + k * MS, T0 + k * MS, T0 + k * MS)
        t_k = min(100 * MS + k * MS, 100 * MS + d.driver.clock_horizon_ns)   # clock horizon
        expect = np.clip(c.torque(x_k, t_k), [-30, -10], [30, 10])
        np.testing.assert_allclose(d.tau_next, expect, rtol=0, atol=1e-15)
    assert abs(d.tau_next[0] - 1.0) > 1e-3                       # it moved with x and t


def test_hold_then_soft_ramp_bounds_the_torque_step(plant_and_x0):
    plant, x0 = plant_and_x0
    d = rt_driver(plant, x0, hold_timeout_s=0.02, ramp_time_s=0.05, effort_hold_timeout_s=0.02)
    d.sampled(0, 100 * MS, T0, T0)
    d.message("effort_command", cmd(100 * MS, [8.0, -4.0]), T0 + 300 * US)
    taus = []
    for k in range(1, 90):
        assert d.advance(k, T0 + k * MS)
        d.sampled(k, 100 * MS + k * MS, T0 + k * MS, T0 + k * MS)
        taus.append(d.tau_next.copy())
    taus = np.array(taus)
    np.testing.assert_array_equal(taus[:20], [[8.0, -4.0]] * 20)   # held for hold_timeout
    np.testing.assert_array_equal(taus[-10:], 0.0)                 # then ramped to zero
    step = np.abs(np.diff(taus, axis=0)).max()
    assert step <= 8.0 * MS / (50 * MS) + 1e-12                    # no kick: 1/50 of it a tick
    assert d.driver.max_stop_step == pytest.approx(step)
    assert d.realtime_stats()["stop_torque_step_max"] == pytest.approx(step)
    assert d.input.timeouts == 1


def test_lockstep_feedback_and_effort_answers_integrate_the_same(plant_and_x0):
    plant, x0 = plant_and_x0
    xs = []
    for answer in ("effort", "feedback"):
        d = SimulatedDriver(plant, x0, MS, 10, JOINT_NAMES, (30.0, 10.0), 10 * MS, 2 * MS,
                            realtime=False)
        for k in range(5):
            stamp = k * MS
            d.sampled(k, stamp, 0, 0)
            d.input.await_stamp(stamp)
            tau = np.array([1.0 + k, -2.0])
            if answer == "effort":
                d.input.take(JOINT_NAMES, tau.tolist(), stamp, 0)
            else:
                K = np.full((2, 12), 7.0)
                d.input.take_feedback(fb(stamp, tau0=tau, K=K, tau_t=(3.0, 3.0), x0=d.x), 0)
            assert d.lockstep_step(stamp)
        xs.append(d.x.copy())
    np.testing.assert_array_equal(xs[0], xs[1])                    # tau0 at (x0, t0): bit equal


def test_plant_failure_is_an_error_not_an_exception(plant_and_x0):
    plant, x0 = plant_and_x0
    d = SimulatedDriver(plant, x0, MS, 10, JOINT_NAMES, (30.0, 10.0), 10 * MS, 2 * MS,
                        realtime=False)
    assert not d.step([np.nan, 0.0], 0.25)
    assert d.error.startswith("plant stopped at t = 0.250000 s")


@pytest.mark.parametrize("kind", ["effort", "feedback"])
def test_lockstep_loop_equals_the_offline_simulator(kind):
    """SimulatedDriver.run_lockstep with the controller answering each state (as the
    controller node does: stamp = k * period, t = stamp * 1e-9): the offline rows, to the bit."""
    from flexarm_tools.sim.simulation import COL, build, simulate
    scen = load_scenario("paper-3.2-sine").with_overrides(duration=0.05, rate_hz=1000.0,
                                                          discretization="sampled")
    ref = simulate(scen).log
    plant, ctrl = build(scen)
    ctrl.reset()
    d = SimulatedDriver(plant, scen.x0, MS, len(ref), JOINT_NAMES, (30.0, 10.0), 10 * MS,
                        2 * MS, realtime=False)
    xs = []

    def answer(stamp):
        x = d.x.copy()
        xs.append(x)
        if kind == "effort":
            tau, *_ = ctrl.update(stamp * 1e-9, x[:6], x[6:])
            d.input.take(JOINT_NAMES, tau.tolist(), stamp, 0)
        else:
            tau, K, tau_t, *_ = ctrl.feedback(stamp * 1e-9, x[:6], x[6:])
            d.input.take_feedback(FeedbackCommand(stamp, tau, x, K, tau_t), 0)
        return True
    d.run_lockstep(lambda stamp: None, answer)
    assert d.k == len(ref) and d.error == ""
    cols = [COL[c] for c in ("theta1", "theta2", "delta11", "delta12", "delta21", "delta22",
                             "dtheta1", "dtheta2", "ddelta11", "ddelta12", "ddelta21",
                             "ddelta22")]
    assert np.array_equal(np.array(xs), ref[:, cols])


def test_histogram_percentiles_are_the_bins_of_the_durations():
    """Bins of 10 us up to 1 s, an overflow bin, negatives counted as 0; percentiles at the bin
    centre of the q-th duration (the same from summary and from percentile)."""
    from flexarm_plant.tick import Histogram
    h = Histogram()
    assert np.isnan(h.percentile(50)) and np.isnan(h.summary()["max"])
    for us in range(100):                     # 0, 10, ..., 990 us: one per bin
        h.add(us * 10_000 + 3_000)
    h.add(-5)                                 # a clock step backwards: 0
    h.add(5 * 10 ** 9)                        # beyond 1 s: the overflow bin
    assert h.n == 102 and h.max == 5 * 10 ** 9 and h.counts[0] == 2 and h.counts[-1] == 1
    s = h.summary()
    assert s["p50"] == h.percentile(50) == pytest.approx((49 + 0.5) * 0.01)
    assert s["p99"] == pytest.approx((99 + 0.5) * 0.01)
    assert h.percentile(100) == pytest.approx((Histogram.BINS + 0.5) * 0.01)
    assert s["mean"] == pytest.approx(h.total / 102 * 1e-6) and s["n"] == 102
