"""scripts/plot (flexarm_tools.recording.plot) and the arm shape (flexarm_msgs_cfg.shape)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flexarm_msgs_cfg.robot import COORD_NAMES, JOINT_NAMES, MODE_NAMES, load_robot
from flexarm_msgs_cfg.shape import arm_shape, hermite_deflection, joint_position, tip_position

FIGURES = ("theta", "delta", "errors", "velocities", "torques", "elastic_energy")


@pytest.fixture(scope="module")
def model():
    return load_robot()


# ------------------------------------------------------------------------------------ shape
def test_undeformed_arm_is_two_straight_links(model):
    l1, l2 = model.link1.l, model.link2.l
    for th1, th2 in ((-math.pi / 2, 0.0), (0.3, -1.1), (2.5, 0.7)):
        p1, p2 = arm_shape(model, [th1, th2, 0, 0, 0, 0], n=11)
        assert p1.shape == p2.shape == (11, 2)
        s = np.linspace(0, 1, 11)[:, None]
        np.testing.assert_allclose(p1, s * l1 * np.array([math.cos(th1), math.sin(th1)]),
                                   atol=1e-15)
        j = l1 * np.array([math.cos(th1), math.sin(th1)])
        np.testing.assert_allclose(
            p2, j + s * l2 * np.array([math.cos(th1 + th2), math.sin(th1 + th2)]), atol=1e-15)
        np.testing.assert_allclose(np.linalg.norm(p1[-1] - p1[0]), l1)
        np.testing.assert_allclose(np.linalg.norm(p2[-1] - p2[0]), l2)
        np.testing.assert_allclose(tip_position(model, [th1, th2, 0, 0, 0, 0]), p2[-1], atol=1e-15)


def test_hanging_down_is_minus_y(model):
    tip = tip_position(model, [-math.pi / 2, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(tip, [0.0, -(model.link1.l + model.link2.l)], atol=1e-15)


def test_pure_delta11_gives_the_reports_tip_values(model):
    d11 = 0.05
    phi, dphi, l1 = model.link1.phi_e[0], model.link1.dphi_e[0], model.link1.l
    for th1 in (0.0, -math.pi / 2, 0.8):
        q = [th1, 0.0, d11, 0, 0, 0]
        p1, p2 = arm_shape(model, q, n=2001)
        # in link 1's frame: tip at (l1, phi_11e d11), slope phi'_11e d11
        c, s = math.cos(th1), math.sin(th1)
        local = p1 @ np.array([[c, -s], [s, c]])       # rotate back by -theta1
        np.testing.assert_allclose(local[-1], [l1, phi * d11], atol=1e-15)
        np.testing.assert_allclose(local[0], [0.0, 0.0], atol=1e-15)
        slope_tip = (local[-1, 1] - local[-2, 1]) / (local[-1, 0] - local[-2, 0])
        assert slope_tip == pytest.approx(dphi * d11, rel=2e-3)
        slope_hub = (local[1, 1] - local[0, 1]) / (local[1, 0] - local[0, 0])
        assert abs(slope_hub) < 1e-3 * abs(dphi * d11)      # clamped: w'(0) = 0
        # link 2 (theta2 = 0, undeformed) continues on link 1's tip tangent
        direction = p2[-1] - p2[0]
        assert math.atan2(direction[1], direction[0]) == pytest.approx(th1 + dphi * d11)
        np.testing.assert_allclose(np.linalg.norm(direction), model.link2.l)


def test_hermite_end_conditions():
    l, a, b = 0.5, 0.03, -0.2
    w, dw = hermite_deflection(l, a, b, np.array([0.0, l]))
    np.testing.assert_allclose(w, [0.0, a], atol=1e-17)
    np.testing.assert_allclose(dw, [0.0, b], atol=1e-16)


def test_links_are_continuous_at_the_joint(model):
    rng = np.random.default_rng(3)
    Q = np.column_stack([rng.uniform(-math.pi, math.pi, (20, 2)), rng.uniform(-0.1, 0.1, (20, 4))])
    L1, L2 = arm_shape(model, Q, n=17)
    assert L1.shape == L2.shape == (20, 17, 2)
    np.testing.assert_allclose(L2[:, 0], L1[:, -1], atol=1e-15)
    np.testing.assert_allclose(joint_position(model, Q), L1[:, -1], atol=1e-15)
    np.testing.assert_allclose(tip_position(model, Q), L2[:, -1], atol=1e-15)
    for k in range(3):       # the stacked form equals the single form
        p1, p2 = arm_shape(model, Q[k], n=17)
        np.testing.assert_allclose(p1, L1[k], atol=1e-15)
        np.testing.assert_allclose(p2, L2[k], atol=1e-15)
    # link 2 leaves the joint at theta1 + w1'(l1) + theta2 (w2'(0) = 0) ...
    L1, L2 = arm_shape(model, Q, n=20001)
    t2 = L2[:, 1] - L2[:, 0]
    w1p = Q[:, 2:4] @ np.array(model.link1.dphi_e)
    np.testing.assert_allclose(np.arctan2(t2[:, 1], t2[:, 0]),
                               np.angle(np.exp(1j * (Q[:, 0] + w1p + Q[:, 1]))), atol=2e-4)
    # ... and with theta2 = 0 the drawn tangent is continuous (to the small-angle difference
    # atan(w') vs w' of the linear model, O(w'^3))
    Q[:, 1] = 0.0
    L1, L2 = arm_shape(model, Q, n=20001)
    t1 = L1[:, -1] - L1[:, -2]
    t2 = L2[:, 1] - L2[:, 0]
    gap = np.angle(np.exp(1j * (np.arctan2(t2[:, 1], t2[:, 0]) - np.arctan2(t1[:, 1], t1[:, 0]))))
    np.testing.assert_allclose(gap, w1p - np.arctan(w1p), atol=2e-4)


# ------------------------------------------------------------------------------------ runs
@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """A 1.5 s run of paper-3.1-constant (sampled, 1 kHz) written as a run directory."""
    from flexarm_msgs_cfg.scenario import load_scenario
    from flexarm_tools.recording import runfiles
    from flexarm_tools.sim.simulation import simulate
    scen = load_scenario("paper-3.1-constant").with_overrides(duration=1.5, rate_hz=1000.0,
                                                              discretization="sampled")
    res = simulate(scen)
    assert not res.error
    out = tmp_path_factory.mktemp("run")
    runfiles.write_run(out, scen, res.log)
    return out, res.log, scen


def write_mcap(path, log, metadata=None, skip_effort_rows=(), scen=None):
    """A run.mcap as the recorder writes it (SPEC section 8), from a simulation log; with the
    scenario metadata of ``scen`` (default: the sim_run scenario; False: none)."""
    from flexarm_tools.recording.reader import scenario_metadata
    if scen is None:
        from flexarm_msgs_cfg.scenario import load_scenario
        scen = load_scenario("paper-3.1-constant").with_overrides(
            duration=1.5, rate_hz=1000.0, discretization="sampled")
    if scen is not False:
        metadata = dict(scenario_metadata(scen), **(metadata or {}))
    from flexarm_msgs_cfg.cdr import encode_joint_state
    from flexarm_tools.recording.mcap_io import BagWriter
    from flexarm_tools.sim.simulation import COL
    q = lambda *names: log[:, [COL[n] for n in names]]           # noqa: E731
    th, dth = q("theta1", "theta2"), q("dtheta1", "dtheta2")
    de = q("delta11", "delta12", "delta21", "delta22")
    dde = q("ddelta11", "ddelta12", "ddelta21", "ddelta22")
    q_d = q("theta_d1", "theta_d2", "delta_d11", "delta_d12", "delta_d21", "delta_d22")
    q_dot_d = q("dtheta_d1", "dtheta_d2", "ddelta_d11", "ddelta_d12", "ddelta_d21", "ddelta_d22")
    tau = q("tau1", "tau2")
    with BagWriter(path) as w:
        for topic in ("/joint_states", "/flexarm/elastic_states", "/flexarm/effort_command",
                      "/flexarm/desired_state"):
            w.add_topic(topic, "sensor_msgs/msg/JointState")
        if metadata:
            w.add_metadata("flexarm", metadata)
        for r in range(len(log)):
            ns = int(round(log[r, 0] * 1e9))
            w.write("/joint_states", encode_joint_state(ns, JOINT_NAMES, th[r], dth[r], tau[r]),
                    ns, ns)
            # names in another order than ours: the loader must map them
            w.write("/flexarm/elastic_states",
                    encode_joint_state(ns, MODE_NAMES[::-1], de[r][::-1], dde[r][::-1]), ns, ns)
            w.write("/flexarm/desired_state", encode_joint_state(ns, COORD_NAMES, q_d[r], q_dot_d[r]),
                    ns, ns)
            if r not in skip_effort_rows:
                w.write("/flexarm/effort_command",
                        encode_joint_state(ns, JOINT_NAMES, effort=tau[r]), ns + 1000, ns)


def test_help(capsys):
    from flexarm_tools.recording import plot
    with pytest.raises(SystemExit) as exc:
        plot.main(["--help"])
    assert exc.value.code == 0
    assert "--animate" in capsys.readouterr().out


def test_load_run_csv_and_mcap_agree(sim_run, tmp_path):
    from flexarm_tools.recording import plot
    from flexarm_tools.sim.simulation import COLUMNS, CSV_COLUMNS
    run_dir, log, _ = sim_run
    mcap = tmp_path / "run.mcap"
    write_mcap(mcap, log, metadata={"scenario": "paper-3.1-constant", "law": "3.1",
                                    "discretization": "sampled", "rate_hz": "1000"})
    c_csv, a_csv, m_csv = plot.load_run(run_dir)
    c_mc, a_mc, m_mc = plot.load_run(mcap)
    assert m_csv["format"] == "csv" and m_mc["format"] == "mcap"
    assert c_csv == list(CSV_COLUMNS)
    assert c_mc == list(COLUMNS)              # desired rates from /flexarm/desired_state
    assert a_csv.shape == (len(log), len(CSV_COLUMNS))
    np.testing.assert_array_equal(a_mc[:, :len(CSV_COLUMNS)], a_csv)
    np.testing.assert_array_equal(a_mc, log[:, :len(COLUMNS)])
    # no scenario.yaml next to this MCAP: the title comes from the MCAP metadata
    assert m_mc["scenario"] == "paper-3.1-constant" and m_mc["rate_hz"] == 1000.0
    assert "paper-3.1-constant" in plot.title_of(m_mc)
    # the same summary from either source
    model = plot.run_model(m_csv)
    s_csv = plot.run_summary(c_csv, a_csv, m_csv, model)
    s_mc = plot.run_summary(c_mc, a_mc, m_mc, model)
    assert s_mc["peak_torque"] == s_csv["peak_torque"]
    assert s_mc["delta_d_end"] == s_csv["delta_d_end"]
    assert "tracking_energy_mean" in s_mc


def test_mcap_rows_need_every_topic(sim_run, tmp_path):
    from flexarm_tools.recording import plot
    _, log, _ = sim_run
    mcap = tmp_path / "gaps.mcap"
    write_mcap(mcap, log[:50], skip_effort_rows=(10, 11))
    cols, a, meta = plot.load_run(mcap)
    assert len(a) == 48
    assert 10 not in np.round(a[:, 0] * 1000).astype(int)
    assert any("unmatched" in n for n in meta["notes"])


def test_decimate_keeps_extremes():
    from flexarm_tools.recording.plot import decimate
    t = np.linspace(0, 20, 20001)
    y = np.sin(2 * np.pi * 32.46 * t) * np.exp(-t / 5)
    td, yd = decimate(t, y, 2000)
    assert len(td) <= 2002 and np.all(np.diff(td) > 0)
    assert yd.max() == y.max() and yd.min() == y.min()
    assert td[0] == t[0] and td[-1] == t[-1]
    assert len(decimate(t[:100], y[:100], 2000)[0]) == 100


def test_default_scale(model):
    from flexarm_tools.recording.plot import default_scale
    from flexarm_tools.sim.simulation import CSV_COLUMNS
    log = np.zeros((3, len(CSV_COLUMNS)))
    cols = list(CSV_COLUMNS)
    assert default_scale(model, log, cols) == 1.0              # no deflection
    log[1, cols.index("delta21")] = 0.001                      # tip 1.49 mm of 0.5 m
    s = default_scale(model, log, cols)
    rel = 0.001 * model.link2.phi_e[0] / model.link2.l
    assert s in (1, 2, 5, 10, 20, 50, 100, 200) and 0.4 * 0.1 <= s * rel <= 0.1
    log[1, cols.index("delta11")] = -0.166                     # already visible
    assert default_scale(model, log, cols) == 1.0
