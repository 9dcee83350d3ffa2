"""The plant integrator: energy conservation, energy balance, agreement with scipy, hard stops."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexarm_msgs_cfg.robot import load_robot
from flexarm_plant.plant import DEFAULT_MAX_SUBSTEP, Plant, PlantError, substeps_for

REST = np.array([-math.pi / 2, 0, 0, 0, 0, 0])


def displaced_state():
    """Away from rest with every mode excited (modes up to ~40 Hz)."""
    q = np.array([-math.pi / 3, 0.4, 0.02, -0.004, 0.003, 2e-4])
    q_dot = np.array([0.5, -0.8, 0.1, 0.05, -0.05, 0.02])
    return np.concatenate([q, q_dot])


def test_substeps_respect_the_step():
    assert substeps_for(1e-4, 1e-4) == 1 and substeps_for(1e-3, 1e-4) == 10
    assert substeps_for(2e-3, 1e-4) == 20
    # the default: 3 substeps per 1 kHz period, the 10 kHz period in one
    assert substeps_for(1e-3) == 3 and substeps_for(1e-4) == 1 and substeps_for(2e-3) == 6


# The integration's error budget (the default substep is the cheapest that keeps it):
ENERGY_DRIFT_PER_S = 1e-7     # relative energy drift of the free, undamped arm per simulated s
DISTANCE_BUDGET = 1e-8        # rad (theta) and m (delta) from DOP853 on paper-3.2-sine at 1 kHz


def energy_drift_per_s(max_substep, seconds=10.0):
    """Largest relative energy error (above rest) of the free undamped arm over ``seconds``,
    per simulated second, stepping 1 ms periods with ``max_substep``."""
    m = load_robot(structural_factor=0.0)
    plant = Plant(m, max_substep)
    x = displaced_state()
    E_rest = m.energy(REST, np.zeros(6))
    E0 = m.energy(x[:6], x[6:]) - E_rest
    drift = 0.0
    for k in range(int(round(seconds * 1000))):
        x = plant.step(x, np.zeros(2), 1e-3)
        if k % 50 == 49:
            drift = max(drift, abs(m.energy(x[:6], x[6:]) - E_rest - E0) / E0)
    return drift / seconds


def closed_loop_distance(max_substep, seconds=1.0):
    """Largest |theta|, |delta| distance of paper-3.2-sine at 1 kHz (sampled) from the same loop
    with each period integrated by DOP853 (rtol 1e-12)."""
    from flexarm_msgs_cfg import kernels
    from flexarm_msgs_cfg.scenario import load_scenario
    from flexarm_tools.sim.simulation import build
    scen = load_scenario("paper-3.2-sine").with_overrides(rate_hz=1000, discretization="sampled")
    m = scen.plant_model()
    work, q_ddot = kernels.plant_work(), np.empty(6)

    def rhs(t, z, tau):   # Gl. (2.11) (kernels.accel: tested against the numpy reference)
        kernels.accel(m.kernel, z, tau, q_ddot, work)
        return np.concatenate([z[6:], q_ddot])

    dist = np.zeros(2)
    x = y = np.array(scen.x0, float)
    for reference in (False, True):
        _, ctrl = build(scen)
        plant = Plant(m, max_substep)
        ctrl.reset()
        z = np.array(scen.x0, float)
        path = []
        for k in range(int(round(seconds * 1000))):
            tau = ctrl.update(k * 1e-3, z[:6], z[6:])[0]
            if reference:
                z = solve_ivp(rhs, (k * 1e-3, (k + 1) * 1e-3), z, method="DOP853", rtol=1e-12,
                              atol=1e-14, args=(tau,)).y[:, -1]
            else:
                z = plant.step(z, tau, 1e-3)
            path.append(z[:6].copy())
        if reference:
            y = np.array(path)
        else:
            x = np.array(path)
    dist[0] = np.abs(x[:, :2] - y[:, :2]).max()
    dist[1] = np.abs(x[:, 2:] - y[:, 2:]).max()
    assert np.abs(y[:, 0] - y[0, 0]).max() > 0.1       # the arm did move
    return dist


def test_default_substep_keeps_the_error_budget():
    assert energy_drift_per_s(DEFAULT_MAX_SUBSTEP) <= ENERGY_DRIFT_PER_S
    assert np.all(closed_loop_distance(DEFAULT_MAX_SUBSTEP) <= DISTANCE_BUDGET)


def test_a_cheaper_substep_breaks_the_budget():
    """At 1 kHz the next cheaper step (2 substeps: 1.5 x the default) drifts beyond the budget,
    so the default is the cheapest RK4 substep that keeps it."""
    assert substeps_for(1e-3, 1.5 * DEFAULT_MAX_SUBSTEP) == 2
    assert energy_drift_per_s(1.5 * DEFAULT_MAX_SUBSTEP) > ENERGY_DRIFT_PER_S


def test_energy_conserved_without_input_and_damping():
    """u = 0, D = 0: relative energy drift <= 1e-6 over 10 s at the default step."""
    m = load_robot(structural_factor=0.0)
    plant = Plant(m)
    x = displaced_state()
    E_rest = m.energy(REST, np.zeros(6))
    E0 = m.energy(x[:6], x[6:]) - E_rest   # energy above the rest position
    drift = 0.0
    dt = 1e-3
    for k in range(10_000):
        x = plant.step(x, np.zeros(2), dt)
        if k % 50 == 0:
            drift = max(drift, abs(m.energy(x[:6], x[6:]) - E_rest - E0) / E0)
    drift = max(drift, abs(m.energy(x[:6], x[6:]) - E_rest - E0) / E0)
    assert drift <= 1e-6, drift


def test_energy_balance_with_torque_and_damping():
    """E(T) - E(0) = integral of q'^T (u - D q') dt (trapezoid on the fine grid)."""
    m = load_robot()
    plant = Plant(m)
    x = displaced_state()
    dt = 1e-4
    E0 = m.energy(x[:6], x[6:])
    work = 0.0
    for k in range(5000):
        tau = np.array([2 * math.sin(3 * k * dt), -0.5])
        p0 = x[6:] @ (np.r_[tau, 0, 0, 0, 0] - m.D * x[6:])
        x = plant.step(x, tau, dt)
        p1 = x[6:] @ (np.r_[tau, 0, 0, 0, 0] - m.D * x[6:])
        work += 0.5 * dt * (p0 + p1)
    E1 = m.energy(x[:6], x[6:])
    assert E1 - E0 == pytest.approx(work, rel=1e-4, abs=1e-7)


def test_against_solve_ivp():
    """Open-loop piecewise-constant torque, 2 s: <= 1e-6 rad and m from DOP853 (rtol 1e-11)."""
    m = load_robot()
    plant = Plant(m)
    period = 1e-2
    x = np.concatenate([REST, np.zeros(6)])
    y = x.copy()

    def rhs(t, z, u):
        return np.concatenate([z[6:], m.forward_dynamics(z[:6], z[6:], u)])

    for k in range(200):
        t = k * period
        tau = np.array([3.0 * math.sin(2.0 * t) + 1.0, 0.8 * math.cos(5.0 * t)])
        x = plant.step(x, tau, period)
        u = np.r_[tau, 0, 0, 0, 0]      # once per period, not at each of DOP853's ~150 calls
        sol = solve_ivp(rhs, (t, t + period), y, method="DOP853", rtol=1e-11, atol=1e-13,
                        args=(u,))
        y = sol.y[:, -1]
    assert np.abs(x[:6] - y[:6]).max() <= 1e-6
    assert abs(x[0] - REST[0]) > 0.1   # the arm did move


def test_plant_stops_when_H_loses_definiteness():
    m = load_robot()
    plant = Plant(m)
    x = np.concatenate([[0, math.pi / 2, 0.3, 0, 0, 0], np.zeros(6)])
    with pytest.raises(PlantError, match="not positive definite"):
        plant.step(x, np.zeros(2), 1e-3)


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [1.0]])
def test_plant_refuses_bad_torque(bad):
    plant = Plant(load_robot())
    with pytest.raises(PlantError, match="tau"):
        plant.step(np.concatenate([REST, np.zeros(6)]), np.array(bad), 1e-3)


def test_plant_refuses_non_finite_state():
    plant = Plant(load_robot())
    x = np.concatenate([REST, np.zeros(6)])
    x[3] = np.nan
    with pytest.raises(PlantError, match="state"):
        plant.step(x, np.zeros(2), 1e-3)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_plant_refuses_a_non_finite_value_at_every_place_of_the_state(bad):
    plant = Plant(load_robot())
    for i in range(12):
        x = np.concatenate([REST, np.zeros(6)])
        x[i] = bad
        with pytest.raises(PlantError, match="state: expected 12 finite"):
            plant.step(x, np.zeros(2), 1e-3)


def test_plant_takes_huge_finite_states_as_finite():
    """The finite check does not overflow (a sum of these would be inf): whatever stops this
    state, it is not the refusal of a non-finite input."""
    plant = Plant(load_robot())
    with pytest.raises(PlantError) as exc:
        plant.step(np.full(12, 1.7e308), np.zeros(2), 1e-3)
    assert "expected 12 finite" not in str(exc.value)


def test_rest_is_an_equilibrium():
    plant = Plant(load_robot())
    x0 = np.concatenate([REST, np.zeros(6)])
    x = x0
    for _ in range(100):
        x = plant.step(x, np.zeros(2), 1e-3)
    np.testing.assert_allclose(x, x0, atol=1e-12)
