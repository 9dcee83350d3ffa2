"""The offline command path: seeded latency, the apply rule in the loop, plain effort against the
feedback command over the delays of issue 8, multi-rate, the soft stop, the observer hook.
Short runs of paper-3.2-sine at 1 kHz (`sampled`): long enough for the physics to show."""
import functools
import math

import numpy as np
import pytest

from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_tools.sim.command_path import (CommandPath, TrueState, run_command_path,
                                            theta_error_last)
from flexarm_tools.sim.latency import LatencyError, LatencyModel
from flexarm_tools.sim.simulation import build, simulate

LATE = LatencyModel(1, late_fraction=0.3, late_periods=(1, 10), seed=1)


def scen(duration=1.5, **kw):
    return load_scenario("paper-3.2-sine").with_overrides(rate_hz=1000.0,
                                                          discretization="sampled",
                                                          duration=duration, **kw)


@functools.lru_cache(maxsize=None)
def undelayed_feedback(duration):
    """The undelayed feedback loop several tests compare with: run once, only read."""
    return run_command_path(scen(duration), CommandPath(command="feedback"))


@functools.lru_cache(maxsize=None)
def cut_to_zero():
    """The old soft stop (hold 10 ms, then zero at once) after the controller falls silent at
    1 s, both soft-stop cases compare with: run once, only read."""
    return run_command_path(scen(1.8), CommandPath(
        command="feedback", effort_limit=(20.0, 20.0), runaway_theta_error=10,
        runaway_speed=1e3, hold_timeout=0.01, ramp_time=0.0, silence_after=1.0))


def test_latency_draws_are_seeded_and_follow_the_model():
    a = [LATE.sampler(1_000_000).next() for _ in range(1)]
    s1, s2 = LATE.sampler(1_000_000), LATE.sampler(1_000_000)
    d1 = np.array([s1.next() for _ in range(20000)])
    d2 = np.array([s2.next() for _ in range(20000)])
    np.testing.assert_array_equal(d1, d2)
    assert d1[0] == a[0]
    late = d1 > 1_000_000
    assert late.mean() == pytest.approx(0.3, abs=0.015)
    assert set(np.unique(d1[late] // 1_000_000)) == set(range(2, 12))   # 1 + (1 ... 10)
    assert np.all(d1[~late] == 1_000_000)
    other = LatencyModel(1, late_fraction=0.3, seed=2).sampler(1_000_000)
    assert [other.next() for _ in range(50)] != list(d1[:50])
    j = LatencyModel(2, jitter_periods=0.5).sampler(1000)
    dj = np.array([j.next() for _ in range(2000)])
    assert dj.min() >= 2000 and dj.max() <= 2500 and dj.std() > 100
    for kw in ({"delay_periods": -1}, {"late_fraction": 1.5}, {"late_periods": (5, 2)},
               {"jitter_periods": math.nan}, {"seed": -1}):
        with pytest.raises(LatencyError):
            LatencyModel(**kw)


def test_undelayed_plain_effort_is_the_compiled_simulator_bit_for_bit():
    s = scen(0.5)
    ref = simulate(s).log
    got = run_command_path(s, CommandPath()).log
    assert got.shape == ref.shape
    assert got.tobytes() == ref.tobytes()


def test_one_period_of_delay_applies_each_answer_from_the_next_tick():
    """The apply rule in the loop: the answer to x_k acts over [t_k+1, t_k+2) (zero at first),
    the hand-written delayed loop of tests/unit/test_controller.py, to the bit."""
    s = scen(0.3)
    plant, ctrl = build(s)
    x, prev, taus = np.array(s.x0, float), np.zeros(2), []
    for k in range(int(round(s.duration * 1000)) + 1):
        tau = ctrl.update((k * 1_000_000) * 1e-9, x[:6], x[6:])[0]   # the loop's ns clock
        taus.append(prev)
        x = plant.step(x, prev, 1e-3)
        prev = tau
    got = run_command_path(s, CommandPath(latency=LatencyModel(1))).log
    np.testing.assert_array_equal(got[:, 19:21], np.array(taus)[:len(got)])


def test_a_large_initial_error_is_a_start_not_a_runaway():
    """paper-3.1-constant starts 45 deg (0.785 rad) from theta_d, beyond the runaway bound of
    0.5 rad: the delayed loop runs and converges as the undelayed one does (offline at 250 and
    1000 Hz: 0.14 of the initial error at 2 s), it is not stopped at t = 0."""
    s = load_scenario("paper-3.1-constant").with_overrides(rate_hz=250.0, duration=2.0,
                                                           discretization="sampled")
    res = run_command_path(s, CommandPath(latency=LatencyModel(1)))
    assert res.error == "", res.error
    err = np.abs(res.log[:, 1:3] - res.log[:, 13:15]).max(axis=1)
    assert err[0] == pytest.approx(math.pi / 4)
    assert err[-1] < 0.2 * err[0]
    assert err.max() <= err[0] + 1e-12                       # no overshoot past the start


@pytest.mark.parametrize("name,latency", [
    ("none", LatencyModel()), ("late", LATE), ("5", LatencyModel(5)),
    ("20", LatencyModel(20)), ("50", LatencyModel(50))])
def test_delay_table_effort_runs_away_feedback_stays(name, latency):
    """Issue 8's table: plain effort survives no delay only; the feedback command stays
    stable with every delay, and its theta error keeps shrinking from the transient."""
    s = scen(1.5)
    eff = run_command_path(s, CommandPath(command="effort", latency=latency))
    assert eff.ran_away == (name != "none"), eff.error
    fb = run_command_path(s, CommandPath(command="feedback", latency=latency))
    assert not fb.ran_away and fb.error == ""
    err = np.abs(fb.log[:, 1:3] - fb.log[:, 13:15]).max(axis=1)
    t = fb.log[:, 0]
    assert err[t >= 1.0].max() < 0.5 * err[t < 0.5].max()
    assert theta_error_last(fb.log, 0.5) < 0.02        # rad; undelayed ~6e-3 at this point


def test_feedback_with_small_delays_tracks_like_the_undelayed_loop():
    s = scen(1.0)
    base = theta_error_last(undelayed_feedback(1.0).log, 0.3)
    for lat in (LATE, LatencyModel(5)):
        e = theta_error_last(run_command_path(s, CommandPath(command="feedback",
                                                             latency=lat)).log, 0.3)
        assert e < 1.5 * base


@pytest.mark.parametrize("rate", [500.0, 250.0])
def test_multirate_controller_uses_its_own_period(rate):
    s = scen(1.0)
    res = run_command_path(s, CommandPath(command="feedback", latency=LatencyModel(1),
                                          controller_rate_hz=rate))
    assert not res.ran_away
    assert res.controller_samples == int(round(1.0 * rate)) + 1
    # each answer comes into force (the last one arrives after the run's last tick)
    assert res.driver["activations"] == res.controller_samples - 1
    # between two answers the driver evaluates the same command with fresh states: the torque
    # changes every tick (a zero-order hold of the effort would step once per answer)
    tau = res.log[200:400, 19]
    assert np.count_nonzero(np.diff(tau)) > 0.9 * len(tau)
    ref = undelayed_feedback(1.0).log
    assert theta_error_last(res.log, 0.5) < 1.5 * theta_error_last(ref, 0.5)


def test_multirate_plain_effort_holds_the_torque_between_samples():
    res = run_command_path(scen(0.5), CommandPath(command="effort", controller_rate_hz=250.0))
    assert not res.ran_away
    tau = res.log[:, 19]
    changes = np.flatnonzero(np.diff(tau)) + 1
    assert np.all(changes % 4 == 0)


def test_rate_must_divide():
    with pytest.raises(ParameterError, match="must divide"):
        run_command_path(scen(0.1), CommandPath(controller_rate_hz=400.0))


@pytest.mark.parametrize("how", ["silence", "latched"])
def test_soft_stop_in_the_loop_bounds_the_torque_step(how):
    """The controller falls silent (or a latched stop) at 1 s: the driver holds the local
    feedback for hold_timeout, then ramps to zero; no tick steps the torque by more than the
    running law does plus effort_limit * tick / ramp_time. The old cut to zero after a timeout
    steps by the whole torque (~1.7 N m here, gravity)."""
    kw = {"silence_after": 1.0} if how == "silence" else {"stop_at": 1.0}
    path = CommandPath(command="feedback", effort_limit=(20.0, 20.0), runaway_theta_error=10,
                       runaway_speed=1e3, hold_timeout=0.1, ramp_time=0.5, **kw)
    res = run_command_path(scen(1.8), path)
    t, tau = res.log[:, 0], res.log[:, 19:21]
    step = np.abs(np.diff(tau, axis=0)).max(axis=1)
    running = step[(t[1:] > 0.5) & (t[1:] <= 1.0)].max()
    stop = step[t[1:] > 1.0].max()
    bound = running + 20.0 * 1e-3 / 0.5
    assert stop <= bound
    assert res.driver["max_stop_step"] <= bound
    ramp_start = 1.0 + (0.1 if how == "silence" else 0.0)
    np.testing.assert_array_equal(tau[t > ramp_start + 0.5 + 1e-3], 0.0)
    assert np.abs(tau[(t > ramp_start - 0.05) & (t <= ramp_start)]).max() > 1.0  # held before
    assert res.driver["driver_state"] == "stopped"
    cut = cut_to_zero()
    cstep = np.abs(np.diff(cut.log[:, 19:21], axis=0)).max(axis=1)
    assert cstep[cut.log[1:, 0] > 1.0].max() > 10 * stop


class _Counting(TrueState):
    def __init__(self, bias=0.0):
        self.bias, self.measured, self.estimated = bias, 0, 0

    def measure(self, t_ns, x_true, tau_applied):
        super().measure(t_ns, x_true, tau_applied)
        self.measured += 1

    def estimate(self, t_ns):
        self.estimated += 1
        x = np.array(super().estimate(t_ns))
        x[0] += self.bias
        return x


def test_observer_hook_sees_every_tick_and_feeds_the_controller():
    s = scen(1.0)
    obs = _Counting()
    res = run_command_path(s, CommandPath(command="feedback", controller_rate_hz=250.0),
                           observer=obs)
    assert obs.measured == len(res.log) and obs.estimated == res.controller_samples
    ref = run_command_path(s, CommandPath(command="feedback", controller_rate_hz=250.0))
    assert res.log.tobytes() == ref.log.tobytes()       # TrueState is the default
    # a biased estimate of theta1 pulls the arm the other way (the controller tracks the
    # estimate: theta -> theta_d - bias, a quarter of the way there after 1 s)
    biased = run_command_path(s, CommandPath(command="effort"), observer=_Counting(0.01))
    plain = run_command_path(s, CommandPath(command="effort"))
    shift = biased.log[-200:, 1] - plain.log[-200:, 1]
    assert -0.012 < shift.mean() < -0.001


@pytest.mark.parametrize("flags,key", [
    (["--late-fraction", "1.5"], "--late-fraction"), (["--late-periods", "3"], "--late-periods"),
    (["--delay-periods", "-1"], "--delay-periods"), (["--controller-rate", "400"],
                                                     "controller_rate"),
    (["--predict", "--late-fraction", "0.3"], "--predict"), (["--latency-seed", "-2"],
                                                            "--latency-seed")])
def test_simulate_refuses_bad_command_path_flags_in_one_line(tmp_path, capsys, flags, key):
    from flexarm_tools.sim.cli_simulate import main
    rc = main(["--scenario", "paper-3.2-sine", "--rate", "1000", "--discretization", "sampled",
               "--duration", "0.05", "--out", str(tmp_path / "o"), "--quiet", *flags])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and key in err[0] and "Traceback" not in err[0]


def test_simulate_runs_the_command_path_and_reports_it(tmp_path):
    import json
    from flexarm_tools.sim.cli_simulate import main
    out = tmp_path / "o"
    rc = main(["--scenario", "paper-3.2-sine", "--rate", "1000", "--discretization", "sampled",
               "--duration", "0.3", "--out", str(out), "--quiet", "--command", "feedback",
               "--delay-periods", "1", "--late-fraction", "0.3", "--latency-seed", "4",
               "--controller-rate", "500"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())["command_path"]
    assert s["command"] == "feedback" and s["controller_rate_hz"] == 500.0
    assert s["driver"]["accepted_feedback"] == 151 and not s["ran_away"]
    assert not (out / "run.mcap").exists()


def test_prediction_over_a_known_fixed_delay_rescues_plain_effort():
    """Controller.predict over the 5 periods with the answers in flight held: plain effort,
    which runs away within 50 ms without it, tracks as if undelayed."""
    s = scen(0.6)
    res = run_command_path(s, CommandPath(command="effort", latency=LatencyModel(5),
                                          predict=True))
    ref = run_command_path(s, CommandPath(command="effort")).log
    assert not res.ran_away
    assert theta_error_last(res.log, 0.3) < 1.5 * theta_error_last(ref, 0.3)


def test_stability_cases_are_classified_by_what_the_run_did():
    from flexarm_tools.sim import stability
    away = stability.run_case(2.0, "effort", LatencyModel(5))
    assert away["ran_away"] and not away["stable"] and away["theta_err"] is None
    ok = stability.run_case(2.0, "feedback", LatencyModel(5))
    assert ok["stable"] and 0 < ok["theta_err"] < ok["theta_err_mid"]
    assert stability._ratio(away, ok) is None
    assert stability._ratio(ok, ok) == 1.0


@pytest.mark.parametrize("side", ["controller", "driver"])
def test_an_estimator_that_fails_while_measuring_ends_the_run_in_one_line(side):
    """A filter that refuses a measurement (e.g. more of them than one filter sample takes)
    stops the offline run with the reason, as one that fails to estimate does; no traceback."""
    from flexarm_controller.estimator import EstimatorError
    from flexarm_tools.sim.observer import TrueStateObserver

    class Refusing(TrueStateObserver):
        def measure(self, t_ns, x_true, tau_applied):
            if t_ns >= 5_000_000:
                raise EstimatorError("too many measurements between two filter samples")
            super().measure(t_ns, x_true, tau_applied)
    kw = {"observer" if side == "controller" else "driver_observer": Refusing()}
    r = run_command_path(scen(0.05), CommandPath(command="feedback"), **kw)
    assert "estimator stopped at t = 0.005" in r.error and "too many measurements" in r.error
    assert "\n" not in r.error and r.log[-1, 0] < 0.006
