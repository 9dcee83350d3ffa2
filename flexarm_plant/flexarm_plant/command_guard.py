"""What a driver does with effort commands before they reach the motors (docs/hardware.md).

ROS-free, so the simulated plant and any hardware driver in Python share it, and it is tested
without DDS. ros2_control's effort controller holds the last command forever when commands stop;
this guard does not:

- a command is *rejected* (counted by reason, never applied) when its names are not the joints',
  its length is wrong, a value is not finite, or it is *stale*: older than the newest accepted
  command, or (real-time) older than ``command_timeout`` against the state it should answer;
- an accepted command is *clamped* to ``effort_limit`` per joint (counted);
- without a fresh accepted command for ``command_timeout`` the torque is zero (each entry into
  that state is counted as a timeout).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

REASONS = ("nonfinite", "length", "names", "stale")


@dataclass
class CommandGuard:
    joint_names: tuple
    effort_limit: tuple                  # N m per joint, > 0 (inf: no limit)
    command_timeout_ns: int              # real-time: no fresh command for this long -> zero torque
    rejected: dict = field(default_factory=lambda: dict.fromkeys(REASONS, 0))
    accepted: int = 0
    clamped: int = 0
    timeouts: int = 0
    last_reason: str = ""
    _tau: list = field(default_factory=list)
    _stamp_ns: int = -1                  # stamp of the newest accepted command
    _received_ns: int = -1               # when it was accepted (the guard's clock)
    _timed_out: bool = True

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

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def _reject(self, reason: str, detail: str) -> tuple[bool, str]:
        self.rejected[reason] += 1
        self.last_reason = f"{reason}: {detail}"
        return False, self.last_reason

    def offer(self, names, effort, stamp_ns: int, now_ns: int,
              state_stamp_ns: int | None = None) -> tuple[bool, str]:
        """Validate a command; returns (accepted, reason). ``names`` may be None for an unnamed
        input (Float64MultiArray), which is then taken in joint order."""
        n = len(self.joint_names)
        if names is not None and tuple(names) != tuple(self.joint_names):
            if sorted(names) != sorted(self.joint_names):
                return self._reject("names", f"got {list(names)}, expected {list(self.joint_names)}")
            order = [list(names).index(j) for j in self.joint_names]   # any order, by name
            if len(effort) != n:
                return self._reject("length", f"{len(effort)} efforts for {n} joints")
            effort = [effort[i] for i in order]
        if len(effort) != n:
            return self._reject("length", f"{len(effort)} efforts for {n} joints")
        for i, v in enumerate(effort):
            if not math.isfinite(v):
                return self._reject("nonfinite", f"effort[{i}] = {v!r}")
        if stamp_ns < self._stamp_ns:
            return self._reject("stale", f"stamp {stamp_ns} ns older than the last accepted "
                                         f"{self._stamp_ns} ns")
        if state_stamp_ns is not None and state_stamp_ns - stamp_ns > self.command_timeout_ns:
            return self._reject("stale", f"answers a state {(state_stamp_ns - stamp_ns) / 1e6:.3f} "
                                         "ms old, beyond command_timeout")
        tau = []
        for v, lim in zip(effort, self.effort_limit):
            c = min(max(v, -lim), lim)
            if c != v:
                self.clamped += 1
            tau.append(float(c))
        self._tau = tau
        self._stamp_ns, self._received_ns = stamp_ns, now_ns
        self._timed_out = False
        self.accepted += 1
        return True, ""

    def torque(self, now_ns: int) -> tuple[list, bool]:
        """The torque to apply now and whether it is fresh (False: zero after a timeout)."""
        if self._received_ns < 0 or now_ns - self._received_ns > self.command_timeout_ns:
            if not self._timed_out:
                self.timeouts += 1
                self._timed_out = True
            return [0.0] * len(self.joint_names), False
        return list(self._tau), True

    def counters(self) -> dict:
        """For /diagnostics."""
        d = {f"rejected_{k}": v for k, v in self.rejected.items()}
        d.update(rejected_commands=self.rejected_total, accepted_commands=self.accepted,
                 clamped_commands=self.clamped, command_timeouts=self.timeouts,
                 last_rejection=self.last_reason)
        return d
