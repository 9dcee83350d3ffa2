"""ROS 2 node ``flexarm_plant``: the simulated arm, a thin shell around `Plant.step`.

Publishes (topic names of flexarm_msgs_cfg.contract, all remappable):
  joint_states              joint1, joint2: position theta, velocity theta', effort = the torque
                            applied over the control period that ENDS at this sample (zero at
                            the first sample; in real-time mode the command actually held)
  flexarm/elastic_states    link1_mode1 ... link2_mode2: position delta, velocity delta'
  /clock                    simulation time (lock-step mode only)
  /diagnostics              health, ~1 Hz
Subscribes:
  flexarm/effort_command    JointState joint1, joint2: effort tau, header.stamp = the state's

Timing modes (parameter ``mode``):
  lockstep   deterministic. For k = 0, 1, ...: publish the state x_k stamped t_k = k * period_ns
             (integer ns, the offline simulator's time), wait for the command stamped t_k
             (re-publishing x_k every ``state_timeout`` s while none comes), integrate one period
             with it. The result does not depend on machine load; it equals
             flexarm_tools.simulation.simulate to the bit.
  realtime   the period is integrated on the wall clock (absolute monotonic deadlines), with
             the latest command held (zero-order hold); stamps are ROS (system) time. The first
             state is handshaken like in lock-step, then the schedule starts. Latency (state
             stamp to command receipt) and missed periods (no fresh command) are measured and
             written to ``stats_file``.
"""
from __future__ import annotations

import gc
import json
import math
import sys
import time

import numpy as np

from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.node_support import (STOP, NodeParameters, WaitLoop, diagnostic_array,
                                           fine_timer_slack, finish_publishers,
                                           realtime_scheduling, run_main,
                                           scenario_from_parameters)
from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES, N
from flexarm_plant.plant import Plant, PlantError

DIAG_PERIOD_NS = 1_000_000_000
RING = 4096                      # real-time: samples whose answer is still awaited


class Histogram:
    """Durations in 10 us bins up to 1 s (and one overflow bin): percentiles in bounded memory."""

    BINS = 100_000
    WIDTH = 10_000               # ns

    def __init__(self):
        self.counts = np.zeros(self.BINS + 1, dtype=np.int64)
        self.n = 0
        self.total = 0
        self.max = 0

    def add(self, ns: int) -> None:
        ns = max(int(ns), 0)
        self.counts[min(ns // self.WIDTH, self.BINS)] += 1
        self.n += 1
        self.total += ns
        if ns > self.max:
            self.max = ns

    def percentile(self, q: float) -> float:
        """In ms (bin centre); nan if empty."""
        if not self.n:
            return float("nan")
        i = int(np.searchsorted(np.cumsum(self.counts), q / 100.0 * self.n))
        return (min(i, self.BINS) + 0.5) * self.WIDTH * 1e-6

    def summary(self) -> dict:
        nan = float("nan")
        return {"p50": self.percentile(50), "p90": self.percentile(90),
                "p99": self.percentile(99), "max": self.max * 1e-6 if self.n else nan,
                "mean": self.total / self.n * 1e-6 if self.n else nan, "n": self.n}


class PlantNode:
    """The plant node (composition: holds an rclpy Node)."""

    def __init__(self, args=None):
        from rclpy.node import Node
        self.node = Node(contract.PLANT_NODE)
        self.log = self.node.get_logger()
        p = NodeParameters(self.node, "plant")
        self.scenario, self.mode = scenario_from_parameters(p)
        self.state_timeout = p.get("state_timeout")
        if not self.state_timeout > 0:
            from flexarm_msgs_cfg.params import ParameterError
            raise ParameterError(f"parameter state_timeout = {self.state_timeout!r}: must be > 0")
        self.min_subscribers = p.get("min_subscribers")
        if self.min_subscribers < 1:
            from flexarm_msgs_cfg.params import ParameterError
            raise ParameterError(f"parameter min_subscribers = {self.min_subscribers!r}: must "
                                 "be >= 1")
        self.exit_at_end = p.get("exit_at_end")
        self.sched_priority = p.get("sched_priority")
        self.command_timeout = p.get("command_timeout")
        self.max_lag = p.get("max_lag")
        if not self.max_lag > 0:
            from flexarm_msgs_cfg.params import ParameterError
            raise ParameterError(f"parameter max_lag = {self.max_lag!r}: must be > 0")
        if self.command_timeout < 0:
            from flexarm_msgs_cfg.params import ParameterError
            raise ParameterError(f"parameter command_timeout = {self.command_timeout!r}: must be "
                                 ">= 0 (0 = hold the last command)")
        lim = p.get("effort_limit")
        if lim:
            from flexarm_msgs_cfg.node_support import check_vector
            self.effort_limit = np.array(check_vector("effort_limit", lim, 2, positive=True))
        else:
            self.effort_limit = None
        self.stats_file = p.get("stats_file")

        sc = self.scenario
        self.rate = sc.controller.rate_hz
        self.dt_ns = contract.period_ns(self.rate)
        self.dt = self.dt_ns * 1e-9
        self.nsteps = int(round(sc.duration * 1e9 / self.dt_ns)) + 1   # samples t = 0 ... duration
        self.plant = Plant(sc.plant_model(), sc.max_substep)
        self.x = np.ascontiguousarray(sc.x0, float).copy()
        self.plant.step(self.x, np.zeros(2), self.dt)     # compile / load the kernels now

        # messages
        self.js_codec = cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields)
        self.es_codec = cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields)
        self.cmd_codec = cdr.JointStateCodec(JOINT_NAMES, ("effort",))
        data_qos = contract.qos("data")
        n = self.node
        self.pub_js = n.create_publisher(contract.msg_class("joint_states"), contract.JOINT_STATES,
                                         data_qos)
        self.pub_es = n.create_publisher(contract.msg_class("elastic_states"),
                                         contract.ELASTIC_STATES, data_qos)
        self.pub_clock = (n.create_publisher(contract.msg_class("clock"), contract.CLOCK,
                                             contract.qos("clock"))
                          if self.mode == "lockstep" else None)
        self.pub_diag = n.create_publisher(contract.msg_class("diagnostics"), contract.DIAGNOSTICS,
                                           contract.qos("diagnostics"))
        self.loop = WaitLoop(n)
        self.sub_cmd = self.loop.subscribe("effort_command", contract.EFFORT_COMMAND, data_qos,
                                           self._on_command)
        # command bookkeeping: the command answering the awaited stamp, the latest one
        self.t_created_ns = time.time_ns()
        self.awaited = None              # stamp (ns) whose answer we wait for
        self.answer = None               # tau for `awaited`, when it came
        self.answer_mono = 0
        self.latest_tau = np.zeros(2)    # zero-order hold (real-time)
        self.latest_stamp = None
        self.rejected = 0
        self.counts = {"rejected_nonfinite": 0, "rejected_length": 0, "rejected_names": 0,
                       "rejected_stale": 0, "clamped_commands": 0, "command_timeouts": 0}
        self.latest_mono = 0
        self.stale = 0
        self.republished = 0
        self.k = 0
        self.error = ""
        self._next_diag = 0
        self._warned = 0.0
        self._diagnostics(message="starting", force=True)   # (also imports the message types now)

    # ----------------------------------------------------------------------- messages in
    def _on_command(self, data: bytes, info: dict) -> None:
        recv = time.monotonic_ns()
        try:
            stamp, f = self.cmd_codec.decode(data)
        except cdr.CdrError as exc:
            why = str(exc)
            kind = "names" if ("lack" in why or "duplicate" in why) else "length"
            self._reject(kind, f"effort command rejected: {why}")
            return
        tau = f["effort"]
        if not (math.isfinite(tau[0]) and math.isfinite(tau[1])):
            self._reject("nonfinite", f"effort command rejected: non-finite effort {tau.tolist()}")
            return
        # a command published before this plant existed answers an earlier run (transient-local)
        if info.get("source_timestamp", self.t_created_ns) < self.t_created_ns:
            self.counts["rejected_stale"] += 1
            return
        if self.effort_limit is not None and np.any(np.abs(tau) > self.effort_limit):
            tau = np.clip(tau, -self.effort_limit, self.effort_limit)
            self.counts["clamped_commands"] += 1
        if stamp == self.awaited and self.answer is None:
            self.answer = np.array(tau)
            self.answer_mono = recv
        elif self.mode == "lockstep":
            self.stale += 1           # a repeated answer to an earlier state: ignored
        if self.mode == "realtime":
            if self.latest_stamp is not None and stamp < self.latest_stamp:
                self.counts["rejected_stale"] += 1        # older than the one in force
                return
            self.latest_tau = np.array(tau)
            self.latest_stamp = stamp
            self.latest_mono = recv
            self._on_rt_command(stamp, recv)

    def _on_rt_command(self, stamp, recv):  # replaced in real-time mode
        pass

    def _reject(self, kind: str, why: str) -> None:
        self.rejected += 1
        self.counts[f"rejected_{kind}"] += 1
        now = time.monotonic()
        if now - self._warned > 2.0:
            self.log.warning(why)
            self._warned = now

    # ----------------------------------------------------------------------- messages out
    def _publish_state(self, stamp_ns: int, tau_applied) -> None:
        x = self.x
        self.pub_js.publish(self.js_codec.encode(stamp_ns, position=x[0:2], velocity=x[N:N + 2],
                                                 effort=tau_applied))
        self.pub_es.publish(self.es_codec.encode(stamp_ns, position=x[2:N], velocity=x[N + 2:]))
        if self.pub_clock is not None:
            self.pub_clock.publish(cdr.encode_clock(stamp_ns))

    def _diagnostics(self, level=0, message="running", force=False, **extra) -> None:
        now = time.monotonic_ns()
        if not force and now < self._next_diag:
            return
        self._next_diag = now + DIAG_PERIOD_NS
        vals = {"mode": self.mode, "scenario": self.scenario.name, "rate_hz": self.rate,
                "sample": self.k, "samples": self.nsteps, "sim_time_s": self.k * self.dt,
                "rejected_commands": self.rejected, **self.counts, "torque_enabled": True,
                "republished_states": self.republished}
        vals.update(extra)
        stamp = self.k * self.dt_ns if self.mode == "lockstep" else time.time_ns()
        self.pub_diag.publish(diagnostic_array(self.node, stamp, level, message, vals))

    # ----------------------------------------------------------------------- start-up
    def wait_for_peer(self) -> bool:
        """Until the controller's command publisher and min_subscribers readers of each state
        topic are matched (either start order works)."""
        t0 = time.monotonic()
        said = False
        while not STOP.stopped:
            if (self.sub_cmd.get_publisher_count() >= 1
                    and self.pub_js.get_subscription_count() >= self.min_subscribers
                    and self.pub_es.get_subscription_count() >= self.min_subscribers):
                self.log.info(f"peer matched after {time.monotonic() - t0:.2f} s; starting "
                              f"{self.mode} run: {self.scenario.name}, {self.rate:g} Hz, "
                              f"{self.nsteps} samples ({self.scenario.duration:g} s)")
                return True
            if not said and time.monotonic() - t0 > 2.0:
                self.log.info(f"waiting for the controller on {self.sub_cmd.topic_name} "
                              f"(and {self.min_subscribers} subscriber(s) of "
                              f"{self.pub_js.topic_name}, {self.pub_es.topic_name})")
                said = True
            self._diagnostics(message="waiting for the controller")
            self.loop.spin_once(20_000_000)
        return False

    def _await_answer(self, stamp_ns: int, tau_applied) -> bool:
        """Wait for the command stamped ``stamp_ns``, re-publishing the state on timeout."""
        timeout_ns = int(self.state_timeout * 1e9)
        deadline = time.monotonic_ns() + timeout_ns
        while self.answer is None:
            if STOP.stopped:
                return False
            now = time.monotonic_ns()
            if now >= deadline:
                self.republished += 1
                if self.republished <= 3 or self.republished % 100 == 0:
                    self.log.warning(f"no command for t = {stamp_ns * 1e-9:.6f} s after "
                                     f"{self.state_timeout:g} s: re-publishing the state")
                self._publish_state(stamp_ns, tau_applied)
                deadline = now + timeout_ns
                self._diagnostics(level=1, message="waiting for a command")
                continue
            self.loop.spin_once(deadline - now)
        return True

    # ----------------------------------------------------------------------- lock-step
    def run_lockstep(self) -> None:
        tau_applied = np.zeros(2)
        clock = time.perf_counter_ns
        t_pub = t_wait = t_step = 0          # where the wall time goes (ns, summed)
        for k in range(self.nsteps):
            self.k = k
            stamp = k * self.dt_ns
            self.awaited, self.answer = stamp, None
            c0 = clock()
            self._publish_state(stamp, tau_applied)
            c1 = clock()
            if not self._await_answer(stamp, tau_applied):
                return
            c2 = clock()
            t_pub += c1 - c0
            t_wait += c2 - c1
            if k == self.nsteps - 1:
                break
            tau = self.answer
            try:
                self.x = self.plant.step(self.x, tau, self.dt)
            except PlantError as exc:
                self.error = f"plant stopped at t = {stamp * 1e-9:.6f} s: {exc}"
                return
            tau_applied = tau
            t_step += clock() - c2
            self._diagnostics()
        self.k = self.nsteps
        n = max(self.nsteps, 1)
        self.breakdown_us = {"publish_state": t_pub / n / 1e3, "wait_for_command": t_wait / n / 1e3,
                             "integrate_and_rest": t_step / n / 1e3}

    # ----------------------------------------------------------------------- real-time
    def run_realtime(self) -> None:
        n = self.nsteps
        period = self.dt_ns
        lat = Histogram()                 # state stamp (scheduled tick) -> command receipt
        lat_pub = Histogram()             # actual publication -> command receipt
        wake = Histogram()                # tick lateness (wake-up after the deadline)
        work = Histogram()                # integrate + publish time of a tick
        self.rt_hist = lat
        ring = RING
        ring_k = np.full(ring, -1, dtype=np.int64)     # sample held in the slot
        ring_sched = np.zeros(ring, dtype=np.int64)    # its scheduled time (monotonic ns)
        ring_pub = np.zeros(ring, dtype=np.int64)      # its publication time
        stamp0 = self.node.get_clock().now().nanoseconds

        def on_rt(stamp, recv):
            j, rem = divmod(stamp - stamp0, period)
            if rem == 0 and j >= 1 and ring_k[j % ring] == j:
                ring_k[j % ring] = -1     # the first answer only
                lat.add(recv - ring_sched[j % ring])
                lat_pub.add(recv - ring_pub[j % ring])
        self._on_rt_command = on_rt

        # sample 0: handshake (published until answered), then the schedule starts
        tau_applied = np.zeros(2)
        self.k = 0
        self.awaited, self.answer = stamp0, None
        self._publish_state(stamp0, tau_applied)
        if not self._await_answer(stamp0, tau_applied):
            return
        base = self.answer_mono          # tick k at base + k * period (monotonic)
        self.missed = 0
        late = 0
        timeout_ns = int(self.command_timeout * 1e9)
        max_lag_ns = int(self.max_lag * 1e9)
        self.slipped_ns = 0
        self.rebases = 0
        in_timeout = False
        zero = np.zeros(2)
        for k in range(1, n):
            deadline = base + k * period
            self.loop.sleep_until(deadline)
            if STOP.stopped:
                self.k = k
                break
            now = time.monotonic_ns()
            wake.add(now - deadline)
            if now - deadline > period:
                late += 1
            if now - deadline > max_lag_ns:
                # a stall (the machine did not run us): drop the lost wall time instead of
                # integrating the backlog with stale commands; simulated time slips behind
                self.slipped_ns += now - deadline
                self.rebases += 1
                base += now - deadline
                deadline = now
            if self.latest_stamp != stamp0 + (k - 1) * period:
                self.missed += 1          # no fresh answer to sample k - 1: the old one held
            tau = self.latest_tau
            if timeout_ns and now - self.latest_mono > timeout_ns:
                if not in_timeout:
                    in_timeout = True
                    self.counts["command_timeouts"] += 1
                tau = zero
            else:
                in_timeout = False
            try:
                self.x = self.plant.step(self.x, tau, self.dt)
            except PlantError as exc:
                self.error = f"plant stopped at t = {(k - 1) * self.dt:.6f} s: {exc}"
                self.k = k
                break
            tau_applied = tau
            self.k = k
            slot = k % ring
            ring_k[slot], ring_sched[slot], ring_pub[slot] = k, deadline, time.monotonic_ns()
            self._publish_state(stamp0 + k * period, tau_applied)
            self._diagnostics(missed_periods=self.missed,
                              latency_mean_ms=round(lat.total / max(lat.n, 1) * 1e-6, 4),
                              latency_max_ms=round(lat.max * 1e-6, 4))
            work.add(time.monotonic_ns() - now)
        else:
            self.k = n
            self.loop.sleep_until(base + n * period)    # the answer to the last sample
        done = max(self.k - 1, 0)          # periods integrated
        self.stats = {
            "mode": "realtime", "scenario": self.scenario.name, "rate_hz": self.rate,
            "samples": int(self.k), "periods": int(done), "missed_periods": int(self.missed),
            "missed_fraction": self.missed / done if done else float("nan"),
            "late_ticks": int(late), "rebases": int(self.rebases),
            "slipped_s": self.slipped_ns * 1e-9,
            "latency_ms": lat.summary(),
            "latency_from_publish_ms": lat_pub.summary(),
            "wakeup_lateness_ms": wake.summary(),
            "tick_work_ms": work.summary(),
            "rejected_commands": self.rejected, **self.counts,
        }

    # ----------------------------------------------------------------------- run
    def run(self) -> int:
        self.stats = {}
        if self.mode == "realtime":
            fine_timer_slack()
            if self.sched_priority:
                why = realtime_scheduling(self.sched_priority)
                if why:
                    self.log.warning(f"{why}; running with normal scheduling")
        gc.collect()
        gc.freeze()          # start-up objects out of the collector's way: shorter GC pauses
        if not self.wait_for_peer():
            return self.shutdown(0)
        t0 = time.perf_counter()
        if self.mode == "lockstep":
            self.run_lockstep()
        else:
            self.run_realtime()
        wall = time.perf_counter() - t0
        if self.mode == "lockstep":
            self.stats = {"mode": "lockstep", "scenario": self.scenario.name, "rate_hz": self.rate,
                          "samples": int(self.k), "wall_time_s": wall,
                          "steps_per_s": self.k / wall if wall > 0 else float("nan"),
                          "republished_states": self.republished,
                          "rejected_commands": self.rejected, "ignored_commands": self.stale,
                          "per_step_us": getattr(self, "breakdown_us", {})}
        self.stats["completed"] = self.k >= self.nsteps
        self.stats["error"] = self.error
        if self.error:
            self.log.error(self.error)
            self._diagnostics(level=2, message=self.error, force=True)
        elif self.k >= self.nsteps:
            self.log.info(f"run complete: {self.nsteps} samples in {wall:.2f} s wall "
                          f"({self.nsteps / wall:.0f} samples/s)")
            self._diagnostics(message="run complete", force=True)
        code = 1 if self.error else 0
        if not STOP.stopped and not self.error and not self.exit_at_end:
            while not STOP.stopped:        # idle until stopped, services still answered
                self.loop.spin_once(50_000_000)
        return self.shutdown(code)

    def shutdown(self, code: int) -> int:
        finish_publishers([self.pub_js, self.pub_es], 2.0)
        if self.stats_file:
            try:
                with open(self.stats_file, "w", encoding="utf-8") as fh:
                    json.dump(self.stats, fh, indent=1)
            except OSError as exc:
                print(f"{contract.PLANT_NODE}: cannot write stats_file "
                      f"{self.stats_file!r}: {exc}", file=sys.stderr)
        self.node.destroy_node()
        return code


def _make_and_run(args) -> int:
    return PlantNode(args).run()


def main(args=None) -> int:
    return run_main(contract.PLANT_NODE, _make_and_run, args)


if __name__ == "__main__":
    sys.exit(main())
