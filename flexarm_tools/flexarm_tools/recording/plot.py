"""scripts/plot RUN [--out DIR] [--animate] [--scale S] [--fps N]: the report's figures of a run.

RUN is a run directory (its run.csv, else its run.mcap), a run.csv or a run.mcap. Written to
DIR (default: RUN's directory/plots), each figure as PNG and SVG (Bild 3.2-3.21 of the report):

    theta.png/svg            theta1, theta2 against theta_d (deg)
    delta.png/svg            delta11 ... delta22 against delta_d (m)
    errors.png/svg           q - q_d of all six coordinates
    velocities.png/svg       theta' (deg/s), delta' (m/s); desired rates dashed when logged
    torques.png/svg          tau1, tau2 (N m), peaks marked
    elastic_energy.png/svg   elastic oscillation energy (log scale; does the vibration decay?)
    summary.json, summary.txt  `flexarm_tools.sim.summary.summarize` of the log (+ actual delta end
                               values against -K^-1 g_delta(theta_d) for a constant theta_d)
    arm.gif                  with --animate: the deformed arm (deflections scaled by --scale),
                             theta_d's rigid arm as a dashed ghost

Long runs are min/max-decimated per plotted line (every bucket keeps its extremes, so
oscillation envelopes survive); the summary uses every row.

`load_run` reads any of the three inputs into the same (columns, log, meta); from an MCAP it
assembles one row per header stamp from the JointState topics of SPEC section 8 (`reader`, the
project's one MCAP reader). The model of the summary and the energy plot is rebuilt from the
run's recorded scenario (the MCAP metadata, or the scenario.yaml beside a run.csv); a run
without one is refused (exit 2), never plotted with a default robot.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from flexarm_msgs_cfg import contract
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import RobotModel

from ..cli_args import OneLineParser
from . import reader, runfiles
from .reader import RecordingError

from .runfiles import print_summary, read_csv
from ..sim.simulation import COLUMNS, CSV_COLUMNS, EXTRA_COLUMNS
from ..sim.summary import ELASTIC, oscillation_energy, summarize, tracking_energy

MAX_POINTS = 2000          # per plotted line (min/max decimation above this)
ANIMATION_MAX_S = 10.0     # longest animation
VISIBLE_DEFLECTION = 0.10  # default --scale: largest tip deflection drawn as 10 % of a link
_EPOCH_THRESHOLD_NS = 86_400 * 10 ** 9   # stamps above one day are wall-clock: t from 0
_NS = 1_000_000_000


# ----------------------------------------------------------------------------------- loading
def _resolve(path) -> tuple[str, Path, Path]:
    """(format, file, run directory) of a run directory, run.csv or run.mcap."""
    p = Path(path)
    if p.is_dir():
        for name, kind in (("run.csv", "csv"), ("run.mcap", "mcap")):
            if (p / name).is_file():
                return kind, p / name, p
        mcaps = sorted(p.glob("*.mcap"))
        if len(mcaps) == 1:
            return "mcap", mcaps[0], p
        raise FileNotFoundError(f"{p}: no run.csv or run.mcap in this directory")
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such run directory or file")
    if p.suffix == ".csv":
        return "csv", p, p.parent
    if p.suffix == ".mcap":
        return "mcap", p, p.parent
    raise ValueError(f"{p}: expected a run directory, a .csv or a .mcap file")


def _meta_of_scenario(scen, where: str) -> dict:
    """What the plots need of the run's scenario (and the scenario itself)."""
    c = scen.controller
    return {"scenario": scen.name, "description": scen.description, "law": c.law,
            "discretization": c.discretization, "rate_hz": float(c.rate_hz),
            "trajectory_kind": scen.trajectory.kind, "robot_file": scen.robot_file,
            "scenario_source": where, "scenario_object": scen}


def _scenario_of_run_dir(f: Path, run_dir: Path) -> dict:
    """The scenario of a run.csv: the scenario.yaml its run directory holds (written with it by
    `runfiles.write_run`); `RecordingError` without one."""
    from flexarm_msgs_cfg.params import load_yaml
    from flexarm_msgs_cfg.scenario import Scenario
    sf = run_dir / "scenario.yaml"
    if not sf.is_file():
        raise RecordingError(f"{f}: no scenario.yaml beside it (the run's parameters, written "
                             "with run.csv by scripts/simulate and scripts/run); plot the "
                             "run directory or its run.mcap")
    return _meta_of_scenario(Scenario.from_dict(load_yaml(sf), str(sf), run_dir), str(sf))


def _run_summary_meta(run_dir: Path) -> dict:
    """``stopped_early`` of the run's own summary.json (written by the driver)."""
    f = run_dir / "summary.json"
    try:
        with open(f) as fh:
            s = json.load(fh)
        return {"stopped_early": s.get("stopped_early")} if s.get("stopped_early") else {}
    except (OSError, ValueError, AttributeError):
        return {}


def _load_mcap(path: Path, topics: dict) -> tuple[list, np.ndarray, dict]:
    """(columns, log, meta) of a recording: `reader.records` paired by `reader.pair_by_stamp`."""
    recs = reader.records(path, topics=topics)
    smp = reader.pair_by_stamp(recs, {"joint_states": ("position",),
                                      "elastic_states": ("position",),
                                      "desired_state": ("position",),
                                      "effort_command": ("effort",)})
    counts = {topics.get(k, "/" + contract.TOPICS[k].name): v
              for k, v in smp.report["messages"].items()}
    for k in ("joint_states", "elastic_states"):
        if not smp.present[k].any():
            raise RecordingError(f"{path}: no messages on {contract.TOPICS[k].name} (messages "
                                 f"found: {counts})")
    have = [k for k in reader.ROW_TOPICS if smp.present[k].any()]
    rows = smp.where(*have)
    if not rows.any():
        raise RecordingError(f"{path}: the topics {have} share no header stamp")
    notes = []
    dropped = {k: int(smp.present[k].sum() - rows.sum()) for k in have}
    if any(dropped.values()):
        notes.append(f"rows = stamps present on every topic; unmatched messages: {dropped}")
    if smp.report["undecodable"]:
        notes.append(f"{smp.report['undecodable']} messages with other names or empty fields "
                     "not used")
    stamps = smp.stamps[rows]

    def take(k, f):
        return smp.values[k][f][rows]

    js_pos, js_vel = take("joint_states", "position"), take("joint_states", "velocity")
    el_pos, el_vel = take("elastic_states", "position"), take("elastic_states", "velocity")
    t0 = int(stamps[0]) if stamps[0] > _EPOCH_THRESHOLD_NS else 0
    t = (stamps - t0) * 1e-9
    for label, pos, vel in (("joint_states", js_pos, js_vel), ("elastic_states", el_pos, el_vel)):
        bad = np.isnan(vel).any(axis=0)
        if bad.any():
            notes.append(f"{contract.TOPICS[label].name}: velocity missing, taken as the finite "
                         "difference of the position")
            vel[:, bad] = (np.gradient(pos[:, bad], t, axis=0) if len(t) > 1
                           else np.zeros_like(pos[:, bad]))
    if "desired_state" in have:
        q_d, q_dot_d = take("desired_state", "position"), take("desired_state", "velocity")
    else:
        q_d, q_dot_d = np.full((len(t), 6), np.nan), np.full((len(t), 6), np.nan)
        notes.append(f"no {contract.DESIRED_STATE}: desired values are NaN")
    if "effort_command" in have:
        tau = take("effort_command", "effort")
    else:
        tau = take("joint_states", "effort")
        notes.append(f"no {contract.EFFORT_COMMAND}: tau is the effort of "
                     f"{contract.JOINT_STATES} (torque applied)")
    cols = [t[:, None], js_pos, el_pos, js_vel, el_vel, q_d, tau]
    columns = list(CSV_COLUMNS)
    if not np.isnan(q_dot_d).any():
        cols.append(q_dot_d)
        columns += EXTRA_COLUMNS
    log = np.hstack(cols)
    meta = {"topics": counts, "rows": int(len(t))}
    if t0:
        meta["t0_ns"] = t0
    if notes:
        meta["notes"] = notes
    return columns, log, meta


def load_run(path, topics: dict | None = None) -> tuple[list, np.ndarray, dict]:
    """(columns, log, meta) of a run directory, a run.csv or a run.mcap.

    ``columns`` are the names of `simulation.CSV_COLUMNS` (followed by `EXTRA_COLUMNS`, the
    desired rates, when the source has them), ``log`` the (rows, len(columns)) array in SI units.
    ``meta``: format ("csv"/"mcap"), source, run_dir, the run's scenario (``scenario_object``,
    and its name, law, discretization, rate_hz, trajectory_kind, robot_file), stopped_early (the
    run directory's summary.json), notes. The scenario comes from the MCAP metadata
    (`reader.recorded_scenario`) or, for a run.csv, the scenario.yaml of its run directory;
    without it `RecordingError` (the plots never guess the robot).

    From an MCAP (`reader.records`, paired by `reader.pair_by_stamp`) one row per header stamp
    present on every topic: /joint_states (position theta, velocity theta'),
    /flexarm/elastic_states (delta, delta'), /flexarm/desired_state (position q_d, velocity
    q_dot_d), /flexarm/effort_command (effort tau, stamped with the state it answers); ``topics``
    ({key: name}) for remapped names. Stamps are seconds of sim time (or, for wall-clock
    stamps, seconds since the first row).
    """
    kind, f, run_dir = _resolve(path)
    if kind == "csv":
        header, data = read_csv(f)
        missing = [c for c in CSV_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"{f}: columns {missing} missing")
        known = [c for c in COLUMNS if c in header]
        log = data[:, [header.index(c) for c in known]]
        columns, meta = known, _scenario_of_run_dir(f, run_dir)
        if reader.FRESH_COLUMN in header:      # a real-time run: say how many had no command
            unanswered = int(np.count_nonzero(data[:, header.index(reader.FRESH_COLUMN)] == 0))
            if unanswered:
                meta["notes"] = [f"{unanswered} of {len(data)} samples without a fresh command "
                                 f"({reader.FRESH_COLUMN} = 0)"]
    else:
        columns, log, meta = _load_mcap(f, dict(topics or {}))
        scen = reader.recorded_scenario(f)
        meta.update(_meta_of_scenario(scen, f"{f} (MCAP metadata)"))
    meta.update({k: v for k, v in _run_summary_meta(run_dir).items() if k not in meta})
    meta.update(format=kind, source=str(f), run_dir=str(run_dir))
    return list(columns), log, meta


def run_model(meta: dict) -> RobotModel:
    """The robot model of a run: its scenario's plant model (`load_run` put the scenario in
    ``meta``; `RecordingError` without it)."""
    scen = meta.get("scenario_object")
    if scen is None:
        raise RecordingError(f"{meta.get('source', 'run')}: no scenario known for this run")
    return scen.plant_model()


def is_constant_theta_d(columns, log, meta) -> bool:
    kind = meta.get("trajectory_kind")
    if kind is not None:
        return kind == "constant"
    td = log[:, [columns.index("theta_d1"), columns.index("theta_d2")]]
    return bool(len(td)) and bool(np.all(np.ptp(td, axis=0) == 0.0))


def run_summary(columns, log, meta, model: RobotModel) -> dict:
    """`summarize` of the log, plus the actual delta's end values vs -K^-1 g_delta(theta_d)."""
    const = is_constant_theta_d(columns, log, meta)
    s = summarize(log, columns, model, constant_theta_d=const,
                  scenario=str(meta.get("scenario") or ""), law=str(meta.get("law") or ""),
                  discretization=str(meta.get("discretization") or ""),
                  rate_hz=float(meta.get("rate_hz") or 0.0),
                  error=str(meta.get("stopped_early") or ""))
    if const and len(log):
        exact = np.array(s["delta_d_end"]["exact_minus_Kinv_g_delta"])
        d_end = log[-1, [columns.index(k) for k in ELASTIC]]
        s["delta_end"] = {"simulated": d_end.tolist(),
                          "exact_minus_Kinv_g_delta": exact.tolist(),
                          "relative_error_vs_exact": (np.abs(d_end - exact)
                                                      / np.abs(exact)).tolist()}
    s["source"] = {k: meta[k] for k in ("format", "source", "notes") if k in meta}
    return s


def summary_text(s: dict, title: str) -> str:
    import io
    buf = io.StringIO()
    print(title, file=buf)
    print(f"  {s['samples']} rows, t_end = {s['t_end']:g} s"
          + (f"; stopped early: {s['stopped_early']}" if s.get("stopped_early") else ""), file=buf)
    print_summary(s, file=buf)
    if "delta_d_end" in s:
        dd = s["delta_d_end"]
        print("  delta_d end [m]      " + "  ".join(f"{v: .6g}" for v in dd["simulated"]),
              file=buf)
        print("  -K^-1 g_delta [m]    " + "  ".join(f"{v: .6g}" for v in
                                                     dd["exact_minus_Kinv_g_delta"]), file=buf)
        print("  (3.52) printed [m]   " + "  ".join(f"{v: .6g}" for v in dd["paper_3_52"]),
              file=buf)
    if "delta_end" in s:
        de = s["delta_end"]
        print("  delta end [m]        " + "  ".join(f"{v: .6g}" for v in de["simulated"])
              + f"   (max rel. error vs exact {max(de['relative_error_vs_exact']):.2e})",
              file=buf)
    for key, label in (("oscillation_energy_mean", "elastic oscillation energy"),
                       ("tracking_energy_mean", "elastic tracking energy")):
        if s.get(key):
            print(f"  {label} (5 s window means) [J]: " + ", ".join(
                f"{w} {v:.3g}" for w, v in s[key].items()), file=buf)
    for n in s.get("source", {}).get("notes", []):
        print(f"  note: {n}", file=buf)
    return buf.getvalue()


# ----------------------------------------------------------------------------------- plotting
def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS):
    """Min/max decimation: at most ~max_points samples, each bucket keeps its min and max."""
    n = len(t)
    if n <= max_points:
        return t, y
    nb = max(max_points // 2, 1)
    k = -(-n // nb)
    nb = -(-n // k)
    pad = nb * k - n
    yy = np.concatenate([y, np.full(pad, y[-1])]) if pad else y
    blocks = yy.reshape(nb, k)
    off = np.arange(nb) * k
    i = np.concatenate([off + np.argmin(blocks, axis=1), off + np.argmax(blocks, axis=1),
                        [0, n - 1]])
    i = np.unique(np.minimum(i, n - 1))
    return t[i], y[i]


def title_of(meta: dict) -> str:
    parts = [str(meta.get("scenario") or Path(meta.get("source", "run")).parent.name)]
    if meta.get("law"):
        parts.append(f"law {meta['law']}")
    if meta.get("discretization"):
        parts.append(str(meta["discretization"]))
    if meta.get("rate_hz"):
        parts.append(f"{float(meta['rate_hz']):g} Hz")
    return parts[0] + (" \u2014 " + ", ".join(parts[1:]) if len(parts) > 1 else "") + \
        f"  [{meta.get('format', '')}]"


_LABEL = {"theta1": r"$\theta_1$", "theta2": r"$\theta_2$", "delta11": r"$\delta_{11}$",
          "delta12": r"$\delta_{12}$", "delta21": r"$\delta_{21}$", "delta22": r"$\delta_{22}$"}
_ERR_LABEL = {"theta1": r"$\theta_1-\theta_{d1}$", "theta2": r"$\theta_2-\theta_{d2}$",
              "delta11": r"$\delta_{11}-\delta_{d11}$", "delta12": r"$\delta_{12}-\delta_{d12}$",
              "delta21": r"$\delta_{21}-\delta_{d21}$", "delta22": r"$\delta_{22}-\delta_{d22}$"}
_COORDS = ("theta1", "theta2", "delta11", "delta12", "delta21", "delta22")


def _desired(name: str) -> str:
    return name.replace("theta", "theta_d") if name.startswith("theta") else \
        name.replace("delta", "delta_d")


def _figure(rows: int, cols: int, title: str, height: float | None = None):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(11, height or 2.6 * rows + 0.8), layout="constrained")
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    fig.suptitle(title, fontsize=11)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    return fig, axes


def _save(fig, out: Path, stem: str, written: list) -> None:
    for ext, kw in (("png", {"dpi": 100}), ("svg", {})):
        f = out / f"{stem}.{ext}"
        fig.savefig(f, **kw)
        written.append(f)
        fig.set_layout_engine("none")   # laid out by the first save; keep it for the second


class _Data:
    """Column access with unit conversion for plotting."""

    def __init__(self, columns, log):
        self.columns = list(columns)
        self.log = log
        self.t = log[:, self.columns.index("t")]

    def has(self, name):
        return name in self.columns

    def __getitem__(self, name):
        return self.log[:, self.columns.index(name)]

    @staticmethod
    def unit(name, rate=False):
        if name.startswith(("theta", "dtheta")):
            return ("deg/s" if rate else "deg"), 180.0 / math.pi
        return ("m/s" if rate else "m"), 1.0

    def line(self, ax, name, scale=1.0, **kw):
        t, y = decimate(self.t, self[name] * scale)
        return ax.plot(t, y, **kw)


def plot_coordinates(d: _Data, title: str, out: Path, written: list) -> None:
    """theta.png (Bild: theta vs theta_d) and delta.png (delta vs delta_d)."""
    fig, axes = _figure(2, 1, title + "\nrigid coordinates: actual vs desired", height=5.6)
    for ax, c in zip(axes[:, 0], ("theta1", "theta2")):
        unit, k = d.unit(c)
        d.line(ax, c, k, label="actual", lw=1.2)
        d.line(ax, _desired(c), k, label="desired", ls="--", lw=1.2)
        ax.set_ylabel(f"{_LABEL[c]} [{unit}]")
        ax.legend(loc="best", fontsize=8)
    _save(fig, out, "theta", written)
    fig, axes = _figure(2, 2, title + "\nelastic coordinates: actual vs desired $\\delta_d$")
    for ax, c in zip(axes.flat, ("delta11", "delta12", "delta21", "delta22")):
        d.line(ax, c, label="actual", lw=1.0)
        d.line(ax, _desired(c), label="desired", ls="--", lw=1.2)
        ax.set_ylabel(f"{_LABEL[c]} [m]")
        ax.legend(loc="best", fontsize=8)
    _save(fig, out, "delta", written)


def plot_errors(d: _Data, summary: dict, title: str, out: Path, written: list) -> None:
    fig, axes = _figure(3, 2, title + "\ntracking errors $q - q_d$ (dotted: settling time, "
                        "last exit from 2 % of the peak error)")
    for ax, c in zip(axes.flat, _COORDS):
        unit, k = d.unit(c)
        t, y = decimate(d.t, (d[c] - d[_desired(c)]) * k)
        ax.plot(t, y, lw=1.0)
        ax.axhline(0.0, color="k", lw=0.5)
        st = summary.get("settling", {}).get(c)
        if st:
            ax.axvline(st["settling_time"], color="C3", ls=":", lw=1.2)
        ax.set_ylabel(f"{_ERR_LABEL[c]} [{unit}]")
    _save(fig, out, "errors", written)


def plot_velocities(d: _Data, title: str, out: Path, written: list) -> None:
    fig, axes = _figure(3, 2, title + "\nvelocities")
    for ax, c in zip(axes.flat, _COORDS):
        unit, k = d.unit(c, rate=True)
        d.line(ax, "d" + c, k, label="actual", lw=1.0)
        if d.has("d" + _desired(c)):
            d.line(ax, "d" + _desired(c), k, label="desired", ls="--", lw=1.2)
            ax.legend(loc="best", fontsize=8)
        ax.set_ylabel(f"d{_LABEL[c]}/dt [{unit}]")
    _save(fig, out, "velocities", written)


def plot_torques(d: _Data, summary: dict, title: str, out: Path, written: list) -> None:
    fig, axes = _figure(2, 1, title + "\njoint torques", height=5.6)
    for ax, c, lab in zip(axes[:, 0], ("tau1", "tau2"), (r"$\tau_1$", r"$\tau_2$")):
        d.line(ax, c, lw=1.0)
        pk = summary["peak_torque"][c]
        ax.plot([pk["t"]], [pk["value"]], "o", color="C3", ms=5,
                label=f"peak {pk['value']:.4g} N m at {pk['t']:.4g} s")
        ax.set_ylabel(f"{lab} [N m]")
        ax.legend(loc="best", fontsize=8)
    _save(fig, out, "torques", written)


def plot_energy(d: _Data, model: RobotModel, summary: dict, title: str, out: Path,
                written: list) -> None:
    E = oscillation_energy(d.log, d.columns, model)
    fig, axes = _figure(1, 1, title + "\nelastic oscillation energy "
                        r"$\frac{1}{2}(\delta-\delta_s)^T K (\delta-\delta_s) + "
                        r"\frac{1}{2}\dot\delta^T H_{\delta\delta}\dot\delta$, "
                        r"$\delta_s = -K^{-1} g_\delta(\theta_d)$", height=4.8)
    ax = axes[0, 0]
    t, y = decimate(d.t, E)
    ax.semilogy(t, y, lw=0.8, label="oscillation energy")
    if d.has("ddelta_d11"):
        t, y = decimate(d.t, tracking_energy(d.log, d.columns, model))
        ax.semilogy(t, y, lw=0.8, alpha=0.8, label=r"tracking energy ($\delta - \delta_d$)")
    for key, style in (("oscillation_energy_mean", "C0"), ("tracking_energy_mean", "C1")):
        for w, v in (summary.get(key) or {}).items():
            a, b = (float(x) for x in w.rstrip("s").split("-"))
            if v > 0:
                ax.plot([a, b], [v, v], color=style, lw=2.5, alpha=0.6)
    ax.plot([], [], color="grey", lw=2.5, alpha=0.6, label="5 s window means")
    ax.set_ylabel("energy [J]")
    ax.legend(loc="best", fontsize=8)
    _save(fig, out, "elastic_energy", written)


def default_scale(model: RobotModel, log: np.ndarray, columns) -> float:
    """Deflection scale so the largest tip deflection |w_i(l_i)| of the run is drawn as
    VISIBLE_DEFLECTION of its link length (1 if it already is that large or larger), rounded
    down to 1, 2 or 5 times a power of ten."""
    dl = log[:, [columns.index(k) for k in ELASTIC]]
    r1 = np.abs(dl[:, 0:2] @ np.asarray(model.link1.phi_e)) / model.link1.l
    r2 = np.abs(dl[:, 2:4] @ np.asarray(model.link2.phi_e)) / model.link2.l
    rel = float(np.nanmax(np.concatenate([r1, r2]))) if len(dl) else 0.0
    if not rel > 0 or rel >= VISIBLE_DEFLECTION:
        return 1.0
    s = VISIBLE_DEFLECTION / rel
    e = 10.0 ** math.floor(math.log10(s))
    return max(1.0, max(m * e for m in (1, 2, 5) if m * e <= s))


def _canvas_writer():
    """A PillowWriter that takes each frame from the canvas as drawn (blitted) instead of
    re-rendering the whole figure with savefig (3 full draws per frame in Animation.save)."""
    from matplotlib.animation import PillowWriter
    from PIL import Image

    class CanvasPillowWriter(PillowWriter):
        palette = None

        def _image(self):
            return Image.fromarray(np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy(),
                                   "RGB")

        def set_palette(self):
            """One palette for all frames, from the canvas as drawn now (fast octree; the
            default per-frame median cut of PIL would take most of the run time)."""
            self.palette = self._image().quantize(255, method=Image.Quantize.FASTOCTREE,
                                                  dither=Image.Dither.NONE)

        def grab_frame(self, **savefig_kwargs):
            im = self._image()
            self._frames.append(im if self.palette is None else
                                im.quantize(palette=self.palette, dither=Image.Dither.NONE))

    return CanvasPillowWriter


def animate(d: _Data, model: RobotModel, title: str, out: Path, scale: float | None,
            fps: int, dpi: int = 80) -> tuple[Path, float, int]:
    """arm.gif: the deformed arm (deflections x scale) and theta_d's rigid arm (dashed).

    At most ANIMATION_MAX_S of animation at ``fps``: the run is time-lapsed onto that many
    frames (the nearest logged row to each frame time). The elastic coordinates are multiplied by
    ``scale`` before `shape.arm_shape` (default: `default_scale`); the factor is in the title.
    The static parts are drawn once, each frame blits only the moving artists.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from flexarm_msgs_cfg.shape import arm_shape, tip_position

    S = default_scale(model, d.log, d.columns) if scale is None else float(scale)
    T = float(d.t[-1] - d.t[0]) if len(d.t) > 1 else 0.0
    nframes = max(2, int(round(fps * min(T, ANIMATION_MAX_S)))) if T > 0 else 1
    tf = np.linspace(d.t[0], d.t[-1], nframes)
    rows = np.minimum(np.searchsorted(d.t, tf), len(d.t) - 1)
    q = np.stack([d[c] for c in _COORDS], axis=1)[rows]
    q[:, 2:] *= S
    q_d = np.zeros_like(q)
    q_d[:, 0], q_d[:, 1] = d["theta_d1"][rows], d["theta_d2"][rows]
    l1, l2 = arm_shape(model, q, n=24)
    g1, g2 = arm_shape(model, q_d, n=2)
    tip = tip_position(model, q)
    speed = T / (nframes / fps) if T > 0 else 1.0
    R = 1.08 * (model.link1.l + model.link2.l)
    fig = Figure(figsize=(5.0, 5.6), dpi=dpi, layout="constrained")
    canvas = FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.set_xlim(-R, R)
    ax.set_ylim(-R, R)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]   (gravity along $-y$)")
    ax.set_title(f"{title}\ndeflections \u00d7{S:g}, playback \u00d7{speed:.3g}", fontsize=8)
    ax.plot([0], [0], "ks", ms=6)
    kw = dict(animated=True)
    ghost, = ax.plot([], [], "--", color="k", lw=1.0, alpha=0.7, label=r"$\theta_d$ (rigid)",
                     **kw)
    trail, = ax.plot([], [], "-", color="C1", lw=0.8, alpha=0.7, label="tip, last 1 s", **kw)
    arm1, = ax.plot([], [], "-", color="C0", lw=3, label="link 1", **kw)
    arm2, = ax.plot([], [], "-", color="C2", lw=3, label="link 2", **kw)
    joints, = ax.plot([], [], "o", color="k", ms=4, **kw)
    clock = ax.text(0.03, 0.96, "", transform=ax.transAxes, va="top", fontsize=9,
                    family="monospace", **kw)
    ax.legend(loc="upper right", fontsize=7)
    ntrail = max(1, int(round(nframes / max(T, 1e-9)))) if T > 0 else 1
    moving = (trail, arm1, arm2, joints, ghost, clock)   # drawn in this order

    def frame(i):
        ghost.set_data(np.r_[g1[i, :, 0], g2[i, 1:, 0]], np.r_[g1[i, :, 1], g2[i, 1:, 1]])
        arm1.set_data(l1[i, :, 0], l1[i, :, 1])
        arm2.set_data(l2[i, :, 0], l2[i, :, 1])
        joints.set_data([l2[i, 0, 0], tip[i, 0]], [l2[i, 0, 1], tip[i, 1]])
        a = max(0, i - ntrail)
        trail.set_data(tip[a:i + 1, 0], tip[a:i + 1, 1])
        clock.set_text(f"t = {tf[i]:6.2f} s")
        return moving

    canvas.draw()                        # static parts, laid out once
    fig.set_layout_engine("none")
    background = canvas.copy_from_bbox(fig.bbox)
    writer = _canvas_writer()(fps=fps)
    f = out / "arm.gif"
    writer.setup(fig, f, dpi=dpi)
    for artist in frame(nframes - 1):    # every colour on the canvas once, for the palette
        ax.draw_artist(artist)
    writer.set_palette()
    for i in range(nframes):
        canvas.restore_region(background)
        for artist in frame(i):
            ax.draw_artist(artist)
        writer.grab_frame()
    writer.finish()
    return f, S, nframes


# ----------------------------------------------------------------------------------- CLI
def plot_run(run, out=None, animate_arm=False, scale=None, fps=20) -> list:
    """Write every figure (and summary.json/.txt, arm.gif with animate_arm) of ``run`` into
    ``out`` (default: the run's directory/plots); returns the paths written."""
    columns, log, meta = load_run(run)
    if len(log) == 0:
        raise ValueError(f"{meta['source']}: the run has no rows")
    out = Path(out) if out is not None else Path(meta["run_dir"]) / "plots"
    try:
        runfiles.make_out_dir(out)
    except ParameterError as exc:
        raise ValueError(str(exc)) from None
    from ..precheck import checkpoint
    checkpoint()                     # first use: the input is checked (precheck.py)
    model = run_model(meta)
    title = title_of(meta)
    summary = run_summary(columns, log, meta, model)
    written = []
    with open(out / "summary.json", "w") as fh:
        json.dump(summary, fh, indent=1)
    written.append(out / "summary.json")
    (out / "summary.txt").write_text(summary_text(summary, title))
    written.append(out / "summary.txt")
    d = _Data(columns, log)
    plot_coordinates(d, title, out, written)
    plot_errors(d, summary, title, out, written)
    plot_velocities(d, title, out, written)
    plot_torques(d, summary, title, out, written)
    plot_energy(d, model, summary, title, out, written)
    if animate_arm:
        f, _, _ = animate(d, model, title, out, scale, fps)
        written.append(f)
    return written


def main(argv=None) -> int:
    p = OneLineParser(
        prog="scripts/plot",
        description="Plot a flexarm run (the report's Bild 3.2-3.21: coordinates against the "
                    "desired ones, errors, velocities, torques, elastic energy) as PNG and SVG, "
                    "and write its summary.json/summary.txt.")
    p.add_argument("run", metavar="RUN", help="a run directory, its run.csv or a run.mcap")
    p.add_argument("--out", metavar="DIR", help="output directory (default: RUN's directory/plots)")
    p.add_argument("--animate", action="store_true",
                   help=f"also write arm.gif, the deformed arm (at most {ANIMATION_MAX_S:g} s of "
                        "animation, the whole run time-lapsed)")
    p.add_argument("--scale", type=float, metavar="S",
                   help="deflection scale of the animation (default: the largest tip deflection "
                        f"drawn as {100 * VISIBLE_DEFLECTION:g} %% of a link length)")
    p.add_argument("--fps", type=int, default=20, metavar="N",
                   help="frames per second of the animation (default 20)")
    args = p.parse_args(argv)
    if args.scale is not None and not (args.scale > 0 and math.isfinite(args.scale)):
        p.error(f"--scale must be > 0, got {args.scale}")
    if not 1 <= args.fps <= 100:
        p.error(f"--fps must be in 1..100, got {args.fps}")
    t0 = time.perf_counter()
    try:
        written = plot_run(args.run, args.out, args.animate, args.scale, args.fps)
    except (OSError, ValueError) as exc:
        print(f"plot: {exc}", file=sys.stderr)
        return 2
    for f in written:
        print(f)
    print(f"plot: {len(written)} files in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
