"""Pre-flight stability check of scripts/simulate and scripts/run: the controller package's
`flexarm_controller.preflight` closed over the simulated plant (the arm the run will have;
the controller node runs the same check over its own model)."""
from __future__ import annotations

from flexarm_controller.preflight import (CANDIDATE_RATES, Point, Verdict,  # noqa: F401
                                          check_points, equilibrium, spectral_radius_at)
from flexarm_controller.preflight import check as _check


def plant_arm(controller_model=None):
    """``arm`` for `check`: the scenario's simulated plant and its controller."""
    def arm(scenario):
        from .simulation import build
        plant, ctrl = build(scenario, controller_model)
        return plant.step, ctrl
    return arm


def check(scenario, delay_periods: int = 0, advise: bool = True,
          controller_model=None) -> Verdict:
    """The verdict over the simulated plant (see flexarm_controller.preflight)."""
    return _check(scenario, delay_periods, advise, plant_arm(controller_model))


def add_arguments(p) -> None:
    """--strict / --no-preflight (scripts/simulate and scripts/run)."""
    p.add_argument("--strict", action="store_true",
                   help="refuse to start (exit 2) when the pre-flight stability check finds the "
                        "sampled loop unstable (default: warn and run)")
    p.add_argument("--no-preflight", action="store_true",
                   help="skip the pre-flight stability check (one-sample spectral radius)")


def run_check(scenario, args, prog: str, delay_periods: int = 0,
              controller_rate_hz: float | None = None) -> int | None:
    """The check as the command-line tools run it: prints one line to stderr; returns 2 when
    ``--strict`` and unstable (the caller exits with it), else None. ``controller_rate_hz``: a
    multi-rate run's controller rate, when its plain effort is held over its own period, so
    the map is one controller sample (as the controller node judges itself), instead of the
    scenario's (the driver's) rate."""
    import sys
    if getattr(args, "no_preflight", False):
        return None
    if controller_rate_hz and controller_rate_hz != scenario.controller.rate_hz:
        scenario = scenario.with_overrides(rate_hz=controller_rate_hz)
    try:
        v = check(scenario, delay_periods)
    except Exception as exc:  # noqa: BLE001 - the check must never stop a run it cannot judge
        print(f"{prog}: pre-flight check not possible: {exc}", file=sys.stderr)
        return None
    if v.stable:
        if not getattr(args, "quiet", False):
            print(f"{prog}: {v.message()}", file=sys.stderr)
        return None
    print(f"{prog}: {'ERROR' if args.strict else 'WARNING'}: {v.message()}"
          f"{'' if args.strict else ' (--strict refuses such a run)'}", file=sys.stderr)
    return 2 if args.strict else None
