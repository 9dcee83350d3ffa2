"""When the controller may command, and when it must stop (ROS-free; the node wraps it).

Faults and what they do (docs/nodes.md, "Safety"):

| fault | detected when | effect |
|---|---|---|
| ``stale`` | no state for ``stale_periods`` sample periods | stop, resume by itself (*) |
| ``nonfinite`` | a NaN/inf in q or q' | stop, resume by itself |
| ``stamp_backwards`` | a state stamp older than the last one | stop, resume by itself |
| ``overspeed`` | ``|q'| > v_max`` (the v_m of Satz 3.1) | stop, latched |
| ``deflection`` | ``max |delta| > delta_bound`` (Eigenschaft 2.1) | stop, latched |
| ``mass_matrix`` | ``lambda_min(H(q)) < h_margin * lambda_ref`` (the model's H) | stop, latched |

A *stop* publishes zero torque once and then no command at all (so a driver's command timeout
keeps the arm unpowered, and ros2_control's effort controller, which holds the last command, holds
zero). A self-resetting stop resumes after ``resume_samples`` consecutive valid states; a latched
one only after `reset` (deactivate/activate). (*) With ``stale_resumes_at_once`` (the node sets it
when it sends feedback commands) a stale stop resumes at the next valid state: its zero is
stamped like the last command, so a driver holding that command's local law keeps it (and ramps
down on its own after its ``hold_timeout``); the gap was the transport's, and waiting for
``resume_samples`` more states would only lengthen the hold past a stall of the machine. Nor is
the law re-initialized then ("continue"): the arm was under the held local law, not unpowered,
so delta_d goes on from where it was (integrated over the gap like any longer sample) — if the
gap was at most ``stale_continue_ns`` (the node: the plant's default ``hold_timeout``, 0.25 s,
as long as a driver holds); after a longer gap (a driver restarted, an arm ramped down) the
law is re-initialized as after any stop. On resuming after any other stop, delta_d and
delta_d' restart from the measured delta, delta' (zero elastic error, so no torque step from
the elastic rows; the report's delta_d(0) = 0 only fits an arm at rest), the (3.56) clock
restarts, theta_d(t) continues.

H(q) positive definite: the model of appendix 6 holds only where H(q) = A0 + cos(theta2) A1 +
sin(theta2) sum_k delta_k B_k is positive definite, and the law solves with it at every sample.
``delta_bound`` cannot guard that: H is lost at |delta_11| ~ 0.16 m near theta2 = +-90 deg, but
does not depend on delta at theta2 = 0, where paper-3.1-constant legitimately reaches 0.167 m. So
with ``model`` (the controller's RobotModel) the supervisor watches the smallest eigenvalue of H
itself and stops while it is still ``h_margin`` (1/4) of ``lambda_ref``, the smallest one of the
undeformed arm (delta = 0, any theta2; the four report scenarios stay above 0.96 lambda_ref).
The test is exact and cheap: lambda_min(H) >= h_min exactly when H - h_min I has a Cholesky
factor (every pivot > 0), one compiled 6x6 factorization per state (`_definite_above`, ~2 us).

Stamps: after a stamp went backwards the new (older) stamp is the reference, so a driver whose
stamps restarted (a restarted lock-step simulation, a clock stepped back) is followed after
``resume_samples`` states instead of being refused forever. A state whose stamp repeats the last
one is a ``duplicate`` when it was answered (command, resume or stop); a repeat of a state that
was held is looked at again (a lock-step plant re-publishes the state it waits for: after
`reset` that repeat resumes), without counting towards ``resume_samples``.
"""
from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field

import numpy as np

from flexarm_msgs_cfg.jit import bind, njit
from flexarm_msgs_cfg.kernels import ldl_factor

SELF_RESETTING = ("stale", "nonfinite", "stamp_backwards")
LATCHED = ("overspeed", "deflection", "mass_matrix")
ANSWERED = ("command", "resume", "continue", "stop")


@dataclass
class StateSupervisor:
    period_ns: int
    stale_periods: int = 20
    v_max: float = 10.0            # the v_m of Satz 3.1, |q'| in mixed units (rad/s, m/s)
    delta_bound: float = 0.2       # m, Eigenschaft 2.1
    resume_samples: int = 10
    model: object = None           # the controller's RobotModel (A0, A1, B, H): H(q) watched
    h_margin: float = 0.25         # stop where lambda_min(H) < h_margin * lambda_ref
    stale_resumes_at_once: bool = False   # (*) in the module docstring
    stale_continue_ns: int = 250_000_000  # (*): a gap up to this continues the law
    active: bool = True            # commanding (False after a stop or while deactivated)
    fault: str = ""                # the reason of the current stop
    latched: bool = False
    counts: dict = field(default_factory=lambda: dict.fromkeys(SELF_RESETTING + LATCHED, 0))
    stops: int = 0
    resumes: int = 0
    _last_stamp: int = -1
    _last_valid_ns: int = -1       # receiver clock of the last valid state
    _gap_from_ns: int = -1         # ... of the last state answered while active
    _good_run: int = 0
    _started: bool = False         # a first valid state has been seen
    _last_outcome: str = ""
    lambda_ref: float = field(default=0.0, init=False)   # lambda_min(H), delta = 0, any theta2
    _h_args: tuple = field(default=(), init=False)
    _h_work: tuple = field(default=(), init=False)

    def __post_init__(self):
        for name in ("period_ns", "stale_periods", "resume_samples"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        for name in ("v_max", "delta_bound"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
        if not 0 < self.h_margin < 1:
            raise ValueError(f"h_margin: must be in (0, 1), got {self.h_margin!r}")
        if self.model is not None:
            A0, A1 = np.asarray(self.model.A0, float), np.asarray(self.model.A1, float)
            # lambda_min(A0 + c A1) is concave in c: its minimum over c = cos(theta2) in
            # [-1, 1] is at an end
            self.lambda_ref = float(min(np.linalg.eigvalsh(A0 + A1)[0],
                                        np.linalg.eigvalsh(A0 - A1)[0]))
            if not self.lambda_ref > 0:
                raise ValueError("model: H(q) is not positive definite even at delta = 0")
            self._h_args = (np.ascontiguousarray(A0), np.ascontiguousarray(A1),
                            np.ascontiguousarray(self.model.B, float))
            self._h_work = (np.empty((6, 6)), np.empty((6, 6)))
            # the compiled entry point for these types: no per-call dispatch (jit.bind)
            self._h_call = bind(_definite_above, *self._h_args, np.zeros(6), 0.0,
                                *self._h_work)
            self._near_indefinite(np.zeros(6))        # compile (or load) now, not mid-run

    @property
    def h_min(self) -> float:
        """The smallest eigenvalue of H(q) below which the supervisor stops (0: no model)."""
        return self.h_margin * self.lambda_ref

    def lambda_min(self, q) -> float:
        """The smallest eigenvalue of the model's H(q)."""
        return float(np.linalg.eigvalsh(self.model.H(np.asarray(q, float)))[0])

    def _near_indefinite(self, q) -> bool:
        """lambda_min(H(q)) < h_min (a NaN in H counts as lost)."""
        A0, A1, B = self._h_args
        H, L = self._h_work
        return not self._h_call(A0, A1, B, np.ascontiguousarray(q, dtype=float), self.h_min,
                                H, L)

    @property
    def stale_ns(self) -> int:
        return self.stale_periods * self.period_ns

    def _stop(self, reason: str) -> str:
        self.counts[reason] += 1
        self._good_run = 0
        if self.active:
            self.active = False
            self.stops += 1
            self.fault = reason
            self.latched = reason in LATCHED
            return "stop"
        if reason in LATCHED and not self.latched:
            self.latched, self.fault = True, reason
        return "hold"

    def observe(self, stamp_ns: int, q, q_dot, now_ns: int) -> str:
        """Classify a state: "command" (compute and send), "stop" (send zero once, then
        silence), "resume" (re-initialize, then command), "continue" (command without
        re-initializing: the end of a stale gap the driver held through, see (*)), "hold"
        (send nothing), "duplicate"."""
        out = self._observe(stamp_ns, q, q_dot, now_ns)
        if out != "duplicate":
            self._last_outcome = out
        return out

    def _observe(self, stamp_ns, q, q_dot, now_ns) -> str:
        repeat = stamp_ns == self._last_stamp
        if repeat and self._last_outcome in ANSWERED:
            return "duplicate"
        # the checks on plain floats (numpy scalars cost several times as much per operation;
        # the same IEEE operations in the same order, so the same results)
        qf = q.tolist() if type(q) is np.ndarray else [float(v) for v in q]
        vf = q_dot.tolist() if type(q_dot) is np.ndarray else [float(v) for v in q_dot]
        if not all(map(math.isfinite, qf)) or not all(map(math.isfinite, vf)):
            return self._stop("nonfinite")
        if stamp_ns < self._last_stamp:
            self._last_stamp = stamp_ns          # the new reference (a restart of the stamps)
            return self._stop("stamp_backwards")
        self._last_stamp = stamp_ns
        if math.sqrt(sum(map(operator.mul, vf, vf))) > self.v_max:
            return self._stop("overspeed")
        if max(map(abs, qf[2:])) > self.delta_bound:
            return self._stop("deflection")
        if self.model is not None and self._near_indefinite(q):
            return self._stop("mass_matrix")
        if self.active:
            self._gap_from_ns = now_ns          # (a gap is measured from the last commanded state)
        self._last_valid_ns = now_ns
        self._started = True
        if self.active:
            return "command"
        if self.latched or self.fault == "inactive":
            return "hold"
        if not repeat:
            self._good_run += 1
        held = (self.fault == "stale" and self.stale_resumes_at_once
                and now_ns - self._gap_from_ns <= self.stale_continue_ns)
        if self._good_run >= (1 if held else self.resume_samples):
            self.active, self.fault = True, ""
            self.resumes += 1
            return "continue" if held else "resume"
        return "hold"

    def restart(self, stamp_ns: int) -> None:
        """The driver restarted on purpose (lock-step: its stamps start again at 0): take
        ``stamp_ns`` as the new reference without a stop."""
        self._last_stamp = stamp_ns - 1
        self._last_outcome = ""

    def tick(self, now_ns: int) -> str:
        """Between states: "stop" once when they have gone stale, else ""."""
        if (self.active and self._started and
                now_ns - self._last_valid_ns > self.stale_periods * self.period_ns):
            return self._stop("stale")
        return ""

    def deadline_ns(self) -> int | None:
        """Receiver time at which `tick` would stop for staleness (None: it cannot)."""
        if self.active and self._started:
            return self._last_valid_ns + self.stale_periods * self.period_ns + 1
        return None

    def deactivate(self) -> bool:
        """Stop commanding until `reset`; True if it was commanding (send zero once)."""
        was = self.active
        self.active, self.fault, self.latched = False, "inactive", False
        self._good_run = 0
        return was

    def reset(self) -> None:
        """Activate (again): clears a latched stop; the next valid state resumes."""
        self.active, self.fault, self.latched = False, "", False
        self._good_run = self.resume_samples       # the next valid state (even a repeat) resumes

    def status(self) -> dict:
        d = {f"fault_{k}": v for k, v in self.counts.items()}
        d.update(commanding=self.active, fault=self.fault, latched=self.latched,
                 stops=self.stops, resumes=self.resumes)
        return d


@njit
def _definite_above(A0, A1, B, q, shift, H, L):
    """True if H(q) - shift I is positive definite, i.e. lambda_min(H(q)) > shift (appendix 6:
    H = A0 + cos(theta2) A1 + sin(theta2) sum_k delta_k B_k; lower triangle, LDL^T)."""
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    n = A0.shape[0]
    for i in range(n):
        for j in range(i + 1):
            bq = 0.0
            for k in range(B.shape[0]):
                bq += q[2 + k] * B[k, i, j]
            H[i, j] = A0[i, j] + c2 * A1[i, j] + s2 * bq
        H[i, i] -= shift
    return ldl_factor(H, L, n)           # reads the lower triangle; a NaN pivot fails
