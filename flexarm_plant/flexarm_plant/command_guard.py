"""What a driver does with effort commands before they reach the motors (docs/hardware.md).

ROS-free, so the simulated plant and any hardware driver in Python share it, and it is tested
without DDS. ros2_control's effort controller holds the last command forever when commands stop;
this guard does not:

- a command is *rejected* (counted by reason, never applied) when it cannot be decoded
  (``malformed``: the node reports that with `reject`), its names are not the joints'
  (``names``), its length is wrong (``length``), a value is not finite (``nonfinite``), or it is
  *stale* (``stale``): older than the newest accepted command, or (real-time) answering a state
  published more than ``command_timeout`` ago (a feedback command: ``hold_timeout``, as long as
  the driver would hold it), or (with ``track_samples``) answering a stamp
  this driver never published (a replayed history, another run, garbage);
- an accepted command is *clamped* to ``effort_limit`` per joint (counted once per command);
- without a fresh accepted command for ``command_timeout`` the torque is zero (each entry into
  that state is counted as a timeout; before the first command it is zero too, not counted).

Time: every ``now_ns`` is the guard's clock (any monotonic ns clock of the driver; the simulated
plant passes monotonic time minus the wall time it slipped in machine stalls). Stamps are the
state stamps (ROS time); an unstamped input (Float64MultiArray) is judged by arrival: the driver
offers it with ``names=None`` and the stamp of the newest state it published.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from flexarm_msgs_cfg import cdr
from flexarm_msgs_cfg.cdr import LengthError, NamesError, reorder_by_name
from flexarm_msgs_cfg.contract import Reject, Rejection

# the guard's rejection counters, in /diagnostics order (rejected_<kind>)
REASONS = tuple(r.value for r in (Reject.NONFINITE, Reject.LENGTH, Reject.NAMES,
                                  Reject.STALE, Reject.MALFORMED, Reject.KIND))


@dataclass
class CommandGuard:
    joint_names: tuple
    effort_limit: tuple                  # N m per joint, > 0 (inf: no limit)
    command_timeout_ns: int              # real-time: no fresh command for this long -> zero torque
    track_samples: bool = False          # stamped commands must answer a recent `sample`
    max_samples: int = 4096              # samples remembered (bounded memory)
    rejected: dict = field(default_factory=lambda: dict.fromkeys(REASONS, 0))
    accepted: int = 0
    clamped: int = 0
    timeouts: int = 0
    last_rejection: Rejection | None = None
    _tau: list = field(default_factory=list)
    _stamp_ns: int = -1                  # stamp of the newest accepted command
    _received_ns: int = -1               # when it was accepted (the guard's clock)
    _timed_out: bool = True
    _samples: OrderedDict = field(default_factory=OrderedDict)   # stamp -> published at

    def __post_init__(self):
        if len(self.effort_limit) != len(self.joint_names):
            raise ValueError(f"effort_limit: expected {len(self.joint_names)} values, got "
                             f"{list(self.effort_limit)}")
        for i, v in enumerate(self.effort_limit):
            if not (v > 0):
                raise ValueError(f"effort_limit[{i}]: must be > 0, got {v!r}")
        if not self.command_timeout_ns > 0:
            raise ValueError(f"command_timeout: must be > 0, got {self.command_timeout_ns} ns")
        self._tau = [0.0] * len(self.joint_names)
        self._index = {n: i for i, n in enumerate(self.joint_names)}

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    @property
    def stamp_ns(self) -> int:
        """Stamp of the newest accepted command (-1: none yet)."""
        return self._stamp_ns

    def reject(self, reason: Reject, detail: str) -> Rejection:
        """Count a rejection (also for what the node could not decode: ``malformed``) and keep
        it as `last_rejection`; returns it (its kind and detail: no caller splits a text)."""
        self.rejected[reason] += 1
        self.last_rejection = rejection = Rejection(Reject(reason), detail)
        return rejection

    def sample(self, stamp_ns: int, now_ns: int) -> None:
        """Register a published state sample: stamped commands may answer it until
        ``command_timeout`` after ``now_ns`` (with ``track_samples``)."""
        self._samples[stamp_ns] = now_ns
        if len(self._samples) > self.max_samples:
            self._samples.popitem(last=False)

    def validate(self, names, effort) -> tuple[bool, Rejection | None, list]:
        """Structure, finiteness and clamping only (no time; no state change but the counters):
        (ok, the rejection or None, tau in joint order, clamped to effort_limit)."""
        n = len(self.joint_names)
        if names is not None and tuple(names) != tuple(self.joint_names):
            try:      # any order, by name; exactly the joints
                effort = reorder_by_name(names, effort, self.joint_names, exact=True).tolist()
            except NamesError:
                return False, self.reject(Reject.NAMES, f"got {list(names)}, expected "
                                                        f"{list(self.joint_names)}"), []
            except LengthError:
                return False, self.reject(Reject.LENGTH, f"{len(effort)} efforts for {n} "
                                                         "joints"), []
        if len(effort) != n:
            return False, self.reject(Reject.LENGTH, f"{len(effort)} efforts for {n} joints"), []
        for i, v in enumerate(effort):
            if not math.isfinite(v):
                return False, self.reject(Reject.NONFINITE, f"effort[{i}] = {v!r}"), []
        tau = []
        clamped = False
        for v, lim in zip(effort, self.effort_limit):
            c = min(max(float(v), -lim), lim)
            clamped |= c != v
            tau.append(c)
        if clamped:
            self.clamped += 1
        return True, None, tau

    def offer(self, names, effort, stamp_ns: int, now_ns: int,
              state_stamp_ns: int | None = None) -> tuple[bool, Rejection | None]:
        """Validate a command; returns (accepted, the rejection or None). ``names`` may be None
        for an unnamed input (Float64MultiArray), which is then taken in joint order."""
        ok, why, tau = self.validate(names, effort)
        if not ok:
            return False, why
        ok, why = self.check_stamp(stamp_ns, now_ns, state_stamp_ns, names is not None)
        if not ok:
            return ok, why
        self._tau = tau
        self._stamp_ns, self._received_ns = stamp_ns, now_ns
        self._timed_out = False
        self.accepted += 1
        return True, None

    def check_stamp(self, stamp_ns: int, now_ns: int, state_stamp_ns: int | None = None,
                    stamped: bool = True, max_age_ns: int | None = None
                    ) -> tuple[bool, Rejection | None]:
        """Is a command answering the state ``stamp_ns`` fresh? (stale: older than the newest
        accepted; beyond ``max_age_ns``, default ``command_timeout``, behind ``state_stamp_ns``;
        with ``track_samples`` and ``stamped``: no state this driver published within
        ``max_age_ns``.)"""
        max_age = self.command_timeout_ns if max_age_ns is None else max_age_ns
        if stamp_ns < self._stamp_ns:
            return False, self.reject(Reject.STALE, f"stamp {stamp_ns} ns older than the last "
                                                    f"accepted {self._stamp_ns} ns")
        if state_stamp_ns is not None and state_stamp_ns - stamp_ns > max_age:
            return False, self.reject(Reject.STALE, f"answers a state "
                                                    f"{(state_stamp_ns - stamp_ns) / 1e6:.3f} "
                                                    "ms old, beyond command_timeout")
        if self.track_samples and stamped:
            published = self._samples.get(stamp_ns)
            if published is None:
                return False, self.reject(Reject.STALE, f"stamp {stamp_ns} ns is no state this "
                                                        "driver published recently")
            if now_ns - published > max_age:
                return False, self.reject(Reject.STALE, f"answers a state published "
                                                        f"{(now_ns - published) / 1e6:.3f} ms "
                                                        f"ago, beyond {max_age / 1e6:g} ms")
        return True, None

    def accept_stamp(self, stamp_ns: int, now_ns: int) -> None:
        """A command answering ``stamp_ns`` was accepted (counted; older ones are stale now)."""
        self._stamp_ns, self._received_ns = stamp_ns, now_ns
        self._timed_out = False
        self.accepted += 1

    @property
    def tau(self) -> list:
        """The torque of the newest accepted effort command (joint order, clamped)."""
        return list(self._tau)

    def torque(self, now_ns: int) -> tuple[list, bool]:
        """The torque to apply now and whether it is fresh (False: zero after a timeout)."""
        if self._received_ns < 0 or now_ns - self._received_ns > self.command_timeout_ns:
            if not self._timed_out:
                self.timeouts += 1
                self._timed_out = True
            return [0.0] * len(self.joint_names), False
        return list(self._tau), True

    @property
    def in_timeout(self) -> bool:
        """True while zero torque is applied for want of a fresh command (as of the last
        `torque` call)."""
        return self._timed_out

    def drop_command(self) -> None:
        """Forget the command in force (torque disabled, re-enabled): zero until a fresh one.
        The newest accepted stamp is kept (older commands stay stale)."""
        self._received_ns = -1
        self._timed_out = True
        self._tau = [0.0] * len(self.joint_names)

    def counters(self) -> dict:
        """For /diagnostics."""
        d = {f"rejected_{k}": v for k, v in self.rejected.items()}
        d.update(rejected_commands=self.rejected_total, accepted_commands=self.accepted,
                 clamped_commands=self.clamped, command_timeouts=self.timeouts,
                 last_rejection=str(self.last_rejection or ""))   # its log line
        return d


class PlantInput:
    """The simulated plant's command intake (ROS-free; the node receives, this decides): which
    command answers the awaited lock-step sample, which real-time command the `CommandGuard`
    accepts (validation, staleness) and hands to the `DriverTick` (apply rule, local feedback,
    hold, ramp), torque enable/disable (``~/set_active``: `DriverTick.stop` / `reset`), and the
    counters of /diagnostics.

    Lock-step: a valid command (effort or feedback, of an accepted kind) answers the sample whose
    stamp it carries, once (``answer``); a repeat, an unstamped array, or a command published
    before this plant was created (an earlier run's, ``source_ns`` < ``created_ns``) is ignored
    or stale. Real time: while the torque is disabled valid commands are counted and not
    applied."""

    TOPICS = ("effort_command", "effort_controller_commands", "feedback_command")

    def __init__(self, guard: CommandGuard, driver, lockstep: bool, active: bool = True,
                 created_ns: int = 0):
        self.guard = guard
        self.driver = driver             # flexarm_plant.driver.DriverTick
        self.lockstep = lockstep
        self.active = active
        self.created_ns = created_ns
        self.received = dict.fromkeys(self.TOPICS, 0)
        self.ignored = 0                 # lock-step: valid commands answering no awaited stamp
        self.ignored_inactive = 0        # valid commands while the torque is disabled
        self.activations = self.deactivations = 0
        self.awaited = None              # lock-step: the stamp whose answer is awaited
        self.answer = None               # lock-step: tau or FeedbackCommand for `awaited`
        self._codec = cdr.JointStateCodec(guard.joint_names, ("effort",))
        self.timeouts = 0                # entries into the soft stop for want of a command
        self.entered_timeout = False     # ... at the last tick
        self._was_timeout = False
        if not active:
            driver.stop(0, "inactive")

    def await_stamp(self, stamp_ns: int) -> None:
        """Lock-step: from now on the answer to ``stamp_ns`` is awaited."""
        self.awaited, self.answer = stamp_ns, None

    def take_message(self, topic: str, data: bytes, now_ns: int, source_ns=None,
                     last_state_ns: int = 0) -> tuple[bool, Rejection | None, int | None]:
        """A serialized command of ``topic`` (never raises): decoded, then as `take` or
        `take_feedback`; returns (taken, the rejection or None, its stamp or None). Not taken
        with no rejection: valid but ignored (lock-step: no awaited answer; torque disabled)."""
        self.received[topic] += 1
        try:
            if topic == "feedback_command":
                cmd = cdr.decode_feedback(data)
                return (*self.take_feedback(cmd, now_ns, source_ns), cmd.stamp_ns)
            if topic == "effort_controller_commands":    # judged by arrival
                names, stamp = None, None
                effort = cdr.decode_float64_multiarray(data)[2].tolist()
            elif self._codec.is_own_layout(data):
                stamp, f = self._codec.decode(data)
                names, effort = self.guard.joint_names, f["effort"].tolist()
            else:
                rec = cdr.decode_joint_state(data)
                stamp, names, effort = rec.stamp_ns, rec.names, rec.effort.tolist()
        except cdr.CdrError as exc:
            return False, self.guard.reject(exc.reason, str(exc)), None
        return (*self.take(names, effort, stamp, now_ns, source_ns, last_state_ns), stamp)

    def _lockstep_answer(self, stamp_ns, answer, source_ns) -> tuple[bool, None]:
        if stamp_ns is None:                 # an array cannot answer a lock-step sample
            self.ignored += 1
            return False, None
        if source_ns is not None and source_ns < self.created_ns:
            self.guard.reject(Reject.STALE, "published before this plant started")
            return False, None
        if stamp_ns == self.awaited and self.answer is None:
            self.answer = answer
            self.guard.accept_stamp(stamp_ns, 0)
            return True, None
        self.ignored += 1                    # a repeated answer to an earlier state (or kind)
        return False, None

    def take(self, names, effort, stamp_ns, now_ns: int, source_ns=None,
             last_state_ns: int = 0) -> tuple[bool, Rejection | None]:
        """A decoded effort command (``names`` None: an unnamed array, ``stamp_ns`` None: judged
        by arrival, taken as answering ``last_state_ns``); ``now_ns`` on the driver's clock.
        Returns (taken, the rejection or None)."""
        g = self.guard
        if self.driver.accept == "feedback":
            return False, g.reject(Reject.KIND, "effort commands are not accepted (accept = "
                                                "feedback)")
        if self.lockstep or not self.active:
            ok, why, tau = g.validate(names, effort)
            if not ok:
                return False, why
            if self.lockstep:
                return self._lockstep_answer(stamp_ns, np.array(tau), source_ns)
            self.ignored_inactive += 1           # torque disabled: valid, but not applied
            return False, None
        stamp = last_state_ns if stamp_ns is None else stamp_ns
        ok, why = g.offer(names, effort, stamp, now_ns)
        if ok:
            self.driver.offer_effort(g.tau, now_ns, stamp)
        return ok, why

    def take_feedback(self, cmd, now_ns: int, source_ns=None) -> tuple[bool, Rejection | None]:
        """A decoded feedback command (flexarm_msgs_cfg.feedback.FeedbackCommand): (taken, the
        rejection or None)."""
        g = self.guard
        if self.driver.accept == "effort":
            return False, g.reject(Reject.KIND, "feedback commands are not accepted (accept = "
                                                "effort)")
        bad = cmd.check()
        if bad is not None:    # a kind the guard does not count (stamp) is a malformed command
            return False, g.reject(bad.reason if bad.reason in g.rejected else Reject.MALFORMED,
                                   bad.detail)
        if self.lockstep:
            return self._lockstep_answer(cmd.stamp_ns, cmd, source_ns)
        if not self.active:
            self.ignored_inactive += 1
            return False, None
        # a late local law is still the best one there is (it was shown stable with 500
        # periods of delay): it is taken while it may be held, not only for command_timeout
        ok, why = g.check_stamp(cmd.stamp_ns, now_ns, max_age_ns=max(
            g.command_timeout_ns, self.driver.hold_timeout_ns))
        if ok:
            g.accept_stamp(cmd.stamp_ns, now_ns)
            self.driver.offer_feedback(cmd, now_ns, checked=True)   # (checked above)
        return ok, why

    def tick(self, now_ns: int, x, t_ns: int):
        """The torque from this tick on (`DriverTick.tick` with the driver's fresh x and
        clock); lock-step: the awaited answer is offered first (applied at this tick)."""
        if self.lockstep and self.active and self.answer is not None:
            if isinstance(self.answer, np.ndarray):
                self.driver.offer_effort(self.answer, now_ns, self.awaited)
            else:
                self.driver.offer_feedback(self.answer, now_ns, checked=True)  # take_feedback
        tau = self.driver.tick(now_ns, x, t_ns)
        timeout = self.in_timeout and self.guard.accepted > 0
        self.entered_timeout = timeout and not self._was_timeout
        self.timeouts += self.entered_timeout
        self._was_timeout = timeout
        return tau

    @property
    def in_timeout(self) -> bool:
        """No fresh command within ``hold_timeout``: ramping down or stopped (torque enabled)."""
        return self.active and self.driver.state in ("ramping", "stopped")

    def set_active(self, active: bool, now_ns: int = 0) -> str:
        """``~/set_active``: the response's message."""
        if active == self.active:
            return f"already {'active' if active else 'inactive'}"
        self.active = active
        self._was_timeout = True         # zero until a fresh command: not a timeout
        if active:
            self.activations += 1
            self.driver.reset()          # nothing from before counts: zero until a fresh one
            return "active: torque enabled (zero until a fresh valid command)"
        self.deactivations += 1
        self.driver.stop(now_ns, "inactive")
        return ("inactive: torque disabled (ramped to zero over ramp_time; states are still "
                "published)")

    def status(self, running_realtime: bool, hold_timeout_s: float,
               ramp_time_s: float) -> tuple[int, str]:
        """(level, message) of /diagnostics."""
        if not self.active:
            return 1, "inactive: torque disabled (~/set_active)"
        if running_realtime and self.in_timeout:
            if not self.guard.accepted:
                return 1, "zero torque: no valid command yet"
            return 1, (f"command timeout: {self.driver.state} (no fresh valid command for > "
                       f"hold_timeout {hold_timeout_s:g} s: ramp to zero over {ramp_time_s:g} s)")
        return 0, "running"

    def counters(self, realtime: bool) -> dict:
        d = {"commands_received": sum(self.received.values()),
             "commands_received_effort_command": self.received["effort_command"],
             "commands_received_effort_controller": self.received["effort_controller_commands"],
             "commands_received_feedback": self.received["feedback_command"]}
        d.update(self.guard.counters())
        drv = self.driver.counters()
        drv["command_activations"] = drv.pop("activations")
        d.update(drv, command_timeouts=self.timeouts,
                 ignored_commands=self.ignored, ignored_inactive=self.ignored_inactive,
                 torque_enabled=self.active, in_timeout=bool(realtime and self.in_timeout),
                 activations=self.activations, deactivations=self.deactivations)
        return d
