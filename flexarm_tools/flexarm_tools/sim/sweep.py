"""scripts/sweep: grids and random draws of offline runs on Dask, with stability maps.

    scripts/sweep --scenario paper-3.2-constant --param eps=1e-6:1e-4:5:log \\
                  --param beta=1e-3,1e-2,1e-1,1 --out DIR
    scripts/sweep --scenario paper-3.2-sine --draws 200 --seed 1 --mismatch masses=±20% --out DIR
    scripts/sweep ... --scheduler tcp://HOST:8786      # a running Dask cluster instead

One task per combination (every grid point times every draw), submitted to a Dask client: by
default a LocalCluster with one worker process per core on 127.0.0.1, created and closed by the
sweep itself; ``--scheduler ADDRESS`` uses a running cluster (docs/analysis.md: how to start
``dask scheduler`` and ``dask worker`` on several machines). Workers import the core, never ROS.
When a worker dies mid-task the scheduler runs its task again on another worker (it replaces no
worker: a nanny restarts a dead worker process, a LocalCluster's or, by default, that of
``dask worker``).

Results stream to DIR/sweep.csv as tasks finish (one flushed line each), so a killed sweep keeps
what it had and ``--resume`` runs only the missing tasks. A task that gives no result (lost with
its workers, or an exception in it, e.g. a worker that cannot read the scenario) is a row with
its one-line ``error`` and no verdict: it is left out of the maps and the robustness share,
``--resume`` runs it again, and the sweep exits 1 after writing everything else. A run that
diverged is a result (``diverged``, why it stopped in ``stop_reason``), not an error. At the
end: DIR/sweep.json (the spec, every row, the robustness summary; strict JSON, null for a figure
that is not finite, which sweep.csv keeps as nan or inf), DIR/decay.png/.svg (oscillation energy
against time), for two swept axes the stability maps DIR/map_<figure>.png/.svg (decay rate,
theta error RMS, diverged), and for draws DIR/robustness.png/.svg with the line "stable in 97 %
of 200 draws with ...": with swept parameters one such line per grid point (and one distribution
per point in the figure), then the pooled one.

Per task (sim/sweep_tasks.py): decay rate sigma of the elastic oscillation energy (slope of ln E
over 5 s windows from 5 s on) and its half-life, theta error RMS over the last half and its
largest value over the last second, and the verdict `diverged` (the run stopped or that error
exceeds 0.05 rad).
"""
from __future__ import annotations

from ..ops import lifetime as _lifetime

_lifetime.tie_spawned_child(__name__)   # in a spawned Dask worker: dies with this process

import argparse
import csv
import itertools
import json
import math
import os
import re
import sys
import textwrap
import time
import uuid
from pathlib import Path

import numpy as np

from flexarm_msgs_cfg.params import ParameterError

from ..cli_args import OneLineParser
from .sweep_tasks import (PARAMS, ROBOT_ENTRIES, ROBOT_GROUPS, build_scenario,  # noqa: F401
                          decay, run_task)

# swept axes of the offline command path (real-time issue): they go to the task's `latency`
LATENCY_PARAMS = {
    "delay_periods": "fixed command delay in control periods",
    "command": "command kind: effort (plain) or feedback (local feedback at the driver)",
    "late_fraction": "fraction of the answers that come late",
    "controller_rate": "controller rate in Hz below the plant's (multi-rate)",
}
STRING_PARAMS = {"command": ("effort", "feedback")}
# latency-model entries a draw may pick at random (--latency NAME=lo:hi)
LATENCY_DRAWS = {
    "delay_periods": "fixed command delay, periods (an integer in [lo, hi], both whole)",
    "late_fraction": "fraction of the answers 1-10 periods late",
    "jitter_periods": "uniform extra delay in [0, jitter) periods",
}
RESULTS = "sweep.csv"
SPEC = "sweep_spec.json"


# ---------------------------------------------------------------------------- parsing
def parse_values(name: str, text: str) -> list:
    """``v1,v2,...`` or ``lo:hi:n`` (linear) or ``lo:hi:n:log`` (logarithmic)."""
    if name in STRING_PARAMS:
        vals = [v.strip() for v in text.split(",") if v.strip()]
        bad = [v for v in vals if v not in STRING_PARAMS[name]]
        if not vals or bad:
            raise ParameterError(f"--param {name}: values must be among "
                                 f"{list(STRING_PARAMS[name])}, got {text!r}")
        return vals
    try:
        if ":" in text:
            parts = text.split(":")
            if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] not in ("log", "lin")):
                raise ValueError
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            if n < 1:
                raise ValueError
            if len(parts) == 4 and parts[3] == "log":
                if not (lo > 0 and hi > 0):
                    raise ParameterError(f"--param {name}: a log range needs lo, hi > 0, "
                                         f"got {text!r}")
                vals = np.geomspace(lo, hi, n).tolist()
            else:
                vals = np.linspace(lo, hi, n).tolist()
        else:
            vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ParameterError(f"--param {name}: expected v1,v2,... or lo:hi:n[:log], "
                             f"got {text!r}") from None
    if not vals or not all(math.isfinite(v) and v >= 0 for v in vals):
        raise ParameterError(f"--param {name}: values must be finite and >= 0, got {text!r}")
    return vals


def parse_param(text: str):
    if "=" not in text:
        raise ParameterError(f"--param: expected NAME=v1,v2,... or NAME=lo:hi:n[:log], "
                             f"got {text!r}")
    name, values = text.split("=", 1)
    if name not in PARAMS and name not in LATENCY_PARAMS:
        raise ParameterError(f"--param: {name!r} is not one of "
                             f"{sorted(PARAMS) + sorted(LATENCY_PARAMS)}")
    return name, parse_values(name, values)


def parse_mismatch(text: str):
    """``NAME=±P%`` (also ``+-P%``, ``P%`` or a fraction ``0.1``): NAME a robot entry or group;
    each draw scales it by a factor uniform in [1 - P, 1 + P]."""
    if "=" not in text:
        raise ParameterError(f"--mismatch: expected NAME=±P%, got {text!r}")
    name, spread = text.split("=", 1)
    names = ROBOT_GROUPS.get(name, (name,))
    for n in names:
        if n not in ROBOT_ENTRIES:
            raise ParameterError(f"--mismatch: {name!r} is not a robot entry or group (groups: "
                                 f"{sorted(ROBOT_GROUPS)}; entries such as M1, Jo2, f_mode12, "
                                 f"phi_e21, Mp)")
    s = spread.strip().replace("±", "").replace("+-", "")
    try:
        p = float(s[:-1]) / 100 if s.endswith("%") else float(s)
    except ValueError:
        raise ParameterError(f"--mismatch {name}: expected ±P% (e.g. ±10%), got {spread!r}") \
            from None
    if not (0 <= p < 1):
        raise ParameterError(f"--mismatch {name}: the spread must be in [0 %, 100 %), got "
                             f"{spread!r}")
    return name, names, p


# ---------------------------------------------------------------------------- the task list
def parse_latency_draw(text: str):
    """``NAME=lo:hi``: each draw takes NAME uniform in [lo, hi] (delay_periods: an integer)."""
    name, _, rng_text = text.partition("=")
    if name not in LATENCY_DRAWS:
        raise ParameterError(f"--latency: {name!r} is not one of {sorted(LATENCY_DRAWS)} "
                             f"(NAME=lo:hi)")
    try:
        lo, hi = (float(v) for v in rng_text.split(":"))
    except ValueError:
        raise ParameterError(f"--latency {name}: expected lo:hi, got {rng_text!r}") from None
    top = 1.0 if name == "late_fraction" else 1e6
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi <= top):
        raise ParameterError(f"--latency {name}: need 0 <= lo <= hi <= {top:g}, got "
                             f"{rng_text!r}")
    if name == "delay_periods" and (lo != int(lo) or hi != int(hi)):
        # the draws are whole periods (make_specs): 0.5:0.7 holds none (numpy's "low >= high"
        # traceback), 0.5:2.5 would quietly be 1:2
        raise ParameterError(f"--latency delay_periods: lo and hi must be whole numbers of "
                             f"periods (the draws are), got {rng_text!r}")
    return name, lo, hi


def make_specs(scenario: str, overrides: dict, grid: list, draws: int, seed: int,
               mismatch: list, latency_draws: list = ()) -> list[dict]:
    """Every grid point times every draw, ids in a fixed order (so --resume finds its place).
    Draw d perturbs the controller's model, and draws the latency model (its values and the
    seed of its lateness), the same way at every grid point (common random numbers: the maps
    compare like with like)."""
    rng = np.random.default_rng(seed)
    draw_factors, draw_latency = [], []
    for _ in range(draws):
        f = {}
        for _name, names, p in mismatch:
            for n in names:
                f[n] = float(rng.uniform(1 - p, 1 + p))
        draw_factors.append(f)
        lat = {}
        for name, lo, hi in latency_draws:
            lat[name] = (int(rng.integers(int(math.ceil(lo)), int(math.floor(hi)) + 1))
                         if name == "delay_periods" else float(rng.uniform(lo, hi)))
        draw_latency.append(lat)
    if not draw_factors:
        draw_factors, draw_latency = [{}], [{}]
    names = [g[0] for g in grid]
    specs = []
    for combo in itertools.product(*[g[1] for g in grid]) if grid else [()]:
        for d, factors in enumerate(draw_factors):
            params = {n: v for n, v in zip(names, combo) if n in PARAMS}
            latency = {n: v for n, v in zip(names, combo) if n in LATENCY_PARAMS}
            latency.update(draw_latency[d])
            specs.append({"id": len(specs), "scenario": scenario, "overrides": overrides,
                          "params": params, "latency": latency or None, "draw": d,
                          "mismatch": factors, "seed": seed * 100003 + d})
    return specs


def failed(row: dict) -> bool:
    """A task that gave no result (its ``error`` says why), as opposed to a run's verdict."""
    return bool(row.get("error"))


# an exception's one line, as the task guard wrote it: "FileNotFoundError: ..." (a run's own
# stop reason begins "run stopped at")
_EXCEPTION_LINE = re.compile(r"^\w+(Error|Exception):")


def _old_failed(row: dict) -> bool:
    """A row of the earlier layout that was a failed task, not a run: those rows were written
    without the run's figures (an empty wall_s or t_end), a lost task's error began with
    'task lost:', and a task's exception was its one line, 'NameError: ...'. A file without
    the figures' columns is judged by the error's text alone."""
    err = row.get("error") or ""
    return bool(err) and (err.startswith("task lost:") or bool(_EXCEPTION_LINE.match(err))
                          or row.get("wall_s", None) == "" or row.get("t_end", None) == "")


def prepare_resume(path: Path, keys: list) -> set:
    """The ids --resume need not run again: the rows of ``path`` with a result. The rows of failed
    tasks are dropped (they run again, one row per id stays), and a file of an earlier layout
    (no ``stop_reason``: its ``error`` was why the run stopped) gets today's columns; the file is
    rewritten only then, atomically (a kill leaves the old or the new one; an OSError, e.g. a
    full disk, leaves the old one and no ``sweep.csv.tmp``)."""
    if not path.exists() or path.stat().st_size == 0:
        return set()
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        header = list(reader.fieldnames or [])
        rows = list(reader)
    if "id" not in header:
        raise ValueError("no id column")
    old_layout = "error" in header and "stop_reason" not in header
    if old_layout:
        for r in rows:
            if not _old_failed(r):
                r["stop_reason"], r["error"] = r.get("error") or "", ""
    kept = [r for r in rows if (r.get("id") or "").isdigit() and not failed(r)]
    new_header = keys + [k for k in header if k not in keys]
    if len(kept) != len(rows) or new_header != header:
        tmp = path.with_suffix(".csv.tmp")
        try:
            with open(tmp, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(new_header)
                for r in kept:
                    w.writerow([r.get(k) or "" for k in new_header])
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        finally:
            try:
                tmp.unlink(missing_ok=True)     # gone after os.replace; a half file otherwise
            except OSError:
                pass
    return {int(r["id"]) for r in kept}


def _flat(row: dict, keys: list) -> list:
    return [row.get(k, "") for k in keys]


class ResultSink:
    """sweep.csv written as rows arrive: header once, one flushed line per task."""

    def __init__(self, path: Path, keys: list, append: bool):
        self.path, self.keys = path, keys
        new = not (append and path.exists() and path.stat().st_size > 0)
        if not new:
            with open(path, newline="") as fh:
                header = next(csv.reader(fh), None)
            if header:
                self.keys = header
        self.fh = open(path, "w" if new else "a", newline="")
        self.writer = csv.writer(self.fh)
        if new:
            self.writer.writerow(self.keys)
            self.fh.flush()

    def add(self, row: dict) -> None:
        self.writer.writerow(_flat(row, self.keys))
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        self.fh.close()


def result_keys(specs: list) -> list:
    s = specs[0]
    return (["id", "draw"] + [f"param_{k}" for k in s["params"]]
            + [f"latency_{k}" for k in (s["latency"] or {})]
            + [f"mismatch_{k}" for k in s["mismatch"]]
            + ["diverged", "model_invalid", "lambda_min_H0_controller", "stopped", "t_end",
               "theta_err_max_last_s", "theta_err_rms_last_half", "decay_rate_per_s",
               "half_life_s", "energy_5_10s", "energy_last_5s", "peak_tau1", "peak_tau2",
               "wall_s", "stop_reason", "error"])


class Progress:
    """A progress bar with the rate and an ETA on stderr (a line per 10 % when not a tty)."""

    def __init__(self, total: int, done: int = 0, enabled: bool = True):
        self.total, self.done, self.enabled = total, done, enabled
        self.start_done, self.t0 = done, time.monotonic()
        self.tty = sys.stderr.isatty()
        self._last_decile = -1

    def step(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        el = time.monotonic() - self.t0
        rate = (self.done - self.start_done) / el if el > 0 else 0.0
        left = self.total - self.done
        eta = left / rate if rate > 0 else float("inf")
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        text = (f"sweep: [{bar}] {self.done}/{self.total} ({100 * frac:3.0f} %)  "
                f"{rate:5.2f} tasks/s  ETA {_fmt_s(eta)}")
        if self.tty:
            print("\r" + text, end="" if self.done < self.total else "\n", file=sys.stderr,
                  flush=True)
        elif int(10 * frac) != self._last_decile or self.done == self.total:
            self._last_decile = int(10 * frac)
            print(text, file=sys.stderr, flush=True)


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "--"
    m, sec = divmod(int(round(s)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


# ---------------------------------------------------------------------------- execution
def default_workers() -> int:
    """One worker per core this process may run on (its CPU affinity: a container or a
    ``taskset`` of 2 cores on a 64-core machine gets 2 workers, not 64 fighting for them)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):     # no sched_getaffinity (macOS, Windows)
        return os.cpu_count() or 1


def local_cluster(workers: int | None = None):
    """A LocalCluster on loopback: one single-threaded worker process per core, no dashboard
    (the scheduler's and workers' small HTTP servers bind 127.0.0.1 too, port 8787 or, when a
    second sweep holds it, another one: that is not worth a warning)."""
    import logging
    import warnings
    warnings.filterwarnings("ignore", message="Port 8787 is already in use")

    import dask
    from dask.distributed import LocalCluster
    # preload: each worker process is tied to this one (sim/worker_lifetime.py: SIGKILLed by
    # the kernel when this process ends, even by kill -9); after the user's own preloads
    # (Dask's config), which an explicit preload= would otherwise replace
    preload = dask.config.get("distributed.worker.preload", None) or []
    preload = [preload] if isinstance(preload, str) else list(preload)
    return LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1,
                        processes=True, host="127.0.0.1", dashboard_address=None,
                        silence_logs=logging.ERROR,
                        preload=preload + ["flexarm_tools.sim.worker_lifetime"])


def _probe_scheduler(address: str, timeout: float = 5.0) -> None:
    """OSError at once when nothing listens at a tcp:// ``address`` (Dask's Client retries a
    refused connection until its timeout: 30 to 70 s here for a typo in the port)."""
    import socket
    from urllib.parse import urlsplit
    u = urlsplit(address if "://" in address else f"tcp://{address}")
    if u.scheme != "tcp" or not u.hostname or not u.port:
        return      # tls://, inproc:// ...: left to Dask
    with socket.create_connection((u.hostname, u.port), timeout=timeout):
        pass


def execute(specs: list, on_result, client=None, func=run_task) -> None:
    """Run ``func`` on every spec; ``on_result(row)`` as each finishes. ``client``: a Dask
    client (None: a plain loop in this process, the baseline of sweep_task_overhead_ms)."""
    if client is None:
        for s in specs:
            on_result(_guarded(func, s))
        return
    from dask.distributed import as_completed
    # a token of this call in the keys: fut.release() below is asynchronous, so a second call
    # on the client right after (bench's rounds, another sweep of the same ids) could bind to
    # a key not yet released and get that task's old result
    token = uuid.uuid4().hex
    futures = client.map(_guarded, [func] * len(specs), specs, pure=False,
                         key=[f"flexarm-sweep-{s['id']}-{os.getpid()}-{token}" for s in specs])
    spec_of = {f.key: s for f, s in zip(futures, specs)}
    for fut in as_completed(futures):
        try:
            row = fut.result()
        except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker after repeated deaths
            row = error_row(spec_of[fut.key], f"task lost: {type(exc).__name__}: {exc}")
        # the result is taken: the cluster need not keep it, nor run the task again when the
        # worker holding it dies (Dask recomputes a lost result that a client still holds)
        fut.release()
        on_result(row)


def error_row(spec: dict, reason: str) -> dict:
    """The row of a task that gave no result: which task (id, draw, its values) and why, on one
    line; no verdict (it is not a run that diverged)."""
    return {"id": spec["id"], "draw": spec.get("draw", 0),
            **{f"param_{k}": v for k, v in spec.get("params", {}).items()},
            **{f"mismatch_{k}": v for k, v in spec.get("mismatch", {}).items()},
            **{f"latency_{k}": v for k, v in (spec.get("latency") or {}).items()},
            "error": " ".join(str(reason).split()) or "failed"}


def _guarded(func, spec: dict) -> dict:
    """A task's exception becomes its error row (the sweep goes on)."""
    try:
        return func(spec)
    except Exception as exc:  # noqa: BLE001 - any failure of one task is reported, not raised
        return error_row(spec, f"{type(exc).__name__}: {exc}")


# ---------------------------------------------------------------------------- figures
def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k, v in r.items():
            if k in ("error", "stop_reason", "latency_command"):
                continue
            if v in ("True", "False"):
                r[k] = v == "True"
            else:
                try:
                    r[k] = float(v)
                except (TypeError, ValueError):
                    pass
        r["id"] = int(r["id"])
    return sorted(rows, key=lambda r: r["id"])


def robustness(rows: list, mismatch: list, latency_draws: list = ()) -> dict:
    """The share of the draws that stayed stable. Failed tasks (no result) are not draws: they
    are counted apart (``failed``), so a sweep whose workers cannot run it does not read as an
    unstable controller."""
    n_failed = sum(1 for r in rows if failed(r))
    rows = [r for r in rows if not failed(r)]
    n = len(rows)
    stable = sum(1 for r in rows if not r.get("diverged"))
    invalid = sum(1 for r in rows if r.get("model_invalid"))
    what = ", ".join([f"±{100 * p:g} % in {name}" for name, _n, p in mismatch]
                     + [f"{name} in [{lo:g}, {hi:g}]" for name, lo, hi in latency_draws]) \
        or "no mismatch"
    text = f"stable in {100 * stable / n:.0f} % of {n} draws with {what}" if n else \
        f"no draw finished with {what}"
    if invalid:
        text += (f" ({100 * invalid / n:.0f} % of the draws give the controller a model whose "
                 "H(q) is indefinite at the initial state)")
    if n_failed:
        text += f"; {n_failed} task{'s' if n_failed != 1 else ''} failed"
    return {"draws": n, "stable": stable, "stable_fraction": stable / n if n else None,
            "model_invalid": invalid, "failed": n_failed, "text": text}


def point_of(spec: dict, names: list) -> tuple:
    """The grid point of a task: the values of the swept ``names`` (not the drawn ones)."""
    lat = spec.get("latency") or {}
    return tuple(spec["params"][n] if n in PARAMS else lat[n] for n in names)


def robustness_by_point(rows: list, specs: list, grid: list, mismatch: list,
                        latency_draws: list = ()) -> list[dict]:
    """`robustness` of each grid point's draws (in the grid's order), each with its ``point``
    (NAME -> value) and its text led by the values that vary, e.g. "command=effort: stable in
    40 % of 200 draws with ..." (a share pooled over the points mixes, say, the two command
    kinds). Empty for a single point."""
    names = [n for n, _v in grid]
    varying = [n for n, v in grid if len(v) > 1]
    if not varying:
        return []
    point_of_id = {s["id"]: point_of(s, names) for s in specs}
    by_point: dict = {}
    for s in specs:
        by_point.setdefault(point_of_id[s["id"]], [])
    for r in rows:
        pt = point_of_id.get(int(r["id"]))
        if pt is not None:
            by_point[pt].append(r)
    out = []
    for pt, sel in by_point.items():
        s = robustness(sel, mismatch, latency_draws)
        s["ids"] = sorted(int(r["id"]) for r in sel)
        values = dict(zip(names, pt))
        label = ", ".join(f"{n}={_tick(values[n])}" for n in varying)
        s.update(point=values, label=label, text=f"{label}: {s['text']}")
        out.append(s)
    return out


def draw_maps(rows: list, axes: list, out: Path, title: str) -> list[str]:
    """Heat maps over two swept axes (mean over draws): decay rate, theta error RMS, share of
    diverged runs. Returns the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    (a, av), (b, bv) = axes
    ka, kb = _key(a), _key(b)
    figs = (("decay_rate_per_s", "decay rate of the oscillation energy [1/s]", "viridis"),
            ("theta_err_rms_last_half", "theta error RMS, last half [rad] (log10)", "magma_r"),
            ("diverged", "share of diverged runs", "Reds"))
    files = []
    for key, label, cmap in figs:
        M = np.full((len(bv), len(av)), np.nan)
        for i, y in enumerate(bv):
            for j, x in enumerate(av):
                vals = [r.get(key) for r in rows if r.get(ka) == x and r.get(kb) == y]
                vals = [float(v) for v in vals if isinstance(v, (int, float, bool))]
                if vals:
                    v = float(np.mean(vals))
                    if key == "theta_err_rms_last_half":
                        v = math.log10(v) if v > 0 and math.isfinite(v) else np.nan
                    M[i, j] = v
        fig, ax = plt.subplots(figsize=(6.4, 4.8))
        im = ax.imshow(M, origin="lower", aspect="auto", cmap=cmap)
        ax.set_xticks(range(len(av)), [_tick(x) for x in av], rotation=45, fontsize=8)
        ax.set_yticks(range(len(bv)), [_tick(y) for y in bv], fontsize=8)
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        for i in range(len(bv)):
            for j in range(len(av)):
                if np.isfinite(M[i, j]):
                    ax.text(j, i, f"{M[i, j]:.2g}", ha="center", va="center", fontsize=7,
                            color="w" if key != "diverged" or M[i, j] > 0.5 else "k")
        fig.colorbar(im, ax=ax, label=label)
        ax.set_title(title, fontsize=9)
        fig.tight_layout()
        files += _save(fig, out, f"map_{key}")
    return files


def _save(fig, out: Path, stem: str) -> list[str]:
    """``fig`` as out/stem.png and .svg (closed); the names written."""
    import matplotlib.pyplot as plt
    names = []
    for ext in ("png", "svg"):
        fig.savefig(out / f"{stem}.{ext}", dpi=120)
        names.append(f"{stem}.{ext}")
    plt.close(fig)
    return names


def _key(name: str) -> str:
    return f"latency_{name}" if name in LATENCY_PARAMS else f"param_{name}"


def _tick(v) -> str:
    return v if isinstance(v, str) else f"{v:.3g}"


def draw_robustness(rows: list, summary: dict, out: Path, title: str) -> list[str]:
    """The distribution of the largest theta error over the last second: one histogram of all
    draws, or with several grid points (``summary["points"]``) one column of draws per point."""
    if summary.get("points"):
        return _draw_robustness_by_point(rows, summary, out, title)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    # _num: NaN for an empty cell (a run with no finite error); the histogram shows the rest
    err = np.array([_num(r, "theta_err_max_last_s") for r in rows], float)
    fin = err[np.isfinite(err) & (err > 0)]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    if len(fin):
        ax.hist(np.log10(fin), bins=30, color="tab:blue")
    ax.axvline(math.log10(0.05), color="tab:red", ls="--", label="diverged above 0.05 rad")
    ax.set_xlabel("log10 largest theta error over the last second [rad]")
    ax.set_ylabel("draws")
    # wrapped: the summary line of a mismatch sweep is wider than the figure (it was cut off)
    ax.set_title("\n".join(textwrap.wrap(title, 80) + textwrap.wrap(summary["text"], 80)),
                 fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out, "robustness")


def _draw_robustness_by_point(rows: list, summary: dict, out: Path, title: str) -> list[str]:
    """One column per grid point: each draw's log10 largest theta error over the last second
    (jittered sideways; red: the draw diverged, which a run that stopped early can do below the
    threshold), runs with no finite error as crosses at the top, the point's stable share in its
    label."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    points = summary["points"]
    ids = {int(r["id"]): r for r in rows}
    limit = math.log10(0.05)
    cols, divs = [], []
    for pt in points:
        sel = [ids[i] for i in pt["ids"] if i in ids]
        errs = [_num(r, "theta_err_max_last_s") for r in sel]
        cols.append(np.array([e if e > 0 else np.nan for e in errs], float))
        divs.append(np.array([bool(r.get("diverged")) for r in sel], bool))
    fin = np.concatenate([c[np.isfinite(c)] for c in cols]) if cols else np.zeros(0)
    top = max(float(np.log10(fin.max())) if len(fin) else limit, limit) + 0.5
    rng = np.random.default_rng(0)       # the same jitter every time: figures comparable
    fig, ax = plt.subplots(figsize=(max(6.4, 0.45 * len(points) + 2), 4.8))
    labelled = set()

    def once(text):
        if text in labelled:
            return None
        labelled.add(text)
        return text
    for i, (pt, c, d) in enumerate(zip(points, cols, divs)):
        ok = np.isfinite(c)
        x = i + rng.uniform(-0.25, 0.25, len(c))
        for sel, color, what in ((ok & ~d, "tab:blue", "a stable draw"),
                                 (ok & d, "tab:red", "a diverged draw")):
            if sel.any():
                ax.scatter(x[sel], np.log10(c[sel]), s=9, color=color, alpha=0.6,
                           label=once(what))
        if (~ok).any():
            ax.scatter(x[~ok], np.full((~ok).sum(), top), s=14, marker="x", color="tab:red",
                       label=once("no finite error (stopped)"))
    ax.axhline(limit, color="tab:red", ls="--", label="diverged above 0.05 rad")
    ax.set_xticks(range(len(points)),
                  [f"{pt['label']}: " + (f"{100 * pt['stable_fraction']:.0f} % stable"
                                         if pt["draws"] else "no draw")
                   for pt in points], rotation=30, ha="right", fontsize=7)
    bottom = float(np.log10(fin.min())) if len(fin) else limit - 1
    ax.set_ylim(min(bottom, limit) - 0.3, top + 0.3)
    ax.set_ylabel("log10 largest theta error, last second [rad]")
    ax.set_title(textwrap.fill(f"{title}; "
                               f"{summary['text']}", 90), fontsize=8)
    ax.legend(fontsize=7, loc="best", framealpha=0.8)
    fig.tight_layout()
    return _save(fig, out, "robustness")


def draw_decay(curves: dict, out: Path, title: str) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 5))
    for label, (t, E) in curves.items():
        ax.semilogy(t, np.maximum(E, 1e-300), label=label, lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("elastic oscillation energy [J]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    if len(curves) <= 20:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out, "decay")


def curve_label(row: dict) -> str:
    return ", ".join(f"{k[6:]}={row[k]:g}" for k in row if k.startswith("param_")) \
        or ", ".join(f"{k[8:]}={row[k]}" for k in row if k.startswith("latency_")) or "as given"


# ---------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = OneLineParser(
        prog="scripts/sweep", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="parameters: " + "; ".join(f"{k}: {v}" for k, v in
                                          {**PARAMS, **LATENCY_PARAMS}.items())
        + ". mismatch groups: " + "; ".join(f"{k}: {', '.join(v)}"
                                            for k, v in ROBOT_GROUPS.items()))
    p.add_argument("--scenario", default="paper-3.2-constant")
    p.add_argument("--param", action="append", default=[],
                   metavar="NAME=v1,v2,...|NAME=lo:hi:n[:log]")
    p.add_argument("--draws", type=int, default=0, help="random draws per grid point")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mismatch", action="append", default=[], metavar="NAME=±P%",
                   help="the controller's model entry (or group) off by a uniform factor "
                        "in [1-P, 1+P] per draw; the plant keeps the robot file's values")
    p.add_argument("--latency", action="append", default=[], metavar="NAME=lo:hi",
                   help="per draw, the latency model's NAME uniform in [lo, hi] ("
                        + ", ".join(LATENCY_DRAWS) + "); with --draws")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--rate", type=float)
    p.add_argument("--discretization", choices=("direct", "sampled"))
    p.add_argument("--law", choices=("3.1", "3.2"))
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://host:8786); default: a LocalCluster")
    p.add_argument("--worker-timeout", type=float, default=60.0, metavar="S",
                   help="with --scheduler: how long to wait for a first worker to join "
                        "(default 60 s), then exit 2")
    p.add_argument("--workers", type=int, help="LocalCluster workers (default: one per core "
                   "this process may use)")
    p.add_argument("--resume", action="store_true", help="run only the tasks missing or failed "
                   "in DIR/sweep.csv (the same sweep options are required)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--curves", type=int, default=12,
                   help="grid points drawn in decay.png (their first draw; 0 = none)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        grid = [parse_param(t) for t in args.param]
        mismatch = [parse_mismatch(t) for t in args.mismatch]
        latency_draws = [parse_latency_draw(t) for t in args.latency]
        if args.draws < 0 or ((mismatch or latency_draws) and args.draws == 0):
            raise ParameterError(f"--draws: {args.draws!r}: must be >= 1 with --mismatch or "
                                 "--latency")
        if args.seed < 0:
            raise ParameterError(f"--seed: must be an integer >= 0, got {args.seed}")
        if {n for n, _, _ in latency_draws} & {n for n, _ in grid}:
            raise ParameterError("--latency: a latency entry is both swept (--param) and drawn")
        if args.curves is not None and args.curves < 0:
            raise ParameterError(f"--curves: must be >= 0, got {args.curves}")
        if not (math.isfinite(args.worker_timeout) and args.worker_timeout > 0):
            raise ParameterError(f"--worker-timeout: must be > 0 s, got {args.worker_timeout:g}")
        if args.workers is not None and args.workers < 1:
            raise ParameterError(f"--workers: must be >= 1, got {args.workers}")
        if len({g[0] for g in grid}) != len(grid):
            raise ParameterError("--param: a parameter is given twice")
        overrides = {k: v for k, v in (("duration", args.duration), ("rate_hz", args.rate),
                                       ("discretization", args.discretization),
                                       ("law", args.law)) if v is not None}
        specs = make_specs(args.scenario, overrides, grid, args.draws, args.seed, mismatch,
                           latency_draws)
        base = build_scenario(specs[0])       # validates the scenario and the first point
    except ParameterError as exc:
        print(f"sweep: {exc}", file=sys.stderr)
        return 2
    from ..precheck import checkpoint
    checkpoint()                     # first use: the input is checked (precheck.py)
    out = Path(args.out)
    if (args.resume and out.is_dir() and not (out / SPEC).exists()
            and any(p.name != RESULTS for p in out.iterdir())):
        # a directory some other tool wrote: resuming would mix a new sweep into it
        print(f"sweep: --resume: {out} has no {SPEC} (not a sweep's directory); drop --resume "
              "or give the sweep's --out", file=sys.stderr)
        return 2
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"sweep: --out {args.out}: cannot create it ({exc.strerror})", file=sys.stderr)
        return 2
    sweep_spec = {"argv": {k: v for k, v in vars(args).items()
                           if k not in ("resume", "no_progress", "scheduler", "workers",
                                        "worker_timeout", "out", "curves")},
                  "tasks": len(specs)}
    results = out / RESULTS
    if args.resume and (out / SPEC).exists():
        try:
            old = json.loads((out / SPEC).read_text())
        except (ValueError, OSError) as exc:
            print(f"sweep: --resume: {out / SPEC}: not a sweep spec ({exc})", file=sys.stderr)
            return 2
        if not isinstance(old, dict) or old != sweep_spec:
            old = old if isinstance(old, dict) else {}
            print(f"sweep: --resume: {out / SPEC} was written by another sweep "
                  f"({old.get('argv')}); use the same options or another --out", file=sys.stderr)
            return 2
    try:
        (out / SPEC).write_text(json.dumps(sweep_spec, indent=1))
    except OSError as exc:           # a read-only directory, a full disk
        print(f"sweep: --out {args.out}: cannot write {out / SPEC} ({exc.strerror or exc})",
              file=sys.stderr)
        return 2
    keys = result_keys(specs)
    try:
        done = prepare_resume(results, keys) if args.resume else set()
    except (ValueError, csv.Error) as exc:    # UnicodeDecodeError is a ValueError
        print(f"sweep: --resume: {results}: not a sweep's results ({exc})", file=sys.stderr)
        return 2
    except OSError as exc:           # reading it, or writing its new layout (a full disk)
        where = f"{exc.filename}: " if exc.filename and str(exc.filename) != str(results) else ""
        print(f"sweep: --resume: {results}: cannot read or rewrite it "
              f"({where}{exc.strerror or exc})", file=sys.stderr)
        return 2
    todo = [s for s in specs if s["id"] not in done]
    sink = ResultSink(results, keys, append=args.resume)
    bar = Progress(len(specs), len(specs) - len(todo), enabled=not args.no_progress)
    print(f"sweep: {len(specs)} tasks ({len(todo)} to run) of {base.name}, law "
          f"{base.controller.law} {base.controller.discretization} at "
          f"{base.controller.rate_hz:g} Hz", file=sys.stderr)
    cluster = client = None
    curves = {}
    curves_dir = out / "curves"
    curves_dir.mkdir(exist_ok=True)
    t0 = time.monotonic()
    try:
        if todo:
            from dask.distributed import Client
            if args.scheduler:
                _probe_scheduler(args.scheduler)
                client = Client(args.scheduler, timeout="30s")
                try:
                    # a scheduler without workers keeps the tasks pending for ever
                    client.wait_for_workers(1, timeout=args.worker_timeout)
                except TimeoutError:
                    print(f"sweep: --scheduler {args.scheduler}: no worker joined within "
                          f"{args.worker_timeout:g} s (start one: dask worker "
                          f"{args.scheduler} --nthreads 1)", file=sys.stderr)
                    return 2
            else:
                cluster = local_cluster(args.workers)
                client = Client(cluster)

            def take(row):
                curve = row.pop("_curve", None)
                if curve is not None and len(curves) < args.curves:
                    np.savez_compressed(curves_dir / f"{row['id']}.npz", t=curve[0], E=curve[1],
                                        label=curve_label(row))
                    curves[row["id"]] = curve
                sink.add(row)
                bar.step()
            execute(todo, take, client)
    except KeyboardInterrupt:
        print(f"\nsweep: interrupted; {results} keeps the finished tasks (--resume continues)",
              file=sys.stderr)
        return 130
    except OSError as exc:
        where = f"--scheduler {args.scheduler}: " if args.scheduler and client is None else ""
        print(f"sweep: {where}{exc}", file=sys.stderr)
        return 2
    finally:
        sink.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    rows = read_rows(results)
    bad = [r for r in rows if failed(r)]
    good = [r for r in rows if not failed(r)]
    swept = {n for n, _v in grid}
    fixed = ", ".join(f"{n}={_tick(v[0])}" for n, v in grid if len(v) == 1)
    title = (f"{base.name}: law {base.controller.law}, {base.controller.discretization}"
             + ("" if "rate" in swept else f" at {base.controller.rate_hz:g} Hz")
             + f", {base.duration:g} s" + (f", {fixed}" if fixed else ""))
    files = [RESULTS]
    summary = robustness(rows, mismatch, latency_draws) if args.draws else None
    if summary:
        summary["points"] = robustness_by_point(rows, specs, grid, mismatch, latency_draws)
        if summary["points"]:
            summary["text"] = (f"pooled over {len(summary['points'])} grid points: "
                               + summary["text"])
    axes = [(n, v) for n, v in grid if len(v) > 1]
    if len(axes) == 2 and good:
        files += draw_maps(good, axes, out, title)
    if summary:
        files += draw_robustness(good, summary, out, title)
        for pt in summary["points"]:
            print(f"sweep: {pt['text']}", file=sys.stderr)
        print(f"sweep: {summary['text']}", file=sys.stderr)
    if args.curves:
        # curves of this session and of earlier ones (--resume), in task order
        saved = {}
        for f in sorted(curves_dir.glob("*.npz"), key=lambda f: int(f.stem))[:args.curves]:
            with np.load(f) as z:
                saved[str(z["label"])] = (z["t"], z["E"])
        if saved:
            files += draw_decay(saved, out, title)
    for r in rows[:40]:
        if failed(r):
            print(f"sweep: {curve_label(r)}: FAILED: {r['error']}", file=sys.stderr)
            continue
        print(f"sweep: {curve_label(r)}: decay rate {_num(r, 'decay_rate_per_s'):.4g} 1/s, "
              f"theta error RMS {_num(r, 'theta_err_rms_last_half'):.3g} rad"
              f"{', DIVERGED' if r.get('diverged') else ''}", file=sys.stderr)
    (out / "sweep.json").write_text(strict_json(
        {"scenario": base.name, "spec": sweep_spec, "robustness": summary,
         "failed": len(bad), "wall_s": time.monotonic() - t0, "rows": rows}))
    files.append("sweep.json")
    print(f"sweep: wrote {', '.join(files)} in {out}", file=sys.stderr)
    if bad:
        # after everything else is written: the rows that have results are kept and shown
        print(f"sweep: {len(bad)} of {len(rows)} tasks failed (left out of the maps and the "
              f"robustness share; --resume runs them again); the first, id {bad[0]['id']}: "
              f"{bad[0]['error']}", file=sys.stderr)
        return 1
    return 0


def _finite_or_none(obj):
    """``obj`` with every float that is not finite (NaN, ±inf) replaced by None, in dicts, lists
    and tuples at any depth."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj


def strict_json(obj) -> str:
    """sweep.json's text: strict JSON, which jq and JavaScript read (they refuse the bare NaN
    and Infinity of ``json.dumps``' default). A figure that is not finite is null there: the
    decay rate of a run shorter than 15 s (NaN), the theta error of a run that stopped (inf),
    the stable share of a grid point where no draw finished; sweep.csv keeps nan and inf."""
    return json.dumps(_finite_or_none(obj), indent=1, default=str, allow_nan=False)


def _num(row: dict, key: str) -> float:
    v = row.get(key)
    return float(v) if isinstance(v, (int, float)) else float("nan")


if __name__ == "__main__":
    sys.exit(main())
