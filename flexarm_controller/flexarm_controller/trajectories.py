"""Joint trajectories theta_d(t) with theta_d'(t), theta_d''(t).

Constant (Gl. 3.51), sine (Gl. 3.53: theta_d = offset + amplitude sin(omega t + phase)), a table
(piecewise-cubic Hermite through given samples; velocities and accelerations taken from the table
when given, else from finite differences), or any Python function returning the three vectors.
The first three are compiled (`traj_eval`) so the offline loop can run without Python per step.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from flexarm_msgs_cfg.jit import bind, njit

from flexarm_msgs_cfg.params import ParameterError, Section
from flexarm_msgs_cfg.scenario import TrajectorySpec, read_trajectory

KIND_CONSTANT, KIND_SINE, KIND_TABLE = 0, 1, 2


class TrajSpec(NamedTuple):
    """A compiled trajectory's data: kind, parameters P, table times tt and rows tab."""
    kind: int
    P: np.ndarray      # constant: theta_d (2); sine: offset, amplitude, omega, phase (8)
    tt: np.ndarray     # table: sample times (n,)
    tab: np.ndarray    # table: rows [theta, theta', theta''] (n, 6)


@njit
def traj_eval(spec, t, out):
    """out = [theta_d (2), theta_d' (2), theta_d'' (2)] at time t."""
    kind, P, tt, tab = spec.kind, spec.P, spec.tt, spec.tab
    if kind == KIND_CONSTANT:
        for i in range(2):
            out[i] = P[i]
            out[2 + i] = 0.0
            out[4 + i] = 0.0
    elif kind == KIND_SINE:
        for i in range(2):
            off, amp, om, ph = P[i], P[2 + i], P[4 + i], P[6 + i]
            a = om * t + ph
            out[i] = off + amp * math.sin(a)
            out[2 + i] = amp * om * math.cos(a)
            out[4 + i] = -amp * om * om * math.sin(a)
    else:
        n = tt.shape[0]
        if t <= tt[0]:
            k = 0
            t = tt[0]
        elif t >= tt[n - 1]:
            k = n - 2
            t = tt[n - 1]
        else:
            k = np.searchsorted(tt, t) - 1
        dt = tt[k + 1] - tt[k]
        u = (t - tt[k]) / dt
        # cubic Hermite on position (with tabulated velocity), linear on acceleration
        h00 = 2 * u ** 3 - 3 * u ** 2 + 1
        h10 = u ** 3 - 2 * u ** 2 + u
        h01 = -2 * u ** 3 + 3 * u ** 2
        h11 = u ** 3 - u ** 2
        d00 = (6 * u ** 2 - 6 * u) / dt
        d10 = 3 * u ** 2 - 4 * u + 1
        d01 = (-6 * u ** 2 + 6 * u) / dt
        d11 = 3 * u ** 2 - 2 * u
        for i in range(2):
            p0, p1 = tab[k, i], tab[k + 1, i]
            v0, v1 = tab[k, 2 + i], tab[k + 1, 2 + i]
            out[i] = h00 * p0 + h10 * dt * v0 + h01 * p1 + h11 * dt * v1
            out[2 + i] = d00 * p0 + d10 * v0 + d01 * p1 + d11 * v1
            out[4 + i] = (1 - u) * tab[k, 4 + i] + u * tab[k + 1, 4 + i]


class Trajectory:
    """theta_d(t): ``traj(t) -> array of 6`` = [theta_d, theta_d', theta_d'']."""

    def __init__(self, kind: int, P, tt=None, tab=None, func: Callable | None = None,
                 description: str = ""):
        self.kind = kind
        self.P = np.ascontiguousarray(P, dtype=float)
        self.tt = np.ascontiguousarray(tt if tt is not None else np.zeros(2), dtype=float)
        self.tab = np.ascontiguousarray(tab if tab is not None else np.zeros((2, 6)), dtype=float)
        self.func = func
        self.description = description
        self.spec = TrajSpec(int(kind), self.P, self.tt, self.tab)
        self._bound = None       # `eval_into`'s entry point of traj_eval (at its first call)

    @property
    def compiled(self) -> bool:
        """True when the trajectory can be evaluated inside compiled loops."""
        return self.func is None

    def __call__(self, t: float, out: np.ndarray | None = None) -> np.ndarray:
        out = np.empty(6) if out is None else out
        if self.func is not None:
            th, dth, ddth = self.func(t)
            out[0:2], out[2:4], out[4:6] = th, dth, ddth
            if not np.all(np.isfinite(out)):
                raise ValueError(f"trajectory function returned non-finite values at t={t}: {out}")
        else:
            traj_eval(self.spec, float(t), out)
        return out

    def eval_into(self, t: float, out: np.ndarray) -> np.ndarray:
        """`__call__` into ``out``, a C-contiguous float64 array of 6 that the caller owns (a
        controller's buffers): the same compiled code through its entry point for these types,
        without numba's per-call dispatch, which types the spec field by field (jit.bind; 3 of
        the 4 us of a call)."""
        if self.func is not None:
            return self(t, out)
        ev = self._bound
        if ev is None:
            ev = self._bound = bind(traj_eval, self.spec, 0.0, out)
        ev(self.spec, float(t), out)
        return out

    # ---- constructors ---------------------------------------------------------------------
    @classmethod
    def constant(cls, theta_d) -> "Trajectory":
        """Gl. (3.51): a step to theta_d at t = 0."""
        return cls(KIND_CONSTANT, np.asarray(theta_d, float),
                   description=f"constant {np.degrees(theta_d).round(6).tolist()} deg")

    @classmethod
    def sine(cls, offset, amplitude, omega, phase=(0.0, 0.0)) -> "Trajectory":
        """Gl. (3.53): theta_d = offset + amplitude sin(omega t + phase)."""
        P = np.concatenate([offset, amplitude, omega, phase]).astype(float)
        return cls(KIND_SINE, P, description="sine")

    @classmethod
    def table(cls, t, theta, dtheta=None, ddtheta=None) -> "Trajectory":
        """Through samples (t_k, theta_k); missing rates from finite differences (np.gradient)."""
        t = np.asarray(t, float)
        theta = np.asarray(theta, float).reshape(len(t), 2)
        if len(t) < 2 or not np.all(np.diff(t) > 0) or not np.all(np.isfinite(theta)):
            raise ParameterError("trajectory table: needs >= 2 rows, strictly increasing t and "
                                 "finite values")
        dtheta = np.gradient(theta, t, axis=0) if dtheta is None else np.asarray(dtheta, float)
        ddtheta = np.gradient(dtheta, t, axis=0) if ddtheta is None else np.asarray(ddtheta, float)
        tab = np.hstack([theta, dtheta.reshape(-1, 2), ddtheta.reshape(-1, 2)])
        return cls(KIND_TABLE, np.zeros(1), t, tab, description=f"table of {len(t)} rows")

    @classmethod
    def function(cls, func: Callable) -> "Trajectory":
        """Any Python function t -> (theta_d, theta_d', theta_d'')."""
        return cls(-1, np.zeros(1), func=func, description=getattr(func, "__name__", "function"))


def trajectory_from_spec(spec: TrajectorySpec) -> Trajectory:
    """The evaluator of a scenario's parsed trajectory (`Scenario.trajectory`, SI units)."""
    if spec.kind == "constant":
        return Trajectory.constant(spec.theta_d)
    if spec.kind == "sine":
        return Trajectory.sine(spec.offset, spec.amplitude, spec.omega, spec.phase)
    if spec.kind == "table":
        return Trajectory.table(spec.t, spec.theta, spec.dtheta, spec.ddtheta)
    raise ParameterError(f"trajectory.kind: {spec.kind!r} is not constant, sine or table")


def trajectory_from_config(sec: Section, base: Path | None = None) -> Trajectory:
    """Build a trajectory from a ``trajectory`` section (validated by
    `flexarm_msgs_cfg.scenario.read_trajectory`)."""
    return trajectory_from_spec(read_trajectory(sec, base))
