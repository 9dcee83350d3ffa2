"""The model of appendix 6 against physics and an independent transcription (SPEC section 2)."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from flexarm_msgs_cfg import kernels
from flexarm_msgs_cfg.robot import load_robot

VECTORS = Path(__file__).resolve().parents[2] / "tests" / "data" / "model.json"


@pytest.fixture(scope="module")
def model():
    return load_robot()


def random_states(n, seed=1, theta2_span=1.2, delta_span=(0.08, 0.01, 0.01, 0.001)):
    """States like those the runs visit: theta2 within +-theta2_span, deltas within the spans."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = np.concatenate([[rng.uniform(-math.pi, math.pi), rng.uniform(-theta2_span, theta2_span)],
                            rng.uniform(-1, 1, 4) * np.array(delta_span)])
        q_dot = rng.normal(size=6) * np.array([2, 2, 0.5, 0.1, 0.1, 0.02])
        yield q, q_dot


def test_against_independent_transcription(model):
    """H, C q' and g at six states, K and D, as computed by an independent implementation."""
    v = json.loads(VECTORS.read_text())
    np.testing.assert_allclose(model.K, v["K_diag"], rtol=1e-12)
    np.testing.assert_allclose(model.D, v["D_diag"], rtol=1e-12)
    for case in v["cases"]:
        q, q_dot = np.array(case["q"]), np.array(case["qd"])
        np.testing.assert_allclose(model.H(q), case["H"], atol=1e-13)
        np.testing.assert_allclose(model.C(q, q_dot) @ q_dot, case["C_qd"], atol=1e-13)
        np.testing.assert_allclose(model.g(q), case["g"], atol=1e-12)


def test_stiffness_and_damping_from_appendix(model):
    """k = omega^2 M, d_jj = 0.1 sqrt(k_jj) on the elastic coordinates, no joint friction."""
    omega = 2 * math.pi * np.array([1.40, 5.10, 5.21, 32.46])
    np.testing.assert_allclose(model.K, omega ** 2 * 0.5, rtol=1e-14)
    np.testing.assert_array_equal(model.D[:2], 0.0)
    np.testing.assert_allclose(model.D[2:], 0.1 * np.sqrt(model.K), rtol=1e-14)


def test_H_symmetric_positive_definite(model):
    for q, _ in random_states(300):
        H = model.H(q)
        np.testing.assert_array_equal(H, H.T)
        assert np.linalg.eigvalsh(H).min() > 0


def test_H_independent_of_theta1(model):
    q = np.array([0.3, 0.7, 0.05, -0.01, 0.004, 1e-4])
    q2 = q.copy()
    q2[0] = -2.0
    np.testing.assert_array_equal(model.H(q), model.H(q2))


def test_H_loses_positive_definiteness_where_spec_says(model):
    """SPEC section 7: with theta2 at +-90 deg H is lost at |delta11| ~ 0.16 or |delta12| ~ 0.15;
    at theta2 = 0 it does not depend on delta."""
    def first_loss(theta2, index):
        for d in np.linspace(0, 0.4, 4001):
            for sign in (1, -1):
                q = np.array([0, theta2, 0, 0, 0, 0.0])
                q[index] = sign * d
                if np.linalg.eigvalsh(model.H(q)).min() <= 0:
                    return d
        return None
    for theta2 in (math.pi / 2, -math.pi / 2):
        assert first_loss(theta2, 2) == pytest.approx(0.16, abs=0.005)
        assert first_loss(theta2, 3) == pytest.approx(0.155, abs=0.005)
    np.testing.assert_array_equal(model.H(np.zeros(6)), model.H(np.array([0, 0, 0.3, -0.3, 1, 1])))


def test_Hdot_minus_2C_skew_symmetric(model):
    """Eigenschaft 2.3 with Hdot by central differences along q'."""
    for q, q_dot in random_states(50, seed=2):
        e = 1e-6
        Hdot = (model.H(q + e * q_dot) - model.H(q - e * q_dot)) / (2 * e)
        N = Hdot - 2 * model.C(q, q_dot)
        scale = np.abs(Hdot).max() + 1e-12
        assert np.abs(N + N.T).max() <= 1e-8 * scale + 1e-12


def test_g_is_gradient_of_potential(model):
    for q, _ in random_states(50, seed=3):
        e = 1e-6
        grad = np.array([(model.U_g(q + e * ei) - model.U_g(q - e * ei)) / (2 * e)
                         for ei in np.eye(6)])
        np.testing.assert_allclose(model.g(q), grad, atol=1e-8)


def test_energy_balance_pointwise(model):
    """dE/dt = q'^T (u - D q') along the dynamics (2.11), at random states and torques."""
    rng = np.random.default_rng(4)
    for q, q_dot in random_states(50, seed=4):
        u = np.concatenate([rng.normal(size=2) * 3, np.zeros(4)])
        q_ddot = model.forward_dynamics(q, q_dot, u)
        e = 1e-6
        dE = (model.energy(q + e * q_dot, q_dot + e * q_ddot) - model.energy(q - e * q_dot, q_dot - e * q_ddot)) / (2 * e)
        assert dE == pytest.approx(q_dot @ (u - model.D * q_dot), rel=1e-6, abs=1e-8)


def test_compiled_kernels_match_reference(model):
    """The numba kernels evaluate the same formulas as the numpy reference."""
    H, T1, M, C = (np.empty((6, 6)) for _ in range(4))
    v6, out, g = np.empty(6), np.empty(6), np.empty(6)
    km = model.kernel
    work = kernels.plant_work()
    for q, q_dot in random_states(30, seed=5):
        kernels.mass_matrix(km, q, H, T1)
        np.testing.assert_allclose(H, model.H(q), atol=1e-14)
        np.testing.assert_allclose(T1, model.dH(q)[1], atol=1e-14)
        s2 = math.sin(q[1])
        v = np.random.default_rng(0).normal(size=6)
        kernels.coriolis_times(km, s2, T1, q_dot, v, out, M, v6)
        np.testing.assert_allclose(out, model.C(q, q_dot) @ v, atol=1e-13)
        kernels.coriolis_matrix(km, s2, T1, q_dot, C, v6)
        np.testing.assert_allclose(C, model.C(q, q_dot), atol=1e-13)
        kernels.gravity(km, q, g)
        np.testing.assert_allclose(g, model.g(q), atol=1e-13)
        assert kernels.energy(km, q, q_dot) == pytest.approx(model.energy(q, q_dot), abs=1e-13)
        u = np.array([1.5, -0.7])
        q_ddot = np.empty(6)
        assert kernels.accel(km, np.concatenate([q, q_dot]), u, q_ddot, work)
        np.testing.assert_allclose(q_ddot, model.forward_dynamics(q, q_dot, np.r_[u, 0, 0, 0, 0]),
                                   rtol=1e-10, atol=1e-10)


def test_kernel_model_is_built_once_from_the_model_arrays(model):
    """The kernel arrays are derived once per model (not per user): C-contiguous float64 copies
    of the model's arrays."""
    km = model.kernel
    assert model.kernel is km and load_robot().kernel is not km
    for name in km._fields:
        a = getattr(km, name)
        np.testing.assert_array_equal(a, getattr(model, name))
        assert a.dtype == np.float64 and a.flags.c_contiguous
    assert km.B.shape == (4, 6, 6)


def test_one_status_enumeration_and_typed_errors():
    """Every kernel returns a kernels.Status; raise_for maps it to the caller's error class."""
    from flexarm_controller.controller import ControllerError
    from flexarm_plant.plant import PlantError
    assert [s.name for s in kernels.Status] == ["OK", "NOT_PD", "NONFINITE", "SINGULAR"]
    kernels.raise_for(kernels.OK, PlantError)             # OK raises nothing
    for cls in (PlantError, ControllerError):
        assert issubclass(cls, kernels.ModelError)
        with pytest.raises(cls, match="not positive definite") as info:
            kernels.raise_for(kernels.NOT_PD, cls, np.zeros(12))
        assert info.value.status is kernels.Status.NOT_PD and info.value.q.shape == (12,)


def test_ldl_reports_loss_of_definiteness():
    A = np.eye(6)
    A[3, 3] = -1e-3
    assert not kernels.ldl_solve(A, np.ones(6), np.empty(6), np.empty((6, 6)), 6)
    A[3, 3] = np.nan
    assert not kernels.ldl_solve(A, np.ones(6), np.empty(6), np.empty((6, 6)), 6)


def test_ldl_solves_the_mass_matrix_system(model):
    """The plant's and the law's solve: H x = b at states across the model's range, against
    LAPACK; the factor's leading block is that of the leading block of A (the law uses it)."""
    F = np.empty((6, 6))
    x, x4 = np.empty(6), np.empty(4)
    for q, _ in random_states(30, seed=7):
        H = model.H(q)
        b = np.random.default_rng(1).normal(size=6)
        assert kernels.ldl_solve(H, b, x, F, 6)
        np.testing.assert_allclose(x, np.linalg.solve(H, b), rtol=1e-11,
                                   atol=1e-11 * np.abs(x).max())
        kernels.ldl_substitute(F, b[:4], x4, 4)
        np.testing.assert_allclose(x4, np.linalg.solve(H[:4, :4], b[:4]), rtol=1e-11,
                                   atol=1e-11 * np.abs(x4).max())
