"""The simulated flexible arm: integrates Gl. (2.11) for a torque held over a control period.

    H(q) q'' + C(q, q') q' + K_e q + D q' + g(q) = u,   u = [tau1, tau2, 0, 0, 0, 0]

Fixed-step classical Runge-Kutta (RK4), the control period split into substeps of at most
``max_substep`` (default `kernels.DEFAULT_MAX_SUBSTEP` = 1/3 ms, the cheapest substep that keeps
the integration's error budget: energy drift of the free undamped arm <= 1e-7 per simulated
second, <= 1e-8 rad and m from a tight DOP853 run of paper-3.2-sine at 1 kHz; omega h = 0.068 on
the 32.46 Hz mode). A state where H is not positive definite, or any non-finite number, stops the
run with `PlantError`.

`Plant.step` is a thin wrapper over the compiled `kernels.plant_step`, the same function the
offline loop calls.
"""
from __future__ import annotations

import math

import numpy as np

# (the integrator kernel lives with the model kernels: the controller's predictor uses it too)
from flexarm_msgs_cfg.jit import bind
from flexarm_msgs_cfg.kernels import (DEFAULT_MAX_SUBSTEP, N, ModelError, plant_step, plant_work,
                                      raise_for)
from flexarm_msgs_cfg.robot import RobotModel

__all__ = ["DEFAULT_MAX_SUBSTEP", "Plant", "PlantError", "substeps_for"]


class PlantError(ModelError):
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
        self.work = plant_work()
        self._step = bind(plant_step, model.kernel, np.zeros(2 * N), np.zeros(2), 0.0, 1,
                          np.zeros(2 * N), self.work)

    def step(self, x: np.ndarray, tau, dt: float) -> np.ndarray:
        """Integrate Gl. (2.11) over ``dt`` with the torque ``tau`` held (zero-order hold)."""
        x = np.ascontiguousarray(x, dtype=float)
        tau = np.ascontiguousarray(tau, dtype=float)
        # finite checks on Python floats: np.all(np.isfinite(...)) on 12 values took a
        # quarter of this method's time (exact, unlike a sum, which can overflow)
        if x.shape != (2 * N,) or not all(map(math.isfinite, x.tolist())):
            raise PlantError(f"state: expected 12 finite values, got {x!r}")
        if tau.shape != (2,) or not all(map(math.isfinite, tau.tolist())):
            raise PlantError(f"tau: expected 2 finite values, got {tau!r}")
        out = np.empty(2 * N)
        status = self._step(self.model.kernel, x, tau, float(dt),
                            substeps_for(dt, self.max_substep), out, self.work)
        raise_for(status, PlantError, out)
        return out
