"""State estimator (issue 9): an extended Kalman filter on the 12-state model of Gl. (2.11),
driven by the applied torque, for sensors of different rates and delays. ROS-free.

    x = [q, q'],  x' = f(x, tau) = [q', H(q)^-1 (u - C(q, q') q' - K_e q - D q' - g(q))]

Prediction over an interval dt with tau held (as the driver holds it): the mean by RK4 (the
kernel the plant and the controller's predictor use, substeps <= PREDICT_SUBSTEP), the
covariance by Phi P Phi^T + Q with Phi = exp(A dt) (4th-order Taylor series; |A dt| <= 0.25 at
1 kHz on this arm), A = df/dx by forward differences of the compiled acceleration at the start of
the interval, and Q from white accelerations of spectral densities (joint_accel_noise,
modal_accel_noise). Measurements are the linear channels of `sensor_config` (y = c . x + offset),
applied one scalar at a time.

Late data as robot_localization handles it: the filter keeps a short history (the prior state,
covariance and held torque at each of its samples, and every measurement by stamp). A
measurement stamped before the newest sample rewinds the filter to the last sample at or before
its stamp, and the filter re-runs from there to the present, applying every stored measurement at
its own time (between two samples: predict to the stamp, update, predict on). So a measurement
that arrives late gives the estimate it would have given on time, up to the later arrival.

Observability (`check_observable`): on the linearisation at a given state, the PBH rank test
(every eigenvector of A seen by some channel), then the filter's own steady-state accuracy (the
discrete algebraic Riccati equation at the sample rate, each channel's variance scaled by how
much slower than the filter it samples): a set that does not determine every delta_ij to
``max_delta_std`` is refused. The controller package never imports the plant: this module uses
only the robot model and the sensor file of flexarm_msgs_cfg.
"""
from __future__ import annotations

import heapq
import math

import numpy as np

from flexarm_msgs_cfg.jit import njit
from flexarm_msgs_cfg.kernels import accel, plant_step, plant_work
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import N, RobotModel
from flexarm_msgs_cfg.sensor_config import SensorConfig

NX = 2 * N
NB = 4                          # augmented states: the biases of the tip gyros and the tip
                                # deflection sensors of links 1, 2 (random walks)
NA = NX + NB
PREDICT_SUBSTEP = 2.5e-4        # s: RK4 substep of the mean (omega h = 0.06 on the 39 Hz mode)
STATUS_OK, STATUS_MODEL, STATUS_LOST = 0, 1, 2
# counters (`Estimator.counters`)
C_ACCEPTED, C_LATE, C_DROPPED_OLD, C_DROPPED_FUTURE, C_REWINDS = range(5)
_COUNTER_NAMES = ("accepted", "late", "dropped_old", "dropped_future", "rewinds")


class EstimatorError(RuntimeError):
    """The estimator cannot continue (model failure or a non-finite state)."""


# ---------------------------------------------------------------------------- compiled core
@njit
def _matmul(A, B, out):
    n, m, p = A.shape[0], A.shape[1], B.shape[1]
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for k in range(m):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc


@njit
def _predict(km, qa, x, P, tau, dt, xo, Po, W, pw):
    """Mean (RK4) and covariance (Phi P Phi^T + Q) over dt with tau held; in place into xo, Po.

    km: the model's KernelModel; W: (6, 16, 16) work; pw: the plant kernels' PlantWork.
    Returns a kernel status."""
    A, Phi, T, M = W[0, :NX, :NX], W[1, :NX, :NX], W[2, :NX, :NX], W[3]
    acc0, acc1, xp = W[4, 0, :N], W[4, 1, :N], W[4, 2, :NX]
    if not accel(km, x, tau, acc0, pw):
        return 1
    for i in range(NX):
        for j in range(NX):
            A[i, j] = 0.0
    for i in range(N):
        A[i, N + i] = 1.0
    for j in range(NX):
        for i in range(NX):
            xp[i] = x[i]
        e = 1e-6 * (1.0 + abs(x[j]))
        xp[j] += e
        if not accel(km, xp, tau, acc1, pw):
            return 1
        for i in range(N):
            A[N + i, j] = (acc1[i] - acc0[i]) / e
    # Phi = I + A dt + (A dt)^2 / 2 + (A dt)^3 / 6 + (A dt)^4 / 24 (Horner form); the biases
    # do not enter the dynamics, so the full transition is blockdiag(Phi, I)
    Mx = M[:NX, :NX]
    for i in range(NX):
        for j in range(NX):
            A[i, j] *= dt
            T[i, j] = A[i, j] / 4.0
        T[i, i] += 1.0
    for order in (3.0, 2.0, 1.0):
        _matmul(A, T, Mx)
        for i in range(NX):
            for j in range(NX):
                T[i, j] = Mx[i, j] / order
            T[i, i] += 1.0
    for i in range(NX):
        for j in range(NX):
            Phi[i, j] = T[i, j]
    # P <- blockdiag(Phi, I) P blockdiag(Phi, I)^T + Q
    _matmul(Phi, P[:NX, :], M[:NX, :])          # M = Phi [Pxx Pxb]
    for i in range(NX):
        for j in range(i, NX):
            acc = 0.0
            for k in range(NX):
                acc += M[i, k] * Phi[j, k]
            Po[i, j] = acc
            Po[j, i] = acc
        for j in range(NX, NA):
            Po[i, j] = M[i, j]
            Po[j, i] = M[i, j]
    for i in range(NX, NA):
        for j in range(NX, NA):
            Po[i, j] = P[i, j]
    for i in range(N):
        s = qa[i]
        Po[i, i] += s * dt * dt * dt / 3.0
        Po[i, N + i] += s * dt * dt / 2.0
        Po[N + i, i] += s * dt * dt / 2.0
        Po[N + i, N + i] += s * dt
    for i in range(NB):
        Po[NX + i, NX + i] += qa[N + i] * dt
    nsub = max(1, int(math.ceil(dt / PREDICT_SUBSTEP - 1e-9)))
    st = plant_step(km, x[:NX], tau, dt, nsub, xo[:NX], pw)
    for i in range(NX, NA):
        xo[i] = x[i]
    return st


@njit
def _update(x, P, c, y, r, pc):
    """Scalar measurement y = c . x + noise (variance r): Kalman update in place."""
    s = r
    z = y
    for i in range(NA):
        acc = 0.0
        for k in range(NA):
            acc += P[i, k] * c[k]
        pc[i] = acc
        z -= c[i] * x[i]
    for i in range(NA):
        s += c[i] * pc[i]
    if not s > 0.0:
        return False
    for i in range(NA):
        x[i] += pc[i] * z / s
    for i in range(NA):
        for j in range(i, NA):
            v = P[i, j] - pc[i] * pc[j] / s
            P[i, j] = v
            P[j, i] = v
    return True


@njit
def _copy_state(xs, Ps, xd, Pd):
    for i in range(NA):
        xd[i] = xs[i]
        for j in range(NA):
            Pd[i, j] = Ps[i, j]


@njit
def ekf_tick(km, qa, Cm, R, offset, ht, hx, hP, hu, hs, mt, mc, mv, new_t, new_c, new_v, n_new,
             t_new, u_prev, x_out, P_out, counters, W, pw, pc, xa, Pa):
    """One filter sample at t_new (ns): the torque u_prev was held since the newest history entry;
    n_new measurements (stamp, channel, value) arrived since the last call.

    History ring (capacity NH = ht.size): hs = [head, count, n_meas]; entry k (0 = oldest) is at
    (head + k) % NH and holds the prior state/covariance at ht, and hu the torque held from it.
    Measurement store mt/mc/mv (sorted by stamp, hs[2] entries). Returns STATUS_*."""
    NH = ht.shape[0]
    NM = mt.shape[0]
    head, count = hs[0], hs[1]
    last = (head + count - 1) % NH
    t_last = ht[last]
    hu[last, 0] = u_prev[0]
    hu[last, 1] = u_prev[1]
    # 1. file the new measurements (sorted insert), note the oldest stamp
    t_old = t_new
    for m in range(n_new):
        ts = new_t[m]
        if ts < ht[head]:
            counters[2] += 1
            continue
        if ts > t_new:
            counters[3] += 1
            continue
        if ts < t_last:
            counters[1] += 1
        if ts < t_old:
            t_old = ts
        nm = hs[2]
        if nm == NM:                      # full: forget the oldest
            for k in range(NM - 1):
                mt[k], mc[k], mv[k] = mt[k + 1], mc[k + 1], mv[k + 1]
            nm -= 1
        k = nm
        while k > 0 and mt[k - 1] > ts:
            mt[k], mc[k], mv[k] = mt[k - 1], mc[k - 1], mv[k - 1]
            k -= 1
        mt[k], mc[k], mv[k] = ts, new_c[m], new_v[m]
        hs[2] = nm + 1
        counters[0] += 1
    # 2. where to restart: the newest entry at or before the oldest new stamp
    j = count - 1
    while j > 0 and ht[(head + j) % NH] > t_old:
        j -= 1
    if j < count - 1:
        counters[4] += 1
    idx = (head + j) % NH
    _copy_state(hx[idx], hP[idx], xa, Pa)
    # first stored measurement at or after that entry
    m = 0
    nm = hs[2]
    while m < nm and mt[m] < ht[idx]:
        m += 1
    # 3. re-run entry by entry to the present
    for jj in range(j, count):
        e = (head + jj) % NH
        tcur = ht[e]
        t_next = ht[(e + 1) % NH] if jj < count - 1 else t_new
        u = hu[e]
        while m < nm and mt[m] < t_next:
            if mt[m] > tcur:
                st = _predict(km, qa, xa, Pa, u, (mt[m] - tcur) * 1e-9, x_out, P_out, W, pw)
                if st != 0:
                    return STATUS_MODEL
                _copy_state(x_out, P_out, xa, Pa)
                tcur = mt[m]
            ch = mc[m]
            _update(xa, Pa, Cm[ch], mv[m] - offset[ch], R[ch], pc)
            m += 1
        if t_next > tcur:
            st = _predict(km, qa, xa, Pa, u, (t_next - tcur) * 1e-9, x_out, P_out, W, pw)
            if st != 0:
                return STATUS_MODEL
            _copy_state(x_out, P_out, xa, Pa)
        if jj < count - 1:
            e2 = (e + 1) % NH
            _copy_state(xa, Pa, hx[e2], hP[e2])
    # 4. the new entry (prior at t_new); drop the oldest if the ring is full
    if t_new > t_last:
        if count == NH:
            head = (head + 1) % NH
            count -= 1
        e = (head + count) % NH
        ht[e] = t_new
        _copy_state(xa, Pa, hx[e], hP[e])
        hu[e, 0] = u_prev[0]
        hu[e, 1] = u_prev[1]
        count += 1
    else:                                   # same time again (a restart of the clock is reset())
        e = last
        _copy_state(xa, Pa, hx[e], hP[e])
    hs[0], hs[1] = head, count
    # 5. measurements stamped t_new: the posterior is the estimate
    while m < nm and mt[m] <= t_new:
        ch = mc[m]
        _update(xa, Pa, Cm[ch], mv[m] - offset[ch], R[ch], pc)
        m += 1
    _copy_state(xa, Pa, x_out, P_out)
    # 6. forget measurements older than the history
    t0 = ht[head]
    k = 0
    while k < nm and mt[k] < t0:
        k += 1
    if k > 0:
        for i in range(nm - k):
            mt[i], mc[i], mv[i] = mt[i + k], mc[i + k], mv[i + k]
        hs[2] = nm - k
    for i in range(NX):
        if not math.isfinite(x_out[i]):
            return STATUS_LOST
    return STATUS_OK


# ---------------------------------------------------------------------------- Python shell
class Estimator:
    """EKF with late-data replay for one sensor file on one robot model (see module docstring).

    ``reset(t0_ns, x0)``; then per filter sample ``add(stamp_ns, channels, values)`` for what
    arrived and ``update(t_ns, tau_held) -> (x_hat, P)``, tau_held being the torque applied since
    the previous sample. The filter state is x (12) plus the bias of each tip gyro and each
    tip deflection sensor (random walks, prior std from the tuning; a constant bias the model
    cannot explain would otherwise pull the rate estimates); x_hat and P are the 12-state part."""

    def __init__(self, model: RobotModel, sensors: SensorConfig, rate_hz: float,
                 check: bool = True, x_lin=None):
        self.model, self.sensors, self.rate_hz = model, sensors, float(rate_hz)
        self.channels = sensors.channels(model)
        self.names = [c.name for c in self.channels]
        tun = sensors.tuning
        self.qa, self.C, self.bias_slots = augmented(self.channels, tun)
        # a zero variance (ideal sensor) would make S = 0 on a measured coordinate
        self.R = np.array([max(c.variance, 1e-18) for c in self.channels])
        self.offset = np.array([c.offset for c in self.channels])
        period = 1.0 / self.rate_hz
        nh = int(math.ceil(tun.history / period)) + 2
        self.ht = np.zeros(nh, np.int64)
        self.hx = np.zeros((nh, NA))
        self.hP = np.zeros((nh, NA, NA))
        self.hu = np.zeros((nh, 2))
        self.hs = np.zeros(3, np.int64)
        rates = [c.rate_hz for c in self.channels]
        nm = int(sum(min(r, self.rate_hz) for r in rates) * tun.history * 1.5) + 4 * len(rates) + 8
        self.mt = np.zeros(nm, np.int64)
        self.mc = np.zeros(nm, np.int64)
        self.mv = np.zeros(nm)
        self._new_t = np.zeros(nm, np.int64)
        self._new_c = np.zeros(nm, np.int64)
        self._new_v = np.zeros(nm)
        self._n_new = 0
        self.counters = np.zeros(5, np.int64)
        self.xa = np.zeros(NA)
        self.Pa = np.zeros((NA, NA))
        self._w = (np.zeros((6, NA, NA)), plant_work(), np.zeros(NA), np.zeros(NA),
                   np.zeros((NA, NA)))
        self._u = np.zeros(2)
        self.observability = None
        if check:
            x_lin = np.array([-math.pi / 2, 0, 0, 0, 0, 0] + [0.0] * 6) if x_lin is None else x_lin
            self.observability = check_observable(model, sensors, self.rate_hz, x_lin)

    @property
    def x_hat(self) -> np.ndarray:
        return self.xa[:NX]

    @property
    def P(self) -> np.ndarray:
        return self.Pa[:NX, :NX]

    @property
    def bias_hat(self) -> np.ndarray:
        """Estimated biases: tip gyros of links 1, 2 (rad/s), tip deflection of links 1, 2 (m);
        0 where the sensor is absent or its bias not estimated."""
        return self.xa[NX:]

    def reset(self, t0_ns: int, x0, P0_std=None) -> None:
        """Start at t0 from x0 with std P0_std (default: 1 mrad, 1 mm, 10 mrad/s, 10 mm/s)."""
        std = np.array([1e-3] * 2 + [1e-3] * 4 + [1e-2] * 2 + [1e-2] * 4) if P0_std is None \
            else np.asarray(P0_std, float)
        self.hs[:] = (0, 1, 0)
        self.ht[0] = int(t0_ns)
        self.hx[0] = 0.0
        self.hx[0, :NX] = np.asarray(x0, float)
        self.hP[0] = np.diag(np.concatenate([std ** 2, self.bias_slots
                                             * bias_prior_std(self.sensors.tuning) ** 2]))
        self.hu[0] = 0.0
        self.counters[:] = 0
        self._n_new = 0
        self.xa[:] = self.hx[0]
        self.Pa[:] = self.hP[0]

    def add(self, stamp_ns: int, channels, values) -> None:
        """Measurements that arrived (channel indices into ``self.channels``)."""
        for c, v in zip(channels, values):
            if self._n_new == self._new_t.size:
                raise EstimatorError("too many measurements between two filter samples")
            k = self._n_new
            self._new_t[k], self._new_c[k], self._new_v[k] = stamp_ns, c, v
            self._n_new += 1

    def update(self, t_ns: int, tau_held):
        """Advance to t_ns with tau_held applied since the previous sample; (x_hat, P)."""
        self._u[:] = tau_held
        st = ekf_tick(self.model.kernel, self.qa, self.C, self.R, self.offset,
                      self.ht, self.hx, self.hP, self.hu, self.hs, self.mt, self.mc, self.mv,
                      self._new_t, self._new_c, self._new_v, self._n_new, int(t_ns), self._u,
                      self.xa, self.Pa, self.counters, *self._w)
        self._n_new = 0
        if st != STATUS_OK:
            raise EstimatorError("estimator: H(q) of the model not positive definite at the "
                                 f"estimate q = {np.round(self.xa[:N], 5).tolist()}"
                                 if st == STATUS_MODEL else
                                 "estimator: non-finite estimate; stopping")
        return self.x_hat, self.P

    def counter_dict(self) -> dict:
        return dict(zip(_COUNTER_NAMES, (int(c) for c in self.counters)))


def augmented(channels, tuning):
    """(qa (8), C (channels, 14), bias_slots (2)): process noise densities squared (joints,
    modes, gyro bias walks), measurement rows with each gyro's bias column, used slots."""
    C = np.zeros((len(channels), NA))
    slots = np.zeros(NB)
    for k, c in enumerate(channels):
        C[k, :NX] = c.c
        if c.group == "tip_gyros" and tuning.gyro_bias_std > 0:
            C[k, NX + c.index] = 1.0
            slots[c.index] = 1.0
        if c.group == "tip_deflection" and tuning.deflection_bias_std > 0:
            C[k, NX + 2 + c.index] = 1.0
            slots[2 + c.index] = 1.0
    walk = np.array([tuning.gyro_bias_walk] * 2 + [tuning.deflection_bias_walk] * 2)
    qa = np.concatenate([[tuning.joint_accel_noise ** 2] * 2, [tuning.modal_accel_noise ** 2] * 4,
                         slots * walk ** 2])
    return qa, np.ascontiguousarray(C), slots


def bias_prior_std(tuning) -> np.ndarray:
    return np.array([tuning.gyro_bias_std] * 2 + [tuning.deflection_bias_std] * 2)


# ---------------------------------------------------------------------------- observability
def linearise(model: RobotModel, x, tau=None, eps: float = 1e-7) -> np.ndarray:
    """A = df/dx of Gl. (2.11) at x (central differences of the numpy reference)."""
    x = np.asarray(x, float)
    u = np.zeros(N)
    u[:2] = model.g(x[:N])[:2] if tau is None else tau

    def f(y):
        return np.concatenate([y[N:], model.forward_dynamics(y[:N], y[N:], u)])
    A = np.zeros((NX, NX))
    for i in range(NX):
        e = np.zeros(NX)
        e[i] = eps * (1 + abs(x[i]))
        A[:, i] = (f(x + e) - f(x - e)) / (2 * e[i])
    return A


# physical scales for the rank test: 1 rad, 1 cm, 1 rad/s, 0.1 m/s
_SCALE = np.array([1.0, 1.0, 0.01, 0.01, 0.01, 0.01, 1.0, 1.0, 0.1, 0.1, 0.1, 0.1])
_STATE_NAMES = ("theta1", "theta2", "delta11", "delta12", "delta21", "delta22",
                "dtheta1", "dtheta2", "ddelta11", "ddelta12", "ddelta21", "ddelta22",
                "link1_gyro_bias", "link2_gyro_bias", "link1_deflection_bias",
                "link2_deflection_bias")


def check_observable(model: RobotModel, sensors: SensorConfig, rate_hz: float, x_lin,
                     tol: float = 1e-9) -> dict:
    """Rank test and steady-state accuracy of ``sensors`` at x_lin; raises ParameterError (one
    line: the file, the weakest coordinate, the figure) if the set cannot estimate the state."""
    import scipy.linalg as sl
    chans = sensors.channels(model)
    src = f"{sensors.source}: sensors"
    names = ", ".join(sorted({c.group for c in chans}))
    if sensors.is_exact_state:
        return {"pbh_margin": 1.0, "delta_std": [0.0] * 4, "rank": NX, "state_std": [0.0] * NX}
    tun = sensors.tuning
    qa, Ca, slots = augmented(chans, tun)
    keep = np.concatenate([np.arange(NX), NX + np.flatnonzero(slots)])
    nk = keep.size
    A = np.zeros((NA, NA))
    A[:NX, :NX] = linearise(model, x_lin)
    A, C = A[np.ix_(keep, keep)], Ca[:, keep]
    scale = np.concatenate([_SCALE, [0.01, 0.01, 1e-4, 1e-4]])[keep]   # biases: 0.01 rad/s, 0.1 mm
    Rw = np.array([max(c.variance, 1e-30) for c in chans])
    # PBH: rank [lambda I - A; C] = n for every eigenvalue, in scaled, noise-whitened units
    As = A * scale[None, :] / scale[:, None]
    Cs = C * scale[None, :] / np.sqrt(Rw)[:, None]
    lam, V = np.linalg.eig(As)
    norm = max(np.linalg.norm(As, 2), np.linalg.norm(Cs, 2))
    margin = np.inf
    rank = nk
    seen = []
    for k in range(nk):
        Mk = np.vstack([lam[k] * np.eye(nk) - As, Cs])
        sv = np.linalg.svd(Mk, compute_uv=False)[-1] / norm
        margin = min(margin, sv)
        seen.append(sv)
        if sv < tol:
            rank -= 1
    if rank < nk:
        weak = int(keep[int(np.argmax(np.abs(V[:, int(np.argmin(seen))])))])
        raise ParameterError(f"{src}: the set ({names}) leaves the state unobservable at the "
                             f"linearisation (PBH rank {rank} of {nk}; {_STATE_NAMES[weak]} "
                             "not seen)")
    # steady-state filter accuracy at the filter's rate
    h = 1.0 / rate_hz
    Phi = sl.expm(A * h)
    Q = np.zeros((NA, NA))
    for i in range(N):
        Q[i, i], Q[i, N + i], Q[N + i, N + i] = qa[i] * h ** 3 / 3, qa[i] * h ** 2 / 2, qa[i] * h
        Q[N + i, i] = Q[i, N + i]
    for i in range(NB):
        Q[NX + i, NX + i] = qa[N + i] * h
    Q = Q[np.ix_(keep, keep)]
    Reff = np.diag([max(c.variance, 1e-30) * max(1.0, rate_hz / c.rate_hz) for c in chans])
    try:
        P = sl.solve_discrete_are(Phi.T, C.T, Q, Reff)
        std = np.sqrt(np.maximum(np.diag(P), 0.0))
    except (np.linalg.LinAlgError, ValueError):
        std = np.full(nk, np.inf)
    worst = int(np.argmax(std[2:6])) + 2
    if not std[worst] <= tun.max_delta_std:
        raise ParameterError(
            f"{src}: the set ({names}) does not observe {_STATE_NAMES[worst]}: steady-state "
            f"std {std[worst] * 1e3:.3g} mm > max_delta_std {tun.max_delta_std * 1e3:.3g} mm "
            f"(EKF linearised at q = {np.round(np.asarray(x_lin)[:N], 3).tolist()}, "
            f"{rate_hz:g} Hz); add tip sensors")
    return {"pbh_margin": float(margin), "rank": rank, "delta_std": std[2:6].tolist(),
            "state_std": std.tolist()}


# ---------------------------------------------------------------------------- node core
class EstimatorTicks:
    """The ROS-free core of the estimator node: readings in, one estimate per state sample.

    ``reading(channel, stamp_ns, value)`` buffers a sensor reading; ``tick(stamp_ns,
    tau_applied)`` announces a state sample (the driver's /joint_states: its stamp and the torque
    applied up to it; its positions are not used). ``ready()`` returns (stamp, x_hat, P) for
    every announced sample, in order, whose readings are in: in lock-step (``wait=True``) that
    is every reading the sensor file's schedule (`sensor_config.GroupClock`) makes arrive by
    the sample's stamp, so the estimates do not depend on message timing; in real time, what
    has come and is stamped at or before the sample (a reading stamped later waits for its
    sample: after a stall the node gets a backlog of samples and readings at once, and each
    sample is estimated with the readings of its own time, none dropped as "from the future").

    ``t0_ns``: the stamp of the initial state x0 (0 in lock-step); None (real time, whose
    stamps are the wall clock): the first announced sample's stamp, so the filter starts there
    instead of predicting from 1970."""

    def __init__(self, estimator: Estimator, x0, t0_ns: int | None = 0, wait: bool = True):
        from collections import deque
        self.est, self.wait = estimator, wait
        self._x0 = x0
        self._clocks = None
        if t0_ns is not None:
            self._start(t0_ns)
        self._expected = deque()      # (arrival_ns, channel, stamp_ns) the schedule promises
        self._have = {}               # (channel, stamp_ns) -> value
        self._ticks = deque()         # (stamp_ns, tau, {(channel, stamp): True} awaited)
        self._pending = []            # real time: heap of (stamp_ns, channel, value)
        self.late_readings = 0        # readings for a sample already estimated

    def _start(self, t0_ns: int) -> None:
        from flexarm_msgs_cfg.sensor_config import group_clocks
        self.est.reset(int(t0_ns), self._x0)
        self._clocks = group_clocks(self.est.channels, int(t0_ns))
        self._members = {g: [k for k, c in enumerate(self.est.channels) if c.group == g]
                         for g in self._clocks}

    def reading(self, channel: int, stamp_ns: int, value: float) -> None:
        if self.wait:
            self._have[(int(channel), int(stamp_ns))] = float(value)
        else:
            heapq.heappush(self._pending, (int(stamp_ns), int(channel), float(value)))

    def tick(self, stamp_ns: int, tau_applied) -> None:
        stamp_ns = int(stamp_ns)
        if self._clocks is None:
            self._start(stamp_ns)
        if not self.wait:             # real time: no schedule to wait for
            self._ticks.append((stamp_ns, np.array(tau_applied, float), ()))
            return
        for g, clk in self._clocks.items():
            if clk.due(stamp_ns):
                for ch in self._members[g]:
                    self._expected.append((stamp_ns + clk.latency_ns, ch, stamp_ns))
        awaited = []
        keep = type(self._expected)()
        for arr, ch, st in self._expected:
            if arr <= stamp_ns:
                awaited.append((ch, st))
            else:
                keep.append((arr, ch, st))
        self._expected = keep
        self._ticks.append((stamp_ns, np.array(tau_applied, float), awaited))

    def ready(self) -> list:
        out = []
        while self._ticks:
            stamp, tau, awaited = self._ticks[0]
            if self.wait and any(k not in self._have for k in awaited):
                break
            self._ticks.popleft()
            if self.wait:
                for key in awaited:
                    if key in self._have:
                        self.est.add(key[1], [key[0]], [self._have.pop(key)])
            else:
                pend = self._pending
                while pend and pend[0][0] <= stamp:
                    st, ch, v = heapq.heappop(pend)
                    self.est.add(st, [ch], [v])
            x, P = self.est.update(stamp, tau)
            out.append((stamp, x.copy(), P.copy()))
        return out
