"""The EKF of issue 9: observability refusal, late and multi-rate measurements, accuracy."""
import dataclasses
import math

import numpy as np
import pytest
import yaml

from flexarm_controller.estimator import Estimator, check_observable
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import _build, load_robot
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_msgs_cfg.sensor_config import load_sensors
from flexarm_plant.plant import Plant
from flexarm_plant.sensors import DelayLine, SensorModel
from flexarm_tools.sim.observed_loop import OBSERVED_COLUMNS, simulate_observed
from flexarm_tools.sim.observer import make_observer
from flexarm_tools.sim.simulation import simulate

MODEL = load_robot(structural_factor=0.0)
REST = np.array([-math.pi / 2, 0, 0, 0, 0, 0] + [0.0] * 6)
COL = {n: i for i, n in enumerate(OBSERVED_COLUMNS)}


def write(tmp_path, sensors: dict, name="s.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump({"sensors": sensors}))
    return load_sensors(p)


# ---------------------------------------------------------------------------- observability
def test_planar_arm_without_encoders_is_refused(tmp_path):
    """Without gravity theta1 enters no equation but its own kinematics (H does not depend on
    it): tip gyros alone cannot tell where the arm is. The PBH test refuses, naming theta1."""
    flat = _build("flat", "", 0.0, MODEL.link1, MODEL.link2, MODEL.Mp, MODEL.Jp, 0.0,
                  MODEL.delta_bound)
    cfg = write(tmp_path, {"tip_gyros": {"rate": 1000, "noise": 0.003}})
    with pytest.raises(ParameterError) as e:
        check_observable(flat, cfg, 1000.0, REST)
    msg = str(e.value)
    assert "\n" not in msg and "s.yaml" in msg and "theta1" in msg and "unobservable" in msg
    with_enc = write(tmp_path, {"tip_gyros": {"rate": 1000, "noise": 0.003},
                                "tip_deflection": {"rate": 1000, "noise": 1e-5},
                                "encoders": {"rate": 1000, "resolution": 17}}, "t.yaml")
    assert check_observable(flat, with_enc, 1000.0, REST)["rank"] == 12    # no bias states: this file estimates none


def test_encoders_only_refused_when_the_model_is_not_trusted(tmp_path):
    """Encoders see the modes only through the inertial coupling of the model: with a process
    noise that admits model error (0.5 rad/s^2, 2 m/s^2 per sqrt(Hz)) the filter's own
    steady-state std of delta is far above 1 mm and the set is refused; tip sensors fix it."""
    est = {"joint_accel_noise": 0.5, "modal_accel_noise": 2.0, "max_delta_std": 0.001}
    enc = {"rate": 4000, "resolution": 17}
    cfg = write(tmp_path, {"encoders": enc, "estimator": est}, "enc.yaml")
    with pytest.raises(ParameterError) as e:
        Estimator(MODEL, cfg, 1000.0, x_lin=REST)
    msg = str(e.value)
    assert "\n" not in msg and "enc.yaml" in msg and "delta" in msg and "max_delta_std" in msg
    cfg2 = write(tmp_path, {"encoders": enc, "estimator": est,
                            "tip_deflection": {"rate": 1000, "noise": 1e-5},
                            "tip_gyros": {"rate": 1000, "noise": 3.5e-3}}, "full.yaml")
    std = check_observable(MODEL, cfg2, 1000.0, REST)["delta_std"]
    assert max(std) < 1e-3


def test_realistic_file_is_observable():
    obs = check_observable(MODEL, load_sensors("realistic"), 1000.0, REST)
    assert obs["rank"] == 16 and max(obs["delta_std"]) < 1e-4


# ---------------------------------------------------------------------------- late data
def _open_loop(n, dt_ns, seed=0):
    """True states of the plant under a smooth torque about gravity compensation."""
    plant = Plant(MODEL)
    x = REST.copy()
    xs, us = [x.copy()], []
    tau0 = MODEL.g(REST[:6])[:2]
    for k in range(n):
        t = k * dt_ns * 1e-9
        u = tau0 + np.array([0.3 * math.sin(3 * t), 0.1 * math.cos(5 * t)])
        x = plant.step(x, u, dt_ns * 1e-9)
        xs.append(x.copy())
        us.append(u)
    return xs, us


def _run_estimator(cfg, xs, us, dt_ns, latency_ns=None, keep_line=False):
    """Feed the sensors' samples to the estimator: after their own latency, or (latency_ns)
    after a forced one; returns the estimates at every sample."""
    sm = SensorModel(cfg, MODEL)
    est = Estimator(MODEL, cfg, 1e9 / dt_ns, check=False)
    sm.reset(0)
    est.reset(0, xs[0])
    line = DelayLine()
    out = []
    for k, x in enumerate(xs):
        t = k * dt_ns
        for s in sm.sample(t, x):
            if latency_ns is not None:
                s.arrival_ns = s.stamp_ns + latency_ns.get(s.group, 0)
            line.push([s])
        for s in line.pop_arrived(t):
            est.add(s.stamp_ns, s.channels, s.values)
        out.append(est.update(t, us[k - 1] if k else np.zeros(2))[0].copy())
    return (np.array(out), est) + ((line,) if keep_line else ())


def test_delayed_measurement_equals_undelayed_at_its_time():
    """Measurements that arrive late (7 and 3 samples) give, once they have arrived, the
    estimate the filter had with them on time (robot_localization's replay)."""
    cfg = load_sensors("realistic")
    dt_ns = 1_000_000
    K = 300
    xs, us = _open_loop(K, dt_ns)
    on_time, _ = _run_estimator(cfg, xs, us, dt_ns, latency_ns={})
    late_ns = {"tip_deflection": 7_000_000, "tip_gyros": 3_000_000}
    late, est, line = _run_estimator(cfg, xs, us, dt_ns, latency_ns=late_ns, keep_line=True)
    c = est.counter_dict()
    assert c["late"] > 0 and c["rewinds"] > 0 and c["dropped_old"] == 0
    # before the late data are in, the estimates differ (so the comparison below can fail)
    assert np.abs(late[-1] - on_time[-1]).max() > 1e-9
    for s in line.pop_arrived(2 ** 62):          # the rest arrives, still at t_K
        est.add(s.stamp_ns, s.channels, s.values)
    x_late, _ = est.update(K * dt_ns, us[-1])
    np.testing.assert_allclose(x_late, on_time[-1], rtol=1e-9, atol=1e-12)


def test_multi_rate_measurements_between_filter_samples():
    """Sensors slower than the filter (1 kHz, 1.6 kHz under a 10 kHz filter) and measurements
    stamped between filter samples are all applied at their own time."""
    cfg = load_sensors("realistic")
    est = Estimator(MODEL, cfg, 1000.0, check=False)
    est.reset(0, REST)
    ch = {c.name: k for k, c in enumerate(est.channels)}
    # a gyro sample stamped halfway through the period, arriving at the next sample
    est.update(1_000_000, np.zeros(2))
    est.add(1_500_000, [ch["link1_tip_gyro"]], [0.01])
    x_a, _ = est.update(2_000_000, np.zeros(2))
    # the same measurement processed by hand: predict to 1.5 ms, update, predict to 2 ms
    ref = Estimator(MODEL, cfg, 1000.0, check=False)
    ref.reset(0, REST)
    ref.update(1_000_000, np.zeros(2))
    ref.update(1_500_000, np.zeros(2))
    ref.add(1_500_000, [ch["link1_tip_gyro"]], [0.01])
    ref.update(1_500_000, np.zeros(2))
    x_b, _ = ref.update(2_000_000, np.zeros(2))
    np.testing.assert_allclose(x_a, x_b, rtol=1e-9, atol=1e-13)
    assert est.counter_dict()["accepted"] == 1


# ---------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def short_runs():
    scen = load_scenario("paper-3.2-sine").with_overrides(duration=1.5, rate_hz=1000.0,
                                                          discretization="sampled")
    obs = make_observer("realistic", scen)
    return scen, simulate_observed(scen, obs), simulate(scen), obs


def test_estimates_track_the_truth_within_their_covariance(short_runs):
    """Over the second half of a short closed loop on estimates: every delta is estimated to
    a few micrometres, within a few of the filter's own standard deviations."""
    scen, res, _, obs = short_runs
    assert res.error == ""
    L = res.log
    h = L[:, 0] >= 0.75
    for n in ("delta11", "delta12", "delta21", "delta22"):
        e = L[h, COL[f"{n}_hat"]] - L[h, COL[n]]
        sd = L[h, COL[f"{n}_std"]]
        assert np.sqrt(np.mean(e ** 2)) < 2e-5, n
        assert np.sqrt(np.mean((e / sd) ** 2)) < 3.0, n


def test_estimates_beat_the_backward_difference(short_runs):
    """delta' from the EKF against delta' by backward difference of the tip deflection (the
    driver contract's fallback): the filter is at least 10x better."""
    scen, res, _, obs = short_runs
    L = res.log
    h = L[:, 0] >= 0.75
    phi = MODEL.link2.phi_e
    w = phi[0] * L[:, COL["delta21"]] + phi[1] * L[:, COL["delta22"]]
    rng = np.random.default_rng(0)
    w_meas = w + 1e-5 * rng.standard_normal(w.size)           # the realistic PSD noise
    w_dot_bd = np.diff(w_meas) / 1e-3
    w_dot = phi[0] * L[1:, COL["ddelta21"]] + phi[1] * L[1:, COL["ddelta22"]]
    w_dot_hat = phi[0] * L[1:, COL["ddelta21_hat"]] + phi[1] * L[1:, COL["ddelta22_hat"]]
    e_bd = np.sqrt(np.mean((w_dot_bd - w_dot)[h[1:]] ** 2))
    e_ekf = np.sqrt(np.mean((w_dot_hat - w_dot)[h[1:]] ** 2))
    assert e_ekf < e_bd / 10


def test_ideal_sensor_file_is_todays_run_bit_for_bit():
    scen = load_scenario("paper-3.2-sine").with_overrides(duration=0.2, rate_hz=1000.0,
                                                          discretization="sampled")
    res = simulate_observed(scen, make_observer("ideal", scen))
    ref = simulate(scen)
    n = ref.log.shape[1]
    assert np.array_equal(res.log[:, :n], ref.log)
    assert np.array_equal(res.log[:, n:n + 12], ref.log[:, 1:13])


def test_node_core_waits_for_scheduled_readings():
    """The estimator node's core (lock-step): an estimate for a sample waits until every reading
    the sensor file's schedule makes arrive by its stamp is in, whatever order and lateness the
    messages come with; the estimates are then those of the offline observer chain."""
    from flexarm_controller.estimator import EstimatorTicks
    from flexarm_plant.sensors import SensorStream
    cfg = load_sensors("realistic")
    dt_ns = 1_000_000
    xs, us = _open_loop(120, dt_ns)
    offline, _ = _run_estimator(cfg, xs, us, dt_ns)
    stream = SensorStream(cfg, MODEL)
    stream.reset(0)
    ticks = EstimatorTicks(Estimator(MODEL, cfg, 1000.0, check=False), xs[0], 0, wait=True)
    rng = np.random.default_rng(5)
    held = []        # readings "in the network": delivered a random number of samples later
    got = []
    for k, x in enumerate(xs):
        t = k * dt_ns
        for s in stream.due(t, x):
            for ch, v in zip(s.channels, s.values):
                held.append((k + int(rng.integers(0, 3)), ch, s.stamp_ns, v))
        ticks.tick(t, us[k - 1] if k else np.zeros(2))
        rng.shuffle(held)
        for item in [h for h in held if h[0] <= k]:
            ticks.reading(item[1], item[2], item[3])
        held = [h for h in held if h[0] > k]
        got += ticks.ready()
    for item in held:
        ticks.reading(item[1], item[2], item[3])
    got += ticks.ready()
    assert [g[0] for g in got] == [k * dt_ns for k in range(len(xs))]
    np.testing.assert_allclose(np.array([g[1] for g in got]), offline, rtol=1e-9, atol=1e-13)


def test_node_core_real_time_starts_at_the_first_sample():
    """Real time (t0_ns=None, wait=False): the stamps are the wall clock, and the filter starts
    at the first state sample (not by predicting from stamp 0): the estimates are those of
    the same readings with the stamps counted from that sample."""
    from flexarm_controller.estimator import EstimatorTicks
    from flexarm_plant.sensors import SensorStream
    cfg = load_sensors("realistic")
    dt_ns, T0 = 1_000_000, 1_797_403_144_103_193_473
    xs, us = _open_loop(60, dt_ns)
    got = {}
    for origin, t0 in ((0, 0), (T0, None)):
        stream = SensorStream(cfg, MODEL)
        stream.reset(0)
        ticks = EstimatorTicks(Estimator(MODEL, cfg, 1000.0, check=False), xs[0], t0,
                               wait=False)
        out = []
        for k, x in enumerate(xs):
            for s in stream.due(k * dt_ns, x):
                for ch, v in zip(s.channels, s.values):
                    ticks.reading(ch, s.stamp_ns + origin, v)
            ticks.tick(k * dt_ns + origin, us[k - 1] if k else np.zeros(2))
            out += ticks.ready()
        got[origin] = out
    assert [g[0] - T0 for g in got[T0]] == [g[0] for g in got[0]] == \
        [k * dt_ns for k in range(len(xs))]
    a, b = (np.array([g[1] for g in got[o]]) for o in (0, T0))
    np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)
    assert np.abs(a[-1] - xs[-1]).max() < 1e-2        # and they track the arm


def test_node_core_real_time_catches_up_after_a_stall():
    """Real time (wait=False): a node that was not run for 40 samples gets their state samples
    and readings at once, the readings in any order. Each sample is then estimated with its own
    torque and the readings stamped by it (none dropped as "from the future", none lost), so
    from the end of the stall on the estimates equal those of the same messages delivered on
    time (within the stall they are the better ones: they have the readings of their own
    stamp, which on time arrive a sample later)."""
    from flexarm_controller.estimator import EstimatorTicks
    from flexarm_plant.sensors import SensorStream
    cfg = load_sensors("realistic")
    dt_ns = 1_000_000
    xs, us = _open_loop(100, dt_ns)
    stall = range(30, 70)                # samples whose messages wait until sample 70

    def run(stalled):
        stream = SensorStream(cfg, MODEL)
        stream.reset(0)
        ticks = EstimatorTicks(Estimator(MODEL, cfg, 1000.0, check=False), xs[0], 0,
                               wait=False)
        backlog, out = [], []
        rng = np.random.default_rng(3)
        for k, x in enumerate(xs):
            t = k * dt_ns
            msgs = [("r", ch, s.stamp_ns, v) for s in stream.due(t, x)
                    for ch, v in zip(s.channels, s.values)]
            msgs.append(("t", t, us[k - 1] if k else np.zeros(2)))
            if stalled and k in stall:
                backlog += msgs
                continue
            if backlog:                  # the node runs again: the whole backlog at once
                msgs = backlog + msgs
                readings = [m for m in msgs if m[0] == "r"]
                rng.shuffle(readings)    # DDS keeps order per topic only
                msgs = readings + [m for m in msgs if m[0] == "t"]
                backlog = []
            for m in msgs:
                if m[0] == "r":
                    ticks.reading(m[1], m[2], m[3])
                else:
                    ticks.tick(m[1], m[2])
            out += ticks.ready()
        return out, ticks.est.counter_dict()
    on_time, c_on = run(False)
    stalled, c_st = run(True)
    assert [g[0] for g in stalled] == [g[0] for g in on_time] == \
        [k * dt_ns for k in range(len(xs))]
    assert c_st["dropped_future"] == c_st["dropped_old"] == 0
    assert c_st["accepted"] == c_on["accepted"]
    a, b = (np.array([g[1] for g in r]) for r in (stalled, on_time))
    before, after = slice(0, stall.start), slice(stall.stop, None)
    np.testing.assert_allclose(a[before], b[before], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a[after], b[after], rtol=1e-9, atol=1e-12)
    # within the stall: estimates of the arm, each sample's own (not one repeated)
    truth = np.array(xs)[stall]
    assert np.abs(a[stall] - truth)[:, :2].max() < 1e-3
    assert np.abs(a[stall] - b[stall]).max() < 1e-3
