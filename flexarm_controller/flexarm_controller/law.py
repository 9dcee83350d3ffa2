"""The control laws of Arteaga Pérez (1996), section 3, as discrete-time controllers.

Law "3.1" (Satz 3.1): torque Gl. (3.23), desired elastic trajectory Gl. (3.24) (corrected: the
first term is Lambda_d (delta' - delta_d'), SPEC section 6), delta_d(0) = delta_d'(0) = 0 (3.25).
Law "3.2" (Satz 3.2): the same torque, delta_d from Gl. (3.57) with the robust term f of (3.56).

Both are written through the report's full-vector form (3.8),

    u = n + H q_r'' + w,   n = C q' + K_e q + D q' + g,   w = -(C + D + K_p) s - K_e q~,

whose elastic rows (u_delta = 0, plus D_Delta delta_d' + f for law 3.2) are solved for delta_d''
and whose rigid rows are the torque (3.23). Two discretizations of the sample period h:

``direct``   the report's continuous law evaluated once per sample (w as is). With the report's
             gains it is stable only for h below ~0.14 ms (SPEC section 7).
``sampled``  w replaced by H (H + h G)^-1 w, G = C + D + K_p (for law 3.2, w includes the
             elastic rows' D_Delta delta_d' + f): the feedback is treated implicitly
             over the sample (backward Euler of H s' = -G s), so the stiff closed-loop mode
             (~ -1.48e4 1/s) is damped instead of amplified at 1 kHz; it tends to ``direct`` as
             h -> 0.

delta_d and delta_d' are the controller's state, advanced by semi-implicit Euler
(delta_d' += h delta_d'', then delta_d += h delta_d').

The compiled step takes named structures: the model's arrays (`robot.KernelModel`), the gains
(`Gains`, built once by `make_gains`), the state (`ControllerState`), the outputs
(`ControlOutput`) and a workspace (`ControllerWork`). `controller_step` is the one sample that
`Controller.update` and the offline loop both call.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from flexarm_msgs_cfg.jit import njit_fast

from flexarm_msgs_cfg.kernels import (N, NE, NOT_PD, OK, SINGULAR, coriolis_matrix,
                                      coriolis_times, gravity, ldl_factor, ldl_substitute,
                                      mass_matrix)

LAWS = {"3.1": 0, "3.2": 1}
DISCRETIZATIONS = {"direct": 0, "sampled": 1}

# layout of the internals vector of `ControlOutput`
I_S = slice(0, 6)            # s = q~' + Lambda q~                       (3.7)
I_QT = slice(6, 12)          # q~ = q - q_d                              (3.2)
I_F = slice(12, 16)          # f of (3.56) (zero for law 3.1)
I_DDD = slice(16, 20)        # delta_d''                                 (3.24)/(3.57)
N_INTERNALS = 20


class Gains(NamedTuple):
    """The law's constants (built once from a ControllerConfig by `make_gains`)."""
    K_p: np.ndarray       # (6,) diagonal of K_p                           (3.8)
    Lambda: np.ndarray    # (6,) diagonal of Lambda                        (3.7)
    D_Delta: np.ndarray   # (4,) D_Delta of (3.56)-(3.57)
    eps: np.ndarray       # (4,) epsilon of (3.56)
    beta: np.ndarray      # (4,) beta of (3.56), 1/s
    law: int              # LAWS["3.1"] or LAWS["3.2"]
    sampled: int          # 1: the `sampled` discretization, 0: `direct`
    h: float              # sample period, s
    n_int: int            # substeps of delta_d, delta_d' per sample (h / n_int <= DELTA_D_STEP)


# Longest step of the semi-implicit Euler integration of delta_d (3.24)/(3.57). Its fastest
# mode is the elastic one of H_dd^-1 K (about 34 Hz): the integration is stable only for
# omega h < 2, i.e. h < 9.4 ms, and a 100 Hz controller (h = 10 ms, omega h = 2.14) ran away
# with either command kind. Above this step a sample integrates delta_d in equal substeps with
# the sample's measurement held (the torque is computed once, at the sample); at 200 Hz and
# faster there is one substep, the report's scheme, bit for bit.
DELTA_D_STEP = 5e-3


def make_gains(config, model) -> Gains:
    """Gains of a `scenario.ControllerConfig` for the controller's model."""
    f = lambda v: np.ascontiguousarray(v, dtype=float)   # noqa: E731
    h = float(config.period)
    return Gains(f(config.K_p), f(config.Lambda), f(config.D_Delta_for(model)), f(config.eps),
                 f(config.beta), LAWS[config.law], DISCRETIZATIONS[config.discretization], h,
                 max(1, math.ceil(h / DELTA_D_STEP - 1e-9)))


class ControllerState(NamedTuple):
    """delta_d and delta_d' (Gl. 3.25: zero at the start), advanced in place by each sample."""
    delta_d: np.ndarray       # (4,)
    delta_d_dot: np.ndarray   # (4,)


def controller_state() -> ControllerState:
    return ControllerState(np.zeros(NE), np.zeros(NE))


class ControlOutput(NamedTuple):
    """What one sample writes: the torque, the internals and the desired state it used."""
    tau: np.ndarray         # (2,) N m                                      (3.23)
    internals: np.ndarray   # (20,) see I_S, I_QT, I_F, I_DDD
    q_d: np.ndarray         # (6,) [theta_d, delta_d] at t
    q_dot_d: np.ndarray     # (6,) [theta_d', delta_d'] at t


def control_output() -> ControlOutput:
    return ControlOutput(np.empty(2), np.empty(N_INTERNALS), np.empty(N), np.empty(N))


class ControllerWork(NamedTuple):
    """Buffers of `control_step` (one per user; no allocation per sample)."""
    m: np.ndarray    # (6, 6, 6): H, dH/dtheta2, C, LDL^T factor, elimination, H + h G
    v: np.ndarray    # (12, 6) vectors
    e: np.ndarray    # (3, 4) elastic-row vectors
    sub: ControlOutput   # what the delta_d substeps after the first write (discarded)


def controller_work() -> ControllerWork:
    return ControllerWork(np.empty((6, N, N)), np.empty((12, N)), np.empty((3, NE)),
                          control_output())


@njit_fast(refcount=False)
def controller_step(model, gains, state, t, q, q_dot, traj, out, work):
    """One controller sample, as `Controller.update` and the offline loop run it.

    traj = [theta_d (2), theta_d' (2), theta_d'' (2)] at t; ``t`` counts from the controller's
    (re)start (the e^(-beta t) of (3.56)). Writes out.q_d, out.q_dot_d (the desired state at t,
    before the state advances), then `control_step`. Returns a kernels.Status code."""
    for i in range(2):
        out.q_d[i] = traj[i]
        out.q_dot_d[i] = traj[2 + i]
    for k in range(NE):
        out.q_d[2 + k] = state.delta_d[k]
        out.q_dot_d[2 + k] = state.delta_d_dot[k]
    st = control_step(model, gains, state, t, q, q_dot, traj, out, work)
    # the remaining delta_d substeps of a long sample, the measurement and theta_d held
    h_int = gains.h / gains.n_int
    for j in range(1, gains.n_int):
        if st != OK:
            break
        st = control_step(model, gains, state, t + j * h_int, q, q_dot, traj, work.sub, work)
    return st


@njit_fast(refcount=False)
def control_step(model, gains, state, t, q, q_dot, traj, out, work):
    """The law: torque (3.23) and delta_d'' from (3.24) or (3.57) into out.tau, out.internals.

    state (delta_d, delta_d' at t) is advanced in place to t + h. Returns NOT_PD if H(q) is
    not positive definite (a limit of the model), SINGULAR if H + h G is singular."""
    K_e, D = model.K_e, model.D
    K_p, Lam, D_Delta, eps, beta = gains.K_p, gains.Lambda, gains.D_Delta, gains.eps, gains.beta
    law, sampled, h = gains.law, gains.sampled, gains.h
    delta_d, delta_d_dot = state.delta_d, state.delta_d_dot
    tau, internals = out.tau, out.internals
    wm, wv6, we = work.m, work.v, work.e
    Hm, T1, Cm, L, M, Ht = wm[0], wm[1], wm[2], wm[3], wm[4], wm[5]
    qt, qt_dot, qr_dot, s, nvec, wv = wv6[0], wv6[1], wv6[2], wv6[3], wv6[4], wv6[5]
    Wv, grav, tmp, qr_ddot, Cv, tmp2 = wv6[6], wv6[7], wv6[8], wv6[9], wv6[10], wv6[11]
    rhs, f, ddr = we[0], we[1], we[2]
    # errors (3.2)-(3.7); q_d = [theta_d, delta_d]
    for i in range(N):
        if i < 2:
            qdes, qdes_dot = traj[i], traj[2 + i]
        else:
            qdes, qdes_dot = delta_d[i - 2], delta_d_dot[i - 2]
        qt[i] = q[i] - qdes
        qt_dot[i] = q_dot[i] - qdes_dot
        qr_dot[i] = qdes_dot - Lam[i] * qt[i]
        s[i] = qt_dot[i] + Lam[i] * qt[i]
    mass_matrix(model, q, Hm, T1)
    # the model is valid only where H is positive definite (SPEC 7): a limit, not a command.
    # One factorization for that test and the solve with H_dd below: H with the elastic
    # coordinates first, so the factor's leading 4 x 4 block is H_dd's.
    for a in range(N):
        for b in range(a + 1):
            Ht[a, b] = Hm[(a + 2) % N, (b + 2) % N]
    if not ldl_factor(Ht, L, N):
        return NOT_PD
    s2 = math.sin(q[1])
    gravity(model, q, grav)
    # law 3.2 adds D_Delta delta_d' + f to the elastic rows (3.57); it is part of the feedback,
    # so `sampled` filters it with w (else it excites the stiff mode by O(h) each sample)
    for k in range(NE):
        f[k] = 0.0
        if law == 1:
            # (3.56): f = -delta_d' d (delta_d' s_delta) / (|delta_d' s_delta| + eps e^(-beta t))
            p = delta_d_dot[k] * s[2 + k]
            f[k] = -delta_d_dot[k] * D_Delta[k] * p / (abs(p) + eps[k] * math.exp(-beta[k] * t))
    if sampled:
        # n = C q' + K_e q + D q' + g ;  w = -(C + D + K_p) s - K_e q~ (+ D_Delta delta_d' + f)
        coriolis_matrix(model, s2, T1, q_dot, Cm, tmp)
        for i in range(N):
            cq = 0.0
            cs = 0.0
            for j in range(N):
                cq += Cm[i, j] * q_dot[j]
                cs += Cm[i, j] * s[j]
            nvec[i] = cq + K_e[i] * q[i] + D[i] * q_dot[i] + grav[i]
            wv[i] = -cs - (D[i] + K_p[i]) * s[i] - K_e[i] * qt[i]
        if law == 1:
            for k in range(NE):
                wv[2 + k] += D_Delta[k] * delta_d_dot[k] + f[k]
        # W = H (H + h G)^-1 w with G = C + D + K_p (not symmetric: pivoted elimination)
        for i in range(N):
            for j in range(N):
                Ht[i, j] = Hm[i, j] + h * Cm[i, j]
            Ht[i, i] += h * (D[i] + K_p[i])
        if not _solve_general(Ht, wv, tmp, M):
            return SINGULAR
        for i in range(N):
            acc = 0.0
            for j in range(N):
                acc += Hm[i, j] * tmp[j]
            Wv[i] = acc
    else:
        # direct: n + w = C q_r' + D q_r' + K_e q_d + g - K_p s (+ D_Delta delta_d' + f), as (3.8)
        coriolis_times(model, s2, T1, q_dot, qr_dot, Cv, M, tmp2)
        for i in range(N):
            nvec[i] = (Cv[i] + D[i] * qr_dot[i] + K_e[i] * (q[i] - qt[i]) + grav[i]
                       - K_p[i] * s[i])
            Wv[i] = 0.0
        if law == 1:
            for k in range(NE):
                nvec[2 + k] += D_Delta[k] * delta_d_dot[k] + f[k]
    # theta_r'' = theta_d'' - Lambda_theta theta~'
    for i in range(2):
        qr_ddot[i] = traj[4 + i] - Lam[i] * qt_dot[i]
    # elastic rows: H_dd delta_r'' = -[n_d + H_dt theta_r'' + W_d]
    for k in range(NE):
        i = 2 + k
        rhs[k] = nvec[i] + Wv[i] + Hm[i, 0] * qr_ddot[0] + Hm[i, 1] * qr_ddot[1]
    ldl_substitute(L, rhs, ddr, NE)            # H_dd^-1 rhs (H_dd's factor: see above)
    for k in range(NE):
        ddr[k] = -ddr[k]                       # delta_r''
        qr_ddot[2 + k] = ddr[k]
    # torque (3.23): rigid rows of n + H q_r'' + W
    for i in range(2):
        acc = nvec[i] + Wv[i]
        for j in range(N):
            acc += Hm[i, j] * qr_ddot[j]
        tau[i] = acc
    for i in range(N):
        internals[i] = s[i]
        internals[6 + i] = qt[i]
    h_int = h / gains.n_int                     # = h (exactly) with one substep
    for k in range(NE):
        dd = ddr[k] + Lam[2 + k] * qt_dot[2 + k]  # delta_d'' = delta_r'' + Lambda_d delta~'
        internals[12 + k] = f[k]
        internals[16 + k] = dd
        delta_d_dot[k] += h_int * dd               # semi-implicit Euler
        delta_d[k] += h_int * delta_d_dot[k]
    return OK


@njit_fast(refcount=False)
def _solve_general(A, b, x, work):
    """Solve A x = b (6x6) by Gaussian elimination with partial pivoting; False if singular."""
    for i in range(N):
        for j in range(N):
            work[i, j] = A[i, j]
        x[i] = b[i]
    for c in range(N):
        p = c
        big = abs(work[c, c])
        for r in range(c + 1, N):
            if abs(work[r, c]) > big:
                big, p = abs(work[r, c]), r
        if not big > 0.0:
            return False
        if p != c:
            for j in range(N):
                work[c, j], work[p, j] = work[p, j], work[c, j]
            x[c], x[p] = x[p], x[c]
        for r in range(c + 1, N):
            m = work[r, c] / work[c, c]
            for j in range(c, N):
                work[r, j] -= m * work[c, j]
            x[r] -= m * x[c]
    for r in range(N - 1, -1, -1):
        a = x[r]
        for j in range(r + 1, N):
            a -= work[r, j] * x[j]
        x[r] = a / work[r, r]
    return True
