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

Sensor mode (``sensors``): the driver's sensors' readings on flexarm/sensors/* (sensor_messages.py);
the driver evaluates a feedback command on its own estimate from those readings and the torque
it applied (driver_estimate.py), never on the true state.
"""
from __future__ import annotations

import functools
import sys
import time

from flexarm_msgs_cfg import cdr, contract, markers
from flexarm_msgs_cfg.node_support import (STOP, NodeShell, RateMeter, ros_now_ns, run_main,
                                           scenario_from_parameters, set_active_service)
from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES, N
from flexarm_plant.sim_driver import PlantSettings, SimulatedDriver
from flexarm_plant.tick import run_ticks


class PlantNode(NodeShell):
    def __init__(self, args=None):
        super().__init__(contract.PLANT_NODE, "plant")
        p = self.params
        self.scenario, self.mode = sc, mode = scenario_from_parameters(p)
        realtime = mode == "realtime"
        # every value is validated against contract.PARAMETERS (type, range) by NodeParameters;
        # what depends on another parameter is checked by PlantSettings
        self.settings = s = PlantSettings.from_parameters(p.get, realtime)
        self.rate = sc.controller.rate_hz
        self.sim = SimulatedDriver.from_scenario(sc, s, realtime)
        self.dt_ns = self.sim.dt_ns
        self.js_codec = cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields)
        self.es_codec = cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields)
        self.pub_js = self.publisher("joint_states", contract.JOINT_STATES)
        self.pub_es = self.publisher("elastic_states", contract.ELASTIC_STATES)
        self.pub_clock = None if realtime else self.publisher("clock", contract.CLOCK, "clock")
        self.marker_every = markers.marker_every(self.rate, s.marker_rate)
        self.pub_markers = (self.publisher("arm_markers", contract.ARM_MARKERS, "markers")
                            if self.marker_every else None)
        self.marker_codec = (markers.MarkerArrayCodec(s.marker_frame)   # serialized, no objects
                             if self.marker_every else None)
        self.sensor_pub = None           # sensor mode (issue 9): readings on flexarm/sensors/*
        if self.sim.sensing is not None:  # (the driver's own sensors, its estimator reads them)
            from .sensor_messages import SensorPublisher
            self.sensor_pub = SensorPublisher(self.node, self.sim.sensing.channels,
                                              contract.qos("data"))
        self.subs_cmd = [                 # (lock-step waits for a publisher of one)
            self.loop.subscribe(key, topic, contract.qos("commands"),
                                functools.partial(self._on_command, key))
            for key, topic in s.command_topics()]
        self.srv_active = set_active_service(self.node, self._set_active)
        self.stats = {}
        self._sample_rate, self._command_rate = RateMeter(), RateMeter()
        self._config = self.sim.config_values(s, sc.name, self.rate)
        self._diagnostics(message="starting", force=True)   # (also imports the message types now)

    def _set_active(self, active: bool) -> str:
        self._next_diag = 0              # report the change at once
        msg = self.sim.input.set_active(active, self.sim.ticks.local(time.monotonic_ns()))
        self.log_at("info" if active else "warning", f"{msg} (~/set_active)")
        return msg

    def _on_command(self, topic: str, data: bytes, info: dict) -> None:
        """A serialized command: decoded and judged by the driver (never raises)."""
        ok, why = self.sim.message(topic, data, time.monotonic_ns(), info.get("source_timestamp"))
        if why:                          # a contract.Rejection: warnings throttled by its kind
            self._warn(why.reason, f"effort command rejected: {why}")
        self._command_rate.count += ok

    def _publish_state(self, stamp_ns: int) -> None:
        x = self.sim.x
        if self.sensor_pub is not None:
            self.sensor_pub.publish(self.sim.take_readings())
        self.pub_js.publish(self.js_codec.encode(stamp_ns, position=x[0:2], velocity=x[N:N + 2],
                                                 effort=self.sim.tau_applied))
        self.pub_es.publish(self.es_codec.encode(stamp_ns, position=x[2:N], velocity=x[N + 2:]))
        if self.pub_clock is not None:
            self.pub_clock.publish(cdr.encode_clock(stamp_ns))
        if self.marker_every and self.sim.published % self.marker_every == 0:
            self.pub_markers.publish(self.marker_codec.encode(
                self.sim.plant.model, x[:N], stamp_ns, self.settings.marker_scale))
        self.sim.published += 1
        self._sample_rate.count += 1

    def _diagnostics(self, level=None, message=None, force=False) -> None:
        if not self.diagnostics_due(force):
            return
        rates = {"state_rate_hz": self._sample_rate.rate(),
                 "command_rate_hz": self._command_rate.rate()}
        lv, msg, vals = self.sim.diagnostics(self._config, rates, self.settings, level,
                                              message)
        stamp = self.sim.k * self.dt_ns if self.mode == "lockstep" else time.time_ns()
        self.publish_diagnostics(stamp, lv, msg, vals)

    def wait_for_peer(self) -> bool:
        """Lock-step: until the controller's command publisher and min_subscribers readers of
        each state topic are matched (either start order works). Real time: until
        min_subscribers readers are matched; the controller is not waited for."""
        lockstep, s = self.mode == "lockstep", self.settings
        m = s.min_subscribers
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
                          f"samples; commands from {s.command_input}, accept {s.accept}")
        return ok

    def run_lockstep(self) -> None:
        inp, timeout = self.sim.input, self.settings.state_timeout
        self.sim.run_lockstep(self._publish_state, lambda stamp: self.spin_until(
            lambda: inp.answer is not None, timeout, lambda: self._republish(stamp),
            self._diagnostics), self._diagnostics)

    def _republish(self, stamp: int) -> None:
        n = self.sim.republished = self.sim.republished + 1
        if n <= 3 or n % 100 == 0:
            self.log.warning(f"no command for t = {stamp * 1e-9:.6f} s after "
                             f"{self.settings.state_timeout:g} s: re-publishing the state")
        self._publish_state(stamp)
        self._diagnostics(level=1, message="waiting for a command")

    def run_realtime(self) -> None:
        sim = self.sim
        sim.ticks.base_ns = time.monotonic_ns()   # tick k at base + k * period (monotonic)
        sim.k = run_ticks(sim.ticks, sim.nsteps, sleep_until=self.loop.sleep_until,
                          mono=time.monotonic_ns, ros_now=ros_now_ns(self.node),
                          advance=self.sim.advance, sample=self._sample,
                          stopped=lambda: STOP.stopped, work=sim.work)

    def _sample(self, k: int, stamp: int, deadline: int, mono_now: int) -> None:
        if self.sim.sampled(k, stamp, deadline, mono_now):
            s, kind = self.settings, self.sim.input.driver.active_kind
            hold = (f"the hold of the {kind} command in force "
                    f"({self.sim.input.driver.hold_ns(kind) * 1e-9:g} s)" if kind else "its hold")
            self._warn("timeout", f"no fresh valid command within {hold}: torque ramped to "
                                  f"zero over {s.ramp_time:g} s (timeouts: "
                                  f"{self.sim.input.timeouts})")
            self._next_diag = 0
        self._publish_state(stamp)
        self._diagnostics()

    def run(self) -> int:
        self.prepare_run(self.mode == "realtime", self.settings.sched_priority)
        if not self.wait_for_peer():
            return self.shutdown(0)
        t0 = time.perf_counter()
        (self.run_lockstep if self.mode == "lockstep" else self.run_realtime)()
        wall = time.perf_counter() - t0
        sim = self.sim
        self.stats = sim.final_stats(wall, self.scenario.name, self.rate)
        if sim.error:
            self.log.error(sim.error)
            self._diagnostics(force=True)
        elif sim.k >= sim.nsteps:
            self.log.info(f"run complete: {sim.nsteps} samples in {wall:.2f} s wall "
                          f"({sim.nsteps / wall:.0f} samples/s)")
            self._diagnostics(message="run complete", force=True)
        while not STOP.stopped and not sim.error and not self.settings.exit_at_end:
            self.loop.spin_once(50_000_000)    # idle until stopped, services still answered
            self._diagnostics(message="run complete (idle)")
        return self.shutdown(1 if sim.error else 0)

    def shutdown(self, code: int) -> int:
        self.finish([self.pub_js, self.pub_es], self.settings.stats_file,
                    self.stats or self.sim.unrun_stats(self.scenario.name), contract.PLANT_NODE)
        return code


def main(args=None) -> int:
    return run_main(contract.PLANT_NODE, lambda a: PlantNode(a).run(), args)


if __name__ == "__main__":
    sys.exit(main())
