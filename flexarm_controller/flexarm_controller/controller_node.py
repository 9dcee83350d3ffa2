"""ROS 2 node ``flexarm_controller``: a shell around `ControlStep` (assembly.py: sample assembly,
time, multi-rate, prediction, resuming, soft stops, the `StateSupervisor`, `Controller.update`
and `.feedback`). Topics, parameters, timing and safety: docs/nodes.md.

Subscribes joint_states and flexarm/elastic_states (an empty delta' is estimated); publishes for
each state answered (at its own ``rate``) flexarm/feedback_command (tau0, x0, K, tau_t: the
local linear law, ``feedback_command``), flexarm/effort_command (JointState, stamped like the
state), effort_controller/commands (Float64MultiArray, for ros2_control), flexarm/desired_state,
and /diagnostics. Service ~/set_active (std_srvs/SetBool): false = stop commanding (the torque
ramped to zero over ``ramp_time``, then silence), true = clear a latched fault and resume. A
repeated stamp gets the cached answer again. The controller never imports the plant.
"""
from __future__ import annotations

import functools
import sys
import time

from flexarm_controller.assembly import (PUBLISHED, REJECT_REASONS, AnswerCodec, ControlStep,
                                         ControllerSettings, StallClock)
from flexarm_controller.controller import Controller
from flexarm_controller.preflight import node_verdict
from flexarm_controller.trajectories import trajectory_from_spec
from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.contract import Reject
from flexarm_msgs_cfg.node_support import (STOP, NodeShell, RateMeter, ros_now_ns, run_main,
                                           scenario_from_parameters, set_active_service)

MAX_WAIT_NS = 50_000_000
MAX_LAG_NS = 2_000_000       # a wake-up later than this: this process was stalled (not counted
                             # as time without states)


class ControllerNode(NodeShell):
    def __init__(self, args=None):
        super().__init__(contract.CONTROLLER_NODE, "controller")
        self.scenario, self.mode = sc, mode = scenario_from_parameters(self.params)
        # ranges: contract.PARAMETERS (NodeParameters); how the mode combines them: the settings
        self.settings = s = ControllerSettings.from_parameters(self.params.get,
                                                               mode == "realtime")
        model = sc.plant_model()
        traj = trajectory_from_spec(sc.trajectory)
        self.controller = Controller(sc.controller_model(model), sc.controller, traj)
        line = node_verdict(sc, s.preflight, s.feedback)   # the pre-flight check, own model
        if line is not None:
            self.log_at(*line)
        self.step = ControlStep.from_settings(self.controller, sc, model, s)
        self.supervisor, self.assembler = self.step.supervisor, self.step.assembler
        self.codec = AnswerCodec()
        rq = contract.qos("reader")
        self.pubs = {k: self.publisher(k, contract.TOPICS[k].name)
                     for k in PUBLISHED[0 if s.feedback else 1:]}
        # rmw's publish of serialized bytes itself: rclpy's Publisher.publish adds its handle's
        # context manager and two isinstance checks, 3 of the 5 us of a call measured (the
        # publishers live as long as the node; this thread is the only one that publishes)
        self._raw = {k: pub.handle.publish_raw for k, pub in self.pubs.items()}
        self.sub_js = self.loop.subscribe("joint_states", contract.JOINT_STATES, rq,
                                          functools.partial(self._on_state, 0))
        self.sub_es = self.loop.subscribe("elastic_states", contract.ELASTIC_STATES, rq,
                                          functools.partial(self._on_state, 1))
        self.srv_active = set_active_service(self.node, self._set_active)
        self.last_stamp = None       # last published stamp (cache key)
        self.cache = ()              # the serialized answer to it
        self.resent = self.zero_sent = 0
        self.published = dict.fromkeys(PUBLISHED, 0)
        self.received = {contract.JOINT_STATES: 0, contract.ELASTIC_STATES: 0}
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self.error = self.last_event = ""
        self._state_rate, self._command_rate = RateMeter(), RateMeter()
        self.clock = StallClock(MAX_LAG_NS)   # the receiver's clock (real time)
        self._ros_clock = ros_now_ns(self.node)
        self._config = s.config_values(sc, mode, self.supervisor)
        self._diagnostics(force=True)   # (also imports the message types now)

    def _set_active(self, active: bool) -> str:
        self._next_diag = 0
        self.last_event = "activated" if active else "deactivated"
        if active:
            msg = self.step.activate()
            self.log.info(f"{msg} (~/set_active)")
            return msg
        now = self.assembler.last_seen if self.mode == "lockstep" else self.clock.now()
        msg, zero = self.step.deactivate(now)
        if zero:
            self._send_zero(self.step.last_answered)
        self.log.warning(f"{msg} (~/set_active)")
        return msg

    # ----------------------------------------------------------------------- messages in
    def _on_state(self, part: int, data: bytes, info) -> None:
        """joint_states (``part`` 0) or elastic_states (1): checked and buffered only."""
        topic = (contract.JOINT_STATES, contract.ELASTIC_STATES)[part]
        self.received[topic] += 1
        try:
            stamp = self.assembler.add_message(part, data, skip_stamp=self.last_stamp)
        except cdr.CdrError as exc:
            self.rejected[exc.reason] += 1
            return self._warn(exc.reason, f"{topic} rejected: {exc}")
        if part == 0 and stamp == self.last_stamp:
            self._resend()

    # ----------------------------------------------------------------------- answers out
    def _resend(self) -> None:
        self.resent += 1
        for publish, data in self.cache:
            publish(data)

    def _publish(self, stamp: int, tau, q_d=None, q_dot_d=None, feedback=None) -> None:
        msgs = self.codec.encode(stamp, tau, q_d, q_dot_d,
                                 feedback if "feedback_command" in self.pubs else None)
        raw, published = self._raw, self.published
        cache = []
        for key, data in msgs:
            raw[key](data)
            published[key] += 1
            cache.append((raw[key], data))
        self.cache = cache
        self.step.sent(stamp, tau)
        self.last_stamp = stamp
        self._command_rate.count += 1

    def _send_zero(self, stamp) -> None:
        """A stop: zero torque once on both command topics (stamp = the last state's)."""
        self._publish(0 if stamp is None else stamp, (0.0, 0.0))
        self.zero_sent += 1

    def _ros_now(self):
        return self._ros_clock() if self.mode == "realtime" else None

    def _emit(self, a) -> None:
        """Publish what `ControlStep` answered (None: nothing to do)."""
        if a is None:
            return
        for level, text in a.log:
            self.log_at(level, text)
        if a.kind == "reject":
            self.rejected[Reject.FUTURE] += 1
            return self._warn(Reject.FUTURE, a.message)
        self._state_rate.count += a.from_state
        if a.event:
            self.last_event = a.event
            self._next_diag = 0
        if a.kind == "resend":
            self._resend()
        elif a.kind in ("stop", "error"):
            self.error = a.message if a.kind == "error" else self.error
            self._send_zero(a.stamp_ns)
        elif a.kind in ("command", "ramp"):
            self._publish(a.stamp_ns, a.tau, a.q_d, a.q_dot_d, a.feedback)

    def counters(self) -> dict:
        return {"resent": self.resent, "zero_commands": self.zero_sent,
                "states_received_joint": self.received[contract.JOINT_STATES],
                "states_received_elastic": self.received[contract.ELASTIC_STATES],
                "rejected_states": sum(self.rejected.values()),
                **{f"rejected_{k}": v for k, v in self.rejected.items()},
                "slipped_s": round(self.clock.slipped_ns * 1e-9, 6),
                **{f"published_{k}": v for k, v in self.published.items()},
                **self.step.counters()}

    def _diagnostics(self, force=False) -> None:
        if not self.diagnostics_due(force):
            return
        vals = {**self._config, "state_rate_hz": self._state_rate.rate(),
                "command_rate_hz": self._command_rate.rate(), "last_event": self.last_event,
                **self.counters()}
        stamp = self.last_stamp if (self.mode == "lockstep" and self.last_stamp is not None) \
            else time.time_ns()
        self.publish_diagnostics(stamp, *self.step.status(self.error), vals)

    # ----------------------------------------------------------------------- run
    def run(self) -> int:
        c = self.scenario.controller
        self.log.info(f"ready: {self.scenario.name}, law {c.law}, {c.discretization}, "
                      f"{c.rate_hz:g} Hz, {self.mode}; waiting for states on "
                      f"{self.sub_js.topic_name} and {self.sub_es.topic_name}")
        realtime = self.mode == "realtime"
        self.prepare_run(realtime, self.settings.sched_priority)
        sup, clock = self.supervisor, self.clock
        while not STOP.stopped and not self.error:
            due = sup.deadline_ns() if realtime else None
            wait = MAX_WAIT_NS if due is None else max(0, min(MAX_WAIT_NS, due - clock.now()))
            clock.before_wait(wait)
            self.loop.spin_once(wait)
            if realtime:
                clock.after_wait()
            if self.assembler.pending:
                self._emit(self.step.update(clock.now(), self._ros_now()))
            if realtime:
                self._emit(self.step.stale(clock.now()))
            self._diagnostics()
        code = 0
        if self.error:
            self.log.error(self.error)
            self._diagnostics(force=True)
            code = 1
        self.finish(list(self.pubs.values()), self.settings.stats_file,
                    {"mode": self.mode, "scenario": self.scenario.name, "error": self.error,
                     **self.counters()}, contract.CONTROLLER_NODE)
        return code


def main(args=None) -> int:
    return run_main(contract.CONTROLLER_NODE, lambda a: ControllerNode(a).run(), args)


if __name__ == "__main__":
    sys.exit(main())
