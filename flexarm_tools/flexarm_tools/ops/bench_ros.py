"""ROS benchmarks of the nodes (called by scripts/bench through `run`). Measurements, not tests.

* `lockstep_steps_per_s`: lock-step samples per wall second through both nodes (separate
  processes, from the install space; the plant's own count from its first state to the last
  answer, so start-up is excluded).
* `pingpong_steps_per_s`: the yardstick: a bare two-process rclpy ping-pong of the same message
  type (sensor_msgs/JointState out, JointState back, same QoS), written the ordinary rclpy way
  (typed messages, callbacks, SingleThreadedExecutor). ``variant="raw"`` measures the floor of
  the nodes' own transport (serialized messages, the nodes' wait loop, one message each way);
  ``variant="events"`` uses rclpy.experimental.EventsExecutor.
* `realtime_stats`: real-time mode, 1 kHz sampled by default: latency from the state's stamp
  (its scheduled sample time) to the command's receipt at the plant, p50/p99, and the fraction
  of control periods the plant integrated without a fresh command (measured by the plant node,
  from its stats_file).

``python -m flexarm_tools.ops.bench_ros [--quick]`` prints the figures as JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from flexarm_msgs_cfg import contract

from ..cli_args import OneLineParser
from . import lifetime
from .launcher import DomainLock, find_root, install_env, node_command, stop_process


# ---------------------------------------------------------------------------- helpers
def _env(domain_id):
    env = install_env(find_root(), domain_id=domain_id)
    env["FLEXARM_NO_SETUP"] = "1"
    return env


def _run_nodes(params: dict, timeout: float, domain_id=None) -> dict:
    """Start controller and plant with ``params`` (both nodes), wait for the plant, stop the
    controller; returns the plant's stats_file content (plus exit codes)."""
    root = find_root()
    lock = DomainLock(domain_id)
    try:
        env = _env(lock.domain_id)
        with tempfile.TemporaryDirectory(prefix="flexarm-bench-") as tmp:
            stats = Path(tmp) / "stats.json"
            pfile = Path(tmp) / "params.yaml"
            import yaml
            plant = dict(params, stats_file=str(stats))
            ctrl = {k: v for k, v in params.items() if k not in ("duration",)}
            pfile.write_text(yaml.safe_dump({
                "flexarm_plant": {"ros__parameters": plant},
                "flexarm_controller": {"ros__parameters": ctrl}}))
            args = ["--ros-args", "--params-file", str(pfile)]
            logs = [open(Path(tmp) / f"{n}.log", "w") for n in ("controller", "plant")]
            # tied to this process: killed with it, however it ends (lifetime.popen)
            cp = lifetime.popen(node_command(root, "flexarm_controller", "controller_node")
                                + args, signal.SIGKILL, env=env, stdout=logs[0],
                                stderr=subprocess.STDOUT, start_new_session=True)
            pp = lifetime.popen(node_command(root, "flexarm_plant", "plant_node") + args,
                                signal.SIGKILL, env=env, stdout=logs[1],
                                stderr=subprocess.STDOUT, start_new_session=True)
            try:
                pp.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
            codes = {"plant": stop_process(pp, "plant"), "controller": stop_process(cp, "controller")}
            for fh in logs:
                fh.close()
            try:
                out = json.loads(stats.read_text())
            except (OSError, ValueError):
                out = {"error": "no stats: " + (Path(tmp) / "plant.log").read_text()[-2000:]}
            out["exit_codes"] = codes
            return out
    finally:
        lock.release()


# ---------------------------------------------------------------------------- lock-step
def lockstep_steps_per_s(scenario: str = "paper-3.1-constant", rate: float = 10000.0,
                         discretization: str = "direct", duration: float = 1.0,
                         timeout: float = 300.0) -> dict:
    """Lock-step samples per wall second through both nodes."""
    st = _run_nodes({"scenario": scenario, "mode": "lockstep", "rate": float(rate),
                     "discretization": discretization, "duration": float(duration)}, timeout)
    return {"lockstep_steps_per_s": st.get("steps_per_s", float("nan")),
            "lockstep_samples": st.get("samples"), "lockstep_rate_hz": rate,
            "lockstep_error": st.get("error", "")}


# ---------------------------------------------------------------------------- ping-pong
def _pingpong_proc(role: str, variant: str, n: int, domain_id: int, timeout: float) -> None:
    """Body of the ping-pong processes (``python -m flexarm_tools.ops.bench_ros --pingpong ...``)."""
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from flexarm_msgs_cfg import cdr
    from flexarm_msgs_cfg.node_support import WaitLoop
    rclpy.init(args=[], domain_id=domain_id)
    node = Node(f"flexarm_pingpong_{role}")
    q = contract.qos("data")
    out_topic, in_topic = ("bench/ping", "bench/pong") if role == "ping" else ("bench/pong",
                                                                            "bench/ping")
    pub = node.create_publisher(JointState, out_topic, q)
    state = {"k": 0, "stop": False}
    deadline = time.monotonic() + timeout
    names = list(contract.JOINT_NAMES)
    if variant == "raw":
        codec = cdr.JointStateCodec(contract.JOINT_NAMES)
        cmd = cdr.JointStateCodec(contract.JOINT_NAMES, ("effort",))
        loop = WaitLoop(node)

        def on_raw(data, info):
            stamp, _ = (cmd if role == "ping" else codec).decode(data)
            if role == "pong":
                if stamp < 0:
                    state["stop"] = True
                pub.publish(cmd.encode(stamp, effort=(1.0, 2.0)))
            else:
                state["k"] = stamp + 1
        sub = loop.subscribe("joint_states", in_topic, q, on_raw)

        def spin():
            loop.spin_once(50_000_000)

        def send(k):
            pub.publish(codec.encode(k, position=(0.1, 0.2), velocity=(0.3, 0.4),
                                     effort=(0.5, 0.6)))
    else:
        def on_msg(msg):
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if role == "pong":
                if msg.header.stamp.sec < 0:
                    state["stop"] = True
                r = JointState()
                r.header.stamp = msg.header.stamp
                r.name = names
                r.effort = [1.0, 2.0]
                pub.publish(r)
            else:
                state["k"] = stamp + 1
        sub = node.create_subscription(JointState, in_topic, on_msg, q)
        if variant == "events":
            from rclpy.experimental import EventsExecutor
            ex = EventsExecutor()
        else:
            from rclpy.executors import SingleThreadedExecutor
            ex = SingleThreadedExecutor()
        ex.add_node(node)

        def spin():
            ex.spin_once(timeout_sec=0.05)

        def send(k):
            m = JointState()
            sec, nsec = divmod(k, 1_000_000_000)
            m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
            m.name = names
            m.position, m.velocity, m.effort = [0.1, 0.2], [0.3, 0.4], [0.5, 0.6]
            pub.publish(m)
    while (pub.get_subscription_count() < 1 or sub.get_publisher_count() < 1) and \
            time.monotonic() < deadline:
        spin()
    if role == "pong":
        while not state["stop"] and time.monotonic() < deadline:
            spin()
        time.sleep(0.2)
    else:
        time.sleep(0.5)                    # let both sides finish discovery
        # warm-up handshake (re-sent until answered), then the timed loop
        k = 0
        while state["k"] <= 0 and time.monotonic() < deadline:
            send(0)
            t = time.monotonic() + 0.5
            while state["k"] <= 0 and time.monotonic() < t:
                spin()
        t0 = time.perf_counter()
        for k in range(1, n + 1):
            send(k)
            while state["k"] <= k and time.monotonic() < deadline:
                spin()
        wall = time.perf_counter() - t0
        if variant == "raw":
            pub.publish(codec.encode(-1_000_000_000))
        else:
            m = JointState()
            m.header.stamp.sec = -1
            m.name = names
            pub.publish(m)
        pub.wait_for_all_acked()
        print(json.dumps({"round_trips": n, "wall_s": wall, "per_s": n / wall}), flush=True)
    node.destroy_node()
    rclpy.shutdown()
    # EventsExecutor teardown has been seen to hang: leave without waiting for it
    sys.stdout.flush()
    os._exit(0)


def pingpong_steps_per_s(n: int = 5000, variant: str = "executor", timeout: float = 120.0) -> dict:
    """Round trips per second of a bare two-process ping-pong (see the module docstring)."""
    lock = DomainLock(None)
    try:
        env = _env(lock.domain_id)
        base = [sys.executable, "-m", "flexarm_tools.ops.bench_ros", "--pingpong", variant,
                "--n", str(n), "--domain-id", str(lock.domain_id), "--timeout", str(timeout)]
        pong = lifetime.popen(base + ["--role", "pong"], signal.SIGKILL, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
        try:
            ping = lifetime.run(base + ["--role", "ping"], signal.SIGKILL, env=env,
                                capture_output=True, text=True, timeout=timeout + 30)
            res = json.loads(ping.stdout.strip().splitlines()[-1])
        except (subprocess.TimeoutExpired, ValueError, IndexError) as exc:
            res = {"per_s": float("nan"), "error": repr(exc)}
        finally:
            try:
                pong.wait(10)
            except subprocess.TimeoutExpired:
                pong.kill()
                pong.wait()
    finally:
        lock.release()
    key = "pingpong_steps_per_s" if variant == "executor" else f"pingpong_{variant}_steps_per_s"
    return {key: res["per_s"], f"{key}_n": n}


# ---------------------------------------------------------------------------- real-time
def realtime_stats(duration: float = 60.0, rate: float = 1000.0, discretization: str = "sampled",
                   scenario: str = "paper-3.1-constant", timeout: float | None = None,
                   sched_priority: int | None = None) -> dict:
    """Real-time mode: latency p50/p99 (ms) and the missed-period fraction. ``sched_priority``:
    the nodes' parameter (None: its default, SCHED_FIFO 50 where permitted; 0: normal)."""
    if sched_priority is None:
        sched_priority = contract.default("sched_priority")
    st = _run_nodes({"scenario": scenario, "mode": "realtime", "rate": float(rate),
                     "discretization": discretization, "duration": float(duration),
                     "sched_priority": int(sched_priority)},
                    timeout or duration + 120.0)
    lat = st.get("latency_ms", {})
    return {"realtime_latency_p50_ms": lat.get("p50", float("nan")),
            "realtime_latency_p99_ms": lat.get("p99", float("nan")),
            "realtime_latency_max_ms": lat.get("max", float("nan")),
            "realtime_missed_fraction": st.get("missed_fraction", float("nan")),
            "realtime_late_ticks": st.get("late_ticks"),
            "realtime_wakeup_lateness_p99_ms": st.get("wakeup_lateness_ms", {}).get("p99"),
            "realtime_duration_s": duration, "realtime_sched_priority": sched_priority,
            "realtime_error": st.get("error", "")}


def realtime_latency_p50_ms(duration: float = 60.0, **kw) -> dict:
    return realtime_stats(duration, **kw)


realtime_latency_p99_ms = realtime_latency_p50_ms
realtime_missed_fraction = realtime_latency_p50_ms


# ---------------------------------------------------------------------------- recording
def recording_figures(repeats: int = 3, duration: float = 2.0) -> dict:
    """recorder_overhead_ratio: lock-step steps/s (1 kHz sampled, scripts/run) without the
    recorder divided by with it, runs alternating (same machine load), medians;
    mcap_mb_per_min: size of the recorded run.mcap per minute of run time."""
    from flexarm_msgs_cfg.scenario import load_scenario
    from .launcher import run as launch
    scen = load_scenario("paper-3.2-sine").with_overrides(duration=duration, rate_hz=1000.0,
                                                          discretization="sampled")
    rates = {True: [], False: []}
    size = None
    with tempfile.TemporaryDirectory(prefix="flexarm-bench-rec-") as tmp:
        for i in range(repeats):
            for record in (False, True):
                out = Path(tmp) / f"{i}-{record}"
                info = launch(scen, "lockstep", out, quiet=True, record=record)
                rates[record].append(info.get("plant_stats", {}).get("steps_per_s", float("nan")))
                if record and (out / "run.mcap").exists():
                    size = (out / "run.mcap").stat().st_size
    off, on = statistics.median(rates[False]), statistics.median(rates[True])
    return {"recorder_overhead_ratio": off / on, "lockstep_steps_per_s_no_recorder": off,
            "lockstep_steps_per_s_recorder": on,
            "mcap_mb_per_min": (size / 1e6) / (duration / 60.0) if size else float("nan")}


# ---------------------------------------------------------------------------- all
def run(quick: bool = False, repeats: int | None = None) -> dict:
    """Every figure; lock-step and ping-pong alternate (same machine load), medians."""
    repeats = repeats or (1 if quick else 3)
    n = 2000 if quick else 5000
    ls, pp, raw = [], [], []
    res = {}
    for _ in range(repeats):
        pp.append(pingpong_steps_per_s(n)["pingpong_steps_per_s"])
        r = lockstep_steps_per_s(duration=0.5 if quick else 1.0)
        ls.append(r["lockstep_steps_per_s"])
        if r["lockstep_error"]:
            res["lockstep_error"] = r["lockstep_error"]
        raw.append(pingpong_steps_per_s(n, "raw")["pingpong_raw_steps_per_s"])
    res["lockstep_steps_per_s"] = statistics.median(ls)
    res["pingpong_steps_per_s"] = statistics.median(pp)
    res["pingpong_raw_steps_per_s"] = statistics.median(raw)
    res["lockstep_vs_pingpong"] = res["lockstep_steps_per_s"] / res["pingpong_steps_per_s"]
    res["lockstep_runs"], res["pingpong_runs"], res["pingpong_raw_runs"] = ls, pp, raw
    res.update(realtime_stats(10.0 if quick else 60.0))
    res.update(recording_figures(1 if quick else 3, 1.0 if quick else 10.0))
    return res


def main(argv=None) -> int:
    p = OneLineParser(prog="python -m flexarm_tools.ops.bench_ros")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--pingpong", choices=("executor", "raw", "events"), help=argparse.SUPPRESS)
    p.add_argument("--role", choices=("ping", "pong"), help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, default=5000, help=argparse.SUPPRESS)
    p.add_argument("--domain-id", type=int, help=argparse.SUPPRESS)
    p.add_argument("--timeout", type=float, default=120.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.pingpong:
        _pingpong_proc(args.role, args.pingpong, args.n, args.domain_id, args.timeout)
        return 0
    print(json.dumps(run(args.quick), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
