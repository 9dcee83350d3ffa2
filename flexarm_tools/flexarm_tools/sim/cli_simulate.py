"""scripts/simulate: run a scenario offline (plant and controller in one process).

Writes DIR/run.csv (one row per control sample, or per --log-rate), DIR/summary.json,
DIR/scenario.yaml (the resolved parameters, so the run can be repeated or re-run on its log) and
DIR/run.mcap (the topics a lock-step ROS run records, see offline_bag).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.sensor_config import load_sensors
from flexarm_msgs_cfg.scenario import (DISCRETIZATION_NAMES, LAW_NAMES, PAPER_SCENARIOS,
                                       check_overrides, load_scenario)

from ..cli_args import OneLineParser
from ..precheck import checkpoint
from ..recording import runfiles
from . import preflight
from .command_path import COMMANDS, CommandPath, rates, theta_error_last
from .latency import LatencyError, LatencyModel
from .simulation import simulate
from .streaming import StreamedRun, check_disk
from flexarm_plant.driver import DEFAULT_CLOCK_HORIZON, DEFAULT_HOLD_TIMEOUT, DEFAULT_RAMP_TIME


def scenario_arguments(p: argparse.ArgumentParser) -> None:
    """The scenario options shared by scripts/simulate and scripts/run."""
    p.add_argument("--scenario", required=True, metavar="NAME|FILE",
                   help=f"a report scenario ({', '.join(PAPER_SCENARIOS)}) or a scenario YAML file "
                        "(initial state, theta_d, law, gains, plant damping, rate, discretization)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="simulated time in seconds (default: the scenario's, 20 s for the report's)")
    p.add_argument("--rate", type=float, metavar="HZ",
                   help="control rate in Hz (default: the scenario's, 10000 for the report's)")
    p.add_argument("--discretization", choices=DISCRETIZATION_NAMES,
                   help="direct: the report's law evaluated each sample (needs >= ~7.3 kHz with "
                        "the report's gains); sampled: the discrete-time form stable at 1 kHz "
                        "(default: the scenario's, direct for the report's)")
    p.add_argument("--law", choices=LAW_NAMES, help="override the scenario's control law")
    p.add_argument("--log-rate", type=float, metavar="HZ",
                   help="write one row every 1/HZ seconds (a divisor of the control rate; "
                        "default: every control sample)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    preflight.add_arguments(p)


def command_path_arguments(p: argparse.ArgumentParser) -> None:
    """The command path between controller and driver (sim/command_path.py, issue 8)."""
    g = p.add_argument_group("command path (latency, multi-rate, feedback command)")
    g.add_argument("--command", choices=COMMANDS, default="effort",
                   help="what the controller sends: plain effort, or the feedback command "
                        "tau0 + K (x - x0) + tau_t (t - t0) the driver evaluates every tick "
                        "(default: effort)")
    g.add_argument("--delay-periods", type=float, default=0.0, metavar="N",
                   help="fixed command delay in plant periods (0: the answer acts over the "
                        "period it answers, as lock-step; 1: the next tick, nominal real time)")
    g.add_argument("--jitter-periods", type=float, default=0.0, metavar="J",
                   help="plus a uniform random delay in [0, J) periods")
    g.add_argument("--late-fraction", type=float, default=0.0, metavar="F",
                   help="fraction of the answers that come late (seeded random)")
    g.add_argument("--late-periods", default="1:10", metavar="LO:HI",
                   help="a late answer is LO ... HI more periods late (integers; default 1:10)")
    g.add_argument("--latency-seed", type=int, default=0, metavar="S",
                   help="seed of the latency draws (the run is deterministic per seed)")
    g.add_argument("--controller-rate", type=float, metavar="HZ",
                   help="controller rate below the plant's --rate (a whole number of plant "
                        "periods per sample; its sampled law uses its own period)")
    g.add_argument("--predict", action="store_true",
                   help="the controller answers the state predicted over the fixed delay "
                        "(Controller.predict, the commands in flight held)")
    g.add_argument("--hold-timeout", type=float, default=DEFAULT_HOLD_TIMEOUT, metavar="S",
                   help=f"driver: hold the last command this long without a fresh one "
                        f"(default {DEFAULT_HOLD_TIMEOUT:g} s)")
    g.add_argument("--ramp-time", type=float, default=DEFAULT_RAMP_TIME, metavar="S",
                   help=f"driver: then ramp the torque to zero over this time (default "
                        f"{DEFAULT_RAMP_TIME:g} s)")
    g.add_argument("--clock-horizon", type=float, default=DEFAULT_CLOCK_HORIZON, metavar="S",
                   help=f"driver: the clock term tau_t (t - t0) of a feedback command stops "
                        f"growing after this time (default {DEFAULT_CLOCK_HORIZON:g} s)")


def _as_option(exc) -> str:
    """'late_fraction: must ...' -> '--late-fraction: must ...' (the option the user typed)."""
    key, _, rest = str(exc).partition(":")
    return f"--{key.replace('_', '-')}:{rest}"


def resolve_path(args) -> CommandPath:
    """The CommandPath of the command-line options (ParameterError naming the option)."""
    lo_hi = str(args.late_periods).split(":")
    try:
        late = tuple(int(v) for v in lo_hi)
        if len(late) != 2:
            raise ValueError
    except ValueError:
        raise ParameterError(f"--late-periods: expected LO:HI (integers), got "
                             f"{args.late_periods!r}") from None
    try:
        lat = LatencyModel(args.delay_periods, args.jitter_periods, args.late_fraction, late,
                           args.latency_seed)
    except LatencyError as exc:
        raise ParameterError(_as_option(exc)) from None
    if args.predict and (args.jitter_periods or args.late_fraction
                         or args.delay_periods != int(args.delay_periods)):
        raise ParameterError("--predict: needs a fixed whole number of --delay-periods (no "
                             "jitter, no late answers)")
    try:
        return CommandPath(command=args.command, latency=lat,
                           controller_rate_hz=args.controller_rate, predict=args.predict,
                           hold_timeout=args.hold_timeout, ramp_time=args.ramp_time,
                           clock_horizon=args.clock_horizon)
    except ParameterError as exc:
        raise ParameterError(_as_option(exc)) from None


def check_out(out: Path) -> None:
    """``--out``: a directory we can write in, created now; else `ParameterError` (before any
    simulated second is spent)."""
    if out.exists() and not out.is_dir():
        raise ParameterError(f"--out {str(out)!r}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise ParameterError(f"--out {str(out)!r}: not a writable directory: "
                             f"{exc.strerror or exc}") from None


def resolve(args):
    """Scenario with the command-line overrides, and the row thinning factor; ``--out`` is
    checked (and created) too."""
    overrides = dict(duration=args.duration, rate_hz=args.rate,
                     discretization=args.discretization, law=args.law, prefix="--")
    check_overrides(**overrides)          # the options first, then the files
    scen = load_scenario(args.scenario).with_overrides(**overrides)
    every = runfiles.log_every(scen.controller.rate_hz, args.log_rate)
    check_out(Path(args.out))
    return scen, every


def main(argv=None) -> int:
    p = OneLineParser(
        prog="scripts/simulate",
        description="Run a flexarm scenario offline: the same plant and controller code as the "
                    "ROS nodes, in one process, torque held over each control period.")
    scenario_arguments(p)
    p.add_argument("--sensors", metavar="NAME|FILE",
                   help="run the controller on estimates: a sensor file (ideal, realistic or a "
                        "YAML file; the EKF of flexarm_controller.estimator between sensors and "
                        "controller); run.csv gets the estimate columns after the usual ones")
    command_path_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--no-mcap", action="store_true",
                   help="do not write DIR/run.mcap (every control sample, the topics of a "
                        "lock-step ROS run; slow for long 10 kHz runs)")
    args = p.parse_args(argv)
    observer = None
    out = Path(args.out)
    try:
        path = resolve_path(args)              # the options and the sensor file first
        if args.sensors:
            load_sensors(args.sensors)
        scen, every = resolve(args)
        if args.sensors:
            from .observer import make_observer
            observer = make_observer(args.sensors, scen)
        rates(scen, path)                      # the controller rate divides the plant's
        check_disk(out, scen, every, mcap=not args.no_mcap and path.plain)
    except ParameterError as exc:
        print(f"simulate: {exc}", file=sys.stderr)
        return 2
    checkpoint()                               # first use: the input is checked (precheck.py)
    # plain effort: its law at the controller's rate with the torques in flight of the delay;
    # the feedback command: the driver's loop at every tick, as the line says (path_model)
    refused = preflight.run_check(scen, args, "simulate", **preflight.path_model(scen, path))
    if refused:
        return refused
    c = scen.controller
    if not args.quiet:
        print(f"simulate: {scen.name}, law {c.law}, {c.discretization} at {c.rate_hz:g} Hz, "
              f"{scen.duration:g} s", file=sys.stderr)
    if not path.plain:
        args.no_mcap = True        # run.mcap would claim a lock-step run's command topics
        if not args.quiet:
            print(f"simulate: command path: {path.command}, delay {path.latency.describe()}, "
                  f"controller at {path.controller_rate_hz or c.rate_hz:g} Hz (no run.mcap)",
                  file=sys.stderr)
    # run.mcap has every sample; run.csv is thinned to --log-rate
    extra, extra_summary, streamed = (), None, observer is None and path.plain
    if observer is not None and path.plain:
        from .observed_loop import ESTIMATE_COLUMNS, estimator_summary, simulate_observed
        res = simulate_observed(scen, observer, 1 if not args.no_mcap else every)
        extra, extra_summary = ESTIMATE_COLUMNS, estimator_summary(res, observer)
    elif observer is not None:
        from .command_path import run_command_path
        from .observer import make_observer
        # a feedback command is evaluated by the driver on its own estimate (the same sensors:
        # same file and seed), never on the true state, as the plant node's driver does
        dobs = make_observer(args.sensors, scen) if path.command == "feedback" else None
        res = run_command_path(scen, path, observer=observer, driver_observer=dobs,
                               log_every=every)
    elif not path.plain:
        res = simulate(scen, every, progress=not args.quiet and scen.duration * c.rate_hz > 2e4,
                       path=path)
    else:   # the plain loop: rows go to run.csv as the run goes (bounded memory)
        run = StreamedRun(out, scen, every, keep_all=not args.no_mcap)   # run.mcap too
        try:
            res = simulate(scen, 1 if not args.no_mcap else every, sink=run,
                           progress=not args.quiet and scen.duration * c.rate_hz > 2e4)
        finally:
            run.close()
        summary = run.finish(res.error)
    if not streamed:
        rows = res.log[::every] if not args.no_mcap else res.log
        summary = runfiles.write_run(out, scen, rows, error=res.error, extra_columns=extra,
                                     extra_summary=extra_summary)
    if not path.plain:
        summary["command_path"] = {
            "command": path.command, "delay": path.latency.describe(),
            "controller_rate_hz": path.controller_rate_hz or c.rate_hz,
            "predict": path.predict, "hold_timeout_s": path.hold_timeout,
            "ramp_time_s": path.ramp_time, "ran_away": res.ran_away,
            "theta_error_max_last_1s_rad": theta_error_last(res.log) if len(res.log) else None,
            "driver": res.driver}
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if not args.no_mcap and not streamed:
        from ..recording.offline_bag import write_offline_mcap
        from .simulation import period_ns
        write_offline_mcap(out / "run.mcap", scen, res.log, period_ns(c.rate_hz))
    if not args.quiet:
        print(f"simulate: {res.steps} samples in {res.wall_time:.2f} s wall "
              f"(RTF {scen.duration / max(res.wall_time, 1e-9):.1f}); wrote {out}/run.csv, "
              f"summary.json, scenario.yaml{'' if args.no_mcap else ', run.mcap'}",
              file=sys.stderr)
        runfiles.print_summary(summary)
    if res.error:
        print(f"simulate: {res.error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
