"""Compiled evaluation of the model of appendix 6 (numba), the hot path of plant and controller.

The same formulas as the numpy reference in `robot.RobotModel` (tests check one against the
other), written as loops over preallocated arrays: H(q), its derivative along a velocity, C(q, q') v
from the Christoffel symbols, g(q), and a 6x6 Cholesky solve that reports a loss of positive
definiteness instead of producing NaNs.

With T[k] = dH/dq_k (T[0] = 0, T[1] = -s2 A1 + c2 sum_k delta_k B_k, T[2+k] = s2 B_k) and
Hdot(w) = sum_k w_k T[k], the Christoffel form of C gives, for any vector v,

    C(q, q') v = 1/2 ( Hdot(q') v + Hdot(v) q' - [v^T T[i] q']_i ),

and in particular C q' = Hdot(q') q' - 1/2 [q'^T T[i] q']_i.
"""
from __future__ import annotations

import math

import numpy as np
from flexarm_msgs_cfg.jit import njit

N = 6
NE = 4


@njit
def mass_matrix(A0, A1, B, q, H, T1):
    """H(q) into ``H`` and dH/dtheta2 into ``T1`` (appendix 6)."""
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    for i in range(N):
        for j in range(N):
            bq = 0.0
            for k in range(NE):
                bq += q[2 + k] * B[k, i, j]
            H[i, j] = A0[i, j] + c2 * A1[i, j] + s2 * bq
            T1[i, j] = -s2 * A1[i, j] + c2 * bq


@njit
def h_dot(B, s2, T1, w, out):
    """Hdot(w) = sum_k w_k dH/dq_k into ``out``."""
    for i in range(N):
        for j in range(N):
            acc = w[1] * T1[i, j]
            for k in range(NE):
                acc += s2 * w[2 + k] * B[k, i, j]
            out[i, j] = acc


@njit
def quad_T(B, s2, T1, v, w, out):
    """out_i = v^T (dH/dq_i) w."""
    out[0] = 0.0
    a = 0.0
    for i in range(N):
        for j in range(N):
            a += v[i] * T1[i, j] * w[j]
    out[1] = a
    for k in range(NE):
        a = 0.0
        for i in range(N):
            for j in range(N):
                a += v[i] * B[k, i, j] * w[j]
        out[2 + k] = s2 * a


@njit
def coriolis_times(B, s2, T1, qd, v, out, work_m, work_v):
    """C(q, q') v into ``out`` (Christoffel symbols of the first kind)."""
    h_dot(B, s2, T1, qd, work_m)
    for i in range(N):
        acc = 0.0
        for j in range(N):
            acc += work_m[i, j] * v[j]
        out[i] = 0.5 * acc
    h_dot(B, s2, T1, v, work_m)
    quad_T(B, s2, T1, v, qd, work_v)
    for i in range(N):
        acc = 0.0
        for j in range(N):
            acc += work_m[i, j] * qd[j]
        out[i] += 0.5 * (acc - work_v[i])


@njit
def coriolis_matrix(B, s2, T1, qd, C, work_v):
    """The full matrix C(q, q'): C = 1/2 (Hdot(q') + M - M^T) with M[:, j] = T[j] q'."""
    h_dot(B, s2, T1, qd, C)
    for i in range(N):
        for j in range(N):
            C[i, j] *= 0.5
    # M[:, 1] = T1 q', M[:, 2+k] = s2 B_k q', M[:, 0] = 0
    for j in range(1, N):
        for i in range(N):
            acc = 0.0
            for l in range(N):
                if j == 1:
                    acc += T1[i, l] * qd[l]
                else:
                    acc += s2 * B[j - 2, i, l] * qd[l]
            work_v[i] = acc
        for i in range(N):
            C[i, j] += 0.5 * work_v[i]
            C[j, i] -= 0.5 * work_v[i]


@njit
def gravity(gc, q, out):
    """g(q) of appendix 6 (the gradient of U_g)."""
    g11, g14, g31, g41, g32, g42, g51, g61 = gc[0], gc[1], gc[2], gc[3], gc[4], gc[5], gc[6], gc[7]
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    a = g31 * q[2] + g41 * q[3]
    b = g32 * q[2] + g42 * q[3] + g51 * q[4] + g61 * q[5]
    out[0] = g11 * c1 + g14 * c12 - a * s1 - b * s12
    out[1] = g14 * c12 - b * s12
    out[2] = g31 * c1 + g32 * c12
    out[3] = g41 * c1 + g42 * c12
    out[4] = g51 * c12
    out[5] = g61 * c12


@njit
def cholesky_solve(A, b, x, L, n):
    """Solve A x = b for symmetric positive definite A (n x n, upper-left block used).

    Returns False, leaving x undefined, when A is not positive definite (a pivot <= 0 or NaN)."""
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            a = A[i, j]
            for k in range(j):
                a -= L[i, k] * L[j, k]
            L[i, j] = a / L[j, j]
    for i in range(n):
        a = b[i]
        for k in range(i):
            a -= L[i, k] * x[k]
        x[i] = a / L[i, i]
    for i in range(n - 1, -1, -1):
        a = x[i]
        for k in range(i + 1, n):
            a -= L[k, i] * x[k]
        x[i] = a / L[i, i]
    return True


@njit
def energy(A0, A1, B, gc, K_e, q, qd):
    """Total energy 1/2 q'^T H q' + 1/2 q^T K_e q + U_g."""
    H = np.empty((N, N))
    T1 = np.empty((N, N))
    mass_matrix(A0, A1, B, q, H, T1)
    e = 0.0
    for i in range(N):
        for j in range(N):
            e += 0.5 * qd[i] * H[i, j] * qd[j]
        e += 0.5 * K_e[i] * q[i] * q[i]
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    e += (gc[0] * s1 + gc[1] * s12 + (gc[2] * q[2] + gc[3] * q[3]) * c1
          + (gc[4] * q[2] + gc[5] * q[3] + gc[6] * q[4] + gc[7] * q[5]) * c12)
    return e


# ---- packed form for the plant's hot path ---------------------------------------------------
# H is symmetric and B_k is sparse: the 21 upper-triangular entries e = (i, j) are evaluated once
# each, as H_e = a0_e + c2 a1_e + s2 sum_k delta_k Bp[e, k].

def pack(A0, A1, B):
    """(ei, ej, a0, a1, Bp): the upper triangle of H's constant parts, Bp of shape (21, 4)."""
    ei, ej = np.triu_indices(N)
    Bp = np.ascontiguousarray(B[:, ei, ej].T)
    return (ei.astype(np.int64), ej.astype(np.int64), np.ascontiguousarray(A0[ei, ej]),
            np.ascontiguousarray(A1[ei, ej]), Bp)


@njit
def accel_packed(ei, ej, a0, a1, Bp, gc, K_e, D, y, tau, qdd, H, L, wv):
    """q'' of Gl. (2.11) at y = [q, q'] under u = [tau, 0]: the packed twin of the reference.

    H, L are (6, 6) and wv (4, 6) work buffers. Returns False if H is not positive definite."""
    s2, c2 = math.sin(y[1]), math.cos(y[1])
    hq, rhs, grav, quad = wv[0], wv[1], wv[2], wv[3]
    for i in range(N):
        hq[i] = 0.0
        quad[i] = 0.0
    for e in range(ei.shape[0]):
        i, j = ei[e], ej[e]
        bq = 0.0
        bqd = 0.0
        for k in range(NE):
            bq += y[2 + k] * Bp[e, k]
            bqd += y[N + 2 + k] * Bp[e, k]
        he = a0[e] + c2 * a1[e] + s2 * bq
        t1 = -s2 * a1[e] + c2 * bq            # dH_e / dtheta2
        hd = y[N + 1] * t1 + s2 * bqd          # Hdot_e along q'
        H[i, j] = he
        H[j, i] = he
        pp = y[N + i] * y[N + j]
        hq[i] += hd * y[N + j]
        if i != j:
            hq[j] += hd * y[N + i]
            pp *= 2.0
        quad[1] += t1 * pp                     # q'^T (dH/dtheta2) q'
        for k in range(NE):
            quad[2 + k] += Bp[e, k] * pp       # q'^T B_k q'  (times s2 below)
    gravity(gc, y, grav)
    for i in range(N):
        qi = 0.5 * quad[i] if i < 2 else 0.5 * s2 * quad[i]
        u = tau[i] if i < 2 else 0.0
        rhs[i] = u - (hq[i] - qi) - K_e[i] * y[i] - D[i] * y[N + i] - grav[i]
    return cholesky_solve(H, rhs, qdd, L, N)


# ---------------------------------------------------------------------------- RK4
STATUS_OK, STATUS_NOT_PD, STATUS_NONFINITE = 0, 1, 2


def rk4_work():
    """The work buffers of `rk4_hold` (allocated once per caller, not per step)."""
    return (np.empty((N, N)), np.empty((N, N)), np.empty((4, N)), np.empty((4, 2 * N)),
            np.empty(2 * N))


@njit
def rk4_hold(ei, ej, a0, a1, Bp, gc, K_e, D, x, tau, dt, nsub, out, H, L, wv, k, yt):
    """Advance x = [q, q'] by ``dt`` under constant ``tau`` with ``nsub`` RK4 steps into ``out``.

    H, L, wv, k, yt are work buffers (`rk4_work`). Returns a STATUS_* code; on failure ``out``
    holds the last good state."""
    h = dt / nsub
    for i in range(2 * N):
        out[i] = x[i]
    for _ in range(nsub):
        for stage in range(4):
            c = 0.0 if stage == 0 else (0.5 * h if stage < 3 else h)
            for i in range(2 * N):
                yt[i] = out[i] + c * k[stage - 1, i] if stage > 0 else out[i]
            for i in range(N):
                k[stage, i] = yt[N + i]
            if not accel_packed(ei, ej, a0, a1, Bp, gc, K_e, D, yt, tau, k[stage, N:], H, L, wv):
                return STATUS_NOT_PD
        for i in range(2 * N):
            v = out[i] + h / 6.0 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
            if not math.isfinite(v):
                return STATUS_NONFINITE
            yt[i] = v
        for i in range(2 * N):
            out[i] = yt[i]
    return STATUS_OK
