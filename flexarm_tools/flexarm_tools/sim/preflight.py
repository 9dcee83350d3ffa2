"""Pre-flight stability check of scripts/simulate and scripts/run: the controller package's
`flexarm_controller.preflight` closed over the simulated plant (the arm the run will have;
the controller node runs the same check over its own model)."""
from __future__ import annotations

import math

from flexarm_controller.preflight import (CANDIDATE_RATES, MAX_IN_FLIGHT,  # noqa: F401
                                          Point, Verdict, check_points, equilibrium,
                                          spectral_radius_at)
from flexarm_controller.preflight import check as _check


def plant_arm(controller_model=None):
    """``arm`` for `check`: the scenario's simulated plant and its controller."""
    def arm(scenario):
        from .simulation import build
        plant, ctrl = build(scenario, controller_model)
        return plant.step, ctrl
    return arm


def check(scenario, delay_periods: int = 0, advise: bool = True,
          controller_model=None, ticks_per_sample: int = 1, predict: bool = False) -> Verdict:
    """The verdict over the simulated plant (see flexarm_controller.preflight)."""
    return _check(scenario, delay_periods, advise, plant_arm(controller_model),
                  ticks_per_sample, predict)


# what is judged when the driver takes the feedback command (scripts/simulate --command
# feedback, scripts/run in real time): the driver evaluates tau0 + K (x - x0) + tau_t (t - t0)
# at every tick on a fresh state, so the command's delay drops out to first order in x - x0
# (measured: the 1 kHz sampled law runs two periods late with it, plain effort runs away)
def driver_feedback_note(unmodelled=()) -> str:
    """The words a pre-flight line ends with when the driver takes the feedback command."""
    tail = (f"; {' and '.join(unmodelled)} {'is' if len(unmodelled) == 1 else 'are'} not "
            "modelled" if unmodelled else "")
    return (" (feedback command: judged as plain effort at the driver's rate without command "
            f"delay, the driver evaluating the local law at every tick on its own fresh state"
            f"{tail})")


def delay_ticks(latency) -> int:
    """The command delay D in driver ticks that every answer of ``latency`` (a LatencyModel)
    has at least: a command acts from the first tick at or after its arrival, so a fixed
    delay of d periods is ceil(d) ticks, and any positive jitter draw makes it the tick after
    d (the jitter's and the late answers' extra is not in the map: `path_model`)."""
    d = float(latency.delay_periods)
    if latency.jitter_periods:
        return math.floor(d + 1e-9) + 1
    return math.ceil(d - 1e-9)


def path_model(scenario, path) -> dict:
    """The `run_check` keywords for a scripts/simulate command path (sim/command_path.py): what
    the one-sample map can model of it (module flexarm_controller.preflight)."""
    lat = path.latency
    if path.command == "feedback":
        what = [f"the delay ({lat.describe()})"] if not lat.is_zero else []
        crate = path.controller_rate_hz
        if crate and crate != scenario.controller.rate_hz:
            what.append(f"the controller's {crate:g} Hz")
        if path.predict:
            what.append("the prediction")
        return dict(note=driver_feedback_note(what))
    note = ""
    if lat.delay_periods != delay_ticks(lat) and not lat.jitter_periods:
        note = (f" (--delay-periods {lat.delay_periods:g}: a command acts from the first tick "
                "at or after its arrival)")
    extra = ((["the jitter"] if lat.jitter_periods else [])
             + (["the late answers"] if lat.late_fraction else []))
    if extra:      # only what was given: --late-fraction alone has no jitter to speak of
        verb = "adds to it and is" if extra == ["the jitter"] else "add to it and are"
        note = (f" (judged at the shortest delay every answer has, {delay_ticks(lat)} "
                f"period(s) of the driver: {' and '.join(extra)} of {lat.describe()} {verb} "
                "not modelled)")
    # with no delay in ticks the run predicts nothing (run_command_path), and neither may the
    # check: check() refuses a prediction without a delay, and that left the run unjudged
    return dict(delay_periods=delay_ticks(lat), controller_rate_hz=path.controller_rate_hz,
                predict=path.predict and delay_ticks(lat) > 0, note=note)


def add_arguments(p) -> None:
    """--strict / --no-preflight (scripts/simulate and scripts/run)."""
    p.add_argument("--strict", action="store_true",
                   help="refuse to start (exit 2) when the pre-flight stability check finds the "
                        "sampled loop unstable (default: warn and run); a run the check cannot "
                        "judge (a delay beyond the "
                        f"{MAX_IN_FLIGHT} periods in flight it models) is named so and runs")
    p.add_argument("--no-preflight", action="store_true",
                   help="skip the pre-flight stability check (one-sample spectral radius)")


def run_check(scenario, args, prog: str, delay_periods: int = 0,
              controller_rate_hz: float | None = None, predict: bool = False,
              note: str = "") -> int | None:
    """The check as the command-line tools run it: prints one line to stderr; returns 2 when
    ``--strict`` and unstable (the caller exits with it), else None. A check that is not
    possible, or a verdict not judged (a delay beyond the map's `MAX_IN_FLIGHT`), is a WARNING
    line even with ``--quiet`` and the run goes on, also with ``--strict``.
    ``controller_rate_hz``: a multi-rate run's controller rate, when its plain effort is held over its own period, so
    the map is one controller sample (as the controller node judges itself), instead of the
    scenario's (the driver's) rate; ``delay_periods``: the command delay in driver ticks (the
    torques in flight are part of the map), ``predict``: the answers are for the state
    predicted over it; ``note``: what the line must say the check did not model
    (`path_model`)."""
    import sys
    if getattr(args, "no_preflight", False):
        return None
    m = 1
    if controller_rate_hz and controller_rate_hz != scenario.controller.rate_hz:
        m = round(scenario.controller.rate_hz / controller_rate_hz)
        scenario = scenario.with_overrides(rate_hz=controller_rate_hz)
    try:
        v = check(scenario, delay_periods, ticks_per_sample=m, predict=predict)
    except Exception as exc:  # noqa: BLE001 - the check must never stop a run it cannot judge
        print(f"{prog}: pre-flight check not possible: {exc}", file=sys.stderr)
        return None
    if v.stable:
        if not getattr(args, "quiet", False):
            print(f"{prog}: {v.message()}{note}", file=sys.stderr)
        return None
    if not v.judged:
        # as a check that is not possible: said even with --quiet, and the run goes on, also
        # with --strict (it refuses a run judged unstable; this one is not judged either way)
        print(f"{prog}: WARNING: {v.message()}; the run goes on unchecked"
              f"{' (--strict refuses only a run judged unstable)' if args.strict else ''}",
              file=sys.stderr)
        return None
    print(f"{prog}: {'ERROR' if args.strict else 'WARNING'}: {v.message()}{note}"
          f"{'' if args.strict else ' (--strict refuses such a run)'}", file=sys.stderr)
    return 2 if args.strict else None
