"""The controller node's work per state without ROS (scripts/bench: ``controller_state_us``,
``controller_answer_us``; issue 8).

What `ControllerNode` does for one tick of a real-time driver, minus DDS: the two serialized
state messages of the tick (joint_states, flexarm/elastic_states, as the plant node encodes them)
through `SampleAssembler.add_message`, then `ControlStep.update` (pairing, the supervisor, the
multi-rate grid, `Controller.feedback`) and `ControlStep.stale`, and for an answered state the
encode of its messages (`AnswerCodec.encode`) and `ControlStep.sent`. Clocks are made up (the
receiver's and the ROS clock a fixed 0.2 ms after the stamp), and the figures are this thread's
CPU time (CLOCK_THREAD_CPUTIME_ID: on a shared machine the time other processes run in between
is not counted) of the Python path alone: the publications themselves (rclpy, DDS) are not in
them.

The states are an offline run of the scenario at the driver's rate (plausible values: the
supervisor never stops). ``state``: a state not answered (multi-rate: every other one at 500 Hz
under 1 kHz states); ``answer``: a state answered with the feedback command and the three plain
answers. Median and p99 in microseconds, after a warm-up.
"""
from __future__ import annotations

import time

import numpy as np

from flexarm_controller.assembly import AnswerCodec, ControllerSettings, ControlStep
from flexarm_controller.controller import Controller
from flexarm_controller.trajectories import trajectory_from_spec
from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES, N
from flexarm_msgs_cfg.scenario import load_scenario

from ..sim.simulation import COL, simulate

LATENCY_NS = 200_000         # the made-up delivery delay of a state (receiver and ROS clock)
T0_NS = 1_000_000_000        # the first stamp (a real-time driver's ROS time is not 0)
WARMUP = 200                 # states not counted (first answers, caches)


def state_messages(scenario: str, state_rate: float, n: int) -> list:
    """(stamp, joint_states bytes, elastic_states bytes) of ``n`` driver ticks: the states of an
    offline run at ``state_rate``, encoded as the plant node encodes them (plant_node.py)."""
    scen = load_scenario(scenario).with_overrides(rate_hz=state_rate, duration=n / state_rate,
                                                  discretization="sampled")
    log = simulate(scen).log
    x = log[:, COL["theta1"]:COL["theta1"] + 2 * N]
    tau = log[:, COL["tau1"]:COL["tau1"] + 2]
    js = cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields)
    es = cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields)
    period = contract.period_ns(state_rate)
    out = []
    for k in range(min(n, len(log))):
        stamp = T0_NS + k * period
        out.append((stamp,
                    js.encode(stamp, position=x[k, 0:2], velocity=x[k, N:N + 2],
                              effort=tau[k]),
                    es.encode(stamp, position=x[k, 2:N], velocity=x[k, N + 2:])))
    return out


def node_step(scenario: str, controller_rate: float, feedback: bool = True):
    """The `ControlStep` and `AnswerCodec` of a real-time controller node with the contract's
    default parameters (as ControllerNode builds them)."""
    sc = load_scenario(scenario).with_overrides(rate_hz=controller_rate,
                                                discretization="sampled")
    model = sc.plant_model()
    ctrl = Controller(sc.controller_model(model), sc.controller,
                      trajectory_from_spec(sc.trajectory))
    values = {"feedback_command": feedback}
    s = ControllerSettings.from_parameters(lambda k: values.get(k, contract.default(k)), True)
    return ControlStep.from_settings(ctrl, sc, model, s), AnswerCodec()


def run_states(step, codec, messages, clock=time.thread_time_ns) -> tuple[list, list]:
    """Feed ``messages`` through the node's path; (ns per state not answered, ns per state
    answered). Raises RuntimeError if an answer is not a command (the figures would time
    another path)."""
    assembler = step.assembler
    feedback = step.feedback
    last_stamp = None
    idle, answered = [], []
    for stamp, js, es in messages:
        now = stamp + LATENCY_NS
        t0 = clock()
        assembler.add_message(0, js, skip_stamp=last_stamp)
        assembler.add_message(1, es, skip_stamp=last_stamp)
        a = step.update(now, now)
        sent = a is not None and a.kind == "command"
        if sent:
            codec.encode(a.stamp_ns, a.tau, a.q_d, a.q_dot_d, a.feedback if feedback else None)
            step.sent(a.stamp_ns, a.tau)
            last_stamp = a.stamp_ns
        step.stale(now)
        dt = clock() - t0
        if a is None or a.kind not in ("command", "skip"):
            raise RuntimeError(f"state {stamp}: answer {a and a.kind!r}, expected command/skip")
        (answered if sent else idle).append(dt)
    return idle, answered


def _stats(ns: list, key: str) -> dict:
    if not ns:
        return {}
    us = np.asarray(ns, float) / 1e3
    return {f"{key}_median": float(np.median(us)), f"{key}_p99": float(np.percentile(us, 99))}


def figures(n: int = 20000, scenario: str = "paper-3.2-sine") -> dict:
    """``controller_state_us_*`` / ``controller_answer_us_*``: controller at 500 Hz under 1 kHz
    states (multi-rate, the soak's setting); ``controller_single_us_*``: both at 1 kHz."""
    out = {}
    messages = state_messages(scenario, 1000.0, n + WARMUP)
    for rate, key in ((500.0, "controller_answer_us"), (1000.0, "controller_single_us")):
        step, codec = node_step(scenario, rate)
        idle, answered = run_states(step, codec, messages)
        skip = int(WARMUP * rate / 1000.0)      # the warm-up's states of each kind
        if rate < 1000.0:
            out.update(_stats(idle[skip:], "controller_state_us"))
        out.update(_stats(answered[skip:], key))
    return out


if __name__ == "__main__":
    import json
    print(json.dumps(figures(), indent=1))
