"""Estimator node (issue 9): the sensors' readings in, the state the controller reads out.

Between a driver in sensor mode (the simulated plant with ``-p sensors:=realistic``, topics in
`flexarm_plant.sensor_messages`) and the controller, which runs unchanged with its state topics
remapped to this node's outputs:

| in | type | used |
|---|---|---|
| flexarm/sensors/* | JointState / PointStamped / Vector3Stamped / Imu | the readings (stamp = read time) |
| /joint_states | sensor_msgs/JointState | stamp (one estimate per state sample) and effort (the torque applied up to it); not its positions |

| out | type | content |
|---|---|---|
| flexarm/estimate/joint_states | sensor_msgs/JointState | joint1, joint2: estimated theta, theta', effort passed on |
| flexarm/estimate/elastic_states | sensor_msgs/JointState | link1_mode1 ... : estimated delta, delta' |
| flexarm/estimate/covariance | std_msgs/Float64MultiArray | the 12 x 12 covariance of [q, q'] (row-major), after two leading elements [stamp sec, nanosec] of its estimate (layout.data_offset = 2; `cdr.CovarianceCodec`) |

Run the controller with ``-r joint_states:=flexarm/estimate/joint_states -r
flexarm/elastic_states:=flexarm/estimate/elastic_states``. Parameters: ``scenario``, ``rate``
(0: the scenario's), ``mode`` (lockstep: each estimate waits for every reading the sensor
file's schedule makes arrive by its stamp, so runs repeat; realtime: what has come),
``sensors`` (sensor file), ``sched_priority`` (real time: SCHED_FIFO at this priority where
permitted, as the plant and the controller; 0 = normal scheduling). The EKF is
`estimator.Estimator` (ROS-free), driven by `estimator.EstimatorTicks`.

Real time: the node sits in the loop between the driver and the controller, so it runs like
them (SCHED_FIFO, fine timer slack, start-up objects frozen out of the collector's way), and it
reads every state sample and every reading (`contract.qos("estimator")`: as deep as the
writers' history): after a stall it catches up in stamp order, each sample predicted with its
own torque, instead of keeping the newest 10 and predicting across the gap with the last one.
"""
from __future__ import annotations

import sys

from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.node_support import (STOP, WaitLoop, fine_timer_slack, finish_publishers,
                                           realtime_scheduling, run_main)
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES, N
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_msgs_cfg.sensor_config import channel_topic, load_sensors

from .estimator import Estimator, EstimatorError, EstimatorTicks

NODE = contract.ESTIMATOR_NODE
EST_JOINT_STATES = contract.ESTIMATE_JOINT_STATES
EST_ELASTIC_STATES = contract.ESTIMATE_ELASTIC_STATES
EST_COVARIANCE = contract.ESTIMATE_COVARIANCE


class EstimatorNode:
    def __init__(self):
        from geometry_msgs.msg import PointStamped, Vector3Stamped
        from rclpy.node import Node
        from sensor_msgs.msg import Imu, JointState
        from std_msgs.msg import Float64MultiArray
        n = self.node = Node(NODE)
        get = {}
        for name, default in (("scenario", "paper-3.2-sine"), ("mode", "lockstep"),
                              ("rate", 0.0), ("sensors", "realistic"),
                              ("sched_priority", contract.default("sched_priority"))):
            n.declare_parameter(name, default)
            get[name] = n.get_parameter(name).value
        if get["mode"] not in contract.MODES:
            raise ParameterError(f"parameter mode = {get['mode']!r}: not one of {list(contract.MODES)}")
        prio = get["sched_priority"]
        if not (isinstance(prio, int) and not isinstance(prio, bool) and 0 <= prio <= 99):
            raise ParameterError(f"parameter sched_priority = {prio!r}: must be an integer in "
                                 "0..99 (0 = normal scheduling)")
        scen = load_scenario(get["scenario"])
        if get["rate"]:
            scen = scen.with_overrides(rate_hz=float(get["rate"]))
        cfg = load_sensors(get["sensors"])
        pm = scen.plant_model()
        est = Estimator(scen.controller_model(pm), cfg, scen.controller.rate_hz, x_lin=scen.x0)
        # compile / load the EKF's kernel now, not at the first state sample (seconds on a cold
        # numba cache: a real-time run would lose its first estimates); EstimatorTicks resets it
        est.reset(0, scen.x0)
        est.update(contract.period_ns(scen.controller.rate_hz), [0.0, 0.0])
        lockstep = get["mode"] == "lockstep"
        # real time: the stamps are the wall clock, the run starts at the first state sample
        self.ticks = EstimatorTicks(est, scen.x0, 0 if lockstep else None, wait=lockstep)
        self.channels = est.channels
        self.js_codec = cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields)
        self.es_codec = cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields)
        self.cov_codec = cdr.CovarianceCodec(2 * N)
        # every sample read (its torque, each reading), none overwritten unread in a stall
        dq, rq = contract.qos("data"), contract.qos("estimator")
        self.pub_js = n.create_publisher(JointState, EST_JOINT_STATES, dq)
        self.pub_es = n.create_publisher(JointState, EST_ELASTIC_STATES, dq)
        self.pub_cov = n.create_publisher(Float64MultiArray, EST_COVARIANCE, dq)
        self.loop = WaitLoop(n)
        types = {"encoders": JointState, "tip_deflection": PointStamped,
                 "tip_slope": Vector3Stamped, "tip_gyros": Imu}
        topics = {}
        for k, c in enumerate(self.channels):
            topics.setdefault(channel_topic(c), (types[c.group], []))[1].append(k)
        for topic, (mtype, chans) in topics.items():
            sub = n.create_subscription(mtype, topic, lambda _m: None, rq, raw=True)
            self.loop.subs.append((sub, self._reader(mtype, chans)))
        self.sub_js = n.create_subscription(JointState, contract.JOINT_STATES, lambda _m: None,
                                            rq, raw=True)
        self.loop.subs.append((self.sub_js, self._on_state))
        # the driver's modal states are not used, but a plant waits for readers on both topics
        self.sub_es = n.create_subscription(JointState, contract.ELASTIC_STATES, lambda _m: None,
                                            rq, raw=True)
        self.loop.subs.append((self.sub_es, lambda data, info: None))
        self.estimates = 0
        self.errors = 0
        if not lockstep:
            self._prepare_realtime(prio)

    def _prepare_realtime(self, priority: int) -> None:
        """As the plant and the controller (`NodeShell.prepare_run`): fine timer slack,
        SCHED_FIFO for every thread (the DDS threads exist now), the start-up objects frozen
        out of the collector's way. Without it this node, the only one in the loop at normal
        priority, was descheduled for 15-90 ms at a time on a loaded machine."""
        fine_timer_slack()
        why = realtime_scheduling(priority) if priority else ""
        if why:
            self.node.get_logger().warning(f"{why}; running with normal scheduling")
        import gc
        gc.collect()
        gc.freeze()

    def _reader(self, mtype, chans):
        group = self.channels[chans[0]].group
        ticks = self.ticks
        if group == "encoders":
            joints = [(k, f"joint{self.channels[k].index + 1}") for k in chans]

            def encoders(data: bytes, info) -> None:
                try:
                    rec = cdr.decode_joint_state(data)
                except cdr.CdrError:
                    self.errors += 1
                    return
                by_joint = dict(zip(rec.names, rec.position))
                for k, name in joints:
                    v = by_joint.get(name)
                    if v is not None:
                        ticks.reading(k, rec.stamp_ns, v)
            return encoders
        # the CDR bytes read in place (a reading every sample per channel: rclpy's
        # deserialize_message built a whole message object for one double)
        index, count = cdr.SENSOR_FIELDS[f"{mtype.__module__.split('.')[0]}/msg/{mtype.__name__}"]
        k = chans[0]

        def reading(data: bytes, info) -> None:
            try:
                stamp, v = cdr.decode_stamped_double(data, index, count)
            except cdr.CdrError:
                self.errors += 1
                return
            ticks.reading(k, stamp, v)
        return reading

    def _on_state(self, data: bytes, info) -> None:
        try:
            rec = cdr.decode_joint_state(data)
            tau = cdr.reorder_by_name(rec.names, rec.effort, JOINT_NAMES, "effort")
        except cdr.CdrError:
            self.errors += 1
            return
        self.ticks.tick(rec.stamp_ns, tau)

    def spin(self) -> int:
        while not STOP.stopped:
            self.loop.spin_once(50_000_000)
            try:
                done = self.ticks.ready()
            except EstimatorError as exc:
                self.node.get_logger().error(str(exc))
                return 1
            for stamp, x, P in done:
                self.pub_js.publish(self.js_codec.encode(stamp, position=x[0:2],
                                                         velocity=x[N:N + 2],
                                                         effort=[0.0, 0.0]))
                self.pub_es.publish(self.es_codec.encode(stamp, position=x[2:N],
                                                         velocity=x[N + 2:]))
                self.pub_cov.publish(self.cov_codec.encode(stamp, P))
                self.estimates += 1
        finish_publishers([self.pub_js, self.pub_es, self.pub_cov], 2.0)
        return 0


def _make_and_run(args) -> int:
    return EstimatorNode().spin()


def main(args=None) -> int:
    return run_main(NODE, _make_and_run, args)


if __name__ == "__main__":
    sys.exit(main())
