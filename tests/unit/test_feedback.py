"""The feedback command of the controller: tau0 is update's torque to the bit, the controller
state advances as update advances it, and K, tau_t agree with finite differences of
Controller.update taken independently in Python (another step)."""
import math
from dataclasses import replace

import numpy as np
import pytest

from flexarm_controller.controller import Controller, ControllerError
from flexarm_controller.feedback import FeedbackLaw
from flexarm_controller.trajectories import Trajectory
from flexarm_msgs_cfg.robot import load_robot
from flexarm_msgs_cfg.scenario import ControllerConfig

TRAJ = Trajectory.sine([-1.2, 0.1], [0.2, 0.3], [1.0, 2.0])
TYP = np.array([1, 1, 1e-2, 1e-2, 1e-2, 1e-2] * 2, float)


@pytest.fixture(scope="module")
def model():
    return load_robot()


def _states(n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = np.r_[rng.uniform(-1.6, -0.8), rng.uniform(-0.3, 0.4),
                  rng.normal(size=4) * [0.02, 0.003, 0.003, 1e-4]]
        q_dot = rng.normal(size=6) * [0.5, 0.5, 0.1, 0.05, 0.05, 0.01]
        dd, ddd = rng.normal(size=4) * 0.01, rng.normal(size=4) * 0.05
        yield rng.uniform(0.1, 10), q, q_dot, dd, ddd


def _python_difference(ctrl, t, q, q_dot, dd, ddd, rel=1e-4, dt=1e-4, follow=True, rate_from=None):
    """dtau/dx and dtau/dt by central differences of Controller.update, state restored (for
    dtau/dt with ``follow``: moved along the rate one sample of ``rate_from`` advances it)."""
    x = np.r_[q, q_dot]
    r = ctrl if rate_from is None else rate_from
    r.delta_d[:], r.delta_d_dot[:] = dd, ddd
    r.update(t, q, q_dot)
    rate = (np.r_[r.delta_d, r.delta_d_dot] - np.r_[dd, ddd]) / r.h

    def tau_at(tt, xx):
        z = np.r_[dd, ddd] + (rate * (tt - t) if follow else 0.0)
        ctrl.delta_d[:], ctrl.delta_d_dot[:] = z[:4], z[4:]
        return ctrl.update(tt, xx[:6], xx[6:])[0]

    K = np.empty((2, 12))
    for j in range(12):
        h = rel * max(abs(x[j]), TYP[j])
        e = np.zeros(12)
        e[j] = h
        K[:, j] = (tau_at(t, x + e) - tau_at(t, x - e)) / (2 * h)
    tau_t = (tau_at(t + dt, x) - tau_at(t - dt, x)) / (2 * dt)
    return K, tau_t


@pytest.mark.parametrize("law", ["3.1", "3.2"])
@pytest.mark.parametrize("rate", [1000.0, 100.0])
def test_tau0_is_updates_torque_bit_for_bit_and_the_state_advances_alike(model, law, rate):
    cfg = replace(ControllerConfig(), law=law, rate_hz=rate, discretization="sampled")
    a, b = Controller(model, cfg, TRAJ), Controller(model, cfg, TRAJ)
    law_b = FeedbackLaw(b)
    a.reset(0.3, t_origin=0.1)
    b.reset(0.3, t_origin=0.1)
    for k, (t, q, q_dot, _, _) in enumerate(_states(8, 11)):
        ta, ia, q_d_a, q_dot_d_a = a.update(t, q, q_dot)
        tb, K, tau_t, ib, q_d_b, q_dot_d_b = law_b.feedback(t, q, q_dot)
        assert ta.tobytes() == tb.tobytes()
        assert ia.tobytes() == ib.tobytes()
        assert a.delta_d.tobytes() == b.delta_d.tobytes()
        assert a.delta_d_dot.tobytes() == b.delta_d_dot.tobytes()
        np.testing.assert_array_equal(q_d_a, q_d_b)
        np.testing.assert_array_equal(q_dot_d_a, q_dot_d_b)
        assert K.shape == (2, 12) and np.all(np.isfinite(K)) and np.all(np.isfinite(tau_t))


@pytest.mark.parametrize("law,rate,follow", [("3.1", 1000.0, True), ("3.2", 1000.0, True),
                                              ("3.2", 250.0, True), ("3.2", 1000.0, False)])
def test_K_and_tau_t_agree_with_a_python_difference_of_update(model, law, rate, follow):
    cfg = replace(ControllerConfig(), law=law, rate_hz=rate, discretization="sampled")
    ctrl = Controller(model, cfg, TRAJ)
    law_c = FeedbackLaw(ctrl, follow)
    # the local law holds the robust term (3.56) at its sampled value (feedback.py): the
    # reference differentiates the same law with that term switched off (eps -> inf)
    ref = Controller(model, replace(cfg, eps=(math.inf,) * 4), TRAJ)
    for t, q, q_dot, dd, ddd in _states(4, 5):
        ctrl.delta_d[:], ctrl.delta_d_dot[:] = dd, ddd
        _, K, tau_t, *_ = law_c.feedback(t, q, q_dot)
        K_ref, tau_t_ref = _python_difference(ref, t, q, q_dot, dd, ddd, follow=follow,
                                              rate_from=Controller(model, cfg, TRAJ))
        scale = np.abs(K_ref).max(axis=1, keepdims=True)
        np.testing.assert_allclose(K, K_ref, rtol=1e-5, atol=1e-6 * scale.max())
        np.testing.assert_allclose(tau_t, tau_t_ref, rtol=1e-5, atol=1e-6 * np.abs(tau_t_ref).max())
        # the linearisation predicts update's torque for a small step away from x0
        x0 = np.r_[q, q_dot]
        dx = 1e-4 * TYP * np.sign(np.sin(np.arange(12.0)))
        z0 = np.r_[dd, ddd]
        z1 = np.r_[ctrl.delta_d, ctrl.delta_d_dot]     # the real law's advance of the sample
        ref.delta_d[:], ref.delta_d_dot[:] = dd, ddd
        tau0 = ref.update(t, q, q_dot)[0]
        z = z0 + (z1 - z0) * (1e-3 / ctrl.h) if follow else z0
        ref.delta_d[:], ref.delta_d_dot[:] = z[:4], z[4:]
        exact = ref.update(t + 1e-3, (x0 + dx)[:6], (x0 + dx)[6:])[0]
        lin = tau0 + K @ dx + tau_t * 1e-3
        assert np.abs(lin - exact).max() < 1e-3 * np.abs(exact - tau0).max()


def test_sensitivity_of_the_robust_term_is_what_the_local_law_leaves_out(model):
    """Why (3.56) is held: near delta_d' s_delta = 0 it is nearly a sign function (eps = 1e-5),
    and its derivative dwarfs the rest of K; the local law would turn it into a huge gain."""
    cfg = replace(ControllerConfig(), law="3.2", rate_hz=1000.0, discretization="sampled")
    ctrl = Controller(model, cfg, TRAJ)
    q, q_dot = np.r_[-1.2, 0.1, 0.01, 0.001, 0.001, 0.0], np.zeros(6)
    dd, ddd = np.zeros(4), np.r_[0.08, 0.0, 0.0, 0.0]
    # s_delta11 = delta11' - delta_d11' + Lambda (delta11 - delta_d11) = 0: at the switch
    q_dot[2] = ddd[0] - 0.1 * (q[2] - dd[0])
    K_full, _ = _python_difference(ctrl, 1.0, q, q_dot, dd, ddd, rel=1e-7)
    ctrl.delta_d[:], ctrl.delta_d_dot[:] = dd, ddd
    _, K, *_ = FeedbackLaw(ctrl).feedback(1.0, q, q_dot)
    assert abs(K_full[0, 8]) > 50 * abs(K[0, 8])


def test_feedback_raises_as_update_where_the_model_fails(model):
    ctrl = Controller(model, replace(ControllerConfig(), discretization="sampled",
                                     rate_hz=1000.0), Trajectory.constant([0.0, 0.0]))
    with pytest.raises(ControllerError, match="positive definite"):
        FeedbackLaw(ctrl).feedback(0.0, np.r_[0, math.pi / 2, 0.3, 0, 0, 0], np.zeros(6))


def test_command_carries_the_stamp_and_the_state(model):
    ctrl = Controller(model, replace(ControllerConfig(), discretization="sampled",
                                     rate_hz=1000.0), TRAJ)
    q, q_dot = np.r_[-1.2, 0.1, 0.01, 0, 0, 0], np.r_[0.1, 0, 0, 0, 0, 0]
    cmd, internals, q_d, q_dot_d = FeedbackLaw(ctrl).command(123_000_000, 0.123, q, q_dot)
    assert cmd.stamp_ns == 123_000_000 and cmd.check() is None
    np.testing.assert_array_equal(cmd.x0, np.r_[q, q_dot])
    assert cmd.torque(cmd.x0, cmd.stamp_ns).tobytes() == cmd.tau0.tobytes()


def test_controller_feedback_is_the_feedback_law(model):
    cfg = replace(ControllerConfig(), law="3.2", rate_hz=1000.0, discretization="sampled")
    a, b = Controller(model, cfg, TRAJ), Controller(model, cfg, TRAJ)
    for t, q, q_dot, _, _ in _states(3, 2):
        ra, rb = a.feedback(t, q, q_dot), FeedbackLaw(b).feedback(t, q, q_dot)
        for u, v in zip(ra, rb):
            assert u.tobytes() == v.tobytes()
