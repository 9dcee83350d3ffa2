"""The controller as a system: ``tau, internals = controller.update(t, q, qd)``.

A thin object around the compiled `law.control_step`: it owns the gains (validated), the joint
trajectory and the controller state delta_d, delta_d' (Gl. 3.25: zero at the start). It never
imports the plant: its model is the robot description of flexarm_msgs_cfg.
"""
from __future__ import annotations

import math

import numpy as np

from flexarm_msgs_cfg.kernels import STATUS_OK as KERNEL_OK, pack, rk4_hold, rk4_work
from flexarm_msgs_cfg.robot import N, N_ELASTIC, RobotModel
from flexarm_msgs_cfg.scenario import ControllerConfig

from .law import DISCRETIZATIONS, LAWS, N_INTERNALS, STATUS_OK, WORK_SHAPE, control_step
from .trajectories import Trajectory


PREDICT_SUBSTEP = 2.5e-4     # s: RK4 substep of `predict` (omega h = 0.05 on the 32 Hz mode)


class ControllerError(RuntimeError):
    """The controller cannot compute a command (the model's H is not positive definite)."""


class Controller:
    """Discrete-time controller of section 3 (law "3.1" or "3.2"), sample period 1/rate."""

    def __init__(self, model: RobotModel, config: ControllerConfig, trajectory: Trajectory):
        self.model, self.config, self.trajectory = model, config, trajectory
        self.h = config.period
        m = model
        self.model_args = (np.ascontiguousarray(m.A0), np.ascontiguousarray(m.A1),
                           np.ascontiguousarray(m.B), np.ascontiguousarray(m.gc),
                           np.ascontiguousarray(m.K_e), np.ascontiguousarray(m.D))
        self.gain_args = (np.array(config.K_p, float), np.array(config.Lambda, float),
                          config.D_Delta_for(model), np.array(config.eps, float),
                          np.array(config.beta, float), LAWS[config.law],
                          DISCRETIZATIONS[config.discretization] == 1, float(self.h))
        self.delta_d = np.zeros(N_ELASTIC)
        self.ddelta_d = np.zeros(N_ELASTIC)
        self.t_origin = 0.0   # time origin of theta_d(t)
        self.t_start = 0.0    # time origin of the e^(-beta t) of (3.56): the last (re)start
        self._traj = np.empty(6)
        self._w = np.empty(WORK_SHAPE)
        self._pred = None     # predictor work (first `predict`)

    def predict(self, q, qd, tau_held, dt: float):
        """(q, q') ``dt`` ahead by the controller's model with ``tau_held`` held (RK4, substeps
        <= PREDICT_SUBSTEP): delay compensation for a real-time driver that applies a command
        from its arrival on, so the one computed from the state at t_k acts about a period
        later, the previous command acting until then (not the simulated plant: it
        integrates each period with the answer to the state that began it). With the report's gains the sampled law is stable with one period
        of command delay but not with two (tests/test_controller.py); predicting one period
        ahead buys that margin. Raises ControllerError where the model fails."""
        x = np.concatenate([np.asarray(q, float), np.asarray(qd, float)])
        if self._pred is None:
            m = self.model
            self._pred = (pack(m.A0, m.A1, m.B) + (np.ascontiguousarray(m.gc),
                                                   np.ascontiguousarray(m.K_e),
                                                   np.ascontiguousarray(m.D)),
                          np.empty(2 * N), rk4_work())
        args, out, work = self._pred
        nsub = max(1, math.ceil(dt / PREDICT_SUBSTEP - 1e-9))
        status = rk4_hold(*args, x, np.asarray(tau_held, float), float(dt), nsub, out, *work)
        if status != KERNEL_OK:
            raise ControllerError(f"prediction failed at q = {np.asarray(q).round(5).tolist()}: "
                                  "H(q) not positive definite or a non-finite state")
        return out[:N].copy(), out[N:].copy()

    @property
    def kernel_args(self):
        """Model and gain arguments of `control_step`, in order."""
        return self.model_args + self.gain_args

    def reset(self, t_start: float = 0.0, delta_d=None, ddelta_d=None, t_origin=None) -> None:
        """Restart at ``t_start`` with delta_d, delta_d' (default 0, Gl. 3.25).

        ``t_origin`` (default: unchanged) is the time at which theta_d(t) starts."""
        self.t_start = float(t_start)
        if t_origin is not None:
            self.t_origin = float(t_origin)
        self.delta_d[:] = 0.0 if delta_d is None else delta_d
        self.ddelta_d[:] = 0.0 if ddelta_d is None else ddelta_d

    def desired(self, t: float) -> np.ndarray:
        """[theta_d, theta_d', theta_d''] at absolute time t."""
        return self.trajectory(t - self.t_origin, self._traj)

    def update(self, t: float, q, qd):
        """One sample at time t: returns (tau (2), internals (20), q_d (6), qd_d (6)).

        q_d, qd_d are the desired state used at t; delta_d advances to t + h afterwards.
        internals: see law.I_S, I_QT, I_F, I_DDD."""
        traj = self.desired(t)
        q_d = np.concatenate([traj[0:2], self.delta_d])
        qd_d = np.concatenate([traj[2:4], self.ddelta_d])
        tau = np.empty(2)
        internals = np.empty(N_INTERNALS)
        status = control_step(*self.kernel_args, t - self.t_start,
                              np.asarray(q, float), np.asarray(qd, float), traj,
                              self.delta_d, self.ddelta_d, tau, internals, self._w)
        if status != STATUS_OK:
            raise ControllerError(f"H(q) of the controller's model is not positive definite at "
                                  f"q = {np.asarray(q).round(5).tolist()}")
        return tau, internals, q_d, qd_d
