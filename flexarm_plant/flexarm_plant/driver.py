"""The torque a driver applies at each tick: apply rule, local feedback, soft stop (issue 8).

ROS-free (numpy only): the simulated plant node, the offline command path
(flexarm_tools.sim.command_path) and a hardware driver in Python share it, and it is tested with
made-up clocks. The node validates names and staleness with `CommandGuard` first and offers what
it accepts here; `DriverTick` checks the arrays again (shape, finite) so it is safe on its own.

Two clocks: ``now_ns`` is the driver's monotonic clock (arrivals, hold, ramp), ``t_ns`` the clock
of the state stamps (ROS time), in which a feedback command's ``tau_t (t - t0)`` is evaluated.

Rules (docs/hardware.md, "Tick semantics" and "Soft stop"):

* **Apply rule.** A command offered with arrival time ``a`` takes effect from the first tick with
  ``now_ns >= a`` and is never applied to an earlier tick (hardware cannot act on the past). Of
  the commands that arrived by a tick the one answering the newest state wins (a stamp older
  than the command in force is ``stale``; for equal stamps a feedback command replaces an
  effort, the controller publishes both for each sample; in real time a feedback command in
  force is not displaced by a plain effort answering a state less than ``clock_horizon``
  newer, so a feedback command that comes late or not at all does not hand the arm to the
  10 ms hold of an effort while the local law is still good). ``lockstep``: arrival times are
  ignored, the command offered for sample k is applied at the tick of sample k, and nothing
  times out (the lock-step plant waits for every answer), so lock-step runs stay bit-identical
  to the offline simulator.
* **Evaluation.** An effort command is held (zero-order hold). A feedback command is evaluated
  at every tick with the driver's own fresh state and clock, tau0 + K (x - x0) + tau_t (t - t0),
  t - t0 limited to ``clock_horizon`` (default 20 ms: the linear extrapolation of the desired
  trajectory is trusted that far; beyond it the command is a local state feedback about a fixed
  point, which the measured stability region of docs/nodes.md shows stable to 100 periods and
  more, where the extrapolation kept on let a slow elastic mode grow from ~30 periods of delay).
  Then clamped to ``effort_limit`` per joint.
* **Soft stop.** The applied torque is r * clamp(evaluation), with a scale r in [0, 1]. While the
  command in force arrived at most ``hold_timeout`` ago, r = 1 (holding the last local feedback
  when no newer command came: it keeps closing the loop with fresh states; a plain effort is
  held at most ``effort_hold_timeout``, default 10 ms, since a held effort is open loop). Later, or after
  `stop` (latched stops of the controller, deactivation), r falls linearly to 0 over
  ``ramp_time`` (and the clock term of a feedback command is frozen at the ramp's start:
  extrapolating the trajectory beyond the hold would be a guess). At r = 0 the command is
  dropped: zero torque, state ``stopped``. A fresh command after a timeout ramp resumes with r
  climbing back at the same rate, so neither the stop nor the resume steps the torque: the
  extra change per tick a stop adds to what the law itself does is at most
  ``effort_limit * tick / ramp_time`` (`step_bound`). Only the first command after construction
  or `reset` is applied at full scale at once (a start is commanded, as the report's runs begin
  with the controller's full torque). A latched `stop` stays until `reset`.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from flexarm_msgs_cfg.contract import Reject, Rejection
from flexarm_msgs_cfg.feedback import FeedbackCommand

ACCEPT = ("effort", "feedback", "both")
STATES = ("running", "holding", "ramping", "stopped")
# the driver's rejection counters, in /diagnostics order (driver_rejected_<kind>)
REJECT_REASONS = tuple(r.value for r in (Reject.KIND, Reject.LENGTH, Reject.NONFINITE,
                                         Reject.STALE, Reject.STAMP))
# defaults a real arm survives (justified in docs/hardware.md, "Soft stop")
DEFAULT_HOLD_TIMEOUT = 0.25    # s: half the 500 periods of fixed delay the local feedback was shown stable with
DEFAULT_RAMP_TIME = 0.5        # s: 16 periods of the 32 Hz mode: the links follow the ramp quasi-statically
DEFAULT_CLOCK_HORIZON = 0.02   # s: the clock term of a feedback command stops growing (see below)
DEFAULT_EFFORT_HOLD = 0.01     # s: a held effort is open loop (the sampled law runs away with 2 periods)


@dataclass
class _Pending:
    arrival_ns: int
    stamp_ns: int              # ordering key (an unstamped effort: its arrival)
    kind: str                  # "effort" or "feedback"
    tau: np.ndarray | None     # effort
    cmd: FeedbackCommand | None


@dataclass
class DriverTick:
    effort_limit: tuple                    # N m per joint, > 0 (inf: no limit)
    accept: str = "both"                   # which command kinds are applied (ACCEPT)
    hold_timeout_ns: int = int(DEFAULT_HOLD_TIMEOUT * 1e9)
    ramp_time_ns: int = int(DEFAULT_RAMP_TIME * 1e9)
    lockstep: bool = False
    clock_horizon_ns: int | None = int(DEFAULT_CLOCK_HORIZON * 1e9)   # None: no horizon
    effort_hold_timeout_ns: int = int(DEFAULT_EFFORT_HOLD * 1e9)   # the hold of a plain effort
    # counters (diagnostics)
    accepted: dict = field(default_factory=lambda: {"effort": 0, "feedback": 0})
    rejected: dict = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))
    activations: int = 0                   # commands that came into force
    superseded: int = 0                    # arrived but replaced before any tick applied them
    held_ticks: int = 0                    # ticks that held an older command (no fresh one)
    clamped_ticks: int = 0
    ramps: int = 0                         # entries into a ramp down (timeouts and stops)
    stops: int = 0                         # latched stops (`stop`)
    max_stop_step: float = 0.0             # largest |tau_k - tau_(k-1)| at a tick with r < 1
    last_rejection: Rejection | None = None   # the newest rejection (str: its log line)
    state: str = "stopped"
    stop_reason: str = ""

    def __post_init__(self):
        if self.accept not in ACCEPT:
            raise ValueError(f"accept: must be one of {', '.join(ACCEPT)}, got {self.accept!r}")
        lim = np.array(self.effort_limit, dtype=float)
        if lim.shape != (2,) or not np.all(lim > 0):
            raise ValueError(f"effort_limit: expected 2 values > 0, got {list(self.effort_limit)}")
        if self.clock_horizon_ns is not None and not (
                isinstance(self.clock_horizon_ns, (int, np.integer)) and self.clock_horizon_ns >= 0):
            raise ValueError(f"clock_horizon: must be >= 0, got {self.clock_horizon_ns!r} ns")
        for name in ("hold_timeout_ns", "ramp_time_ns", "effort_hold_timeout_ns"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 0):
                raise ValueError(f"{name[:-3]}: must be >= 0, got {v!r} ns")
        self._lim = lim
        self._lim0, self._lim1 = lim.tolist()   # the per-tick clamp on Python floats
        self._pending: list[_Pending] = []
        self._keys: list[int] = []          # arrival of each pending (sorted, for bisect)
        self.reset()

    # ------------------------------------------------------------------------------ control
    def reset(self) -> None:
        """(Re)activation: no command in force, zero torque until the next one, which is applied
        at full scale at once; a latched stop is cleared. Pending commands are dropped (they
        were sent for a driver that was off). Counters are kept."""
        self._pending.clear()
        self._keys.clear()
        self._active: _Pending | None = None
        self._newest_stamp = -1             # newest stamp offered (stale below it)
        self._r = 0.0
        self._started = False               # the next command starts at full scale
        self._latched = False
        self._ramping_down = False
        self._t_freeze = None
        self._prev_now = None
        self._activated_now = None
        self._interval_ns = 0               # between the last two activations (for `holding`)
        self._tau = np.zeros(2)
        self.state, self.stop_reason = "stopped", ""

    def stop(self, now_ns: int, reason: str) -> None:
        """A latched stop (controller's overspeed/deflection stop, deactivation): the torque
        ramps to zero like a timeout, and stays zero until `reset`."""
        if not self._latched:
            self.stops += 1
            self._latched = True
            self.stop_reason = str(reason)

    @property
    def latched(self) -> bool:
        return self._latched

    @property
    def scale(self) -> float:
        """The soft-stop scale r of the last tick."""
        return self._r

    @property
    def active_kind(self) -> str:
        return "" if self._active is None else self._active.kind

    @property
    def active_stamp_ns(self) -> int:
        return -1 if self._active is None else self._active.stamp_ns

    def hold_ns(self, kind: str) -> int:
        """How long a command of ``kind`` is held without a fresh one (real time)."""
        if kind == "feedback":
            return self.hold_timeout_ns
        return min(self.hold_timeout_ns, self.effort_hold_timeout_ns)

    def step_bound(self, tick_ns: int) -> float:
        """The largest extra torque change per tick a stop (or resume) adds: effort_limit times
        the fraction of the ramp one tick covers (inf without a ramp; an unlimited joint: inf)."""
        if self.ramp_time_ns == 0:
            return math.inf
        return float(self._lim.max() * min(1.0, tick_ns / self.ramp_time_ns))

    # ------------------------------------------------------------------------------ input
    def _reject(self, why: Rejection) -> tuple[bool, Rejection]:
        """Count a rejection by its kind and keep it as `last_rejection`: (False, it)."""
        self.rejected[why.reason] += 1
        self.last_rejection = why
        return False, why

    def _buffer(self, p: _Pending) -> tuple[bool, Rejection | None]:
        if p.stamp_ns < self._newest_stamp or (self._active is not None
                                                and p.stamp_ns < self._active.stamp_ns):
            return self._reject(Rejection(Reject.STALE, f"stamp {p.stamp_ns} ns older than the "
                                          f"newest {max(self._newest_stamp, self.active_stamp_ns)}"
                                          " ns"))
        self._newest_stamp = max(self._newest_stamp, p.stamp_ns)
        key = -1 if self.lockstep else int(p.arrival_ns)
        i = bisect.bisect_right(self._keys, key)
        self._keys.insert(i, key)
        self._pending.insert(i, p)
        self.accepted[p.kind] += 1
        return True, None

    def offer_effort(self, tau, arrival_ns: int, stamp_ns: int | None = None
                     ) -> tuple[bool, Rejection | None]:
        """Buffer an effort command (2 values, N m) arriving at ``arrival_ns`` (driver clock);
        ``stamp_ns`` = the answered state's stamp (None: unstamped, ordered by arrival).
        Returns (accepted, the `Rejection` or None)."""
        if self.accept == "feedback":
            return self._reject(Rejection(Reject.KIND, "effort commands are not accepted "
                                                       "(accept = feedback)"))
        tau = np.array(tau, dtype=float).ravel()
        if tau.shape != (2,):
            return self._reject(Rejection(Reject.LENGTH, f"{tau.size} efforts for 2 joints"))
        if not np.all(np.isfinite(tau)):
            return self._reject(Rejection(Reject.NONFINITE, f"effort = {tau.tolist()}"))
        return self._buffer(_Pending(int(arrival_ns), int(arrival_ns if stamp_ns is None
                                                          else stamp_ns), "effort", tau, None))

    def offer_feedback(self, cmd: FeedbackCommand, arrival_ns: int, checked: bool = False
                       ) -> tuple[bool, Rejection | None]:
        """Buffer a feedback command arriving at ``arrival_ns``. Returns (accepted, the
        `Rejection` or None). ``checked``: the caller found ``cmd.check()`` None already
        (`PlantInput` checks each message once; the check is most of the intake's time)."""
        if self.accept == "effort":
            return self._reject(Rejection(Reject.KIND, "feedback commands are not accepted "
                                                       "(accept = effort)"))
        bad = None if checked else cmd.check()
        if bad is not None:
            return self._reject(bad)
        return self._buffer(_Pending(int(arrival_ns), int(cmd.stamp_ns), "feedback", None, cmd))

    def _replaces(self, p: _Pending) -> bool:
        a = self._active
        if a is None:
            return True
        if p.kind == "effort" and a.kind == "feedback" and not self.lockstep:
            # the local law in force closes the loop with fresh states at every tick, a plain
            # effort is open loop (held 10 ms at most): a newer effort takes over only once
            # it answers a state beyond the feedback command's clock horizon (the feedback
            # commands stopped coming)
            horizon = (self.hold_timeout_ns if self.clock_horizon_ns is None
                       else self.clock_horizon_ns)
            return p.stamp_ns > a.stamp_ns + horizon
        if p.stamp_ns > a.stamp_ns:
            return True
        return p.stamp_ns == a.stamp_ns and p.kind == "feedback" and a.kind == "effort"

    # ------------------------------------------------------------------------------ tick
    def tick(self, now_ns: int, x, t_ns: int) -> np.ndarray:
        """The torque to apply from this tick to the next (N m, 2 values): the state x (12) and
        clock t_ns are the driver's own, fresh at this tick."""
        now_ns = int(now_ns)
        fresh = False
        n_in = bisect.bisect_right(self._keys, now_ns) if not self.lockstep else len(self._keys)
        if n_in:
            arrived = self._pending[:n_in]
            del self._pending[:n_in]
            del self._keys[:n_in]
            for p in arrived:
                if self._replaces(p):
                    if fresh:
                        self.superseded += 1
                    self._active, fresh = p, True
                elif p is not self._active:
                    # an older answer that arrived after a newer one (lateness): never applied
                    self.superseded += 1
            if fresh:
                self.activations += 1
                if self._activated_now is not None:
                    self._interval_ns = now_ns - self._activated_now
                self._activated_now = now_ns
        a = self._active
        dt = 0 if self._prev_now is None else max(0, now_ns - self._prev_now)
        self._prev_now = now_ns
        # target scale: 1 while the command in force is within the hold, 0 otherwise
        if a is None or self._latched:
            target = 0.0
        elif self.lockstep:
            target = 1.0
        else:
            target = 1.0 if now_ns - a.arrival_ns <= self.hold_ns(a.kind) else 0.0
        if target == 1.0 and not self._started:
            self._r, self._started = 1.0, True     # the start: full scale at once
        rate = 1.0 if self.ramp_time_ns == 0 else dt / self.ramp_time_ns
        if target < self._r:
            if not self._ramping_down:
                self._ramping_down = True
                self.ramps += 1
                self._t_freeze = int(t_ns)
            self._r = max(0.0, self._r - (rate if self.ramp_time_ns else 1.0))
        elif target > self._r:
            self._r = min(1.0, self._r + (rate if self.ramp_time_ns else 1.0))
        if target == 1.0:
            self._ramping_down, self._t_freeze = False, None
        prev = self._tau
        if self._r <= 0.0 or a is None:
            self._r = 0.0
            if target == 0.0:
                self._active = None          # dropped: nothing from before applies again
            tau = np.zeros(2)
            self.state = "stopped"
        else:
            if a.kind == "effort":
                raw = a.tau
            else:
                t_eval = int(t_ns) if self._t_freeze is None else min(int(t_ns), self._t_freeze)
                if self.clock_horizon_ns is not None:
                    t_eval = min(t_eval, a.stamp_ns + self.clock_horizon_ns)
                raw = a.cmd.torque(x, t_eval)
            # np.minimum(np.maximum(raw, -lim), lim) per joint on Python floats (a tenth of
            # the time on 2 values; the same bits, a NaN kept as numpy keeps it)
            r0, r1 = raw.tolist()
            l0, l1 = self._lim0, self._lim1
            c0 = -l0 if r0 < -l0 else (l0 if r0 > l0 else r0)
            c1 = -l1 if r1 < -l1 else (l1 if r1 > l1 else r1)
            if not (c0 == r0 and c1 == r1):       # (not np.array_equal: NaN counts too)
                self.clamped_ticks += 1
            if self._r < 1.0:
                tau = np.array((self._r * c0, self._r * c1))
                self.state = "ramping"
            else:
                tau = np.array((c0, c1))
                if (not fresh and self._activated_now is not None
                        and now_ns - self._activated_now > 1.5 * self._interval_ns):
                    self.state = "holding"
                else:
                    self.state = "running"
        if not fresh and a is not None:
            self.held_ticks += 1
        if self.state in ("ramping", "stopped") and self.ramps:
            step = float(np.abs(tau - prev).max())
            if step > self.max_stop_step:
                self.max_stop_step = step
        self._tau = tau
        return tau

    def counters(self) -> dict:
        """For /diagnostics."""
        d = {f"accepted_{k}": v for k, v in self.accepted.items()}
        d.update({f"driver_rejected_{k}": v for k, v in self.rejected.items()})
        d.update(driver_state=self.state, torque_scale=self._r, activations=self.activations,
                 superseded_commands=self.superseded, held_ticks=self.held_ticks,
                 clamped_ticks=self.clamped_ticks, ramps=self.ramps, latched_stops=self.stops,
                 stop_reason=self.stop_reason, max_stop_step=self.max_stop_step,
                 active_kind=self.active_kind)
        return d
