"""ROS 2 node ``flexarm_plant``: the simulated arm as a driver, a shell around `SimulatedDriver`
(sim_driver.py: the state, `Plant.step`, the command intake, `DriverTick`: apply rule, local
feedback, hold, ramp; the lock-step loop) and `run_ticks` (tick.py: real-time deadlines,
lateness, rebase, slip). Topics, parameters and timing: docs/nodes.md, docs/hardware.md.

Publishes: joint_states (theta, theta', effort = the torque applied over the period that ENDS at
this sample), flexarm/elastic_states (delta, delta'), /clock (lock-step), /diagnostics (~1 Hz),
flexarm/arm_markers. Subscribes, by ``accept`` and ``command_input``: flexarm/feedback_command,
flexarm/effort_command (stamped with the state it answers), effort_controller/commands (real
time, judged by arrival). Service ~/set_active (std_srvs/SetBool): torque disabled (ramped to
zero) / enabled. Lock-step runs equal the offline simulator to the bit.
"""
from __future__ import annotations

import functools
import math
import sys
import time

import numpy as np

from flexarm_msgs_cfg import cdr, contract, markers
from flexarm_msgs_cfg.node_support import (STOP, NodeShell, RateMeter, run_main,
                                           scenario_from_parameters, set_active_service)
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES, N
from flexarm_plant.plant import Plant
from flexarm_plant.sim_driver import SimulatedDriver
from flexarm_plant.tick import run_ticks

COMMAND_TOPICS = (  # (topic key, name, taken with command_input, with accept)
    ("feedback_command", contract.FEEDBACK_COMMAND, contract.COMMAND_INPUTS, ("feedback", "both")),
    ("effort_command", contract.EFFORT_COMMAND, ("effort_command", "both"), ("effort", "both")),
    ("effort_controller_commands", contract.EFFORT_CONTROLLER_COMMANDS,
     ("effort_controller", "both"), ("effort", "both")))


class PlantNode(NodeShell):
    def __init__(self, args=None):
        super().__init__(contract.PLANT_NODE, "plant")
        p = self.params
        self.scenario, self.mode = sc, mode = scenario_from_parameters(p)
        realtime = mode == "realtime"
        # every value is validated against contract.PARAMETERS (type, range) by NodeParameters;
        # only what depends on another parameter is checked here
        self.state_timeout = p.get("state_timeout")
        self.min_subscribers = p.get("min_subscribers")
        if self.min_subscribers < (0 if realtime else 1):
            raise ParameterError(f"parameter min_subscribers = {self.min_subscribers!r}: must "
                                 f"be >= {0 if realtime else 1}")
        self.exit_at_end, self.sched_priority = p.get("exit_at_end"), p.get("sched_priority")
        self.command_timeout = p.get("command_timeout")
        self.effort_limit = tuple(p.get("effort_limit")) or (math.inf,) * 2   # [] = no limit
        self.command_input = p.get("command_input")
        self.accept = p.get("accept")
        if self.command_input == "effort_controller" and self.accept == "effort" and not realtime:
            raise ParameterError("parameter command_input = 'effort_controller': lock-step needs "
                                 "a stamped command (effort_command, both, or accept feedback)")
        self.hold_timeout, self.ramp_time = p.get("hold_timeout"), p.get("ramp_time")
        self.stats_file = p.get("stats_file")
        marker_rate = p.get("marker_rate")
        self.marker_scale = p.get("marker_scale")
        self.marker_frame = p.get("marker_frame")
        self.rate = sc.controller.rate_hz
        self.dt_ns = contract.period_ns(self.rate)
        nsteps = int(round(sc.duration * 1e9 / self.dt_ns)) + 1   # samples t = 0 ... duration
        plant = Plant(sc.plant_model(), sc.max_substep)
        plant.step(np.asarray(sc.x0, float), np.zeros(2), self.dt_ns * 1e-9)   # compile now
        self.sim = SimulatedDriver(
            plant, sc.x0, self.dt_ns, nsteps, JOINT_NAMES, self.effort_limit,
            int(round(self.command_timeout * 1e9)), int(p.get("max_lag") * 1e9), realtime,
            active=p.get("start_active"), created_ns=time.time_ns(), accept=self.accept,
            hold_timeout_s=self.hold_timeout, ramp_time_s=self.ramp_time)
        self.js_codec = cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields)
        self.es_codec = cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields)
        self.pub_js = self.publisher("joint_states", contract.JOINT_STATES)
        self.pub_es = self.publisher("elastic_states", contract.ELASTIC_STATES)
        self.pub_clock = None if realtime else self.publisher("clock", contract.CLOCK, "clock")
        self.marker_every = markers.marker_every(self.rate, marker_rate)
        self.pub_markers = (self.publisher("arm_markers", contract.ARM_MARKERS, "markers")
                            if self.marker_every else None)
        self.sensor_pub = None           # sensor mode (issue 9): readings on flexarm/sensors/*
        if p.get("sensors"):
            from flexarm_msgs_cfg.sensor_config import load_sensors
            from .sensor_messages import SensorPublisher
            self.sensor_pub = SensorPublisher(self.node, load_sensors(p.get("sensors")),
                                              plant.model, contract.qos("data"))
        self.subs_cmd = []                # (lock-step waits for a publisher of one)
        for key, topic, inputs, kinds in COMMAND_TOPICS:
            if self.command_input in inputs and self.accept in kinds:
                self.subs_cmd.append(self.loop.subscribe(
                    key, topic, contract.qos("commands"), functools.partial(self._on_command, key)))
        self.srv_active = set_active_service(self.node, self._set_active)
        self.published = self.republished = 0   # joint_states (= elastic_states) messages
        self.stats = {}
        self._sample_rate, self._command_rate = RateMeter(), RateMeter()
        self._config = {"mode": mode, "scenario": sc.name, "rate_hz": self.rate,
                        "command_input": self.command_input, "accept": self.accept,
                        "command_timeout_s": self.command_timeout,
                        "hold_timeout_s": self.hold_timeout, "ramp_time_s": self.ramp_time,
                        "clock_horizon_s": self._horizon_s(),
                        "effort_hold_timeout_s": self.sim.driver.effort_hold_timeout_ns * 1e-9,
                        "effort_limit": list(self.effort_limit), "samples": nsteps}
        self._diagnostics(message="starting", force=True)   # (also imports the message types now)

    def _horizon_s(self) -> float:
        h = self.sim.driver.clock_horizon_ns
        return -1.0 if h is None else h * 1e-9

    def _set_active(self, active: bool) -> str:
        self._next_diag = 0              # report the change at once
        msg = self.sim.input.set_active(active, self.sim.ticks.local(time.monotonic_ns()))
        self.log_at("info" if active else "warning", f"{msg} (~/set_active)")
        return msg

    def _on_command(self, topic: str, data: bytes, info: dict) -> None:
        """A serialized command: decoded and judged by the driver (never raises)."""
        ok, why = self.sim.message(topic, data, time.monotonic_ns(), info.get("source_timestamp"))
        if why:                          # why: str of the guard's last rejection
            self._warn(self.sim.input.guard.last_rejection.reason,
                       f"effort command rejected: {why}")
        self._command_rate.count += ok

    def _publish_state(self, stamp_ns: int) -> None:
        x = self.sim.x
        if self.sensor_pub is not None:
            self.sensor_pub.publish(stamp_ns, x)
        self.pub_js.publish(self.js_codec.encode(stamp_ns, position=x[0:2], velocity=x[N:N + 2],
                                                 effort=self.sim.tau_applied))
        self.pub_es.publish(self.es_codec.encode(stamp_ns, position=x[2:N], velocity=x[N + 2:]))
        if self.pub_clock is not None:
            self.pub_clock.publish(cdr.encode_clock(stamp_ns))
        if self.marker_every and self.published % self.marker_every == 0:
            self.pub_markers.publish(markers.marker_array(
                self.sim.plant.model, x[:N], stamp_ns, self.marker_frame, self.marker_scale))
        self.published += 1
        self._sample_rate.count += 1

    def counters(self) -> dict:
        return {"published_states": self.published, "republished_states": self.republished,
                **self.sim.input.counters(realtime=self.mode == "realtime")}

    def _diagnostics(self, level=None, message=None, force=False) -> None:
        if not self.diagnostics_due(force):
            return
        sim = self.sim
        lv, msg = (2, sim.error) if sim.error else sim.input.status(
            self.mode == "realtime" and sim.k > 0, self.hold_timeout, self.ramp_time)
        if message is not None and (level or 0) >= lv:
            lv, msg = max(lv, level or 0), message
        vals = {**self._config, "sample": sim.k, "sim_time_s": sim.k * sim.dt,
                "state_rate_hz": self._sample_rate.rate(),
                "command_rate_hz": self._command_rate.rate(), **self.counters(),
                **sim.diagnostic_values()}
        stamp = sim.k * self.dt_ns if self.mode == "lockstep" else time.time_ns()
        self.publish_diagnostics(stamp, lv, msg, vals)

    def wait_for_peer(self) -> bool:
        """Lock-step: until the controller's command publisher and min_subscribers readers of
        each state topic are matched (either start order works). Real time: until
        min_subscribers readers are matched; the controller is not waited for."""
        lockstep, m = self.mode == "lockstep", self.min_subscribers
        what = (f"the controller on {' or '.join(s.topic_name for s in self.subs_cmd)} and "
                if lockstep else "") + f"{m} reader(s) of each state topic"
        t0 = time.monotonic()
        ok = self.wait_until(
            lambda: ((not lockstep or any(sub.get_publisher_count() for sub in self.subs_cmd))
                     and self.pub_js.get_subscription_count() >= m
                     and self.pub_es.get_subscription_count() >= m), f"waiting for {what}",
            lambda: self._diagnostics(message=f"waiting for {what}", level=0))
        if ok:
            self.log.info(f"matched after {time.monotonic() - t0:.2f} s; starting {self.mode} "
                          f"run: {self.scenario.name}, {self.rate:g} Hz, {self.sim.nsteps} "
                          f"samples; commands from {self.command_input}, accept {self.accept}")
        return ok

    def run_lockstep(self) -> None:
        inp = self.sim.input
        self.sim.run_lockstep(self._publish_state, lambda stamp: self.spin_until(
            lambda: inp.answer is not None, self.state_timeout, lambda: self._republish(stamp),
            self._diagnostics), self._diagnostics)

    def _republish(self, stamp: int) -> None:
        self.republished += 1
        if self.republished <= 3 or self.republished % 100 == 0:
            self.log.warning(f"no command for t = {stamp * 1e-9:.6f} s after "
                             f"{self.state_timeout:g} s: re-publishing the state")
        self._publish_state(stamp)
        self._diagnostics(level=1, message="waiting for a command")

    def run_realtime(self) -> None:
        sim, ros_clock = self.sim, self.node.get_clock()
        sim.ticks.base_ns = time.monotonic_ns()   # tick k at base + k * period (monotonic)
        sim.k = run_ticks(sim.ticks, sim.nsteps, sleep_until=self.loop.sleep_until,
                          mono=time.monotonic_ns, ros_now=lambda: ros_clock.now().nanoseconds,
                          advance=self.sim.advance, sample=self._sample,
                          stopped=lambda: STOP.stopped, work=sim.work)

    def _sample(self, k: int, stamp: int, deadline: int, mono_now: int) -> None:
        if self.sim.sampled(k, stamp, deadline, mono_now):
            self._warn("timeout", f"no valid command for > {self.hold_timeout:g} s: torque "
                                  f"ramped to zero over {self.ramp_time:g} s (timeouts: "
                                  f"{self.sim.input.timeouts})")
            self._next_diag = 0
        self._publish_state(stamp)
        self._diagnostics()

    def run(self) -> int:
        self.prepare_run(self.mode == "realtime", self.sched_priority)
        if not self.wait_for_peer():
            return self.shutdown(0)
        t0 = time.perf_counter()
        (self.run_lockstep if self.mode == "lockstep" else self.run_realtime)()
        wall = time.perf_counter() - t0
        sim = self.sim
        self.stats = {**sim.run_stats(wall), "scenario": self.scenario.name,
                      "rate_hz": self.rate, **self.counters(), "completed": sim.k >= sim.nsteps,
                      "error": sim.error}
        if sim.error:
            self.log.error(sim.error)
            self._diagnostics(force=True)
        elif sim.k >= sim.nsteps:
            self.log.info(f"run complete: {sim.nsteps} samples in {wall:.2f} s wall "
                          f"({sim.nsteps / wall:.0f} samples/s)")
            self._diagnostics(message="run complete", force=True)
        while not STOP.stopped and not sim.error and not self.exit_at_end:
            self.loop.spin_once(50_000_000)    # idle until stopped, services still answered
            self._diagnostics(message="run complete (idle)")
        return self.shutdown(1 if sim.error else 0)

    def shutdown(self, code: int) -> int:
        self.finish([self.pub_js, self.pub_es], self.stats_file, self.stats or {
            "mode": self.mode, "scenario": self.scenario.name, "samples": 0, "completed": False,
            "error": self.sim.error, **self.counters()}, contract.PLANT_NODE)
        return code


def main(args=None) -> int:
    return run_main(contract.PLANT_NODE, lambda a: PlantNode(a).run(), args)


if __name__ == "__main__":
    sys.exit(main())
