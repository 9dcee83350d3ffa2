"""The simulated flexible arm: integrates Gl. (2.11) for a torque held over a control period.

    H(q) q'' + C(q, q') q' + K_e q + D q' + g(q) = u,   u = [tau1, tau2, 0, 0, 0, 0]

Fixed-step classical Runge-Kutta (RK4), the control period split into substeps of at most
``max_substep`` (default 1e-4 s: omega*h = 0.020 on the 32.46 Hz mode, 0.025 on the highest
uncontrolled mode near 40 Hz, where RK4 loses ~(omega h)^6/72 of the energy per step). A state where
H is not positive definite, or any non-finite number, stops the run with `PlantError`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from flexarm_msgs_cfg.kernels import N, cholesky_solve, gravity, h_dot, mass_matrix, quad_T
from flexarm_msgs_cfg.robot import RobotModel

DEFAULT_MAX_SUBSTEP = 1e-4

STATUS_OK, STATUS_NOT_PD, STATUS_NONFINITE = 0, 1, 2


class PlantError(RuntimeError):
    """The plant cannot continue: H lost positive definiteness or a number is not finite."""


@njit(cache=True)
def accel(A0, A1, B, gc, K_e, D, q, qd, tau, qdd, w, wv):
    """q'' = H^-1 (u - C q' - K_e q - D q' - g) into ``qdd``; False if H is not PD.

    ``w`` (4, 6, 6) and ``wv`` (3, 6) are work buffers (no allocation per evaluation)."""
    H, T1, Hd, L = w[0], w[1], w[2], w[3]
    rhs, quad, grav = wv[0], wv[1], wv[2]
    mass_matrix(A0, A1, B, q, H, T1)
    s2 = math.sin(q[1])
    h_dot(B, s2, T1, qd, Hd)
    quad_T(B, s2, T1, qd, qd, quad)
    gravity(gc, q, grav)
    for i in range(N):
        cq = 0.0
        for j in range(N):
            cq += Hd[i, j] * qd[j]
        cq -= 0.5 * quad[i]  # C q' = Hdot q' - 1/2 [q'^T T_i q']
        u = tau[i] if i < 2 else 0.0
        rhs[i] = u - cq - K_e[i] * q[i] - D[i] * qd[i] - grav[i]
    return cholesky_solve(H, rhs, qdd, L, N)


@njit(cache=True)
def rk4_hold(A0, A1, B, gc, K_e, D, x, tau, dt, nsub, out):
    """Advance x = [q, q'] by ``dt`` under constant ``tau`` with ``nsub`` RK4 steps into ``out``.

    Returns a STATUS_* code; on failure ``out`` holds the last good state."""
    w = np.empty((4, N, N))
    wv = np.empty((3, N))
    h = dt / nsub
    y = x.copy()
    k1 = np.empty(2 * N)
    k2 = np.empty(2 * N)
    k3 = np.empty(2 * N)
    k4 = np.empty(2 * N)
    yt = np.empty(2 * N)
    for i in range(2 * N):
        out[i] = x[i]
    for _ in range(nsub):
        ks = (k1, k2, k3, k4)
        for stage in range(4):
            if stage == 0:
                for i in range(2 * N):
                    yt[i] = y[i]
            else:
                c = 0.5 * h if stage < 3 else h
                prev = ks[stage - 1]
                for i in range(2 * N):
                    yt[i] = y[i] + c * prev[i]
            k = ks[stage]
            for i in range(N):
                k[i] = yt[N + i]
            if not accel(A0, A1, B, gc, K_e, D, yt[:N], yt[N:], tau, k[N:], w, wv):
                return STATUS_NOT_PD
        for i in range(2 * N):
            y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            if not math.isfinite(y[i]):
                return STATUS_NONFINITE
        for i in range(2 * N):
            out[i] = y[i]
    return STATUS_OK


def substeps_for(dt: float, max_substep: float = DEFAULT_MAX_SUBSTEP) -> int:
    """Number of equal RK4 substeps so that none is longer than ``max_substep``."""
    return max(1, math.ceil(dt / max_substep - 1e-9))


class Plant:
    """The arm as a system: ``x_next = plant.step(x, tau, dt)`` (x = [q, q'], 12 values)."""

    def __init__(self, model: RobotModel, max_substep: float = DEFAULT_MAX_SUBSTEP):
        if not (max_substep > 0 and math.isfinite(max_substep)):
            raise ValueError(f"max_substep: must be > 0, got {max_substep!r}")
        self.model = model
        self.max_substep = float(max_substep)
        m = model
        self._args = (np.ascontiguousarray(m.A0), np.ascontiguousarray(m.A1),
                      np.ascontiguousarray(m.B), np.ascontiguousarray(m.gc),
                      np.ascontiguousarray(m.K_e), np.ascontiguousarray(m.D))

    @property
    def kernel_args(self):
        """The model arrays in the order the compiled kernels take them."""
        return self._args

    def step(self, x: np.ndarray, tau, dt: float) -> np.ndarray:
        """Integrate Gl. (2.11) over ``dt`` with the torque ``tau`` held (zero-order hold)."""
        x = np.asarray(x, dtype=float)
        tau = np.asarray(tau, dtype=float)
        if x.shape != (2 * N,) or not np.all(np.isfinite(x)):
            raise PlantError(f"state: expected 12 finite values, got {x!r}")
        if tau.shape != (2,) or not np.all(np.isfinite(tau)):
            raise PlantError(f"tau: expected 2 finite values, got {tau!r}")
        out = np.empty(2 * N)
        status = rk4_hold(*self._args, x, tau, float(dt), substeps_for(dt, self.max_substep), out)
        check_status(status, out)
        return out


def check_status(status: int, x: np.ndarray) -> None:
    """Turn a kernel status into a `PlantError` naming the state."""
    if status == STATUS_NOT_PD:
        raise PlantError("H(q) is not positive definite: the model is not valid at "
                         f"q = {np.array2string(x[:N], precision=5)}; stopping")
    if status == STATUS_NONFINITE:
        raise PlantError(f"non-finite state after q = {np.array2string(x[:N], precision=5)}; stopping")
