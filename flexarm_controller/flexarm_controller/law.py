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
"""
from __future__ import annotations

import math

import numpy as np
from flexarm_msgs_cfg.jit import njit

from flexarm_msgs_cfg.kernels import (N, NE, cholesky_solve, coriolis_matrix, coriolis_times,
                                      gravity, mass_matrix)

LAWS = {"3.1": 0, "3.2": 1}
DISCRETIZATIONS = {"direct": 0, "sampled": 1}

# layout of the internals vector returned by `control_step`
I_S = slice(0, 6)            # s = q~' + Lambda q~                       (3.7)
I_QT = slice(6, 12)          # q~ = q - q_d                              (3.2)
I_F = slice(12, 16)          # f of (3.56) (zero for law 3.1)
I_DDD = slice(16, 20)        # delta_d''                                 (3.24)/(3.57)
N_INTERNALS = 20

STATUS_OK, STATUS_NOT_PD = 0, 1


WORK_SHAPE = (9, 6, 6)   # the work buffer `control_step` takes (no allocation per sample)


@njit
def control_step(A0, A1, B, gc, K_e, D, K_p, Lam, D_Delta, eps, beta, law, sampled, h,
                 t, q, qd, traj, delta_d, ddelta_d, tau, internals, w):
    """One controller sample: torque (3.23) and delta_d'' from (3.24) or (3.57).

    traj = [theta_d (2), theta_d' (2), theta_d'' (2)] at t. delta_d, ddelta_d are the controller
    state at t; they are advanced in place to t + h. ``w`` is a WORK_SHAPE work buffer.
    Returns STATUS_NOT_PD if H(q) (or H + h G) is not positive definite (a limit of the model).
    """
    Hm, T1, Cm, L, M, Ht = w[0], w[1], w[2], w[3], w[4], w[5]
    qt, qtd, qrd, s, nvec, wv = w[6, 0], w[6, 1], w[6, 2], w[6, 3], w[6, 4], w[6, 5]
    Wv, grav, tmp, qrdd, Cv, tmp2 = w[7, 0], w[7, 1], w[7, 2], w[7, 3], w[7, 4], w[7, 5]
    rhs, f, ddr = w[8, 0, :NE], w[8, 1, :NE], w[8, 2, :NE]
    # errors (3.2)-(3.7); q_d = [theta_d, delta_d]
    for i in range(N):
        if i < 2:
            qdes, qdes_d = traj[i], traj[2 + i]
        else:
            qdes, qdes_d = delta_d[i - 2], ddelta_d[i - 2]
        qt[i] = q[i] - qdes
        qtd[i] = qd[i] - qdes_d
        qrd[i] = qdes_d - Lam[i] * qt[i]
        s[i] = qtd[i] + Lam[i] * qt[i]
    mass_matrix(A0, A1, B, q, Hm, T1)
    # the model is valid only where H is positive definite (SPEC 7): a limit, not a command
    if not cholesky_solve(Hm, qt, tmp, L, N):
        return STATUS_NOT_PD
    s2 = math.sin(q[1])
    gravity(gc, q, grav)
    # law 3.2 adds D_Delta delta_d' + f to the elastic rows (3.57); it is part of the feedback,
    # so `sampled` filters it with w (else it excites the stiff mode by O(h) each sample)
    for k in range(NE):
        f[k] = 0.0
        if law == 1:
            # (3.56): f = -delta_d' d (delta_d' s_delta) / (|delta_d' s_delta| + eps e^(-beta t))
            p = ddelta_d[k] * s[2 + k]
            f[k] = -ddelta_d[k] * D_Delta[k] * p / (abs(p) + eps[k] * math.exp(-beta[k] * t))
    if sampled:
        # n = C q' + K_e q + D q' + g ;  w = -(C + D + K_p) s - K_e q~ (+ D_Delta delta_d' + f)
        coriolis_matrix(B, s2, T1, qd, Cm, tmp)
        for i in range(N):
            cq = 0.0
            cs = 0.0
            for j in range(N):
                cq += Cm[i, j] * qd[j]
                cs += Cm[i, j] * s[j]
            nvec[i] = cq + K_e[i] * q[i] + D[i] * qd[i] + grav[i]
            wv[i] = -cs - (D[i] + K_p[i]) * s[i] - K_e[i] * qt[i]
        if law == 1:
            for k in range(NE):
                wv[2 + k] += D_Delta[k] * ddelta_d[k] + f[k]
        # W = H (H + h G)^-1 w with G = C + D + K_p (not symmetric: pivoted elimination)
        for i in range(N):
            for j in range(N):
                Ht[i, j] = Hm[i, j] + h * Cm[i, j]
            Ht[i, i] += h * (D[i] + K_p[i])
        if not _solve_general(Ht, wv, tmp, M):
            return STATUS_NOT_PD
        for i in range(N):
            acc = 0.0
            for j in range(N):
                acc += Hm[i, j] * tmp[j]
            Wv[i] = acc
    else:
        # direct: n + w = C q_r' + D q_r' + K_e q_d + g - K_p s (+ D_Delta delta_d' + f), as (3.8)
        coriolis_times(B, s2, T1, qd, qrd, Cv, M, tmp2)
        for i in range(N):
            nvec[i] = (Cv[i] + D[i] * qrd[i] + K_e[i] * (q[i] - qt[i]) + grav[i]
                       - K_p[i] * s[i])
            Wv[i] = 0.0
        if law == 1:
            for k in range(NE):
                nvec[2 + k] += D_Delta[k] * ddelta_d[k] + f[k]
    # theta_r'' = theta_d'' - Lambda_theta theta~'
    for i in range(2):
        qrdd[i] = traj[4 + i] - Lam[i] * qtd[i]
    # elastic rows: H_dd delta_r'' = -[n_d + H_dt theta_r'' + W_d]
    for k in range(NE):
        i = 2 + k
        rhs[k] = nvec[i] + Wv[i] + Hm[i, 0] * qrdd[0] + Hm[i, 1] * qrdd[1]
    for a in range(NE):
        for b in range(NE):
            Ht[a, b] = Hm[2 + a, 2 + b]
    if not cholesky_solve(Ht, rhs, ddr, L, NE):
        return STATUS_NOT_PD
    for k in range(NE):
        ddr[k] = -ddr[k]                       # delta_r''
        qrdd[2 + k] = ddr[k]
    # torque (3.23): rigid rows of n + H q_r'' + W
    for i in range(2):
        acc = nvec[i] + Wv[i]
        for j in range(N):
            acc += Hm[i, j] * qrdd[j]
        tau[i] = acc
    for i in range(N):
        internals[i] = s[i]
        internals[6 + i] = qt[i]
    for k in range(NE):
        dd = ddr[k] + Lam[2 + k] * qtd[2 + k]  # delta_d'' = delta_r'' + Lambda_d delta~'
        internals[12 + k] = f[k]
        internals[16 + k] = dd
        ddelta_d[k] += h * dd                   # semi-implicit Euler
        delta_d[k] += h * ddelta_d[k]
    return STATUS_OK


@njit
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
