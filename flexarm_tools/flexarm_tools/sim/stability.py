"""The stability region of the command path (issue 8): delay x command kind x law x rate.

Each case is an offline run of `command_path` (paper-3.2-sine, plant at 1 kHz, `sampled`), judged
by the largest |theta - theta_d| over the last second. A case is *stable* when it did not run
away (|theta - theta_d| <= 0.5 rad, |q'| <= 10) and its theta error is not growing (the last
second's at most twice that of the second half's first second). Used by scripts/bench (the
``delay_*`` figures, 20 s) and by ``python -m flexarm_tools.sim.stability`` (the table and figure
of docs/nodes.md; shorter runs).
"""
from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from flexarm_msgs_cfg.scenario import load_scenario

from ..cli_args import OneLineParser
from .command_path import CommandPath, run_command_path, theta_error_last
from .latency import LatencyModel

SCENARIO = "paper-3.2-sine"
PLANT_RATE = 1000.0
LATE = LatencyModel(1, late_fraction=0.3, late_periods=(1, 10), seed=1)
DELAYS = (0, 1, 2, 5, 10, 20, 50, 100, 200, 500)
KINDS = {"effort": dict(command="effort"), "feedback": dict(command="feedback"),
         "effort+predict": dict(command="effort", predict=True)}


def scenario(duration: float, law: str | None = None):
    return load_scenario(SCENARIO).with_overrides(rate_hz=PLANT_RATE, discretization="sampled",
                                                  duration=duration, law=law)


def window_error(log, t0, t1) -> float:
    t = log[:, 0]
    sel = (t >= t0) & (t < t1)
    return float(np.abs(log[sel, 1:3] - log[sel, 13:15]).max()) if sel.any() else math.nan


def run_case(duration: float, kind: str, latency: LatencyModel, law: str | None = None,
             controller_rate: float | None = None, **extra) -> dict:
    """One case: {'theta_err': last second's max (rad) or None, 'stable', 'ran_away', ...}."""
    path = CommandPath(latency=latency, controller_rate_hz=controller_rate,
                       **KINDS[kind], **extra)
    res = run_command_path(scenario(duration, law), path)
    ran = res.ran_away or bool(res.error)
    t_end = res.log[-1, 0] if len(res.log) else 0.0
    err = theta_error_last(res.log) if len(res.log) and not ran else None
    mid = window_error(res.log, duration / 2 - 1, duration / 2) if not ran else None
    stable = (not ran) and err <= 2 * mid
    return {"theta_err": err, "theta_err_mid": mid, "stable": bool(stable), "ran_away": ran,
            "t_end": float(t_end), "error": res.error, "wall_s": res.wall_time}


def delay_stable_periods(duration: float, kind: str, delays=DELAYS) -> tuple[int, dict]:
    """The largest fixed delay (periods) up to which every listed delay is stable."""
    best, cases = -1, {}
    for d in delays:
        c = run_case(duration, kind, LatencyModel(d))
        cases[d] = c
        if not c["stable"]:
            break
        best = d
    return best, cases


def _ratio(a: dict, b: dict):
    if a["stable"] and b["stable"] and b["theta_err"] > 0:
        return a["theta_err"] / b["theta_err"]
    return None           # ran away (or not stable): no ratio


def bench_figures(duration: float = 20.0) -> dict:
    """The bench's delay figures (issue 8 item 7), for the feedback command and plain effort."""
    res: dict = {}
    for kind, sfx in (("feedback", ""), ("effort", "_effort")):
        none = run_case(duration, kind, LatencyModel())
        late = run_case(duration, kind, LATE)
        five = run_case(duration, kind, LatencyModel(5))
        res[f"delay_stable_periods{sfx}"], _ = delay_stable_periods(duration, kind)
        res[f"lateness_error_ratio{sfx}"] = _ratio(late, none)
        res[f"delay5_error_ratio{sfx}"] = _ratio(five, none)
        res[f"theta_err_undelayed{sfx}"] = none["theta_err"]
        res[f"theta_err_lateness{sfx}"] = late["theta_err"]
        res[f"theta_err_delay5{sfx}"] = five["theta_err"]
    res.update(stop_figures())
    return res


def stop_figures(effort_limit: float = 20.0, silence_at: float = 5.0) -> dict:
    """The largest torque step per tick at a stop (controller silent at ``silence_at``: hold,
    ramp; and a latched stop), against the running law's own largest step and the stated
    bound running + effort_limit * tick / ramp_time; the old cut to zero for contrast."""
    out = {}
    dur = silence_at + 1.0
    for how, kw in (("silence", {"silence_after": silence_at}), ("latched", {"stop_at": silence_at}),
                    ("cut", {"silence_after": silence_at, "hold_timeout": 0.01,
                             "ramp_time": 0.0})):
        path = CommandPath(command="feedback", effort_limit=(effort_limit,) * 2,
                           runaway_theta_error=10.0, runaway_speed=1e3, **kw)
        r = run_command_path(scenario(dur), path)
        t, tau = r.log[:, 0], r.log[:, 19:21]
        step = np.abs(np.diff(tau, axis=0)).max(axis=1)
        run_max = float(step[(t[1:] > silence_at - 2) & (t[1:] <= silence_at)].max())
        stop_max = float(step[t[1:] > silence_at].max())
        if how == "cut":
            out["stop_torque_step_cut"] = stop_max
            continue
        out[f"stop_torque_step_{how}"] = stop_max
        out["stop_torque_step_running"] = run_max
        out["stop_torque_step_bound"] = run_max + effort_limit * 1e-3 / path.ramp_time
    out["stop_torque_step_max"] = max(out["stop_torque_step_silence"],
                                      out["stop_torque_step_latched"])
    return out


# ------------------------------------------------------------------------------ region
CASES = (("none", LatencyModel()), ("1 + 30 % late 1-10", LATE), ("5", LatencyModel(5)),
         ("20", LatencyModel(20)), ("50", LatencyModel(50)), ("100", LatencyModel(100)))
RATES = (1000.0, 500.0, 250.0, 100.0)


def region(duration: float, laws=("3.2", "3.1"), rates=RATES, kinds=tuple(KINDS),
           progress=True) -> list[dict]:
    rows = []
    for law in laws:
        for rate in rates:
            for kind in kinds:
                for name, lat in CASES:
                    if kind == "effort+predict" and (lat.late_fraction or rate != PLANT_RATE):
                        continue      # prediction needs a fixed delay (and one rate here)
                    c = run_case(duration, kind, lat, law=law,
                                 controller_rate=None if rate == PLANT_RATE else rate)
                    rows.append({"law": law, "controller_rate_hz": rate, "command": kind,
                                 "delay": name, **{k: c[k] for k in ("theta_err", "stable",
                                                                     "ran_away", "t_end")}})
                    if progress:
                        print(f"  law {law} {rate:6g} Hz {kind:15s} {name:20s} "
                              f"{_cell(rows[-1])}", file=sys.stderr, flush=True)
    return rows


def _cell(r: dict) -> str:
    if r["ran_away"]:
        return f"runs away ({r['t_end']:.2f} s)"
    s = f"{r['theta_err']:.2g}"
    return s if r["stable"] else s + " (growing)"


def write_region(rows: list[dict], out: Path, duration: float) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "stability_region.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    names = [n for n, _ in CASES]
    lines = [f"| law | controller rate | command | " + " | ".join(names) + " |",
             "|---|---|---|" + "---|" * len(names)]
    keys = sorted({(r["law"], r["controller_rate_hz"], r["command"]) for r in rows},
                  key=lambda k: (k[0] != "3.2", -k[1], list(KINDS).index(k[2])))
    for law, rate, kind in keys:
        cells = []
        for n in names:
            m = [r for r in rows if (r["law"], r["controller_rate_hz"], r["command"],
                                     r["delay"]) == (law, rate, kind, n)]
            cells.append(_cell(m[0]) if m else "—")
        lines.append(f"| {law} | {rate:g} Hz | {kind} | " + " | ".join(cells) + " |")
    (out / "stability_region.md").write_text(
        f"<!-- python -m flexarm_tools.sim.stability --duration {duration:g} -->\n"
        + "\n".join(lines) + "\n")
    _figure(rows, out / "stability_region.png", duration)


def _figure(rows, path: Path, duration: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [n for n, _ in CASES]
    laws = sorted({r["law"] for r in rows}, reverse=True)
    fig, axes = plt.subplots(1, len(laws), figsize=(6.5 * len(laws), 4.2), squeeze=False)
    for ax, law in zip(axes[0], laws):
        for (rate, kind), style in _series(rows, law):
            ys = []
            for n in names:
                m = [r for r in rows if (r["law"], r["controller_rate_hz"], r["command"],
                                         r["delay"]) == (law, rate, kind, n)]
                ys.append(m[0]["theta_err"] if m and m[0]["stable"] else np.nan)
            ax.semilogy(range(len(names)), ys, style, label=f"{kind}, {rate:g} Hz")
        ax.set_xticks(range(len(names)), names, rotation=20, fontsize=8)
        ax.set_xlabel("command delay (periods of the 1 kHz driver)")
        ax.set_ylabel("largest |theta - theta_d| over the last second [rad]")
        ax.set_title(f"law {law}, paper-3.2-sine, {duration:g} s (missing: runs away/grows)",
                     fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _series(rows, law):
    marks = {"effort": "s--", "feedback": "o-", "effort+predict": "^:"}
    keys = sorted({(r["controller_rate_hz"], r["command"]) for r in rows if r["law"] == law},
                  key=lambda k: (-k[0], k[1]))
    return [((rate, kind), marks[kind]) for rate, kind in keys]


def main(argv=None) -> int:
    p = OneLineParser(prog="python -m flexarm_tools.sim.stability",
                                description="The stability region of the command path: table "
                                            "(CSV, Markdown) and figure (PNG).")
    p.add_argument("--duration", type=float, default=5.0, metavar="S",
                   help="simulated time per case (default 5 s)")
    p.add_argument("--out", default="docs", metavar="DIR",
                   help="writes DIR/stability_region.{csv,md,png} (default docs)")
    p.add_argument("--laws", default="3.2,3.1", metavar="L,L")
    args = p.parse_args(argv)
    if not (args.duration >= 2 and math.isfinite(args.duration)):
        print(f"stability: --duration: must be >= 2 s, got {args.duration!r}", file=sys.stderr)
        return 2
    laws = tuple(args.laws.split(","))
    if not set(laws) <= {"3.1", "3.2"}:
        print(f"stability: --laws: expected 3.1 and/or 3.2, got {args.laws!r}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = region(args.duration, laws)
    write_region(rows, Path(args.out), args.duration)
    print(f"stability: {len(rows)} cases in {time.perf_counter() - t0:.0f} s; wrote "
          f"{args.out}/stability_region.csv, .md, .png", file=sys.stderr)
    print(json.dumps({"cases": len(rows)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
