"""The controller side of the loop without ROS: state samples in, answers out.

The node's subscriptions only decode and buffer (`SampleAssembler.add`); `ControlStep.update`
(ros2_controllers' ``update(time, period)``, apart from the messages) takes the newest complete
sample and decides what to answer. Both are driven with made-up stamps and clocks in
tests/unit/test_assembly.py.

`SampleAssembler` pairs a joint_states and an elastic_states sample by their stamp; the newest
complete pair is the one answered, older ones (and halves of them) are *superseded*. A driver
that leaves the elastic velocity empty gets delta' from a backward difference of consecutive
elastic samples (their stamps): 0 at the first sample, after the stamps went back and after a
gap longer than the stale limit. Lock-step: a stamp older than the last one looked at means the
plant restarted.

`ControlStep` runs one sample through the `StateSupervisor` and the `Controller`:
time is the stamp of the state, t = (stamp - origin) * 1e-9, origin 0 in lock-step (the plant's
sim time starts at 0, so t is exactly the offline simulator's) and the first answered stamp in
real time. A restart (lock-step) restarts the controller too (delta_d = 0, Gl. 3.25). With
``predict_periods`` (real time) the answer is computed for the state the controller's model
predicts that many periods ahead under the commands still in flight (`Controller.predict`). On
resuming after a stop (and at the first real-time command: a real arm need not be at rest)
delta_d, delta_d' restart from the measured delta, delta'; theta_d(t) goes on.
"""
from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.contract import Reject
from flexarm_msgs_cfg.feedback import FeedbackCommand
from flexarm_msgs_cfg.robot import COORD_NAMES, JOINT_NAMES, MODE_NAMES, N

from .controller import Controller, ControllerError
from .supervisor import StateSupervisor

_HDR = 4                     # CDR encapsulation header: a message's stamp follows it
MAX_PENDING = 64             # stamps buffered while waiting for their other half


@dataclass
class Sample:
    """A complete state sample: q = [theta, delta], q' (6 each) at ``stamp_ns``."""
    stamp_ns: int
    q: np.ndarray
    q_dot: np.ndarray
    restarted: bool = False      # lock-step: the stamps went back (the plant restarted)
    x: np.ndarray | None = None  # [q, q'] (`SampleAssembler.take`: q and q_dot are its views)


class SampleAssembler:
    """Pairs joint and elastic samples by stamp (see the module docstring)."""

    def __init__(self, lockstep: bool, stale_ns: int, max_pending: int = MAX_PENDING):
        self.lockstep = lockstep
        self.stale_ns = stale_ns
        self.max_pending = max_pending
        self.pending = {}            # stamp -> [(theta, theta') or None, (delta, delta') or None]
        self.last_seen = None        # the last stamp taken
        self.superseded = 0
        self.restarts = 0
        self.estimated_rates = 0
        self._prev_delta = None      # (stamp, delta) of the last elastic sample taken
        req = ("position", "velocity")
        self._codecs = (cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields,
                                            required=req),
                        cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields,
                                            required=req))
        self._delta_only = cdr.JointStateCodec(MODE_NAMES, ("position",))

    def add_message(self, part: int, data: bytes, skip_stamp=None) -> int:
        """Buffer a serialized joint_states (``part`` 0) or elastic_states (1) message; any
        JointState with these names and fields is accepted (our own layout by the fast path).
        Returns its stamp; a stamp equal to ``skip_stamp`` (already answered) is not buffered.
        Raises `cdr.CdrError` (its ``reason``: malformed, names, length)."""
        codec = self._codecs[part]
        if codec.is_own_layout(data):
            # one check, then floats at fixed offsets (`take` builds the sample's arrays)
            stamp, v = codec.decode_own(data)
            if stamp != skip_stamp:
                n = codec.n
                self.add(stamp, part, v[:n], v[n:])
            return stamp
        rec = cdr.decode_joint_state(data)
        if part == 1 and len(rec.velocity) == 0:     # a driver without delta': estimated
            stamp, f = self._delta_only.select(rec)
            f = {"position": f["position"], "velocity": None}
        else:
            stamp, f = codec.select(rec)
        if stamp != skip_stamp:
            self.add(stamp, part, f["position"], f["velocity"])
        return stamp

    def add(self, stamp_ns: int, part: int, position, velocity) -> None:
        """Buffer half a sample: ``part`` 0 = joint (theta, theta'), 1 = elastic (delta, delta';
        ``velocity`` None: estimated when the sample is taken); arrays or tuples of floats."""
        entry = self.pending.get(stamp_ns)
        if entry is None:
            if len(self.pending) >= self.max_pending:
                self.pending.pop(min(self.pending))
                self.superseded += 1
            entry = self.pending[stamp_ns] = [None, None]
        entry[part] = (position, velocity)

    def take(self) -> Sample | None:
        """The newest complete sample (removed with every older stamp), or None. Real time:
        a complete sample stamped before the last one taken comes first, alone (newer ones
        wait for the next `take`): stamps that went back are the supervisor's to see, even
        when newer samples arrived with them."""
        pending = self.pending
        if len(pending) == 1:
            # the usual case (both halves of one tick, nothing older): the general case's
            # result without its three list passes
            ((best, entry),) = pending.items()
            if entry[0] is None or entry[1] is None:
                return None
            pending.clear()
        else:
            complete = [s for s, e in pending.items() if e[0] is not None and e[1] is not None]
            if not complete:
                return None
            back = [s for s in complete if self.last_seen is not None and s < self.last_seen] \
                if not self.lockstep else []
            best = min(back) if back else max(complete)
            entry = pending.pop(best)
            if not back:
                for s in [s for s in pending if s < best]:
                    self.superseded += 1     # an older sample (or half of one) never looked at
                    del pending[s]
        (theta, theta_dot), (delta, delta_dot) = entry
        restarted = self.lockstep and self.last_seen is not None and best < self.last_seen
        if restarted:
            self.restarts += 1
            self._prev_delta = None
        if type(theta) is type(theta_dot) is type(delta) is type(delta_dot) is tuple:
            # our own layout (`add_message`): one array of [q, q'] from the floats
            x = np.array(theta + delta + theta_dot + delta_dot, float)
        else:
            x = np.empty(2 * N)
            x[:2], x[2:N] = theta, delta
            x[N:N + 2] = theta_dot
            x[N + 2:] = self._delta_rate(best, delta) if delta_dot is None else delta_dot
        return Sample(best, x[:N], x[N:], restarted, x)

    def seen(self, sample: Sample) -> None:
        """``sample`` was looked at (not refused as from the future): the reference of restart
        detection and of the next delta' difference."""
        delta = sample.q[2:]
        if all(map(math.isfinite, delta.tolist())):     # (np.isfinite: 4x the time)
            self._prev_delta = (sample.stamp_ns, delta.copy())
        self.last_seen = sample.stamp_ns

    def _delta_rate(self, stamp: int, delta) -> np.ndarray:
        """delta' by a backward difference (docs/hardware.md section 1)."""
        self.estimated_rates += 1
        prev = self._prev_delta
        if prev is None or stamp <= prev[0] or stamp - prev[0] > self.stale_ns:
            return np.zeros(len(delta))
        return (np.asarray(delta) - prev[1]) / ((stamp - prev[0]) * 1e-9)

    def counters(self) -> dict:
        return {"superseded_states": self.superseded, "restarts": self.restarts,
                "delta_rate_estimated": self.estimated_rates}


def _floats(values) -> list:
    """``values`` flat (row-major) as Python floats, for struct (ndarray.tolist: one C loop)."""
    if type(values) is not np.ndarray:
        values = np.asarray(values, float)
    return values.ravel().tolist()


def _packer(template: bytes, parts) -> tuple[struct.Struct, list]:
    """One `struct.Struct` for a whole message of fixed layout: ``parts`` [(offset, code,
    bytes)] are the variable fields in order, the template's bytes before, between and after
    them become fixed-length string fields (their values, ``consts``: len(parts) + 1 of them,
    b"" where two parts touch)."""
    fmt, consts, at = "<", [], 0
    for off, code, size in parts:
        if off < at:
            raise ValueError(f"overlapping fields at byte {off}")
        fmt += f"{off - at}s{code}"
        consts.append(template[at:off])
        at = off + size
    fmt += f"{len(template) - at}s"
    consts.append(template[at:])
    st = struct.Struct(fmt)
    if st.size != len(template):
        raise ValueError(f"layout of {st.size} bytes for a template of {len(template)}")
    return st, consts


class AnswerCodec:
    """The serialized messages of an answer, as (topic key, bytes) in publication order: the
    feedback command first (a driver taking both applies it, not the plain effort of the same
    stamp), flexarm/effort_command, effort_controller/commands, flexarm/desired_state.

    The layouts are the cdr codecs' templates (`cdr.FeedbackCodec`, `cdr.JointStateCodec`,
    `cdr.Float64ArrayCodec`), each precomputed once as one `struct.Struct` over the whole
    message (`_packer`), so an answer is one stamp split and one pack per message, no template
    copy and numpy view per field (the same bytes: tests/unit/test_assembly.py)."""

    def __init__(self):
        from flexarm_msgs_cfg.feedback import STATE_NAMES
        stamp = (_HDR, "iI", 8)
        cmd = cdr.JointStateCodec(JOINT_NAMES, ("effort",))
        self._cmd, self._cmd_c = _packer(cmd.template,
                                         [stamp, (cmd.offsets["effort"], "2d", 16)])
        des = cdr.JointStateCodec(COORD_NAMES, ("position", "velocity"))
        self._des, self._des_c = _packer(
            des.template, [stamp] + [(des.offsets[f], f"{N}d", 8 * N) for f in des.fields])
        arr = cdr.Float64ArrayCodec(2)
        self._arr, self._arr_c = _packer(arr.encode((0.0, 0.0)), [(arr.offset, "2d", 16)])
        fb = cdr.FeedbackCodec(JOINT_NAMES, STATE_NAMES)
        self._fb, self._fb_c = _packer(fb.template, [stamp] + [
            (fb.offsets[a], f"{fb.lengths[a]}d", 8 * fb.lengths[a]) for a in fb.ARRAYS])

    def encode(self, stamp: int, tau, q_d=None, q_dot_d=None, feedback=None) -> list:
        sec, nsec = cdr.split_stamp(stamp)
        t = _floats(tau)
        out = []
        if feedback is not None:
            c = self._fb_c
            fs = (sec, nsec) if feedback.stamp_ns == stamp else cdr.split_stamp(feedback.stamp_ns)
            out.append(("feedback_command", self._fb.pack(
                c[0], *fs, c[1], *_floats(feedback.tau0), c[2], *_floats(feedback.x0), c[3],
                *_floats(feedback.K), c[4], *_floats(feedback.tau_t), c[5])))
        c = self._cmd_c
        out.append(("effort_command", self._cmd.pack(c[0], sec, nsec, c[1], *t, c[2])))
        c = self._arr_c
        out.append(("effort_controller_commands", self._arr.pack(c[0], *t, c[1])))
        if q_d is not None:
            c = self._des_c
            out.append(("desired_state", self._des.pack(
                c[0], sec, nsec, c[1], *_floats(q_d), c[2],
                *(_floats(q_dot_d) if q_dot_d is not None else [0.0] * N), c[3])))
        return out


class StallClock:
    """The receiver's running clock (real time): monotonic time minus the time this process
    was not run (a wake-up more than ``max_lag_ns`` later than asked for: a stall of the whole
    machine stalls the driver too, so that time does not count as time without states)."""

    def __init__(self, max_lag_ns: int, clock=None):
        import time
        self.clock = clock or time.monotonic_ns
        self.max_lag_ns = max_lag_ns
        self.slipped_ns = 0
        self._asked = None

    def now(self) -> int:
        return self.clock() - self.slipped_ns

    def before_wait(self, wait_ns: int) -> None:
        self._asked = (self.clock(), wait_ns)

    def after_wait(self) -> None:
        t0, wait = self._asked
        late = self.clock() - t0 - wait
        if late > self.max_lag_ns:
            self.slipped_ns += late


@dataclass
class Answer:
    """What the node publishes for a sample. ``kind``: "command" (tau, q_d, q_dot_d, and the
    feedback command when on), "ramp" (a stop's soft ramp: tau, and a feedback command of that
    constant torque), "resend" (the cached answer to a repeated stamp), "stop" (zero torque
    once), "reject" (a state from the future: counted, nothing sent), "hold" / "skip" (nothing
    sent; "skip": not due at the controller's own rate), "error" (the controller failed: zero
    torque once, then the node ends)."""
    kind: str
    stamp_ns: int
    tau: np.ndarray | None = None
    q_d: np.ndarray | None = None
    q_dot_d: np.ndarray | None = None
    feedback: FeedbackCommand | None = None
    message: str = ""            # for the log ("" = nothing to say)
    event: str = ""              # for /diagnostics' last_event
    log: list = field(default_factory=list)   # (level, text): info/warning/error lines
    from_state: bool = True      # False: a stop between states (staleness)


# the states rejected, by kind (rejected_<kind> in /diagnostics, in this order)
REJECT_REASONS = tuple(r.value for r in (Reject.MALFORMED, Reject.NAMES, Reject.LENGTH,
                                         Reject.FUTURE))
PUBLISHED = ("feedback_command", "effort_command", "effort_controller_commands",
             "desired_state")


@dataclass(frozen=True)
class ControllerSettings:
    """The controller node's parameters besides the scenario's (names and units of
    contract.PARAMETERS, each value validated there by NodeParameters), as the mode uses
    them: ``predict_periods`` only in real time, no feedback command with a prediction."""

    realtime: bool
    sched_priority: int
    stats_file: str
    preflight: str
    stale_periods: int
    resume_samples: int
    v_max: float               # rad/s (0: the model's)
    delta_bound: float         # m (0: the model's)
    predict_periods: int
    ramp_time: float           # s
    feedback: bool             # also publish flexarm/feedback_command
    start_active: bool

    @classmethod
    def from_parameters(cls, get, realtime: bool) -> "ControllerSettings":
        """From ``get(name)``, the validated parameter."""
        predict = get("predict_periods") if realtime else 0
        return cls(realtime, get("sched_priority"), get("stats_file"), get("preflight"),
                   get("stale_periods"), get("resume_samples"), get("v_max"),
                   get("delta_bound"), predict, get("ramp_time"),
                   bool(get("feedback_command") and not predict), get("start_active"))

    def config_values(self, scenario, mode: str, sup: StateSupervisor) -> dict:
        """The fixed values of /diagnostics (the run's configuration)."""
        c = scenario.controller
        return {"mode": mode, "scenario": scenario.name, "law": c.law,
                "discretization": c.discretization, "rate_hz": c.rate_hz,
                "stale_periods": sup.stale_periods, "resume_samples": sup.resume_samples,
                "v_max": sup.v_max, "delta_bound": sup.delta_bound,
                "feedback_command": self.feedback, "ramp_time_s": self.ramp_time}


class ControlStep:
    """One controller update per sample (see the module docstring)."""

    def __init__(self, controller: Controller, supervisor: StateSupervisor,
                 assembler: SampleAssembler, lockstep: bool, period_ns: int,
                 predict_periods: int = 0, feedback: bool = False, ramp_time_ns: int = 0):
        self.controller = controller
        self.supervisor = supervisor
        self.assembler = assembler
        self.lockstep = lockstep
        self.period_ns = period_ns
        self.predict_periods = predict_periods
        # the commands still in flight when a new one is computed (real time, predict_periods)
        self.in_flight = deque([np.zeros(2)] * predict_periods, maxlen=max(1, predict_periods))
        self.feedback = feedback     # also the feedback command (Controller.feedback)
        self.ramp_time_ns = int(ramp_time_ns)
        self.origin_ns = None
        self.last_answered = None    # stamp of the last command/stop sent
        self.last_tau = np.zeros(2)  # the torque of the last command sent
        self.answered = self.skipped = self.ramped = 0
        self._ramp = None            # a stop's ramp: (stamp it began at, torque it began from)
        self._next_due = None        # real time: the stamp from which the next answer is due
        self._prev_seen = None
        self._spacing_warned = False

    @classmethod
    def from_settings(cls, controller: Controller, scenario, model,
                      s: ControllerSettings) -> "ControlStep":
        """The step of the controller node: its `StateSupervisor` (real time: every check;
        lock-step: no staleness, which the plant paces, and a stop resumes at the next valid
        state, the plant waiting for an answer) and `SampleAssembler`; the controller's kernels
        compiled / loaded now, then started from Gl. (3.25)."""
        realtime, feedback = s.realtime, s.feedback
        period_ns = contract.period_ns(scenario.controller.rate_hz)
        sup = StateSupervisor(
            period_ns=period_ns, stale_periods=s.stale_periods, v_max=s.v_max,
            delta_bound=s.delta_bound or model.delta_bound,
            resume_samples=s.resume_samples if realtime else 1,
            stale_resumes_at_once=feedback,
            # gaps a driver holds through with its default hold_timeout continue the law
            stale_continue_ns=int(round(contract.default("hold_timeout") * 1e9)),
            model=controller.model)          # stops before H(q) of the model is lost
        if not s.start_active:
            sup.deactivate()
        x0 = np.asarray(scenario.x0, float)
        controller.update(0.0, x0[:N], x0[N:])
        if feedback:
            controller.feedback(0.0, x0[:N], x0[N:])
        controller.reset(0.0, t_origin=0.0)
        return cls(controller, sup, SampleAssembler(not realtime, sup.stale_ns), not realtime,
                   period_ns, s.predict_periods, feedback, int(round(s.ramp_time * 1e9)))

    def sent(self, stamp_ns: int, tau) -> None:
        """The node published ``tau`` for ``stamp_ns`` (a command, a ramp or a stop's zero)."""
        if self.predict_periods:
            self.in_flight.append(np.array(tau, float))
        self.last_answered = stamp_ns
        self.last_tau = np.array(tau, float)

    def begin_ramp(self, clock_ns: int) -> bool:
        """A stop (a fault of a state, deactivation) at ``clock_ns`` (lock-step: the state's
        stamp; real time: the receiver's clock): the torque ramps from the last command's to
        zero over ``ramp_time``, one command per state received. False: no ramp (ramp_time 0,
        or no torque to ramp from): the node sends zero at once."""
        if self.ramp_time_ns <= 0 or not np.any(self.last_tau):
            self._ramp = None
            return False
        self._ramp = (clock_ns, self.last_tau.copy())
        return True

    def activate(self) -> str:
        """``~/set_active`` true: clears a latched stop; the next valid state resumes."""
        sup = self.supervisor
        was = f" (cleared: {sup.fault})" if sup.fault else ""
        sup.reset()
        return f"active: resuming at the next valid state, delta_d = measured delta{was}"

    def deactivate(self, clock_ns) -> tuple[str, bool]:
        """``~/set_active`` false at ``clock_ns`` (as `begin_ramp`): (message, whether the node
        sends zero torque once now; else the torque ramps down with the next states)."""
        if not self.supervisor.deactivate():
            return "inactive: no commands until set_active true", False
        if clock_ns is not None and self.begin_ramp(clock_ns):
            return (f"inactive: torque ramped to zero over {self.ramp_time_ns * 1e-9:g} s, then "
                    "no commands until set_active true"), False
        return "inactive: zero torque sent once, no commands until set_active true", True

    def _ramp_answer(self, stamp: int, clock_ns: int, x, log) -> Answer:
        start, tau0 = self._ramp
        r = min(1.0, 1.0 - (clock_ns - start) / self.ramp_time_ns)
        if r <= 0.0:
            self._ramp = None
            return Answer("stop", stamp, tau=np.zeros(2), log=log)
        tau = r * tau0
        self.ramped += 1
        # K = 0: the ramp is open loop, x0 only labels the command; a stop caused by a
        # non-finite state must not put that state on the wire (the driver would reject the
        # whole command as non-finite and lose the ramp)
        x0 = np.nan_to_num(np.array(x, float), nan=0.0, posinf=0.0, neginf=0.0)
        fb = FeedbackCommand(stamp, tau.copy(), x0, np.zeros((2, 2 * N)),
                             np.zeros(2)) if self.feedback else None
        return Answer("ramp", stamp, tau=tau, feedback=fb, log=log)

    def _due(self, stamp: int) -> bool:
        """Real time: answer at the controller's own rate (the states may come faster: a 1 kHz
        driver, a 100 Hz controller), on a grid of its period from the first answer; a sample
        up to half the state spacing early counts as on time."""
        spacing = stamp - self._prev_seen if self._prev_seen is not None else self.period_ns
        self._prev_seen = stamp
        if self.lockstep or self._next_due is None:
            return True
        return stamp >= self._next_due - min(self.period_ns, max(spacing, 0)) // 2

    def _answered_at(self, stamp: int) -> None:
        nd = self._next_due
        self._next_due = stamp + self.period_ns if nd is None or stamp - nd >= self.period_ns \
            else nd + self.period_ns

    def update(self, now_ns: int, ros_now_ns: int | None = None) -> Answer | None:
        """Answer the newest complete sample, if any. ``now_ns``: the receiver's clock of the
        supervisor (staleness); ``ros_now_ns`` (real time): the ROS time now, to refuse states
        stamped in the future."""
        sample = self.assembler.take()
        if sample is None:
            return None
        sup = self.supervisor
        log = []
        stamp = sample.stamp_ns
        if sample.restarted:
            log.append(("info", f"state stamp went back ({self.assembler.last_seen} -> {stamp} "
                                "ns): the plant restarted; restarting the controller "
                                "(delta_d = 0)"))
            self.controller.reset(0.0, t_origin=0.0)
            self.origin_ns = self._next_due = self._ramp = None
            sup.restart(stamp)
        if not self.lockstep and ros_now_ns is not None:
            ahead = stamp - ros_now_ns
            if ahead > sup.stale_ns:
                return Answer("reject", stamp, message=f"state at {stamp} ns rejected: "
                              f"{ahead * 1e-6:.1f} ms ahead of this node's clock", log=log)
        self.assembler.seen(sample)
        q, q_dot = sample.q, sample.q_dot
        outcome = sup.observe(stamp, q, q_dot, now_ns)
        due = self._due(stamp)
        clock = stamp if self.lockstep else now_ns     # of a stop's ramp
        if outcome == "duplicate":
            return Answer("resend" if stamp == self.last_answered else "hold", stamp, log=log)
        if outcome == "stop":
            latched = sup.latched
            soft = self.begin_ramp(clock)
            how = f"torque ramped to zero over {self.ramp_time_ns * 1e-9:g} s" if soft \
                else "zero torque sent once"
            log.append(("error" if latched else "warning",
                        f"stopped ({sup.fault}{', latched: needs set_active' if latched else ''})"
                        f" at the state stamped {stamp} ns: {how}, then no commands until "
                        f"{'deactivate/activate' if latched else 'valid states return'}"))
            a = self._ramp_answer(stamp, clock, np.concatenate((q, q_dot)), log) if soft else \
                Answer("stop", stamp, tau=np.zeros(2), log=log)
            a.event = f"stopped: {sup.fault}"
            return a
        if outcome == "hold":
            if self._ramp is not None:
                return self._ramp_answer(stamp, clock, np.concatenate((q, q_dot)), log)
            return Answer("hold", stamp, log=log)
        self._ramp = None
        if outcome == "command" and not due:
            self.skipped += 1
            return Answer("skip", stamp, log=log)
        self._answered_at(stamp)
        first = self.origin_ns is None
        if first:
            self.origin_ns = 0 if self.lockstep else stamp
        elif (not self._spacing_warned and self.lockstep and self.last_answered is not None
              and stamp - self.last_answered != self.period_ns):
            self._spacing_warned = True
            log.append(("warning", f"state stamps {self.last_answered} -> {stamp} ns are not "
                                   f"one control period ({self.period_ns} ns) apart: are plant "
                                   "and controller at the same rate?"))
        t = (stamp - self.origin_ns) * 1e-9
        fb = None
        try:
            if self.predict_periods:
                # the command acts predict_periods later, the ones sent before act until then
                # (the supervisor judged the measured state above)
                for tau_held in tuple(self.in_flight):
                    q, q_dot = self.controller.predict(q, q_dot, tau_held, self.period_ns * 1e-9)
                t += self.predict_periods * self.period_ns * 1e-9
            event = ""
            if outcome == "resume" or (first and not self.lockstep):
                # (lock-step keeps Gl. (3.25) at the first command)
                self.controller.reset(t, q[2:], q_dot[2:])
                if outcome == "resume":
                    event = "resumed"
                    log.append(("info", f"resuming at t = {t:.3f} s: delta_d = measured delta"))
            elif outcome == "continue":
                event = "resumed"
                log.append(("info", f"continuing at t = {t:.3f} s: the driver held the last "
                                    "local law through the gap (delta_d goes on)"))
            if self.feedback:
                # tau0 is update's tau to the bit; K, tau_t at the controller state of the sample
                tau, K, tau_t, _internals, q_d, q_dot_d = self.controller.feedback(t, q, q_dot)
                x0 = sample.x if (sample.x is not None and q is sample.q) else \
                    np.concatenate((q, q_dot))        # (np.r_: 6x the time)
                fb = FeedbackCommand(stamp, tau, x0, K, tau_t)
            else:
                tau, _internals, q_d, q_dot_d = self.controller.update(t, q, q_dot)
        except ControllerError as exc:
            return Answer("error", stamp, tau=np.zeros(2),
                          message=f"controller stopped at t = {t:.6f} s: {exc}", log=log)
        self.answered += 1
        return Answer("command", stamp, tau, q_d, q_dot_d, feedback=fb, event=event, log=log)

    def stale(self, now_ns: int) -> Answer | None:
        """Between states (real time): a stop once they have gone stale (zero torque once,
        stamped like the last command: a driver that takes feedback commands keeps its own
        soft stop, the newer command it holds is not replaced)."""
        sup = self.supervisor
        if sup.tick(now_ns) != "stop":
            return None
        self._ramp = None
        return Answer("stop", self.last_answered or 0, tau=np.zeros(2),
                      event="stopped: stale", from_state=False,
                      log=[("warning", f"stopped (stale): no state for {sup.stale_periods} "
                                       f"periods ({sup.stale_ns * 1e-6:g} ms): zero torque sent "
                                       "once, no commands until valid states return")])
    def status(self, error: str = "") -> tuple[int, str]:
        """(level, message) of /diagnostics."""
        sup = self.supervisor
        if error:
            return 2, error
        if sup.latched:
            return 2, f"stopped: {sup.fault} (latched; deactivate/activate to resume)"
        if sup.fault == "inactive":
            return 1, "inactive (~/set_active false): not commanding"
        if not sup.active and sup.fault:
            return 1, f"stopped: {sup.fault} (resumes after {sup.resume_samples} valid states)"
        if not sup.active:
            return 0, "active: resuming at the next valid state"
        return 0, "running" if self.answered else "waiting for states"

    def counters(self) -> dict:
        return {"answered": self.answered, "skipped_states": self.skipped,
                "ramp_commands": self.ramped, **self.assembler.counters(),
                **self.supervisor.status()}
