"""scripts/replay: play a recorded run back, or re-run the controller on its measurements.

    scripts/replay run.mcap [--rate-factor F] [--start S] [--topics T ...] [--loop] [--clock]
        republishes the recorded messages (the bytes as recorded) with their original timing,
        as `ros2 bag play` does: log-time gaps divided by F, starting S seconds into the file,
        only the given topics, over and over with --loop; --clock publishes /clock from the log
        time (for nodes on sim time; a recorded /clock is then not replayed).

    scripts/replay --controller run.mcap [--params FILE] [--out DIR]
        feeds the recorded states (joint_states + elastic_states, paired by stamp) to the
        controller offline, in stamp order, and compares its commands with the recorded
        effort_command: bit-exact for a lock-step run with the same parameters. The parameters
        default to the complete scenario recorded in the file's ``flexarm`` metadata (a file
        without it is refused, exit 2); --params takes any scenario file, e.g. other gains, to see what another
        controller would have done on the same measurements. Writes DIR/controller_replay.csv,
        DIR/controller_replay.json and DIR/controller_replay.png (the difference over time).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from flexarm_msgs_cfg import cdr
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.scenario import load_scenario

from ..cli_args import OneLineParser
from . import reader, runfiles


def scenario_for(path: Path, params: str | None):
    """The scenario to re-run: --params, else the one recorded in the file's metadata
    (`reader.recorded_scenario`; `RecordingError` if it has none)."""
    if params:
        return load_scenario(params)
    try:
        return reader.recorded_scenario(path)
    except reader.RecordingError as exc:
        raise reader.RecordingError(f"{exc}; give the parameters with --params FILE") from None


def _states(path: Path):
    """`reader.Samples` of the file: joint_states and elastic_states paired by stamp (elastic
    velocity may be empty: estimated like the node does), the recorded command where present."""
    recs = reader.records(path)
    return reader.pair_by_stamp(recs, {"joint_states": ("position", "velocity"),
                                       "elastic_states": ("position",),
                                       "effort_command": ("effort",)})


def controller_replay(path: Path, params: str | None, out: Path) -> dict:
    """Re-run the controller on the recorded states; compare with the recorded commands."""
    from ..sim.simulation import build
    smp = _states(path)
    scen = scenario_for(path, params)
    _, ctrl = build(scen)
    ctrl.reset()
    rows = np.flatnonzero(smp.where("joint_states", "elastic_states"))
    if not len(rows):
        raise ParameterError(f"{path}: no paired joint_states/elastic_states samples")
    stamps = smp.stamps[rows]
    js, es = smp.values["joint_states"], smp.values["elastic_states"]
    cmd = smp.values["effort_command"]["effort"]
    origin = 0 if stamps[0] == 0 else int(stamps[0])  # lock-step starts at 0; real time: first
    table = np.full((len(stamps), 5), np.nan)      # t, tau1, tau2 (replayed), recorded tau1, tau2
    prev = None
    for i, (r, s) in enumerate(zip(rows, stamps.tolist())):
        th, dth, d, dd = js["position"][r], js["velocity"][r], es["position"][r], \
            es["velocity"][r]
        if np.isnan(dd).any():   # a driver without delta': backward difference, as the node does
            dd = np.zeros(4) if prev is None else (d - prev[1]) / ((s - prev[0]) * 1e-9)
            prev = (s, d)
        t = (s - origin) * 1e-9
        tau, _, _, _ = ctrl.update(t, np.concatenate([th, d]), np.concatenate([dth, dd]))
        table[i, :3] = (t, tau[0], tau[1])
        if smp.present["effort_command"][r]:
            table[i, 3:5] = cmd[r]
    diff = table[:, 1:3] - table[:, 3:5]
    have = np.isfinite(diff).all(axis=1)
    report = {"file": str(path), "scenario": scen.name, "law": scen.controller.law,
              "discretization": scen.controller.discretization,
              "rate_hz": scen.controller.rate_hz, "params": params or "recorded",
              "samples": len(stamps), "compared": int(have.sum()),
              "max_abs_diff": float(np.abs(diff[have]).max()) if have.any() else None,
              "bit_exact": bool(have.any() and np.array_equal(table[have, 1:3], table[have, 3:5]))}
    out.mkdir(parents=True, exist_ok=True)
    np.savetxt(out / "controller_replay.csv", table, delimiter=",", fmt="%.17g",
               header="t,tau1_replayed,tau2_replayed,tau1_recorded,tau2_recorded", comments="")
    (out / "controller_replay.json").write_text(json.dumps(report, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 4))
    for j in range(2):
        ax.plot(table[have, 0], diff[have, j], lw=0.8, label=f"tau{j + 1} replayed - recorded")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("difference [N m]")
    ax.set_title(f"controller re-run on {path.name}: max |diff| = {report['max_abs_diff']:.3g} N m")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "controller_replay.png", dpi=120)
    plt.close(fig)
    return report


ACK_TIMEOUT_S = 10.0     # bound on waiting for the last acknowledgements (a stuck reader)
MATCH_SETTLE_S = 0.5     # after our publisher matched, for the reader to match it back


def play(path: Path, rate_factor: float, start: float, topics, loop: bool, clock: bool,
         delay: float = 2.0) -> int:
    """Republish the recorded bytes with their original timing (rclpy)."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from flexarm_msgs_cfg.node_support import StopFlag, finish_publishers
    msgs = [(m.log_time, ch.topic, sch.name, bytes(m.data))
            for sch, ch, m in reader.messages(path)
            if (not topics or ch.topic in topics) and not (clock and ch.topic == "/clock")]
    if not msgs and topics:
        print(f"replay: --topics {' '.join(topics)}: none of them is recorded in {path}",
              file=sys.stderr)
        return 2
    if not msgs:
        print(f"replay: nothing to play in {path}", file=sys.stderr)
        return 1
    length = (msgs[-1][0] - msgs[0][0]) / 1e9
    if start <= length:     # (1e300 s would not fit an integer of nanoseconds)
        t0 = msgs[0][0] + int(start * 1e9)
        msgs = [m for m in msgs if m[0] >= t0]
    if start > length or not msgs:
        print(f"replay: --start {start:g}: past the end of {path} ({length:g} s long)",
              file=sys.stderr)
        return 2
    rclpy.init()
    stop = StopFlag()
    stop.install()
    node = rclpy.create_node("flexarm_replay")
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    import importlib
    pubs = {}
    for _, topic, typ, _ in msgs:
        if topic not in pubs:
            pkg, _, name = typ.split("/")
            cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
            pubs[topic] = node.create_publisher(cls, topic, qos)
    clock_pub = node.create_publisher(Clock, "/clock", 10) if clock else None
    print(f"replay: {len(msgs)} messages on {len(pubs)} topics from {path} at x{rate_factor:g}",
          file=sys.stderr)
    # like `ros2 bag play --delay`: give subscribers time to match before the first message
    deadline = time.monotonic() + delay
    while time.monotonic() < deadline and not stop.stopped:
        if all(p.get_subscription_count() > 0 for p in pubs.values()):
            break
        time.sleep(0.02)
    unheard = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
    if unheard and not stop.stopped:
        print(f"replay: no subscriber yet on {' '.join(unheard)} after --delay {delay:g} s; "
              f"playing anyway", file=sys.stderr)
    elif not stop.stopped:
        # We may see the reader before it sees us, and a volatile reader drops (and acknowledges)
        # what was sent before it matched: once, at load 6, 0 of 1001 arrived, all acknowledged.
        settled = time.monotonic() + MATCH_SETTLE_S
        while time.monotonic() < settled and not stop.stopped:
            time.sleep(0.02)
    sent = 0
    try:
        while not stop.stopped:
            wall0 = time.monotonic_ns()
            for log_time, topic, _, data in msgs:
                due = wall0 + int((log_time - t0) / rate_factor)
                while not stop.stopped:
                    left = due - time.monotonic_ns()
                    if left <= 0:
                        break
                    time.sleep(min(left * 1e-9, 0.05))
                if stop.stopped:
                    break
                if clock_pub is not None:
                    clock_pub.publish(Clock(clock=_time_msg(log_time)))
                pubs[topic].publish(data)
                sent += 1
            if not loop:
                break
    finally:
        # reliable readers get the tail before we exit; the bound only matters for a stuck reader
        acked = finish_publishers(list(pubs.values()), ACK_TIMEOUT_S)
        print(f"replay: published {sent} messages", file=sys.stderr)
        if not acked:
            print(f"replay: a subscriber had not acknowledged every message after "
                  f"{ACK_TIMEOUT_S:g} s; it may have missed some", file=sys.stderr)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _time_msg(ns: int):
    from builtin_interfaces.msg import Time
    sec, nsec = cdr.split_stamp(ns)
    return Time(sec=sec, nanosec=nsec)


def main(argv=None) -> int:
    p = OneLineParser(prog="scripts/replay", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("mcap", help="a run.mcap (scripts/run, scripts/simulate or the recorder)")
    p.add_argument("--controller", action="store_true",
                   help="re-run the controller on the recorded states instead of publishing")
    p.add_argument("--params", metavar="FILE", help="scenario file for --controller")
    p.add_argument("--out", metavar="DIR", help="--controller output (default: beside the file)")
    p.add_argument("--rate-factor", type=float, default=1.0, metavar="F")
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="start offset [s]")
    p.add_argument("--topics", nargs="+", metavar="T", help="only these topics")
    p.add_argument("--loop", action="store_true")
    p.add_argument("--clock", action="store_true", help="publish /clock from the log time")
    p.add_argument("--delay", type=float, default=2.0, metavar="S",
                   help="wait up to S seconds for subscribers of every topic before playing")
    args = p.parse_args(argv)
    path = Path(args.mcap)
    try:
        reader.open_summary(path)       # the file is usable (else one line, exit 2)
    except reader.RecordingError as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    if not (args.rate_factor > 0):
        print(f"replay: --rate-factor must be > 0, got {args.rate_factor}", file=sys.stderr)
        return 2
    for opt, v in (("--start", args.start), ("--delay", args.delay)):
        if not (math.isfinite(v) and v >= 0):
            print(f"replay: {opt} must be a finite number of seconds >= 0, got {v}",
                  file=sys.stderr)
            return 2
    from ..precheck import checkpoint
    checkpoint()                     # first use: the input is checked (precheck.py)
    try:
        if args.controller:
            out = Path(args.out) if args.out else path.parent / "controller_replay"
            runfiles.check_out_dir(out)
            r = controller_replay(path, args.params, out)
            print(f"replay: controller re-run on {r['samples']} samples ({r['compared']} with a "
                  f"recorded command): max |tau replayed - recorded| = {r['max_abs_diff']} N m"
                  f"{' (bit-exact)' if r['bit_exact'] else ''}; wrote {out}/controller_replay."
                  "{csv,json,png}", file=sys.stderr)
            return 0
        return play(path, args.rate_factor, args.start, args.topics, args.loop, args.clock,
                    args.delay)
    except (ParameterError, reader.RecordingError) as exc:   # RecordingError: a ValueError
        print(f"replay: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
