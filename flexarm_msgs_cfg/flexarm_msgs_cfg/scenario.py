"""Scenario and controller parameter files (one schema for the offline simulator and the nodes).

A scenario names the robot (a file or inline), the plant's damping, the controller (law,
discretization, rate, gains file or inline gains), the joint trajectory and the initial state.
Gains follow (3.49)/(3.50); eps, beta and D_Delta are those of (3.56)/(3.57). Everything is
validated here, once (`flexarm_msgs_cfg.params`: unknown keys, units, ranges), and a loaded
`Scenario` is self-contained: the robot parameters and the parsed trajectory (a table's samples
included) live in it, no file is read again, and `Scenario.to_dict` / `Scenario.from_dict`
round-trip it exactly (what a recording stores to rebuild the model and re-run the run).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .params import ParameterError, Section, check_number, find_config, load_yaml, plain
from .robot import (DEFAULT_MAX_SUBSTEP, DEFAULT_ROBOT, N, N_ELASTIC, RobotModel, RobotParams,
                    load_robot_params, read_robot)

LAW_NAMES = ("3.1", "3.2")
DISCRETIZATION_NAMES = ("direct", "sampled")
PAPER_SCENARIOS = ("paper-3.1-constant", "paper-3.1-sine", "paper-3.2-constant", "paper-3.2-sine")
DEFAULT_GAINS = "gains_paper.yaml"

# Ranges (SI). Stamps are int64 nanoseconds: a run longer than ~292 years does not fit.
RATE_MIN, RATE_MAX = 1.0, 1e6            # Hz; 1 MHz = a 1 us period
DURATION_MAX = 9.2e9                     # s (int64 ns)
MAX_SUBSTEP_MAX = 1e-2                   # s; the plant's RK4 substep
ANGLE_MAX = 2 * math.pi                  # rad: theta_d, offsets, amplitudes, theta(0)
OMEGA_MAX = 1e4                          # rad/s of a sine trajectory
RATE0_MAX = 100.0                        # rad/s resp. m/s of the initial velocities
DAMPING_FACTOR_MAX = 100.0               # sqrt(kg): d_jj = factor sqrt(k_jj)
CONTROLLER_KEYS = ("law", "discretization", "rate", "K_p", "Lambda", "eps", "beta", "D_Delta",
                   "D_Delta_factor", "model_damping_factor")
SCENARIO_KEYS = ("name", "description", "duration", "robot", "gains", "plant", "controller",
                 "trajectory", "initial_state")


@dataclass(frozen=True)
class ControllerConfig:
    """Law, discretization, rate and gains of the controller (Gl. 3.49, 3.50, 3.56, 3.57)."""

    law: str = "3.1"
    discretization: str = "direct"
    rate_hz: float = 10000.0
    K_p: tuple = (18.0, 18.0, 0.5, 0.5, 0.5, 0.5)
    Lambda: tuple = (1.0, 1.0, 0.1, 0.1, 0.1, 0.1)
    eps: tuple = (1e-5,) * 4
    beta: tuple = (1e-3,) * 4
    D_Delta: tuple | None = None          # explicit diag(d_ij) of D_Delta, or
    D_Delta_factor: float = 0.1           # D_Delta = factor * sqrt(k)
    model_damping_factor: float | None = None   # structural damping in the controller's model
    source: str = ""

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def D_Delta_for(self, model: RobotModel) -> np.ndarray:
        if self.D_Delta is not None:
            return np.array(self.D_Delta, float)
        return self.D_Delta_factor * np.sqrt(model.K)


def read_controller(sec: Section, base: ControllerConfig | None = None) -> ControllerConfig:
    """Read a ``controller`` section; keys not present keep the values of ``base``."""
    sec.allow(*CONTROLLER_KEYS)
    c = base or ControllerConfig()
    kw = {}
    if sec.has("law"):
        kw["law"] = sec.string("law", choices=set(LAW_NAMES))
    if sec.has("discretization"):
        kw["discretization"] = sec.string("discretization", choices=set(DISCRETIZATION_NAMES))
    if sec.has("rate"):
        kw["rate_hz"] = sec.number("rate", dim="frequency", min=RATE_MIN, max=RATE_MAX)
        check_rate(kw["rate_hz"], sec._key("rate"))
    for key, n, dim in (("K_p", N, None), ("Lambda", N, "inverse_time"),
                        ("eps", N_ELASTIC, "squared_velocity"),
                        ("beta", N_ELASTIC, "inverse_time")):
        if sec.has(key):
            kw[key] = tuple(sec.vector(key, n, dim=dim, positive=key != "beta",
                                       nonnegative=True))
    if sec.has("D_Delta") and sec.raw("D_Delta") is not None:
        kw["D_Delta"] = tuple(sec.vector("D_Delta", N_ELASTIC, dim="elastic_damping",
                                         nonnegative=True))
    if sec.has("D_Delta_factor"):
        kw["D_Delta_factor"] = sec.number("D_Delta_factor", dim="damping_factor",
                                          nonnegative=True, max=DAMPING_FACTOR_MAX)
        kw.setdefault("D_Delta", None)
    if sec.has("model_damping_factor") and sec.raw("model_damping_factor") is not None:
        kw["model_damping_factor"] = sec.number("model_damping_factor", dim="damping_factor",
                                                nonnegative=True, max=DAMPING_FACTOR_MAX)
    return replace(c, **kw)


def check_rate(rate_hz: float, key: str = "rate") -> None:
    """A control rate in [RATE_MIN, RATE_MAX] Hz whose period is a whole number of ns (stamps
    are integer nanoseconds)."""
    check_number(key, rate_hz, min=RATE_MIN, max=RATE_MAX, si="Hz")
    if abs(1e9 / rate_hz - round(1e9 / rate_hz)) > 1e-6:
        raise ParameterError(f"{key}: {rate_hz!r} Hz does not give a whole number of "
                             "nanoseconds per sample")


def check_duration(duration: float, key: str = "duration") -> float:
    """A simulated time > 0 whose end fits an int64 nanosecond stamp."""
    return check_number(key, duration, positive=True, max=DURATION_MAX, si="s")


def load_controller(path=DEFAULT_GAINS) -> ControllerConfig:
    """Load a gains/controller file (top-level key ``controller``)."""
    p = find_config(path)
    cfg = read_controller(Section(load_yaml(p), "", p.name).allow("controller")
                          .section("controller"))
    return replace(cfg, source=str(p))


# ---------------------------------------------------------------------------- trajectories
@dataclass(frozen=True, eq=False)
class TrajectorySpec:
    """A parsed ``trajectory`` section in SI units (flexarm_controller.trajectories builds the
    evaluator from it): constant (3.51) ``theta_d``; sine (3.53) ``offset``, ``amplitude``,
    ``omega``, ``phase``; table: samples ``t`` (s), ``theta`` (rad, (n, 2)) and, when the table
    has them, ``dtheta`` (rad/s) and ``ddtheta`` (rad/s^2)."""

    kind: str
    theta_d: tuple = ()
    offset: tuple = ()
    amplitude: tuple = ()
    omega: tuple = ()
    phase: tuple = ()
    t: np.ndarray | None = field(default=None, repr=False)
    theta: np.ndarray | None = field(default=None, repr=False)
    dtheta: np.ndarray | None = field(default=None, repr=False)
    ddtheta: np.ndarray | None = field(default=None, repr=False)
    source: str = ""        # the table's CSV file, if any (informational; never re-read)

    def to_dict(self) -> dict:
        """A ``trajectory`` section readable by `read_trajectory` (radians; a table inline as
        ``data`` rows), exact to the bit."""
        rad = lambda v: {"value": [float(x) for x in v], "unit": "rad"}   # noqa: E731
        if self.kind == "constant":
            return {"kind": "constant", "theta_d": rad(self.theta_d)}
        if self.kind == "sine":
            return {"kind": "sine", "offset": rad(self.offset), "amplitude": rad(self.amplitude),
                    "omega": {"value": [float(x) for x in self.omega], "unit": "rad/s"},
                    "phase": rad(self.phase)}
        cols = [self.t[:, None], self.theta]
        cols += [a for a in (self.dtheta, self.ddtheta) if a is not None]
        data = np.hstack(cols)
        return {"kind": "table", "unit": "rad", "data": [[float(x) for x in row] for row in data]}


def read_trajectory(sec: Section, base: Path | None = None) -> TrajectorySpec:
    """Validate a ``trajectory`` section: constant / sine with angle units, or a table (a CSV
    ``file`` relative to ``base``, or inline ``data`` rows) with columns t, theta_d1, theta_d2
    [, dtheta_d1, dtheta_d2 [, ddtheta_d1, ddtheta_d2]] in ``unit`` (deg or rad; rates per s)."""
    kind = sec.string("kind", choices={"constant", "sine", "table"})
    ang = dict(dim="angle", min=-ANGLE_MAX, max=ANGLE_MAX)
    if kind == "constant":
        sec.allow("kind", "theta_d")
        return TrajectorySpec("constant", theta_d=tuple(sec.vector("theta_d", 2, **ang)))
    if kind == "sine":
        sec.allow("kind", "offset", "amplitude", "omega", "phase")
        return TrajectorySpec(
            "sine", offset=tuple(sec.vector("offset", 2, **ang)),
            amplitude=tuple(sec.vector("amplitude", 2, **ang)),
            omega=tuple(sec.vector("omega", 2, dim="angular_rate", nonnegative=True,
                                   max=OMEGA_MAX)),
            phase=tuple(sec.vector("phase", 2, [0.0, 0.0], **ang)))
    sec.allow("kind", "file", "data", "unit")
    if not sec.has("unit"):
        raise sec.error("unit", "missing key: the unit of the table's angles (deg or rad; "
                        "its rates are per second)")
    unit = sec.string("unit", choices={"rad", "deg"})
    scale = math.pi / 180 if unit == "deg" else 1.0
    if sec.has("file") == sec.has("data"):
        raise sec.error("file", "a table trajectory needs exactly one of `file` (a CSV) or "
                        "`data` (rows)")
    if sec.has("file"):
        fname = Path(sec.string("file"))
        if not fname.is_absolute() and base is not None:
            fname = base / fname
        where, source = f"{sec._key('file')}: {str(fname)!r}", str(fname)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")      # "input contained no data": refused below
                data = np.loadtxt(fname, delimiter=",", comments="#", ndmin=2)
        except (OSError, ValueError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            raise ParameterError(f"{where}: cannot read table: {' '.join(why.split())}") from None
        first = 1
    else:
        rows = sec.raw("data")
        where, source, first = sec._key("data"), "", 0
        if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
            raise ParameterError(f"{where}: expected a list of rows, got {plain(rows)!r}")
        if any(isinstance(x, bool) or not isinstance(x, (int, float)) for r in rows for x in r):
            bad = next(x for r in rows for x in r
                       if isinstance(x, bool) or not isinstance(x, (int, float)))
            raise ParameterError(f"{where}: expected numbers, got {bad!r}")
        if len({len(r) for r in rows}) > 1:
            raise ParameterError(f"{where}: rows of different lengths")
        data = np.array(rows, float).reshape(len(rows), -1 if rows else 0)
    if data.ndim != 2 or data.shape[1] not in (3, 5, 7):
        raise ParameterError(f"{where}: has {data.shape[1] if data.ndim == 2 else 0} columns, "
                             "expected 3 (t, theta_d1, theta_d2), 5 (+ rates) or 7 (+ "
                             "accelerations)")
    if data.shape[0] < 2:
        raise ParameterError(f"{where}: needs at least 2 rows, got {data.shape[0]}")
    names = ("t", "theta_d1", "theta_d2", "dtheta_d1", "dtheta_d2", "ddtheta_d1", "ddtheta_d2")
    bad = np.argwhere(~np.isfinite(data))
    if bad.size:
        r, c = bad[0]
        raise ParameterError(f"{where}: row {r + first}, column {names[c]}: must be finite, got "
                             f"{float(data[r, c])!r}")
    dt = np.diff(data[:, 0])
    if not np.all(dt > 0):
        r = int(np.argmax(~(dt > 0))) + 1
        raise ParameterError(f"{where}: row {r + first}, column t: times must increase strictly, "
                             f"got {float(data[r, 0])!r} after {float(data[r - 1, 0])!r}")
    if data[0, 0] < 0:
        raise ParameterError(f"{where}: row {first}, column t: must be >= 0, got "
                             f"{float(data[0, 0])!r}")
    cols = data[:, 1:] * scale
    for a in (data, cols):
        a.setflags(write=False)
    return TrajectorySpec("table", t=data[:, 0], theta=cols[:, 0:2],
                          dtheta=cols[:, 2:4] if data.shape[1] >= 5 else None,
                          ddtheta=cols[:, 4:6] if data.shape[1] >= 7 else None, source=source)


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything a run needs, validated and self-contained (no file is read after loading)."""

    name: str
    duration: float
    robot: RobotParams                        # the robot file as read (SI)
    plant_damping_factor: float | None       # None: the robot file's value
    max_substep: float
    controller: ControllerConfig
    trajectory: TrajectorySpec
    x0: np.ndarray = field(repr=False)        # [q(0), q'(0)]
    source: str = ""                          # where it was read from (informational)
    description: str = ""

    @property
    def robot_file(self) -> str:
        """The robot file it was read from (informational: the parameters are in `robot`)."""
        return self.robot.source

    def plant_model(self) -> RobotModel:
        """The plant's model (derived once per scenario object, from `robot`)."""
        cached = self.__dict__.get("_plant_model")
        if cached is None:
            cached = self.robot.model(self.plant_damping_factor)
            self.__dict__["_plant_model"] = cached    # a cache, not state: frozen stays true
        return cached

    def controller_model(self, plant_model: RobotModel | None = None) -> RobotModel:
        """The controller's model: the plant's unless ``model_damping_factor`` says otherwise."""
        pm = plant_model or self.plant_model()
        f = self.controller.model_damping_factor
        return pm if f is None or f == pm.structural_factor else pm.with_damping(f)

    def with_overrides(self, *, duration=None, rate_hz=None, discretization=None, law=None,
                       prefix: str = ""):
        """The same scenario with command-line overrides applied (validated; ``prefix`` is put
        before the names in errors, e.g. "--")."""
        check_overrides(duration=duration, rate_hz=rate_hz, discretization=discretization,
                        law=law, prefix=prefix)
        c = self.controller
        if rate_hz is not None:
            c = replace(c, rate_hz=float(rate_hz))
        if discretization is not None:
            c = replace(c, discretization=discretization)
        if law is not None:
            c = replace(c, law=law)
        s = replace(self, controller=c)
        if duration is not None:
            s = replace(s, duration=check_duration(duration, f"{prefix}duration"))
        return s

    # ---- serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The complete scenario as a plain dict (a scenario file: robot, gains and a table
        trajectory inline, SI units), readable by `from_dict` / `load_scenario`; floats are
        kept exactly, so a run of the re-loaded scenario is bit-identical."""
        c = self.controller
        ctrl = {"law": c.law, "discretization": c.discretization,
                "rate": {"value": float(c.rate_hz), "unit": "Hz"},
                "K_p": [float(v) for v in c.K_p], "Lambda": [float(v) for v in c.Lambda],
                "eps": [float(v) for v in c.eps], "beta": [float(v) for v in c.beta]}
        if c.D_Delta is not None:
            ctrl["D_Delta"] = [float(v) for v in c.D_Delta]
        else:
            ctrl["D_Delta_factor"] = float(c.D_Delta_factor)
        if c.model_damping_factor is not None:
            ctrl["model_damping_factor"] = float(c.model_damping_factor)
        plant = {"max_substep": {"value": float(self.max_substep), "unit": "s"}}
        if self.plant_damping_factor is not None:
            plant["structural_damping_factor"] = float(self.plant_damping_factor)
        x0 = [float(v) for v in self.x0]
        return {"scenario": {
            "name": self.name, "description": self.description,
            "duration": {"value": float(self.duration), "unit": "s"},
            "robot": self.robot.to_dict(), "gains": None,
            "plant": plant, "controller": ctrl, "trajectory": self.trajectory.to_dict(),
            "initial_state": {"theta": {"value": x0[0:2], "unit": "rad"},
                              "delta": {"value": x0[2:6], "unit": "m"},
                              "dtheta": {"value": x0[6:8], "unit": "rad/s"},
                              "ddelta": {"value": x0[8:12], "unit": "m/s"}}}}

    @classmethod
    def from_dict(cls, data: dict, source: str = "", base: Path | None = None) -> "Scenario":
        """Validate a scenario mapping (``{"scenario": {...}}``, as in a file or from `to_dict`);
        ``source`` names it in errors, ``base`` resolves relative file names (robot, gains,
        table)."""
        label = Path(source).name if source else "scenario"
        root = Section(data, "", label).allow("scenario").section("scenario")
        root.allow(*SCENARIO_KEYS)
        # gains: a file (default the report's), or null for inline gains only
        gains_file = root.raw("gains", DEFAULT_GAINS)
        if gains_file is None:
            ctrl = ControllerConfig()
        else:
            gp = find_config(root.string("gains"), base) if root.has("gains") else \
                find_config(DEFAULT_GAINS)
            ctrl = replace(read_controller(Section(load_yaml(gp), "", gp.name).allow("controller")
                                           .section("controller")), source=str(gp))
        ctrl = read_controller(root.section("controller", {}), ctrl)
        plant = root.section("plant", {}).allow("structural_damping_factor", "max_substep")
        damping = None
        if plant.has("structural_damping_factor"):
            damping = plant.number("structural_damping_factor", dim="damping_factor",
                                   nonnegative=True, max=DAMPING_FACTOR_MAX)
        init = root.section("initial_state", {}).allow("theta", "delta", "dtheta", "ddelta")
        theta0 = init.vector("theta", 2, [0.0, 0.0], dim="angle", min=-ANGLE_MAX, max=ANGLE_MAX)
        dtheta0 = init.vector("dtheta", 2, [0.0, 0.0], dim="angular_rate", min=-RATE0_MAX,
                              max=RATE0_MAX)
        duration = root.number("duration", dim="time", positive=True, max=DURATION_MAX)
        traj = read_trajectory(root.section("trajectory"), base)
        # the robot after the scenario's own keys: its checks are physics (H(q) > 0, numpy), and
        # the first-use check without numpy (flexarm_tools/precheck.py) judges what comes before
        if isinstance(root.raw("robot", None), dict):
            robot = read_robot(root.section("robot"), f"{source or label} (inline)")
        else:
            rp = find_config(root.string("robot", DEFAULT_ROBOT), base)
            robot = load_robot_params(rp)
        b = robot.delta_bound
        x0 = np.concatenate([
            theta0,
            # at |delta| >= delta_bound the supervisor would stop at t = 0
            init.vector("delta", 4, [0.0] * 4, dim="length", min=-b, max=b),
            dtheta0,
            init.vector("ddelta", 4, [0.0] * 4, dim="velocity", min=-RATE0_MAX, max=RATE0_MAX)])
        return cls(name=root.string("name", Path(source).stem if source else "scenario"),
                   duration=duration,
                   robot=robot, plant_damping_factor=damping,
                   max_substep=plant.number("max_substep", DEFAULT_MAX_SUBSTEP, dim="time",
                                            positive=True, max=MAX_SUBSTEP_MAX),
                   controller=ctrl, trajectory=traj, x0=x0, source=source,
                   description=root.string("description", ""))


def check_overrides(*, duration=None, rate_hz=None, discretization=None, law=None,
                    prefix: str = "") -> None:
    """`Scenario.with_overrides`'s checks on their own, before any file is read (so that the
    first-use check, which has no numpy for the robot's checks, judges them too)."""
    if rate_hz is not None:
        check_rate(rate_hz, f"{prefix}rate")
    if discretization is not None and discretization not in DISCRETIZATION_NAMES:
        raise ParameterError(f"{prefix}discretization: {discretization!r} is not one of "
                             f"{list(DISCRETIZATION_NAMES)}")
    if law is not None and law not in LAW_NAMES:
        raise ParameterError(f"{prefix}law: {law!r} is not one of {list(LAW_NAMES)}")
    if duration is not None:
        check_duration(duration, f"{prefix}duration")


def load_scenario(name_or_path) -> Scenario:
    """Load a scenario by name (``paper-3.1-constant`` ...) or YAML path."""
    name = str(name_or_path)
    if Path(name).is_dir():
        raise ParameterError(f"{name}: is a directory, not a scenario file")
    p = find_config(name if name.endswith((".yaml", ".yml")) else f"{name}.yaml")
    return Scenario.from_dict(load_yaml(p), str(p), p.parent)


def scenario_to_dict(scen: Scenario) -> dict:
    """`Scenario.to_dict` (kept for the callers of the earlier name)."""
    return scen.to_dict()
