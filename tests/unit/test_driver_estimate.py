"""The simulated driver's own estimate in sensor mode (issue 9, item 4), without DDS.

In sensor mode the controller's x0 is an estimate, and a real arm's driver has no modal state:
the feedback command tau0 + K (x - x0) + tau_t (t - t0) must be evaluated on the driver's own
estimate x̂ (its sensors' readings and the torque it applied through the estimator's EKF core),
never on the true x. Checked here: what the driver evaluates, that its x̂ is the offline
observer's (so lock-step on estimates stays the offline run), and the loop of the nodes
(driver -> readings -> estimator node's core -> controller's feedback command, one period of
delay) run ROS-free at 250 Hz against the same loop on the true state."""
from __future__ import annotations

import numpy as np
import pytest

from flexarm_controller.estimator import EstimatorTicks
from flexarm_controller.feedback import FeedbackLaw
from flexarm_msgs_cfg import contract
from flexarm_msgs_cfg.feedback import FeedbackCommand
from flexarm_msgs_cfg.robot import JOINT_NAMES, N
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_msgs_cfg.sensor_config import load_sensors
from flexarm_plant.driver_estimate import DriverEstimate
from flexarm_plant.sim_driver import PlantSettings, SimulatedDriver
from flexarm_tools.sim.observer import make_observer
from flexarm_tools.sim.simulation import build

MS = 1_000_000
T0 = 5_000 * MS          # the made-up monotonic clock's start
RATE = 250.0             # the real-time tests' rate (tests/conftest.py RT_RATE)


def params(**given):
    return lambda name: given[name] if name in given else contract.default(name)


def scenario(duration, rate=RATE):
    return load_scenario("paper-3.2-sine").with_overrides(duration=duration, rate_hz=rate,
                                                          discretization="sampled")


def rt_driver(scen, sensors):
    s = PlantSettings.from_parameters(params(sensors=sensors, effort_limit=[]), True)
    return SimulatedDriver.from_scenario(scen, s, True, clock=lambda: 0)


def test_sensor_mode_evaluates_the_feedback_command_on_the_drivers_estimate():
    scen = scenario(0.2)
    d = rt_driver(scen, "realistic")
    assert d.sensing is not None and d.realtime
    dp = d.dt_ns
    # a mild local law (the arm stays near its rest) in which every entry of x counts
    K = np.array([[-5.0, 0.0, 1.0, 1.0, 1.0, 1.0, -0.5, 0.0, 0.1, 0.1, 0.1, 0.1],
                  [0.0, -2.0, 1.0, -1.0, 1.0, -1.0, 0.0, -0.2, 0.1, -0.1, 0.1, -0.1]])
    seen = []
    for k in range(30):
        now = T0 + k * dp
        if k:
            assert d.advance(k, now), d.error
        d.sampled(k, k * dp, now, now)
        x_hat = d.sensing.x_hat
        if k:
            # the sensors (>= 1 kHz, latency <= 1 ms) deliver at every 250 Hz sample after
            # the first, once (a re-published state has none)
            assert d.take_readings() and d.take_readings() == []
            # the command offered at tick k - 1 is in force: its torque at the driver's x̂
            cmd = seen[-1]
            np.testing.assert_array_equal(d.tau_next, cmd.torque(x_hat, k * dp))
            assert np.abs(cmd.torque(d.x, k * dp) - d.tau_next).max() > 1e-9, \
                "the torque at the true x would differ: the driver must not see it"
            # the estimate is an estimate of this sample's state: close, not equal
            assert not np.array_equal(x_hat, d.x)
            assert np.abs(x_hat[:2] - d.x[:2]).max() < 2e-3
        # about the sample's estimate, as the controller answers it
        cmd = FeedbackCommand(k * dp, np.array([0.1, -0.05]), x_hat.copy(), K, np.zeros(2))
        ok, why = d.input.take_feedback(cmd, now + dp // 2)
        assert ok, why
        seen.append(cmd)
    st = d.final_stats(1.0, scen.name, RATE)["driver_estimate"]
    assert st["sensors"] == "realistic" and st["counters"]["accepted"] > 0


def test_without_sensors_the_driver_evaluates_the_true_state():
    scen = scenario(0.05)
    d = rt_driver(scen, "")
    assert d.sensing is None and d.x_driver is d.x


def test_an_exact_state_sensor_file_gives_the_true_state():
    scen = scenario(0.05)
    d = rt_driver(scen, "ideal")
    d.sampled(0, 0, T0, T0)
    np.testing.assert_array_equal(d.x_driver, d.x)
    assert d.sensing.estimator is None


def test_the_drivers_estimate_is_the_offline_observers_bit_for_bit():
    """Same sensors (seed), same torques, same samples: the driver's x̂ is the estimate the
    offline loop on estimates gives its controller, which the estimator node equals in
    lock-step; so a feedback command evaluated by the driver at its own x0 gives tau0."""
    scen = scenario(0.3, rate=1000.0)
    pm = scen.plant_model()
    de = DriverEstimate.from_scenario(scen, load_sensors("realistic"), pm)
    obs = make_observer("realistic", scen)
    plant, ctrl = build(scen)
    ctrl.reset()
    x = np.array(scen.x0, float)
    obs.reset(0, x.copy())
    tau_prev = np.zeros(2)
    dt_ns = contract.period_ns(1000.0)
    for k in range(300):
        t_ns = k * dt_ns
        de.read(t_ns, x, tau_prev)
        obs.measure(t_ns, x, tau_prev)
        ref = obs.estimate(t_ns)
        np.testing.assert_array_equal(de.x_hat, ref)
        tau, *_ = ctrl.update(t_ns * 1e-9, ref[:N], ref[N:])
        x = plant.step(x, tau, dt_ns * 1e-9)
        tau_prev = np.asarray(tau, float)


def _nodes_loop(scen, sensors: str | None, delay_periods: float = 0.5, kind="feedback"):
    """The real-time loop of scripts/run, ROS-free: the SimulatedDriver ticks on a made-up
    clock; in sensor mode its readings and applied torque go to the estimator node's core
    (EstimatorTicks, real time) and the controller answers that estimate, else the true state;
    the feedback command (FeedbackLaw) arrives ``delay_periods`` after the sample's tick, so it
    is in force from the next tick on (one period of delay, as through the nodes at best);
    ``kind`` effort: the plain effort instead. Returns |theta - theta_d| per sample (until the
    plant stopped) and the driver."""
    sensing = sensors is not None
    d = rt_driver(scen, sensors or "")
    plant, ctrl = build(scen)
    ctrl.reset()
    law = FeedbackLaw(ctrl)
    node = None
    if sensing:
        from flexarm_controller.estimator import Estimator
        pm = scen.plant_model()
        est = Estimator(scen.controller_model(pm), load_sensors(sensors), scen.controller.rate_hz,
                        x_lin=scen.x0)
        node = EstimatorTicks(est, scen.x0, None, wait=False)
    dp = d.dt_ns
    err = []
    for k in range(d.nsteps):
        now = T0 + k * dp
        if k and not d.advance(k, now):
            break
        stamp = k * dp
        d.sampled(k, stamp, now, now)
        t = stamp * 1e-9
        err.append(np.abs(d.x[:2] - ctrl.desired(t)[:2]))
        if sensing:
            for s in d.take_readings():
                for ch, v in zip(s.channels.tolist(), s.values.tolist()):
                    node.reading(ch, s.stamp_ns, v)
            node.tick(stamp, d.tau_applied)
            (stamp_e, x_c, _), = node.ready()
            assert stamp_e == stamp
        else:
            x_c = d.x.copy()
        arrival = now + int(delay_periods * dp)
        if kind == "feedback":
            cmd, *_ = law.command(stamp, t, x_c[:N], x_c[N:])
            ok, why = d.input.take_feedback(cmd, arrival)
        else:
            tau, *_ = ctrl.update(t, x_c[:N], x_c[N:])
            ok, why = d.input.take(JOINT_NAMES, list(tau), stamp, arrival)
        assert ok, why
    return np.array(err), d


def test_the_loop_on_estimates_through_the_driver_tracks_like_the_true_state_loop():
    """Through the nodes' pieces at 250 Hz with one period of command delay: with the driver
    evaluating the feedback command on its own x̂ and the controller on the estimator node's,
    the arm follows theta_d as with the true state everywhere (issue 9's ratio, <= 1.5), and
    the error stays within what the law's tracking allows (no runaway). Today's plain-effort
    loop on estimates ran away here after 0.16 s (offline) / 0.7 s (through the nodes)."""
    scen = scenario(3.0)
    err_true, d_true = _nodes_loop(scen, None)
    err_est, d_est = _nodes_loop(scen, "realistic")
    n = d_true.nsteps
    assert len(err_true) == len(err_est) == n, "a loop stopped early"
    assert d_est.missed == 0 and d_est.driver.accepted["feedback"] == n
    half = slice(n // 2, None)
    rms_true = np.sqrt(np.mean(err_true[half] ** 2, axis=0))
    rms_est = np.sqrt(np.mean(err_est[half] ** 2, axis=0))
    # bounded: the sine's amplitude is 10 deg = 0.17 rad; the tracking error a small part of it
    assert err_est.max() < 0.05
    ratio = rms_est / rms_true
    assert (ratio <= 1.5).all(), f"theta RMS on estimates / on the true state = {ratio}"
    assert d_est.final_stats(1.0, scen.name, RATE)["driver_estimate"]["counters"]["accepted"] > n


@pytest.mark.parametrize("sensors", [None, "realistic"])
def test_the_plain_effort_runs_away_in_that_loop_on_estimates_and_on_the_true_state(sensors):
    """The root cause of the real-time failure on estimates: before, the plant in sensor mode
    took the plain effort only, and at 250 Hz with one period of delay the plain-effort loop
    leaves the arm's valid region within half a second on estimates and on the true state alike
    (the estimator is not what fails; the held effort is open loop over the delay)."""
    scen = scenario(1.0)
    err, d = _nodes_loop(scen, sensors, kind="effort")
    assert len(err) < d.nsteps // 2 and "not positive definite" in d.error, \
        (len(err), d.error)
    assert err.max() > 0.1            # rad: far off the trajectory before the plant stopped


def test_simulate_on_estimates_evaluates_the_feedback_command_on_the_drivers_estimate(tmp_path):
    """scripts/simulate --sensors --command feedback: the driver of the offline command path
    gets its own estimate (the same sensors), as the plant node's: run.csv is the run with a
    driver observer, not the one whose driver reads the true state."""
    from flexarm_tools.recording.runfiles import read_csv
    from flexarm_tools.sim.cli_simulate import main
    from flexarm_tools.sim.command_path import CommandPath, run_command_path
    from flexarm_tools.sim.latency import LatencyModel
    from flexarm_tools.sim.simulation import CSV_COLUMNS
    out = tmp_path / "o"
    assert main(["--scenario", "paper-3.2-sine", "--rate", "250", "--discretization", "sampled",
                 "--duration", "0.3", "--out", str(out), "--quiet", "--sensors", "realistic",
                 "--command", "feedback", "--delay-periods", "1"]) == 0
    _, got = read_csv(out / "run.csv")
    scen = scenario(0.3)
    path = CommandPath(command="feedback", latency=LatencyModel(1))
    nc = len(CSV_COLUMNS)

    def run(driver_observer):
        return run_command_path(scen, path, observer=make_observer("realistic", scen),
                                driver_observer=driver_observer).log[:, :nc]
    np.testing.assert_array_equal(got[:, :nc], run(make_observer("realistic", scen)))
    assert not np.array_equal(got[:, :nc], run(None))
