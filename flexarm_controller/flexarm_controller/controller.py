"""The controller as a system: ``tau, internals, q_d, q_dot_d = controller.update(t, q, q_dot)``.

A thin wrapper over the compiled `law.controller_step` (the function the offline loop calls too):
it owns the gains (`law.Gains`, built once), the joint trajectory, the controller state
delta_d, delta_d' (`law.ControllerState`; Gl. 3.25: zero at the start) and its workspace. It never
imports the plant: its model is the robot description of flexarm_msgs_cfg.
"""
from __future__ import annotations

import math

import numpy as np

from flexarm_msgs_cfg.jit import bind
from flexarm_msgs_cfg.kernels import N, ModelError, plant_step, plant_work, raise_for
from flexarm_msgs_cfg.robot import RobotModel
from flexarm_msgs_cfg.scenario import ControllerConfig

from .law import (control_output, controller_state, controller_step, controller_work,
                  make_gains)
from .trajectories import Trajectory


PREDICT_SUBSTEP = 2.5e-4     # s: RK4 substep of `predict` (omega h = 0.05 on the 32 Hz mode)


class ControllerError(ModelError):
    """The controller cannot compute a command (the model's H is not positive definite)."""


class Controller:
    """Discrete-time controller of section 3 (law "3.1" or "3.2"), sample period 1/rate."""

    def __init__(self, model: RobotModel, config: ControllerConfig, trajectory: Trajectory):
        self.model, self.config, self.trajectory = model, config, trajectory
        self.h = config.period
        self.gains = make_gains(config, model)
        self.state = controller_state()
        self.work = controller_work()
        self.out = control_output()
        self.t_origin = 0.0   # time origin of theta_d(t)
        self.t_start = 0.0    # time origin of the e^(-beta t) of (3.56): the last (re)start
        self._traj = np.empty(6)
        self._step = bind(controller_step, model.kernel, self.gains, self.state, 0.0,
                          np.zeros(N), np.zeros(N), self._traj, self.out, self.work)
        self._pred = None     # predictor work (first `predict`)
        self._feedback = None  # the local linearisation (first `feedback`)

    @property
    def delta_d(self) -> np.ndarray:
        """delta_d of the controller state (the array the kernel advances)."""
        return self.state.delta_d

    @property
    def delta_d_dot(self) -> np.ndarray:
        """delta_d' of the controller state."""
        return self.state.delta_d_dot

    def predict(self, q, q_dot, tau_held, dt: float):
        """(q, q') ``dt`` ahead by the controller's model with ``tau_held`` held (RK4, substeps
        <= PREDICT_SUBSTEP): delay compensation for a real-time driver that applies a command
        from its arrival on, so the one computed from the state at t_k acts about a period
        later, the previous command acting until then (not the simulated plant: it
        integrates each period with the answer to the state that began it). With the report's
        gains the sampled law is stable with one period of command delay but not with two
        (tests/unit/test_controller.py); predicting one period ahead buys that margin. Raises
        ControllerError where the model fails."""
        x = np.concatenate([np.asarray(q, float), np.asarray(q_dot, float)])
        tau = np.ascontiguousarray(tau_held, dtype=float)
        if self._pred is None:
            out, work = np.empty(2 * N), plant_work()
            self._pred = (bind(plant_step, self.model.kernel, x, tau, 0.0, 1, out, work), out,
                          work)
        step, out, work = self._pred
        nsub = max(1, math.ceil(dt / PREDICT_SUBSTEP - 1e-9))
        raise_for(step(self.model.kernel, x, tau, float(dt), nsub, out, work), ControllerError,
                  q, "prediction failed: ")
        return out[:N].copy(), out[N:].copy()

    def reset(self, t_start: float = 0.0, delta_d=None, delta_d_dot=None, t_origin=None) -> None:
        """Restart at ``t_start`` with delta_d, delta_d' (default 0, Gl. 3.25).

        ``t_origin`` (default: unchanged) is the time at which theta_d(t) starts."""
        self.t_start = float(t_start)
        if t_origin is not None:
            self.t_origin = float(t_origin)
        self.state.delta_d[:] = 0.0 if delta_d is None else delta_d
        self.state.delta_d_dot[:] = 0.0 if delta_d_dot is None else delta_d_dot

    def desired(self, t: float) -> np.ndarray:
        """[theta_d, theta_d', theta_d''] at absolute time t."""
        return self.trajectory.eval_into(t - self.t_origin, self._traj)

    def update(self, t: float, q, q_dot):
        """One sample at time t: returns (tau (2), internals (20), q_d (6), q_dot_d (6)).

        q_d, q_dot_d are the desired state used at t; delta_d advances to t + h afterwards.
        internals: see law.I_S, I_QT, I_F, I_DDD."""
        traj = self.desired(t)
        q = np.ascontiguousarray(q, dtype=float)
        q_dot = np.ascontiguousarray(q_dot, dtype=float)
        if q.shape != (N,) or q_dot.shape != (N,):
            raise ValueError(f"q, q_dot: expected 6 values each, got {q.shape} and {q_dot.shape}")
        out = self.out
        status = self._step(self.model.kernel, self.gains, self.state, float(t - self.t_start),
                            q, q_dot, traj, out, self.work)
        raise_for(status, ControllerError, q, "controller's model: ")
        return out.tau.copy(), out.internals.copy(), out.q_d.copy(), out.q_dot_d.copy()

    def feedback(self, t: float, q, q_dot):
        """`update` with the local linearisation of the law at (t, q, q'): returns (tau0 (2),
        K (2, 12), tau_t (2), internals (20), q_d (6), q_dot_d (6)); tau0 and the state advance
        are update's to the bit (feedback.py, the feedback command of issue 8)."""
        if self._feedback is None:
            from .feedback import FeedbackLaw
            self._feedback = FeedbackLaw(self)
        return self._feedback.feedback(t, q, q_dot)
