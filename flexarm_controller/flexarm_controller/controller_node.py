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

import numpy as np

from flexarm_controller.assembly import AnswerCodec, ControlStep, SampleAssembler, StallClock
from flexarm_controller.controller import Controller
from flexarm_controller.supervisor import StateSupervisor
from flexarm_controller.trajectories import trajectory_from_spec
from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.contract import Reject
from flexarm_msgs_cfg.node_support import (STOP, NodeShell, RateMeter, run_main,
                                           scenario_from_parameters, set_active_service)
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import N

MAX_WAIT_NS = 50_000_000
MAX_LAG_NS = 2_000_000       # a wake-up later than this: this process was stalled (not counted
                             # as time without states)
# the states rejected, by kind (rejected_<kind> in /diagnostics, in this order)
REJECT_REASONS = tuple(r.value for r in (Reject.MALFORMED, Reject.NAMES, Reject.LENGTH,
                                         Reject.FUTURE))


class ControllerNode(NodeShell):
    def __init__(self, args=None):
        super().__init__(contract.CONTROLLER_NODE, "controller")
        n, p = self.node, self.params
        self.scenario, self.mode = sc, mode = scenario_from_parameters(p)
        realtime = mode == "realtime"
        self.sched_priority = p.get("sched_priority")
        self.stats_file = p.get("stats_file")
        model = sc.plant_model()
        traj = trajectory_from_spec(sc.trajectory)
        self.controller = Controller(sc.controller_model(model), sc.controller, traj)
        self._preflight(p.get("preflight"))
        period_ns = contract.period_ns(sc.controller.rate_hz)
        stale_periods, resume_samples = p.get("stale_periods"), p.get("resume_samples")
        v_max, delta_bound = p.get("v_max"), p.get("delta_bound")   # ranges: contract.PARAMETERS
        predict_periods = p.get("predict_periods") if realtime else 0
        ramp_time = p.get("ramp_time")
        feedback = p.get("feedback_command") and not predict_periods
        # the supervisor (real time: every check; lock-step: no staleness, which the plant
        # paces, and a stop resumes at the next valid state, the plant waiting for an answer)
        self.supervisor = sup = StateSupervisor(
            period_ns=period_ns, stale_periods=stale_periods, v_max=v_max,
            delta_bound=delta_bound or model.delta_bound,
            resume_samples=resume_samples if realtime else 1,
            stale_resumes_at_once=bool(feedback),
            # gaps a driver holds through with its default hold_timeout continue the law
            stale_continue_ns=int(round(contract.default("hold_timeout") * 1e9)),
            model=self.controller.model)          # stops before H(q) of the model is lost
        if not p.get("start_active"):
            sup.deactivate()
        # compile / load the kernels now, then start from Gl. (3.25)
        x0 = np.asarray(sc.x0, float)
        self.controller.update(0.0, x0[:N], x0[N:])
        if feedback:
            self.controller.feedback(0.0, x0[:N], x0[N:])
        self.controller.reset(0.0, t_origin=0.0)
        self.assembler = SampleAssembler(not realtime, sup.stale_ns)
        self.step = ControlStep(self.controller, sup, self.assembler, not realtime, period_ns,
                                predict_periods, feedback, int(round(ramp_time * 1e9)))

        self.codec = AnswerCodec()
        rq = contract.qos("reader")
        self.pubs = {k: self.publisher(k, contract.TOPICS[k].name) for k in (
            ("feedback_command",) * bool(feedback) + ("effort_command",
                                                      "effort_controller_commands",
                                                      "desired_state"))}
        self.sub_js = self.loop.subscribe("joint_states", contract.JOINT_STATES, rq,
                                          functools.partial(self._on_state, 0))
        self.sub_es = self.loop.subscribe("elastic_states", contract.ELASTIC_STATES, rq,
                                          functools.partial(self._on_state, 1))
        self.srv_active = set_active_service(n, self._set_active)
        self.last_stamp = None       # last published stamp (cache key)
        self.cache = ()              # the serialized answer to it
        self.resent = self.zero_sent = 0
        self.published = dict.fromkeys(("feedback_command", "effort_command",
                                        "effort_controller_commands", "desired_state"), 0)
        self.received = {contract.JOINT_STATES: 0, contract.ELASTIC_STATES: 0}
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self.error = self.last_event = ""
        self._state_rate, self._command_rate = RateMeter(), RateMeter()
        self.clock = StallClock(MAX_LAG_NS)   # the receiver's clock (real time)
        c = sc.controller
        self._config = {"mode": mode, "scenario": sc.name, "law": c.law,
                        "discretization": c.discretization, "rate_hz": c.rate_hz,
                        "stale_periods": sup.stale_periods, "resume_samples": sup.resume_samples,
                        "v_max": sup.v_max, "delta_bound": sup.delta_bound,
                        "feedback_command": bool(feedback), "ramp_time_s": ramp_time}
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
        for pub, data in self.cache:
            pub.publish(data)

    def _publish(self, stamp: int, tau, q_d=None, q_dot_d=None, feedback=None) -> None:
        msgs = self.codec.encode(stamp, tau, q_d, q_dot_d,
                                 feedback if "feedback_command" in self.pubs else None)
        for key, data in msgs:
            self.pubs[key].publish(data)
            self.published[key] += 1
        self.cache = tuple((self.pubs[key], data) for key, data in msgs)
        self.step.sent(stamp, tau)
        self.last_stamp = stamp
        self._command_rate.count += 1

    def _send_zero(self, stamp) -> None:
        """A stop: zero torque once on both command topics (stamp = the last state's)."""
        self._publish(0 if stamp is None else stamp, (0.0, 0.0))
        self.zero_sent += 1

    def _ros_now(self):
        return self.node.get_clock().now().nanoseconds if self.mode == "realtime" else None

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
        self.prepare_run(realtime, self.sched_priority)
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
        self.finish(list(self.pubs.values()), self.stats_file,
                    {"mode": self.mode, "scenario": self.scenario.name, "error": self.error,
                     **self.counters()}, contract.CONTROLLER_NODE)
        return code


    def _preflight(self, how: str) -> None:
        """The pre-flight stability check over the controller's own model (preflight.py)."""
        if how == "off":
            return
        from .preflight import check
        v = check(self.scenario)
        if v.stable:
            self.node.get_logger().info(v.message())
        elif how == "strict":
            raise ParameterError(f"parameter preflight = 'strict': {v.message()}")
        else:
            self.node.get_logger().warning(v.message())

def main(args=None) -> int:
    return run_main(contract.CONTROLLER_NODE, lambda a: ControllerNode(a).run(), args)


if __name__ == "__main__":
    sys.exit(main())
