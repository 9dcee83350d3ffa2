"""Compiled evaluation of the model of appendix 6 (numba), the hot path of plant and controller.

The same formulas as the numpy reference in `robot.RobotModel` (tests check one against the
other), written as loops over preallocated arrays: H(q), its derivative along a velocity, C(q, q') v
from the Christoffel symbols, g(q), and a 6x6 LDL^T solve that reports a loss of positive
definiteness instead of producing NaNs. The per-sample kernels are compiled with
`jit.FAST_MATH` (fused multiply-add, reassociation; NaN and infinity kept), and those that
allocate nothing without numba's reference counting (`jit.njit_fast(refcount=False)`).

With T[k] = dH/dq_k (T[0] = 0, T[1] = -s2 A1 + c2 sum_k delta_k B_k, T[2+k] = s2 B_k) and
Hdot(w) = sum_k w_k T[k], the Christoffel form of C gives, for any vector v,

    C(q, q') v = 1/2 ( Hdot(q') v + Hdot(v) q' - [v^T T[i] q']_i ),

and in particular C q' = Hdot(q') q' - 1/2 [q'^T T[i] q']_i.

Model and data apart (as Pinocchio's Model/Data): the kernels take the model's arrays as one
named structure (`robot.KernelModel`, built once by `RobotModel`), and their buffers as a
workspace each user allocates once (`plant_work`); they return a `Status`, which `raise_for`
turns into the caller's typed error.
"""
from __future__ import annotations

import math
from enum import IntEnum
from typing import NamedTuple

import numpy as np
from flexarm_msgs_cfg.jit import njit, njit_fast
from flexarm_msgs_cfg.robot import (DEFAULT_MAX_SUBSTEP, KernelModel,  # noqa: F401 (re-exported)
                                    kernel_model)

N = 6
NE = 4


class Status(IntEnum):
    """What a compiled step returns (the one status enumeration of plant and controller)."""
    OK = 0
    NOT_PD = 1       # H(q) is not positive definite: the model is not valid there (SPEC 7)
    NONFINITE = 2    # a state or torque is not a finite number
    SINGULAR = 3     # H + h G of the sampled law is singular


# plain ints for the compiled code (numba folds module globals into constants)
OK, NOT_PD, NONFINITE, SINGULAR = (int(s) for s in Status)

_REASON = {
    Status.NOT_PD: "H(q) is not positive definite: the model is not valid at",
    Status.NONFINITE: "non-finite state after",
    Status.SINGULAR: "H + h G of the sampled law is singular at",
}


class ModelError(RuntimeError):
    """A compiled step stopped. ``status`` (a `Status`) says why, ``q`` where (may be None).

    The plant's `PlantError` and the controller's `ControllerError` derive from it."""

    def __init__(self, message: str, status: Status | None = None, q=None):
        super().__init__(message)
        self.status = status
        self.q = None if q is None else np.array(q, float)


def status_text(status: int, q=None) -> str:
    """The one wording of a kernel status (errors, logs, the simulator's stop reason)."""
    st = Status(status)
    if st == Status.OK:
        return "ok"
    where = "" if q is None else " q = " + np.array2string(np.asarray(q)[:N], precision=5,
                                                            max_line_width=10**6)
    return _REASON[st] + where


def raise_for(status: int, error: type, q=None, who: str = "") -> None:
    """Raise ``error`` (a `ModelError` subclass) for a status other than OK."""
    if status != OK:
        raise error(f"{who}{status_text(status, q)}; stopping", Status(status), q)


@njit_fast(refcount=False)
def mass_matrix(model, q, H, T1):
    """H(q) into ``H`` and dH/dtheta2 into ``T1`` (appendix 6), each of the 21 distinct entries
    evaluated once (constant loop bounds: the compiler unrolls them)."""
    A0, A1, B = model.A0, model.A1, model.B
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    d0, d1, d2, d3 = q[2], q[3], q[4], q[5]
    for i in range(N):
        for j in range(i, N):
            bq = d0 * B[0, i, j] + d1 * B[1, i, j] + d2 * B[2, i, j] + d3 * B[3, i, j]
            he = A0[i, j] + c2 * A1[i, j] + s2 * bq
            t1 = -s2 * A1[i, j] + c2 * bq
            H[i, j] = he
            H[j, i] = he
            T1[i, j] = t1
            T1[j, i] = t1


@njit_fast(refcount=False)
def h_dot(B, s2, T1, w, out):
    """Hdot(w) = sum_k w_k dH/dq_k into ``out``."""
    for i in range(N):
        for j in range(N):
            acc = w[1] * T1[i, j]
            for k in range(NE):
                acc += s2 * w[2 + k] * B[k, i, j]
            out[i, j] = acc


@njit_fast(refcount=False)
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


@njit_fast(refcount=False)
def coriolis_times(model, s2, T1, q_dot, v, out, work_m, work_v):
    """C(q, q') v into ``out`` (Christoffel symbols of the first kind)."""
    B = model.B
    h_dot(B, s2, T1, q_dot, work_m)
    for i in range(N):
        acc = 0.0
        for j in range(N):
            acc += work_m[i, j] * v[j]
        out[i] = 0.5 * acc
    h_dot(B, s2, T1, v, work_m)
    quad_T(B, s2, T1, v, q_dot, work_v)
    for i in range(N):
        acc = 0.0
        for j in range(N):
            acc += work_m[i, j] * q_dot[j]
        out[i] += 0.5 * (acc - work_v[i])


@njit_fast(refcount=False)
def coriolis_matrix(model, s2, T1, q_dot, C, work_v):
    """The full matrix C(q, q'): C = 1/2 (Hdot(q') + M - M^T) with M[:, j] = T[j] q'."""
    B = model.B
    h_dot(B, s2, T1, q_dot, C)
    for i in range(N):
        for j in range(N):
            C[i, j] *= 0.5
    # M[:, 1] = T1 q', M[:, 2+k] = s2 B_k q', M[:, 0] = 0
    for j in range(1, N):
        for i in range(N):
            acc = 0.0
            for l in range(N):
                if j == 1:
                    acc += T1[i, l] * q_dot[l]
                else:
                    acc += s2 * B[j - 2, i, l] * q_dot[l]
            work_v[i] = acc
        for i in range(N):
            C[i, j] += 0.5 * work_v[i]
            C[j, i] -= 0.5 * work_v[i]


@njit_fast(refcount=False)
def gravity(model, q, out):
    """g(q) of appendix 6 (the gradient of U_g)."""
    _gravity_sc(model.gc, q, math.sin(q[0]), math.cos(q[0]), math.sin(q[1]), math.cos(q[1]),
                out)


@njit_fast(refcount=False)
def _gravity_sc(gc, q, s1, c1, s2, c2, out):
    """g(q) from the sines and cosines of theta1 and theta2; those of theta1 + theta2 by the
    angle-addition theorem (two library calls fewer per evaluation, the plant makes 12 a
    1 kHz sample)."""
    g11, g14, g31, g41, g32, g42, g51, g61 = gc[0], gc[1], gc[2], gc[3], gc[4], gc[5], gc[6], gc[7]
    s12 = s1 * c2 + c1 * s2
    c12 = c1 * c2 - s1 * s2
    a = g31 * q[2] + g41 * q[3]
    b = g32 * q[2] + g42 * q[3] + g51 * q[4] + g61 * q[5]
    out[0] = g11 * c1 + g14 * c12 - a * s1 - b * s12
    out[1] = g14 * c12 - b * s12
    out[2] = g31 * c1 + g32 * c12
    out[3] = g41 * c1 + g42 * c12
    out[4] = g51 * c12
    out[5] = g61 * c12


# the LDL^T parts inlined into their callers (plant's accel, controller, supervisor): with n
# known there the loops unroll, and the call and its reference counting go
@njit_fast(inline="always")
def ldl_factor(A, F, n):
    """A = L D L^T for symmetric A (n x n, lower triangle of the upper-left block read): F holds
    the unit L below its diagonal, 1/D on it and L D above it (transposed). No square roots and
    one division a column (Cholesky has a root and n divisions a column).

    Returns False, leaving F undefined, when A is not positive definite (a pivot <= 0 or NaN);
    the first m columns are those of A's leading m x m block."""
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= F[j, k] * F[k, j]
        if not d > 0.0:
            return False
        r = 1.0 / d
        F[j, j] = r
        for i in range(j + 1, n):
            a = A[i, j]
            for k in range(j):
                a -= F[i, k] * F[k, j]
            F[j, i] = a
            F[i, j] = a * r
    return True


@njit_fast(inline="always")
def ldl_substitute(F, b, x, n):
    """x = A^-1 b from the factor of `ldl_factor` (its leading n x n block)."""
    for i in range(n):
        a = b[i]
        for k in range(i):
            a -= F[i, k] * x[k]
        x[i] = a
    for i in range(n):
        x[i] *= F[i, i]
    for i in range(n - 1, -1, -1):
        a = x[i]
        for k in range(i + 1, n):
            a -= F[k, i] * x[k]
        x[i] = a


@njit_fast(inline="always")
def ldl_solve(A, b, x, F, n):
    """Solve A x = b for symmetric positive definite A (n x n, lower triangle read).

    Returns False, leaving x undefined, when A is not positive definite (a pivot <= 0 or NaN)."""
    if not ldl_factor(A, F, n):
        return False
    ldl_substitute(F, b, x, n)
    return True


@njit
def energy(model, q, q_dot):
    """Total energy 1/2 q'^T H q' + 1/2 q^T K_e q + U_g."""
    H = np.empty((N, N))
    T1 = np.empty((N, N))
    mass_matrix(model, q, H, T1)
    K_e, gc = model.K_e, model.gc
    e = 0.0
    for i in range(N):
        for j in range(N):
            e += 0.5 * q_dot[i] * H[i, j] * q_dot[j]
        e += 0.5 * K_e[i] * q[i] * q[i]
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    e += (gc[0] * s1 + gc[1] * s12 + (gc[2] * q[2] + gc[3] * q[3]) * c1
          + (gc[4] * q[2] + gc[5] * q[3] + gc[6] * q[4] + gc[7] * q[5]) * c12)
    return e


# ---- the plant's hot path ----------------------------------------------------------------------


class PlantWork(NamedTuple):
    """Buffers of `plant_step` (one per user, allocated once by `plant_work`)."""
    H: np.ndarray    # (6, 6) mass matrix
    L: np.ndarray    # (6, 6) its LDL^T factor (`ldl_factor`)
    wv: np.ndarray   # (4, 6) H q' along q', right-hand side, g, quadratic terms
    k: np.ndarray    # (4, 12) RK4 stages
    yt: np.ndarray   # (12,) stage state


def plant_work() -> PlantWork:
    return PlantWork(np.empty((N, N)), np.empty((N, N)), np.empty((4, N)), np.empty((4, 2 * N)),
                     np.empty(2 * N))


# inlined into plant_step (numba IR): as a call, LLVM keeps it out of line and the RK4 stages
# pay a call and reload the model's arrays every time
@njit_fast(inline="always")
def accel(model, y, tau, q_ddot, work):
    """q'' of Gl. (2.11) at y = [q, q'] under u = [tau, 0] (the compiled twin of the reference).

    Each of the 21 distinct entries of H once (constant loop bounds, sums in registers), the
    lower triangle into work.H for the LDL^T solve. Uses work.H, work.L, work.wv. Returns False
    if H is not positive definite."""
    A0, A1, B, K_e, D = model.A0, model.A1, model.B, model.K_e, model.D
    H, wv = work.H, work.wv
    s1, c1 = math.sin(y[0]), math.cos(y[0])
    s2, c2 = math.sin(y[1]), math.cos(y[1])
    d0, d1, d2, d3 = y[2], y[3], y[4], y[5]
    v1, v2, v3, v4, v5 = y[N + 1], y[N + 2], y[N + 3], y[N + 4], y[N + 5]
    hq, rhs, grav = wv[0], wv[1], wv[2]
    for i in range(N):
        hq[i] = 0.0
    quad1 = 0.0                                # q'^T (dH/dtheta2) q'
    qb0, qb1, qb2, qb3 = 0.0, 0.0, 0.0, 0.0    # q'^T B_k q'  (times s2 below)
    for i in range(N):
        vi = y[N + i]
        for j in range(i, N):
            b0, b1, b2, b3 = B[0, i, j], B[1, i, j], B[2, i, j], B[3, i, j]
            bq = d0 * b0 + d1 * b1 + d2 * b2 + d3 * b3
            bqd = v2 * b0 + v3 * b1 + v4 * b2 + v5 * b3
            he = A0[i, j] + c2 * A1[i, j] + s2 * bq
            t1 = -s2 * A1[i, j] + c2 * bq        # dH_ij / dtheta2
            hd = v1 * t1 + s2 * bqd              # Hdot_ij along q'
            H[j, i] = he
            vj = y[N + j]
            pp = vi * vj
            hq[i] += hd * vj
            if i != j:
                hq[j] += hd * vi
                pp *= 2.0
            quad1 += t1 * pp
            qb0 += b0 * pp
            qb1 += b1 * pp
            qb2 += b2 * pp
            qb3 += b3 * pp
    _gravity_sc(model.gc, y, s1, c1, s2, c2, grav)
    # C q' = Hdot q' - 1/2 [q'^T T_i q']_i (module docstring)
    rhs[0] = tau[0] - hq[0] - K_e[0] * y[0] - D[0] * y[N] - grav[0]
    rhs[1] = tau[1] - (hq[1] - 0.5 * quad1) - K_e[1] * y[1] - D[1] * v1 - grav[1]
    rhs[2] = -(hq[2] - 0.5 * s2 * qb0) - K_e[2] * d0 - D[2] * v2 - grav[2]
    rhs[3] = -(hq[3] - 0.5 * s2 * qb1) - K_e[3] * d1 - D[3] * v3 - grav[3]
    rhs[4] = -(hq[4] - 0.5 * s2 * qb2) - K_e[4] * d2 - D[4] * v4 - grav[4]
    rhs[5] = -(hq[5] - 0.5 * s2 * qb3) - K_e[5] * d3 - D[5] * v5 - grav[5]
    return ldl_solve(H, rhs, q_ddot, work.L, N)


@njit_fast(refcount=False)
def plant_step(model, x, tau, dt, nsub, out, work):
    """Advance x = [q, q'] by ``dt`` under constant ``tau`` with ``nsub`` RK4 steps into ``out``.

    The plant's one step (`Plant.step`, the offline loop and the controller's predictor call
    it). Returns a `Status` code; on failure ``out`` holds the last good state."""
    k, yt = work.k, work.yt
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
            if not accel(model, yt, tau, k[stage, N:], work):
                return NOT_PD
        for i in range(2 * N):
            v = out[i] + h / 6.0 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
            if not math.isfinite(v):
                return NONFINITE
            yt[i] = v
        for i in range(2 * N):
            out[i] = yt[i]
    return OK
