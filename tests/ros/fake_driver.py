#!/usr/bin/env python3
"""A fake flexarm hardware driver with one deliberate fault, for tests of check_driver.

    python tests/fake_driver.py --fault NAME [--commands MODE] [--rate 1000] [--duration S]

Publishes joint_states and flexarm/elastic_states like a driver (docs/hardware.md): serialized
JointStates of a slow sine motion, stamped with the ROS time of the (scheduled) sample, both topics
with the same stamp, reliable + volatile keep-last (contract "data"); /diagnostics at 1 Hz with the
command counters; subscribes flexarm/effort_command and rejects (counts) invalid commands. The
arm does not move (there is none); with ``--commands MODE`` the effort of joint_states is the
torque a driver would apply (flexarm_plant.driver.DriverTick: apply rule, local feedback, hold
0.1 s, ramp 0.5 s, reported in /diagnostics), and it also takes flexarm/feedback_command, with
one deliberate fault in MODE (COMMAND_MODES):

  honest       the contract kept
  effort_only  no feedback subscription (allowed: a plain-effort driver)
  retroactive  a command is applied to the period in which it arrived (reported in the sample
               that ends it), as the simulated plant did before issue 8
  no_hold      zero torque 10 ms after the last command, at once (the old command timeout)
  no_ramp      held for hold_timeout, then zero at once
  tau0_only    a feedback command applied as its constant tau0 (K and tau_t ignored)

``--fault`` breaks exactly one thing:

  none                    the contract kept
  wrong_names             joint_states names shoulder, elbow
  wrong_order             elastic_states names link1_mode2, link1_mode1, link2_mode1, link2_mode2
  nan_values              every 50th elastic_states carries a NaN position
  short_arrays            joint_states position has 1 value for 2 names
  stamps_backwards        every 250th sample is stamped 1 period before the previous one
  mismatched_stamps       elastic_states stamps 250 us later than the joint_states ones
  slow_rate               half the rate
  no_elastic              no elastic_states publisher
  best_effort_qos         state publishers best-effort
  latched_qos             state publishers transient-local (allowed, WARN: a late joiner is
                          sent a backlog of stale states)
  latched_command_reader  the command subscription transient-local (never matches the
                          controller's volatile writer)
  empty_elastic_velocity  elastic_states velocity empty (allowed: WARN only)
  steady_clock_stamps     stamps from the monotonic (boot) clock instead of ROS time
  no_diagnostics          no /diagnostics (WARN only)
  no_command_input        no command subscription

Stops after --duration s or on SIGINT/SIGTERM (exit code 0).
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
import time

FAULTS = ("none", "wrong_names", "wrong_order", "nan_values", "short_arrays", "stamps_backwards",
          "mismatched_stamps", "slow_rate", "no_elastic", "best_effort_qos", "latched_qos",
          "latched_command_reader",
          "empty_elastic_velocity", "steady_clock_stamps", "no_diagnostics", "no_command_input")
COMMAND_MODES = ("honest", "effort_only", "retroactive", "no_hold", "no_ramp", "tau0_only")

_stop = False


def _on_signal(signum, frame):
    global _stop
    _stop = True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fault", choices=FAULTS, default="none")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--commands", choices=COMMAND_MODES, default=None)
    args = ap.parse_args(argv)
    fault = args.fault

    import numpy as np
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from flexarm_msgs_cfg import cdr, contract
    from flexarm_msgs_cfg.node_support import WaitLoop, diagnostic_array, realtime_scheduling
    from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node("fake_driver")
    qos = contract.qos("data")
    if fault == "best_effort_qos":
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    if fault == "latched_qos":
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    cmd_qos = contract.qos("reader")
    if fault == "latched_command_reader":
        cmd_qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    js_names = ("shoulder", "elbow") if fault == "wrong_names" else tuple(JOINT_NAMES)
    es_names = tuple(MODE_NAMES)
    if fault == "wrong_order":
        es_names = (es_names[1], es_names[0]) + es_names[2:]
    pub_js = node.create_publisher(contract.msg_class("joint_states"), contract.JOINT_STATES, qos)
    pub_es = (None if fault == "no_elastic" else
              node.create_publisher(contract.msg_class("elastic_states"), contract.ELASTIC_STATES,
                                    qos))
    pub_diag = (None if fault == "no_diagnostics" else
                node.create_publisher(contract.msg_class("diagnostics"), contract.DIAGNOSTICS,
                                      contract.qos("diagnostics")))

    # the command side: validate and count; with --commands also apply (DriverTick)
    counters = {"rejected_commands": 0, "command_timeouts": 0, "accepted_commands": 0}
    published = set()           # recent state stamps a command may answer
    cmd_codec = cdr.JointStateCodec(JOINT_NAMES, ("effort",))
    loop = WaitLoop(node)
    # a driver's loop runs real time, as the nodes' (SCHED_FIFO 50 where permitted; else normal
    # scheduling): at normal priority on a loaded machine a 1 kHz loop stalls past the
    # checker's limits, which then judges the machine, not the driver
    realtime_scheduling(50)
    mode = args.commands
    drv = None
    if mode:
        from flexarm_plant.driver import DriverTick
        hold, ramp = (10, 0) if mode == "no_hold" else (100, 0) if mode == "no_ramp" else \
            (100, 500)
        drv = DriverTick((30.0, 10.0), hold_timeout_ns=hold * 1_000_000,
                         ramp_time_ns=ramp * 1_000_000)

    def on_command(data, info):
        try:
            stamp, f = cmd_codec.decode(data)
        except cdr.CdrError:
            counters["rejected_commands"] += 1
            return
        if not all(math.isfinite(x) for x in f["effort"]) or stamp not in published:
            counters["rejected_commands"] += 1
            return
        counters["accepted_commands"] += 1
        if drv is not None:
            drv.offer_effort(f["effort"], time.monotonic_ns(), stamp)

    def on_feedback(data, info):
        try:
            c = cdr.decode_feedback(data)
        except cdr.CdrError:
            counters["rejected_commands"] += 1
            return
        if c.check() is not None or c.stamp_ns not in published:
            counters["rejected_commands"] += 1
            return
        counters["accepted_commands"] += 1
        if mode == "tau0_only":
            c.K[:], c.tau_t[:] = 0.0, 0.0
        drv.offer_feedback(c, time.monotonic_ns())
    if fault != "no_command_input":
        loop.subscribe("effort_command", contract.EFFORT_COMMAND, cmd_qos, on_command)
        if mode and mode != "effort_only":
            loop.subscribe("feedback_command", contract.FEEDBACK_COMMAND, cmd_qos, on_feedback)

    rate = args.rate / 2 if fault == "slow_rate" else args.rate
    period = contract.period_ns(rate)
    clock = time.monotonic_ns if fault == "steady_clock_stamps" else time.time_ns
    mono0 = time.monotonic_ns()
    stamp0 = clock()
    prev_stamp = None
    next_diag = mono0
    n = int(args.duration * rate)
    effort = [0.0, 0.0]          # --commands: the torque over the period ending at a sample
    prev_x = np.zeros(12)
    for k in range(n):
        loop.sleep_until(mono0 + k * period)
        if _stop:
            break
        late = time.monotonic_ns() - (mono0 + k * period)
        if late > 2_000_000:     # stalled (a loaded machine): rebase, as a driver does (a
            # backlog published with old stamps fails the checker's latency, not the driver)
            mono0 += late
            stamp0 += late
        stamp = stamp0 + k * period
        if fault == "stamps_backwards" and k % 250 == 249 and prev_stamp is not None:
            stamp = prev_stamp - period
        t = k * period * 1e-9
        s, c = math.sin(t), math.cos(t)
        pos_js = [-math.pi / 2 + 0.1 * s, 0.1 * s]
        vel_js = [0.1 * c, 0.1 * c]
        d = [1e-3 * s, 1e-4 * s, 2e-4 * s, 1e-5 * s]
        v = [1e-3 * c, 1e-4 * c, 2e-4 * c, 1e-5 * c]
        x = np.array(pos_js + d + vel_js + v)
        if drv is not None and mode == "retroactive":
            # the command that arrived during the period is applied to that whole period
            effort = drv.tick(time.monotonic_ns(), prev_x, prev_stamp or stamp).tolist()
        elif drv is None:
            effort = [0.5 * s, 0.1 * s]
        if fault == "short_arrays":
            pos_js = pos_js[:1]
        pub_js.publish(cdr.encode_joint_state(stamp, js_names, pos_js, vel_js, effort))
        if pub_es is not None:
            if fault == "nan_values" and k % 50 == 49:
                d[0] = float("nan")
            if fault == "empty_elastic_velocity":
                v = []
            es_stamp = stamp + 250_000 if fault == "mismatched_stamps" else stamp
            pub_es.publish(cdr.encode_joint_state(es_stamp, es_names, d, v))
        if drv is not None and mode != "retroactive":
            effort = drv.tick(time.monotonic_ns(), x, stamp).tolist()   # from this tick on
        prev_stamp, prev_x = stamp, x
        published.add(stamp)
        if len(published) > 100:
            published.discard(min(published))
        now = time.monotonic_ns()
        if pub_diag is not None and now >= next_diag:
            next_diag = now + 1_000_000_000
            extra = {"hold_timeout_s": 0.1, "ramp_time_s": 0.5,
                     "clock_horizon_s": drv.clock_horizon_ns * 1e-9,
                     "effort_hold_timeout_s": drv.effort_hold_timeout_ns * 1e-9} \
                if drv is not None else {}
            pub_diag.publish(diagnostic_array(node, time.time_ns(), 0, f"fake driver ({fault})",
                                              dict(counters, rate_hz=rate, **extra)))
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
