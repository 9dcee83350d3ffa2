"""The sampled law as a local linear feedback: tau0, K = dtau/dx, tau_t = dtau/dt (issue 8).

For one sample (t, x0 = [q, q']) `feedback_step` computes, in one compiled call,

    tau0   the law's torque at x0, computed by exactly the call `Controller.update` makes (same
           inputs, same kernel), so it equals update's tau to the bit, and the controller state
           (delta_d, delta_d') advanced exactly as update advances it;
    K      dtau/dx (2 x 12) at x0 with the controller state held as it was for the sample;
    tau_t  dtau/dt at fixed x: the desired trajectory moving on, theta_d(t) and (``follow``,
           the default) the controller's desired elastic trajectory delta_d, delta_d' at the
           rate this sample advanced them (and the e^(-beta t) of (3.56)).

Why ``follow``: delta_d is part of the desired trajectory q_d; held fixed, the driver's
extrapolation misses its motion and the error grows with the delay (paper-3.2-sine, 1 kHz,
20 s, largest theta error over the last second: 5 periods of delay 4.9e-4 rad held against 1.28e-4
followed, undelayed 1.28e-4; one period plus 30 % late by 1-10: 2.2e-4 against 1.29e-4). Followed
open-loop over tens of periods, though, the extrapolated delta_d'' feeds a slow elastic mode back
late (30 periods and more grow slowly); the driver therefore stops the clock term after
`clock_horizon` (DriverTick, default 20 ms), where the command becomes a pure local state
feedback about a fixed point, stable with 100 periods of delay and more (docs/nodes.md).

Derivatives by central differences of `law.control_step` on copies of the controller state,
x_j +- h_j, h_j = cbrt(eps_mach) * max(|x_j|, x_typ) (the steps are the actual float differences
(x + h) - (x - h)). The law is smooth in x (trigonometric in theta, polynomial in delta and the
rates), and a central difference has truncation h^2 tau''' / 6 and rounding eps_mach |tau| / h,
both ~1e-11 relative at this h, against ~1e-8 for a forward difference; the cost is 27 law
evaluations per sample (1 + 2 * 12 + 2), measured as `controller_feedback_us_median` by
scripts/bench (budget 100 us, issue 8).

The robust term f of (3.56) (law 3.2) is held at its sampled value, i.e. left out of K and tau_t
(the derivative calls run with its eps = inf, which makes f = 0 there; f itself stays in tau0).
With eps = 1e-5 it is nearly a sign function of p = delta_d' s_delta (SPEC §7): where p crosses
zero its slope is ~ D_Delta delta_d'^2 / eps, a gain of hundreds of N m s/m on delta' against ~1
elsewhere in K, which the sampled law applies for one sample at a time but a local law kept for
tens of periods turns into a runaway (measured: paper-3.2-sine with 20 periods of delay ran away
at 2.9 s with it, stays within 2.6e-3 rad without). The sampled law holds f over a sample too.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from flexarm_msgs_cfg.jit import bind, njit

from flexarm_msgs_cfg.feedback import FeedbackCommand
from flexarm_msgs_cfg.kernels import N, NE, OK, raise_for

from .law import control_output, control_step, controller_state, controller_step

EPS_CBRT = 6.0554544523933395e-06          # cbrt(2.220446049250313e-16)
X_TYP = np.array([1.0, 1.0, 1e-2, 1e-2, 1e-2, 1e-2,      # rad, m: typical magnitudes (x_typ)
                  1.0, 1.0, 1e-2, 1e-2, 1e-2, 1e-2])     # rad/s, m/s
T_STEP = 1e-5                              # s: the clock step of tau_t (theta_d is smooth)


class FeedbackWork(NamedTuple):
    """Buffers of `feedback_step` (one per controller; no allocation per sample)."""
    x: np.ndarray             # (12,) the perturbed state
    state0: np.ndarray        # (8,) delta_d, delta_d' as they were for the sample
    tau_p: np.ndarray         # (2,) torque at x + h
    tau_m: np.ndarray         # (2,) torque at x - h


def feedback_work() -> FeedbackWork:
    return FeedbackWork(np.empty(2 * N), np.empty(2 * NE), np.empty(2), np.empty(2))


@njit
def feedback_step(model, gains, gains_d, state, t, dt, q, q_dot, traj, traj_m, traj_p, x_typ,
                  follow, out, work, scratch, scratch_out, K, tau_t, fw):
    """One sample of the law with its local linearisation.

    ``t`` is the law's clock (from the controller's (re)start, as update passes it); traj,
    traj_m, traj_p the trajectory at t, t - dt, t + dt. ``state`` is advanced in place to t + h
    and ``out`` written exactly by update's call (`controller_step`); K (2, 12) and tau_t (2)
    are outputs. The derivative calls run `control_step` with ``gains_d`` (the robust term held,
    eps = inf) on ``scratch`` (a ControllerState reset to the sample's state before each) into
    ``scratch_out``. Returns a kernels.Status code."""
    for k in range(NE):
        fw.state0[k] = state.delta_d[k]
        fw.state0[NE + k] = state.delta_d_dot[k]
    # tau0: exactly update's call (it advances the controller state in place)
    st = controller_step(model, gains, state, t, q, q_dot, traj, out, work)
    if st != OK:
        return st
    xq, xqd = fw.x[:N], fw.x[N:]
    for i in range(N):
        xq[i] = q[i]
        xqd[i] = q_dot[i]
    for j in range(2 * N):
        v = fw.x[j]
        hj = EPS_CBRT * max(abs(v), x_typ[j])
        vp = v + hj
        vm = v - hj
        for sgn in range(2):
            fw.x[j] = vp if sgn == 0 else vm
            for k in range(NE):
                scratch.delta_d[k] = fw.state0[k]
                scratch.delta_d_dot[k] = fw.state0[NE + k]
            st = control_step(model, gains_d, scratch, t, xq, xqd, traj, scratch_out, work)
            if st != OK:
                return st
            tt = fw.tau_p if sgn == 0 else fw.tau_m
            tt[0] = scratch_out.tau[0]
            tt[1] = scratch_out.tau[1]
        fw.x[j] = v
        step = vp - vm
        for i in range(2):
            K[i, j] = (fw.tau_p[i] - fw.tau_m[i]) / step
    # tau_t: the clock and the trajectory move on at fixed x; with ``follow`` the desired
    # elastic trajectory delta_d, delta_d' too, at the rate the sample just advanced them
    for sgn in range(2):
        c = (dt if sgn == 0 else -dt) / gains.h if follow else 0.0
        for k in range(NE):
            scratch.delta_d[k] = fw.state0[k] + c * (state.delta_d[k] - fw.state0[k])
            scratch.delta_d_dot[k] = fw.state0[NE + k] + c * (state.delta_d_dot[k]
                                                              - fw.state0[NE + k])
        st = control_step(model, gains_d, scratch, (t + dt) if sgn == 0 else (t - dt), q, q_dot,
                          traj_p if sgn == 0 else traj_m, scratch_out, work)
        if st != OK:
            return st
        tt = fw.tau_p if sgn == 0 else fw.tau_m
        tt[0] = scratch_out.tau[0]
        tt[1] = scratch_out.tau[1]
    step = (t + dt) - (t - dt)
    for i in range(2):
        tau_t[i] = (fw.tau_p[i] - fw.tau_m[i]) / step
    return OK


class FeedbackLaw:
    """`Controller.update` with the local linearisation: ``feedback(t, q, q_dot)``.

    Shares the controller's state (delta_d, delta_d', clocks, output and work buffers): a
    sample taken with `feedback` advances it exactly as `update` would, so the two can be mixed
    sample by sample."""

    def __init__(self, ctrl, follow: bool = True, tick_period: float | None = None):
        self.ctrl = ctrl
        self.follow = bool(follow)
        c = ctrl
        self.tick_period = c.h if tick_period is None else float(tick_period)
        if not (0 < self.tick_period <= c.h):
            raise ValueError(f"tick_period: must be in (0, {c.h:g}] s (the controller's "
                             f"period), got {tick_period!r}")
        self.gains_d = c.gains._replace(eps=np.full(NE, np.inf), h=self.tick_period)
        self._scratch = controller_state()
        self._scratch_out = control_output()
        self._fw = feedback_work()
        self._tm = np.empty(6)
        self._tp = np.empty(6)
        self._K = np.empty((2, 2 * N))
        self._tau_t = np.empty(2)
        z = np.zeros(N)
        self._step = bind(feedback_step, c.model.kernel, c.gains, self.gains_d, c.state, 0.0,
                          0.0, z, z, self._tm, self._tm, self._tp, X_TYP, self.follow, c.out, c.work,
                          self._scratch, self._scratch_out, self._K, self._tau_t, self._fw)

    def feedback(self, t: float, q, q_dot):
        """One sample at time t: (tau0 (2), K (2, 12), tau_t (2), internals (20), q_d (6),
        q_dot_d (6)); tau0, internals, q_d, q_dot_d are update's. Raises ControllerError as
        update."""
        c = self.ctrl
        q = np.ascontiguousarray(q, dtype=float)
        q_dot = np.ascontiguousarray(q_dot, dtype=float)
        if q.shape != (N,) or q_dot.shape != (N,):
            raise ValueError(f"q, q_dot: expected 6 values each, got {q.shape} and {q_dot.shape}")
        traj = c.desired(t)
        tr = c.trajectory
        tr.eval_into(t - c.t_origin - T_STEP, self._tm)
        tr.eval_into(t - c.t_origin + T_STEP, self._tp)
        status = self._step(c.model.kernel, c.gains, self.gains_d, c.state,
                            float(t - c.t_start), T_STEP, q, q_dot, traj, self._tm, self._tp,
                            X_TYP, self.follow, c.out, c.work, self._scratch, self._scratch_out, self._K,
                            self._tau_t, self._fw)
        if status != OK:      # (the import only then: one per sample cost a microsecond)
            from .controller import ControllerError
            raise_for(status, ControllerError, q, "controller's model: ")
        out = c.out
        return (out.tau.copy(), self._K.copy(), self._tau_t.copy(), out.internals.copy(),
                out.q_d.copy(), out.q_dot_d.copy())

    def command(self, stamp_ns: int, t: float, q, q_dot):
        """`feedback` as a FeedbackCommand for the state stamped ``stamp_ns`` (plus internals,
        q_d, q_dot_d)."""
        tau0, K, tau_t, internals, q_d, q_dot_d = self.feedback(t, q, q_dot)
        x0 = np.concatenate([np.asarray(q, float), np.asarray(q_dot, float)])
        return FeedbackCommand(int(stamp_ns), tau0, x0, K, tau_t), internals, q_d, q_dot_d
