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

# (the integrator kernel lives with the model kernels: the controller's predictor uses it too)
from flexarm_msgs_cfg.kernels import (N, STATUS_NONFINITE, STATUS_NOT_PD, STATUS_OK,  # noqa: F401
                                      pack, rk4_hold, rk4_work)
from flexarm_msgs_cfg.robot import RobotModel

DEFAULT_MAX_SUBSTEP = 1e-4



class PlantError(RuntimeError):
    """The plant cannot continue: H lost positive definiteness or a number is not finite."""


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
        self._args = pack(m.A0, m.A1, m.B) + (np.ascontiguousarray(m.gc),
                                              np.ascontiguousarray(m.K_e),
                                              np.ascontiguousarray(m.D))
        self._work = rk4_work()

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
        status = rk4_hold(*self._args, x, tau, float(dt), substeps_for(dt, self.max_substep), out,
                          *self._work)
        check_status(status, out)
        return out


def check_status(status: int, x: np.ndarray) -> None:
    """Turn a kernel status into a `PlantError` naming the state."""
    if status == STATUS_NOT_PD:
        raise PlantError("H(q) is not positive definite: the model is not valid at "
                         f"q = {np.array2string(x[:N], precision=5)}; stopping")
    if status == STATUS_NONFINITE:
        raise PlantError(f"non-finite state after q = {np.array2string(x[:N], precision=5)}; stopping")
