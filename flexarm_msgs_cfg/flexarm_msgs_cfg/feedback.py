"""The feedback command (issue 8): the controller's answer to a state as a local linear law.

For the state x0 stamped t0 the controller sends, instead of (or besides) the torque tau0, the
first-order expansion of its sampled law about (x0, t0), the controller state (delta_d,
delta_d') held as it was for that sample:

    tau(x, t) = tau0 + K (x - x0) + tau_t (t - t0),     K = dtau/dx (2 x 12), tau_t = dtau/dt

The driver evaluates it at every tick with its own fresh state and clock (docs/hardware.md,
"Feedback command"), so the stiff part of the loop is closed where the timing is guaranteed and a
late answer costs accuracy, not stability. ROS-free, numpy only.

x = [theta1, theta2, delta11, delta12, delta21, delta22, and their rates] (`STATE_NAMES`, the
ros2_control interface names joint/position and joint/velocity).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .contract import Reject, Rejection
from .robot import COORD_NAMES, JOINT_NAMES

N_STATE = 2 * len(COORD_NAMES)
STATE_NAMES = (tuple(f"{n}/position" for n in COORD_NAMES)
               + tuple(f"{n}/velocity" for n in COORD_NAMES))


@dataclass
class FeedbackCommand:
    stamp_ns: int          # stamp of the state it answers (t0, ns)
    tau0: np.ndarray       # (2,) N m: the sampled law's torque at x0
    x0: np.ndarray         # (12,) state it was computed at (STATE_NAMES)
    K: np.ndarray          # (2, 12) dtau/dx at x0 (controller state as it was for the sample)
    tau_t: np.ndarray      # (2,) dtau/dt at fixed x (N m / s)

    def torque(self, x, t_ns) -> np.ndarray:
        """tau0 + K (x - x0) + tau_t (t - t0), no clamp. At x = x0, t = t0 this is tau0 to the
        bit (K 0 + tau_t 0 adds exact zeros), so a lock-step run with feedback commands equals
        one with plain efforts."""
        dx = np.asarray(x, float) - self.x0
        return self.tau0 + self.K @ dx + self.tau_t * ((int(t_ns) - int(self.stamp_ns)) * 1e-9)

    def check(self) -> Rejection | None:
        """None if well-formed, else the `Rejection` (kind ``length``, ``nonfinite`` or
        ``stamp``): the arrays' shapes, then their finiteness, then the stamp (a driver rejects
        the whole command, docs/hardware.md §4; the effort path's order too,
        `CommandGuard.validate`: names, length, nonfinite)."""
        arrays = (("tau0", (len(JOINT_NAMES),)), ("x0", (N_STATE,)),
                  ("K", (len(JOINT_NAMES), N_STATE)), ("tau_t", (len(JOINT_NAMES),)))
        for name, shape in arrays:
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != shape:
                got = np.shape(a)
                return Rejection(Reject.LENGTH, f"{name} has shape {got}, expected {shape}")
        for name, _ in arrays:
            if not math.isfinite(float(getattr(self, name).sum())):   # NaN, inf propagate
                return Rejection(Reject.NONFINITE,
                                 f"{name} has a non-finite (or overflowing) value")
        if not isinstance(self.stamp_ns, (int, np.integer)) or self.stamp_ns < 0:
            return Rejection(Reject.STAMP,
                             f"stamp_ns = {self.stamp_ns!r}, expected an integer >= 0")
        return None

    @classmethod
    def from_arrays(cls, stamp_ns, tau0, x0, K, tau_t) -> "FeedbackCommand":
        """A command from any array-likes (copied, float64, K reshaped row-major to 2 x 12)."""
        K = np.array(K, dtype=float)
        if K.size == len(JOINT_NAMES) * N_STATE:
            K = K.reshape(len(JOINT_NAMES), N_STATE)
        return cls(int(stamp_ns), np.array(tau0, dtype=float), np.array(x0, dtype=float), K,
                   np.array(tau_t, dtype=float))
