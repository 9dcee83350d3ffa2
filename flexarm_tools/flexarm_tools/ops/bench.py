"""scripts/bench: performance figures, written as JSON and printed as a table.

Benchmarks are measurements, not tests: nothing here asserts a time. Each figure is the median of
a few repetitions after a warm-up run (which also compiles the kernels); for the offline
figures the best run is given too (``*_best``), a steadier estimate on a shared machine.
"""
from __future__ import annotations

from . import lifetime as _lifetime

_lifetime.tie_spawned_child(__name__)   # in a spawned Dask worker: dies with this process

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from flexarm_msgs_cfg.scenario import load_scenario

from ..cli_args import OneLineParser
from ..sim.simulation import build, simulate

TARGETS = {  # key: (comparison, target, unit)
    "controller_feedback_us_median": ("<=", 100, "us"),
    "delay_stable_periods": (">=", 50, "periods"),
    "delay_stable_periods_effort": ("", "", "periods"),
    "lateness_error_ratio": ("<=", 1.5, ""),
    "delay5_error_ratio": ("<=", 3, ""),
    "stop_torque_step_max": ("<=", "stop_torque_step_bound", "N m"),
    "stop_torque_step_bound": ("", "", "N m"),
    "offline_rtf_paper": (">=", 30, "sim s / wall s"),
    "offline_rtf_1khz": (">=", 150, "sim s / wall s"),
    "controller_update_us_median": ("<=", 20, "us"),
    "plant_tick_us_median": ("", "", "us (one real-time plant tick, ROS-free)"),
    "plant_tick_us_p99": ("", "", "us"),
    "plant_tick_us_mean": ("", "", "us (markers amortized)"),
    "controller_state_us_median": ("", "", "us per state not answered (500 Hz under 1 kHz)"),
    "controller_state_us_p99": ("", "", "us"),
    "controller_answer_us_median": ("", "", "us per state answered (500 Hz under 1 kHz)"),
    "controller_answer_us_p99": ("", "", "us"),
    "controller_single_us_median": ("", "", "us per state answered (1 kHz, 1 kHz)"),
    "controller_single_us_p99": ("", "", "us"),
    "lockstep_steps_per_s": (">=", "0.8 x pingpong", "steps/s"),
    "pingpong_steps_per_s": ("", "", "round trips/s"),
    "realtime_latency_p50_ms": ("", "", "ms"),
    "realtime_latency_p99_ms": ("<=", 1.0, "ms"),
    "realtime_missed_fraction": ("<=", 0.001, ""),
    "recorder_overhead_ratio": ("<=", 1.05, ""),
    "mcap_mb_per_min": ("", "", "MB/min"),
    "sweep_tasks_per_s_1worker": ("", "", "tasks/s"),
    "sweep_tasks_per_s_allcores": ("", "", "tasks/s"),
    "sweep_speedup": (">=", 1.8, "allcores / 1 worker"),
    "sweep_task_overhead_ms": ("", "", "ms per task (Dask - plain loop)"),
    "soak_control_kept_s": (">=", "duration", "s (scripts/soak --load)"),
    "soak_theta_err_ratio": ("<=", 2, "theta err RMS / lock-step's (--load)"),
    "soak_lost": ("<=", 0, "messages (--load)"),
    "soak_control_kept_s_noload": (">=", "duration", "s (no load)"),
    "soak_theta_err_ratio_noload": ("<=", 2, "theta err RMS / lock-step's (no load)"),
    "soak_lost_noload": ("<=", 0, "messages (no load)"),
    "multirate_theta_err_rms": ("", "", "rad (controller 100 Hz, driver 1 kHz, real time)"),
    "multirate_theta_err_ratio": ("", "", "over the 1 kHz lock-step run's"),
    "estimated_loop_theta_err_ratio": ("<=", 1.5, "theta err RMS on estimates / on true state"),
    "estimator_update_us_median": ("<=", 100, "us"),
    "estimator_max_latency_ms": ("", "", "ms (largest with ratio <= 1.5)"),
}
for _m in ("11", "12", "21", "22"):   # issue 9: per mode, EKF and backward difference
    TARGETS[f"estimator_delta_rms_{_m}"] = ("", "", "m")
    TARGETS[f"estimator_delta_dot_rms_{_m}"] = ("", "", "m/s")
    TARGETS[f"backward_difference_delta_rms_{_m}"] = ("", "", "m")
    TARGETS[f"backward_difference_delta_dot_rms_{_m}"] = ("", "", "m/s")


def offline_rtf(scenario: str, rate: float, discretization: str, duration: float = 20.0,
                repeats: int = 5) -> tuple[float, float]:
    """Simulated seconds per wall second of `simulate` (log every sample, as scripts/simulate):
    (median, best) over ``repeats`` runs; the best shows the machine's capability under noise."""
    scen = load_scenario(scenario).with_overrides(duration=duration, rate_hz=rate,
                                                  discretization=discretization)
    simulate(scen.with_overrides(duration=0.01))   # warm-up / compile
    walls = [simulate(scen).wall_time for _ in range(repeats)]
    return duration / statistics.median(walls), duration / min(walls)


def controller_update_us(n: int = 20000, feedback: bool = False) -> float:
    """Median time of one `Controller.update` call from Python (what a node does per sample);
    ``feedback``: of `Controller.feedback` (update with K and tau_t, the feedback command)."""
    scen = load_scenario("paper-3.2-sine").with_overrides(rate_hz=1000, discretization="sampled")
    _, ctrl = build(scen)
    x = scen.x0.copy()
    q, q_dot = x[:6], x[6:]
    call = ctrl.feedback if feedback else ctrl.update
    call(0.0, q, q_dot)
    samples = np.empty(n)
    clock = time.perf_counter_ns
    for k in range(n):
        t0 = clock()
        call(k * 1e-3, q, q_dot)
        samples[k] = clock() - t0
    return float(np.median(samples) / 1e3)


def plant_tick_us(n: int = 5000, warm: int = 500) -> dict:
    """One real-time tick of the plant node's work, ROS-free (no DDS, a made-up monotonic
    clock), as `PlantNode` does it under `tick.run_ticks`: the feedback command answering the
    previous sample through `SimulatedDriver.message` (the node's executor takes it while the
    tick sleeps), `advance` (one period of `Plant.step`), `sampled`, the two JointState encodes
    and every `markers.marker_every`-th tick the markers (1 kHz, marker_rate's default 30 Hz).
    The commands are `Controller.feedback`'s answers to the sampled states (encoded outside the
    timed part: that is the controller's work). Per-tick CPU time of the thread
    (CLOCK_THREAD_CPUTIME_ID, as bench_controller: on a shared machine the time other processes
    run in between is not counted) in us: median, p99 and mean (the mean carries the markers
    amortized) over ``n`` ticks after ``warm``."""
    from flexarm_msgs_cfg import cdr, contract, markers
    from flexarm_msgs_cfg.feedback import FeedbackCommand
    from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES, N
    from flexarm_plant.sim_driver import PlantSettings, SimulatedDriver
    from flexarm_plant.tick import run_ticks

    rate = 1000.0
    scen = load_scenario("paper-3.2-sine").with_overrides(
        rate_hz=rate, discretization="sampled", duration=(n + warm) / rate)
    s = PlantSettings.from_parameters(contract.default, True)
    sim = SimulatedDriver.from_scenario(scen, s, True, clock=lambda: 0)
    _, ctrl = build(scen)
    js = cdr.JointStateCodec(JOINT_NAMES, contract.TOPICS["joint_states"].fields)
    es = cdr.JointStateCodec(MODE_NAMES, contract.TOPICS["elastic_states"].fields)
    every = markers.marker_every(rate, s.marker_rate)
    marker_codec = markers.MarkerArrayCodec(s.marker_frame)
    model = sim.plant.model
    period = sim.dt_ns
    fake = {"mono": 10 ** 12, "msg": None}
    clock = time.thread_time_ns      # CPU time: other processes' turns not counted
    times = []
    start = [0]

    def answer(stamp_ns: int) -> bytes:      # the controller's work: not timed
        x = sim.x
        tau0, K, tau_t = ctrl.feedback(stamp_ns * 1e-9, x[:N], x[N:])[:3]
        return cdr.encode_feedback(FeedbackCommand(stamp_ns, tau0, x.copy(), K, tau_t))

    def sleep_until(deadline: int) -> None:
        # woken 30 us late; the answer arrived 400 us before the deadline, taken in the sleep
        start[0] = clock()
        if fake["msg"] is not None:
            sim.message("feedback_command", fake["msg"], deadline - 400_000, None)
        fake["mono"] = deadline + 30_000

    def sample(k: int, stamp: int, deadline: int, mono_now: int) -> None:
        sim.sampled(k, stamp, deadline, mono_now)
        # as PlantNode._publish_state
        x = sim.x
        js.encode(stamp, position=x[0:2], velocity=x[N:N + 2], effort=sim.tau_applied)
        es.encode(stamp, position=x[2:N], velocity=x[N + 2:])
        if every and sim.published % every == 0:
            marker_codec.encode(model, x[:N], stamp, s.marker_scale)
        sim.published += 1
        if k:
            times.append(clock() - start[0])
        fake["msg"] = answer(stamp)

    sim.ticks.base_ns = base = fake["mono"]    # stamps from 0, the controller's clock
    done = run_ticks(sim.ticks, sim.nsteps, sleep_until=sleep_until,
                     mono=lambda: fake["mono"], ros_now=lambda: fake["mono"] - base,
                     advance=sim.advance, sample=sample, work=sim.work)
    if done != sim.nsteps or sim.error:
        raise RuntimeError(f"plant tick bench stopped at tick {done}: {sim.error}")
    # an answer per sample (the last one's in the final sleep): else not the path measured
    if sim.missed or sim.input.guard.accepted != sim.nsteps:
        raise RuntimeError(f"plant tick bench: {sim.missed} periods missed, "
                           f"{sim.input.guard.accepted} of {sim.nsteps} commands accepted")
    t = np.array(times[warm:]) / 1e3
    return {"plant_tick_us_median": float(np.median(t)),
            "plant_tick_us_p99": float(np.percentile(t, 99)),
            "plant_tick_us_mean": float(t.mean()), "plant_tick_ticks": int(t.size)}


def sweep_figures(quick: bool = False, rounds: int = 3) -> dict:
    """Tasks per second of scripts/sweep's engine: a plain loop in this process, a LocalCluster
    of one worker and one of a worker per core (each warmed up first: kernels loaded), on the
    same tasks (paper-3.2-constant, law 3.2 sampled at 1 kHz, 10 s, eps varied). The two
    clusters run in turns, ``rounds`` times: this machine's speed drifts by tens of % within
    seconds, so one timing of each, minutes apart, made the ratio anything from 1.2 to 2.0.
    The figures are the best round of each (the least disturbed); every round is kept."""
    from dask.distributed import Client

    from ..sim.sweep import (default_workers, execute, failed, local_cluster, make_specs,
                             parse_param)
    from ..sim.sweep_tasks import warm_up
    n = 8 if quick else 24
    rounds = 1 if quick else rounds
    specs = make_specs("paper-3.2-constant",
                       {"duration": 10.0, "rate_hz": 1000.0, "discretization": "sampled"},
                       [parse_param(f"eps=1e-6:1e-4:{n}:log")], 0, 0, [])
    out = {}

    def timed(client) -> float:
        rows = []
        t0 = time.perf_counter()
        execute(specs, rows.append, client)
        wall = time.perf_counter() - t0
        assert len(rows) == len(specs)
        # a failed task's row (sweep.failed: an error, no run) takes milliseconds: timing those
        # would give excellent tasks/s and speedups of a sweep that ran nothing
        bad = [r for r in rows if failed(r)]
        if bad:
            raise RuntimeError(f"sweep bench: {len(bad)} of {len(rows)} tasks failed, no timing; "
                               f"the first, id {bad[0]['id']}: {bad[0]['error']}")
        return wall
    warm_up()
    plain = min(timed(None) for _ in range(rounds))
    out["sweep_tasks_per_s_plain"] = n / plain
    walls = {"1worker": [], "allcores": []}
    with local_cluster(1) as c1, Client(c1) as one, \
            local_cluster(default_workers()) as call, Client(call) as every:
        for client in (one, every):
            client.run(warm_up)
        for _ in range(rounds):
            walls["1worker"].append(timed(one))
            walls["allcores"].append(timed(every))
    for key, w in walls.items():
        out[f"sweep_tasks_per_s_{key}"] = n / min(w)
        out[f"sweep_wall_s_{key}_rounds"] = w
    out["sweep_task_overhead_ms"] = (min(walls["1worker"]) - plain) / n * 1e3
    out["sweep_speedup"] = out["sweep_tasks_per_s_allcores"] / out["sweep_tasks_per_s_1worker"]
    out["sweep_speedup_rounds"] = [a / b for a, b in zip(walls["1worker"], walls["allcores"])]
    out["sweep_tasks"] = n
    return out


def soak_figures(duration: float = 600.0, multirate_duration: float = 60.0,
                 say=lambda m: None) -> dict:
    """Issue 8's real-time figures, each from one `scripts/soak` run (1 kHz driver, recording,
    a private ROS domain): the soak with ``--load`` (one busy process per core) and without,
    and the controller at 100 Hz under the 1 kHz driver (multi-rate, no load). The recordings
    go to a temporary directory, removed afterwards (about 23 MB per minute)."""
    import tempfile

    from .launcher import DomainLock
    from .soak import run_soak
    out: dict = {}
    runs = (("", duration, {"load": True}), ("_noload", duration, {}),
            ("multirate", multirate_duration, {"controller_rate": 100.0}))
    for key, seconds, kw in runs:
        lock = DomainLock(None)
        try:
            with tempfile.TemporaryDirectory(prefix="flexarm-bench-soak-") as tmp:
                say(f"soak{key or ' --load'}: {seconds:g} s {kw}")
                s = run_soak(Path(tmp), lock.domain_id, seconds, **kw)
        finally:
            lock.release()
        err = s["theta_error"]
        if key == "multirate":
            out["multirate_theta_err_rms"] = err["rms_rad"]
            out["multirate_theta_err_ratio"] = err["ratio"]
            out["multirate_control_kept_s"] = s["control"]["kept_s"]
            continue
        out[f"soak_control_kept_s{key}"] = s["control"]["kept_s"]
        out[f"soak_theta_err_ratio{key}"] = err["ratio"]
        out[f"soak_theta_err_rms{key}"] = err["rms_rad"]
        out[f"soak_lost{key}"] = s["lost"]
        out[f"soak_latched_stops{key}"] = s["control"]["latched_stops"]
        out[f"soak_latency_p99_ms{key}"] = s["latency_ms"]["p99"]
        out[f"soak_missed_fraction{key}"] = s["missed_fraction"]
    out["soak_duration_s"] = duration
    return out


def run(which: set[str], quick: bool = False, plot_path=None, soak_duration: float = 600.0) -> dict:
    """The figures of the groups in ``which``. A group that cannot measure (RuntimeError: e.g.
    a sweep whose tasks failed) is named in ``not_measured`` with why, and the other groups go
    on, so the figures already measured are kept."""
    res: dict = {}

    def offline():
        d = 5.0 if quick else 20.0
        res["offline_rtf_paper"], res["offline_rtf_paper_best"] = offline_rtf(
            "paper-3.2-sine", 10000, "direct", d)
        res["offline_rtf_1khz"], res["offline_rtf_1khz_best"] = offline_rtf(
            "paper-3.2-sine", 1000, "sampled", d)
        res["controller_update_us_median"] = controller_update_us()
        res["controller_feedback_us_median"] = controller_update_us(feedback=True)

    def controller():
        # the controller node's Python per state and per answer, no DDS (bench_controller.py)
        from .bench_controller import figures as controller_figures
        res.update(controller_figures(5000 if quick else 20000))

    def delay():
        # the command path offline (issue 8): paper-3.2-sine, 1 kHz, sim/stability.py
        from ..sim.stability import bench_figures
        res.update(bench_figures(5.0 if quick else 20.0))

    def estimator():
        from ..sim.estimator_figures import figures
        res.update(figures(duration=5.0 if quick else 20.0,
                           latency_duration=3.0 if quick else 10.0, plot_path=plot_path))

    def ros():
        try:
            from . import bench_ros
        except ImportError as exc:   # the ROS part of the tool set is not installed
            res["ros_error"] = str(exc)
        else:
            res.update(bench_ros.run(quick=quick))

    groups = {
        "offline": offline,
        "plant": lambda: res.update(plant_tick_us(1000 if quick else 5000)),
        "controller": controller,
        "delay": delay,
        "sweep": lambda: res.update(sweep_figures(quick)),
        "estimator": estimator,
        "soak": lambda: res.update(soak_figures(
            60.0 if quick else soak_duration, 20.0 if quick else 60.0,
            say=lambda m: print(f"bench: {m}", file=sys.stderr, flush=True))),
        "ros": ros,
    }
    for name, measure in groups.items():
        if name in which:
            try:
                measure()
            except RuntimeError as exc:
                res.setdefault("not_measured", {})[name] = " ".join(str(exc).split())
    return res


def print_table(res: dict, file=sys.stdout) -> None:
    print(f"{'figure':32s} {'value':>14s}  {'target':>16s}  unit", file=file)
    for k, v in res.items():
        if v is None:
            print(f"{k:32s} {'(runs away)':>14s}", file=file)
            continue
        if not isinstance(v, (int, float)):
            continue
        cmp, target, unit = TARGETS.get(k, ("", "", ""))
        tgt = f"{cmp} {target}" if cmp else ""
        print(f"{k:32s} {v:14.4g}  {tgt:>16s}  {unit}", file=file)


def _check_json_path(path: Path) -> str:
    """Why the figures could not be written to ``path`` ('' when they can)."""
    if path.is_dir():
        return "is a directory (give a file name, e.g. DIR/bench.json)"
    existed = path.exists()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a"):
            pass
    except OSError as exc:
        return f"cannot write it ({exc.strerror or exc})"
    if not existed:
        path.unlink()
    return ""


def main(argv=None) -> int:
    p = OneLineParser(prog="scripts/bench", description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True, metavar="PATH", help="write the figures here")
    p.add_argument("--only", choices=("offline", "plant", "controller", "delay", "sweep",
                                      "ros", "estimator", "soak"),
                   action="append", help="run only this group (repeatable; default: all but "
                   "soak, which takes three real-time runs, about 25 min at the default "
                   "--soak-duration)")
    p.add_argument("--soak-duration", type=float, default=600.0, metavar="S",
                   help="s of each of the two soaks of --only soak (default 600; the "
                   "multi-rate run takes 60 s)")
    p.add_argument("--quick", action="store_true", help="shorter runs (a smoke check)")
    args = p.parse_args(argv)
    which = set(args.only or ("offline", "plant", "controller", "delay", "sweep", "ros",
                              "estimator"))
    refused = _check_json_path(Path(args.json))    # before minutes of measuring, not after
    if refused:
        print(f"bench: --json {args.json}: {refused}", file=sys.stderr)
        return 2
    if not 0 < args.soak_duration < 1e6:
        print(f"bench: --soak-duration {args.soak_duration:g}: must be > 0 s (and below 1e6)",
              file=sys.stderr)
        return 2
    from ..precheck import checkpoint
    checkpoint()                     # first use: the input is checked (precheck.py)
    res = run(which, args.quick, plot_path=Path(args.json).with_name("estimator_delta.png"),
              soak_duration=args.soak_duration)
    res["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(),
                      "load_avg_1min": os.getloadavg()[0], "quick": args.quick,
                      "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=1))
    print_table(res)
    failed = res.get("not_measured", {})
    for group, why in failed.items():        # the figures of the other groups are written
        print(f"bench: --only {group} not measured: {why}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
