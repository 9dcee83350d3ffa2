"""ROS 2 node ``flexarm_controller``: a thin shell around `Controller.update`.

Subscribes (names of flexarm_msgs_cfg.contract, remappable):
  joint_states              joint1, joint2: position theta, velocity theta'
  flexarm/elastic_states    link1_mode1 ... link2_mode2: position delta, velocity delta'
Publishes, once per state sample (a joint_states and an elastic_states of the same stamp):
  flexarm/effort_command       JointState joint1, joint2: effort tau; stamp = the state's
  effort_controller/commands   Float64MultiArray [tau1, tau2] (ros2_control effort controller)
  flexarm/desired_state        JointState of all six coordinates: position q_d, velocity q_d';
                               stamp = the state's (q_d is the desired state used at that t)
  /diagnostics                 health, ~1 Hz

Time is the stamp of the state: t = (stamp_ns - origin_ns) * 1e-9, origin 0 in lock-step (the
plant's sim time starts at 0, so t is exactly the offline simulator's) and the first state's
stamp in real-time mode. Each new stamp is answered once; a state whose stamp was already answered
(the plant re-publishes on a timeout) gets the cached answer again, without advancing delta_d. A
state older than the last answered one means the plant restarted: the controller restarts too
(delta_d = 0, Gl. 3.25). The controller never imports the plant.
"""
from __future__ import annotations

import gc
import sys
import time

import numpy as np

from flexarm_controller.controller import Controller, ControllerError
from flexarm_controller.trajectories import trajectory_from_config
from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.node_support import (STOP, NodeParameters, WaitLoop, diagnostic_array,
                                           finish_publishers, realtime_scheduling, run_main,
                                           scenario_from_parameters)
from flexarm_msgs_cfg.params import Section
from flexarm_msgs_cfg.robot import COORD_NAMES, JOINT_NAMES, MODE_NAMES, N

DIAG_PERIOD_NS = 1_000_000_000
MAX_PENDING = 64


class ControllerNode:
    """The controller node (composition: holds an rclpy Node)."""

    def __init__(self, args=None):
        from rclpy.node import Node
        self.node = Node(contract.CONTROLLER_NODE)
        self.log = self.node.get_logger()
        p = NodeParameters(self.node, "controller")
        self.scenario, self.mode = scenario_from_parameters(p)
        self.sched_priority = p.get("sched_priority")
        sc = self.scenario
        traj = trajectory_from_config(Section(sc.trajectory, "scenario.trajectory",
                                              f"{sc.name}: "), sc.base_dir)
        self.controller = Controller(sc.controller_model(sc.plant_model()), sc.controller, traj)
        self.period_ns = contract.period_ns(sc.controller.rate_hz)
        # compile / load the kernels now, then start from Gl. (3.25)
        x0 = np.asarray(sc.x0, float)
        self.controller.update(0.0, x0[:N], x0[N:])
        self.controller.reset(0.0, t_origin=0.0)

        # the plant's layouts (fast path); any JointState with these names and values is accepted
        self.js_codec = cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields,
                                            required=("position", "velocity"))
        self.es_codec = cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields,
                                            required=("position", "velocity"))
        self.es_pos_codec = cdr.JointStateCodec(MODE_NAMES, ("position",))
        self._prev_delta = None
        self.estimated_rates = 0
        self.cmd_codec = cdr.JointStateCodec(JOINT_NAMES, ("effort",))
        self.des_codec = cdr.JointStateCodec(COORD_NAMES, ("position", "velocity"))
        self.arr_codec = cdr.Float64ArrayCodec(2)
        q = contract.qos("data")
        n = self.node
        self.pub_cmd = n.create_publisher(contract.msg_class("effort_command"),
                                          contract.EFFORT_COMMAND, q)
        self.pub_arr = n.create_publisher(contract.msg_class("effort_controller_commands"),
                                          contract.EFFORT_CONTROLLER_COMMANDS, q)
        self.pub_des = n.create_publisher(contract.msg_class("desired_state"),
                                          contract.DESIRED_STATE, q)
        self.pub_diag = n.create_publisher(contract.msg_class("diagnostics"), contract.DIAGNOSTICS,
                                           contract.qos("diagnostics"))
        self.loop = WaitLoop(n)
        self.sub_js = self.loop.subscribe("joint_states", contract.JOINT_STATES, q, self._on_joint)
        self.sub_es = self.loop.subscribe("elastic_states", contract.ELASTIC_STATES, q,
                                          self._on_elastic)
        self.pending = {}            # stamp -> [rigid (pos, vel) or None, elastic or None]
        self.last_stamp = None       # last answered stamp
        self.cache = ()              # the serialized answer to it
        self.origin_ns = None
        self.answered = 0
        self.resent = 0
        self.rejected = 0
        self.restarts = 0
        self.error = ""
        self._spacing_warned = False
        self._warned = 0.0
        self._next_diag = 0
        self._q = np.empty(N)
        self._qd = np.empty(N)
        self._diagnostics(message="starting", force=True)   # (also imports the message types now)

    # ----------------------------------------------------------------------- messages in
    def _reject(self, why: str) -> None:
        self.rejected += 1
        now = time.monotonic()
        if now - self._warned > 2.0:
            self.log.warning(why)
            self._warned = now

    def _on_joint(self, data: bytes, info) -> None:
        try:
            stamp, f = self.js_codec.decode(data)
        except cdr.CdrError as exc:
            self._reject(f"{contract.JOINT_STATES} rejected: {exc}")
            return
        if stamp == self.last_stamp:
            self._resend()
            return
        self._store(stamp, 0, f)

    def _on_elastic(self, data: bytes, info) -> None:
        try:
            if self.es_codec.is_own_layout(data):
                stamp, f = self.es_codec.decode(data)
            else:
                rec = cdr.decode_joint_state(data)
                if len(rec.velocity) == 0:      # a driver without delta': estimated below
                    stamp, f = self.es_pos_codec.select(rec)
                    f = {"position": f["position"], "velocity": None}
                else:
                    stamp, f = self.es_codec.select(rec)
        except cdr.CdrError as exc:
            self._reject(f"{contract.ELASTIC_STATES} rejected: {exc}")
            return
        if stamp == self.last_stamp:
            return
        if f["velocity"] is None:
            f["velocity"] = self._delta_rate(stamp, f["position"])
        self._store(stamp, 1, f)

    def _delta_rate(self, stamp: int, delta) -> np.ndarray:
        """delta' by a backward difference of consecutive elastic samples (their stamps), for
        drivers that leave the velocity empty (docs/hardware.md section 1); 0 at the first."""
        self.estimated_rates += 1
        prev = self._prev_delta
        self._prev_delta = (stamp, np.array(delta))
        if prev is None or stamp <= prev[0]:
            return np.zeros(len(delta))
        return (np.asarray(delta) - prev[1]) / ((stamp - prev[0]) * 1e-9)

    def _store(self, stamp, part, f) -> None:
        entry = self.pending.get(stamp)
        if entry is None:
            if len(self.pending) >= MAX_PENDING:
                self.pending.pop(min(self.pending))
            entry = self.pending[stamp] = [None, None]
        entry[part] = (f["position"], f["velocity"])

    def _resend(self) -> None:
        self.resent += 1
        for pub, data in self.cache:
            pub.publish(data)

    # ----------------------------------------------------------------------- answer
    def _answer_ready(self) -> None:
        """Answer the newest complete state sample (older complete ones are superseded)."""
        best = None
        for stamp, entry in self.pending.items():
            if entry[0] is not None and entry[1] is not None and (best is None or stamp > best):
                best = stamp
        if best is None:
            return
        entry = self.pending[best]
        for s in [s for s in self.pending if s <= best]:
            del self.pending[s]
        if self.last_stamp is not None and best < self.last_stamp:
            self.restarts += 1
            self.log.info(f"state stamp went back ({self.last_stamp} -> {best} ns): the plant "
                          "restarted; restarting the controller (delta_d = 0)")
            self.controller.reset(0.0, t_origin=0.0)
            self.origin_ns = None
        (qr, qdr), (qe, qde) = entry
        q, qd = self._q, self._qd
        q[:2], q[2:] = qr, qe
        qd[:2], qd[2:] = qdr, qde
        if not (np.isfinite(q).all() and np.isfinite(qd).all()):
            self._reject(f"state at {best} ns rejected: non-finite values")
            return
        if self.origin_ns is None:
            self.origin_ns = 0 if self.mode == "lockstep" else best
        elif (not self._spacing_warned and self.mode == "lockstep"
              and best - self.last_stamp != self.period_ns):
            self._spacing_warned = True
            self.log.warning(f"state stamps {self.last_stamp} -> {best} ns are not one control "
                             f"period ({self.period_ns} ns) apart: are plant and controller at "
                             "the same rate?")
        t = (best - self.origin_ns) * 1e-9
        try:
            tau, _internals, q_d, qd_d = self.controller.update(t, q, qd)
        except ControllerError as exc:
            self.error = f"controller stopped at t = {t:.6f} s: {exc}"
            return
        cmd = self.cmd_codec.encode(best, effort=tau)
        arr = self.arr_codec.encode(tau)
        des = self.des_codec.encode(best, position=q_d, velocity=qd_d)
        self.pub_cmd.publish(cmd)
        self.pub_arr.publish(arr)
        self.pub_des.publish(des)
        self.cache = ((self.pub_cmd, cmd), (self.pub_arr, arr), (self.pub_des, des))
        self.last_stamp = best
        self.answered += 1

    def _diagnostics(self, level=0, message="running", force=False) -> None:
        now = time.monotonic_ns()
        if not force and now < self._next_diag:
            return
        self._next_diag = now + DIAG_PERIOD_NS
        c = self.scenario.controller
        vals = {"mode": self.mode, "scenario": self.scenario.name, "law": c.law,
                "discretization": c.discretization, "rate_hz": c.rate_hz,
                "answered": self.answered, "resent": self.resent,
                "rejected_states": self.rejected, "restarts": self.restarts,
                "delta_rate_estimated": self.estimated_rates}
        stamp = self.last_stamp if (self.mode == "lockstep" and self.last_stamp is not None) \
            else time.time_ns()
        self.pub_diag.publish(diagnostic_array(self.node, stamp, level, message, vals))

    # ----------------------------------------------------------------------- run
    def run(self) -> int:
        c = self.scenario.controller
        self.log.info(f"ready: {self.scenario.name}, law {c.law}, {c.discretization}, "
                      f"{c.rate_hz:g} Hz, {self.mode}; waiting for states on "
                      f"{self.sub_js.topic_name} and {self.sub_es.topic_name}")
        if self.mode == "realtime" and self.sched_priority:
            why = realtime_scheduling(self.sched_priority)
            if why:
                self.log.warning(f"{why}; running with normal scheduling")
        gc.collect()
        gc.freeze()          # start-up objects out of the collector's way: shorter GC pauses
        loop = self.loop
        while not STOP.stopped and not self.error:
            loop.spin_once(50_000_000)
            if self.pending:
                self._answer_ready()
            self._diagnostics(message="running" if self.answered else "waiting for states")
        code = 0
        if self.error:
            self.log.error(self.error)
            self._diagnostics(level=2, message=self.error, force=True)
            code = 1
        finish_publishers([self.pub_cmd, self.pub_arr, self.pub_des], 2.0)
        self.node.destroy_node()
        return code


def _make_and_run(args) -> int:
    return ControllerNode(args).run()


def main(args=None) -> int:
    return run_main(contract.CONTROLLER_NODE, _make_and_run, args)


if __name__ == "__main__":
    sys.exit(main())
