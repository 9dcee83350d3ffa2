"""Scenario and controller parameter files (one schema for the offline simulator and the nodes).

A scenario names the robot file, the plant's damping, the controller (law, discretization, rate,
gains file or inline gains), the joint trajectory and the initial state. Gains follow (3.49)/(3.50);
eps, beta and D_Delta are those of (3.56)/(3.57). Everything is validated here, once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .params import ParameterError, Section, find_config, load_yaml
from .robot import DEFAULT_ROBOT, N, N_ELASTIC, RobotModel, load_robot

LAW_NAMES = ("3.1", "3.2")
DISCRETIZATION_NAMES = ("direct", "sampled")
PAPER_SCENARIOS = ("paper-3.1-constant", "paper-3.1-sine", "paper-3.2-constant", "paper-3.2-sine")
DEFAULT_GAINS = "gains_paper.yaml"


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
    c = base or ControllerConfig()
    kw = {}
    if sec.has("law"):
        kw["law"] = sec.string("law", choices=set(LAW_NAMES))
    if sec.has("discretization"):
        kw["discretization"] = sec.string("discretization", choices=set(DISCRETIZATION_NAMES))
    if sec.has("rate"):
        kw["rate_hz"] = sec.number("rate", positive=True)
    for key, n in (("K_p", N), ("Lambda", N), ("eps", N_ELASTIC), ("beta", N_ELASTIC)):
        if sec.has(key):
            kw[key] = tuple(sec.vector(key, n, positive=key != "beta", nonnegative=True))
    if sec.has("D_Delta"):
        kw["D_Delta"] = tuple(sec.vector("D_Delta", N_ELASTIC, nonnegative=True))
    if sec.has("D_Delta_factor"):
        kw["D_Delta_factor"] = sec.number("D_Delta_factor", nonnegative=True)
        kw.setdefault("D_Delta", None)
    if sec.has("model_damping_factor") and sec.raw("model_damping_factor") is not None:
        kw["model_damping_factor"] = sec.number("model_damping_factor", nonnegative=True)
    cfg = replace(c, **kw)
    check_rate(cfg.rate_hz, f"{sec.source}{sec.path}.rate")
    return cfg


def check_rate(rate_hz: float, key: str = "rate") -> None:
    """Stamps are integer nanoseconds: the sample period must be a whole number of them."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ParameterError(f"{key}: must be > 0, got {rate_hz!r}")
    if abs(1e9 / rate_hz - round(1e9 / rate_hz)) > 1e-6:
        raise ParameterError(f"{key}: {rate_hz!r} Hz does not give a whole number of "
                             "nanoseconds per sample")


def load_controller(path=DEFAULT_GAINS) -> ControllerConfig:
    """Load a gains/controller file (top-level key ``controller``)."""
    p = find_config(path)
    cfg = read_controller(Section(load_yaml(p), "", f"{p.name}: ").section("controller"))
    return replace(cfg, source=str(p))


@dataclass(frozen=True)
class Scenario:
    """Everything a run needs, validated."""

    name: str
    duration: float
    robot_file: str
    plant_damping_factor: float | None       # None: the robot file's value
    max_substep: float
    controller: ControllerConfig
    trajectory: dict                          # the raw ``trajectory`` section (see trajectories)
    x0: np.ndarray = field(repr=False)        # [q(0), q'(0)]
    source: str = ""
    description: str = ""

    @property
    def base_dir(self) -> Path:
        return Path(self.source).parent if self.source else Path.cwd()

    def plant_model(self) -> RobotModel:
        return load_robot(self.robot_file, self.plant_damping_factor)

    def controller_model(self, plant_model: RobotModel | None = None) -> RobotModel:
        """The controller's model: the plant's unless ``model_damping_factor`` says otherwise."""
        pm = plant_model or self.plant_model()
        f = self.controller.model_damping_factor
        return pm if f is None or f == pm.structural_factor else pm.with_damping(f)

    def with_overrides(self, *, duration=None, rate_hz=None, discretization=None, law=None):
        """The same scenario with command-line overrides applied (validated)."""
        c = self.controller
        if rate_hz is not None:
            check_rate(rate_hz)
            c = replace(c, rate_hz=float(rate_hz))
        if discretization is not None:
            if discretization not in DISCRETIZATION_NAMES:
                raise ParameterError(f"discretization: {discretization!r} is not one of "
                                     f"{list(DISCRETIZATION_NAMES)}")
            c = replace(c, discretization=discretization)
        if law is not None:
            if law not in LAW_NAMES:
                raise ParameterError(f"law: {law!r} is not one of {list(LAW_NAMES)}")
            c = replace(c, law=law)
        s = replace(self, controller=c)
        if duration is not None:
            if not (duration > 0 and math.isfinite(duration)):
                raise ParameterError(f"duration: must be > 0, got {duration!r}")
            s = replace(s, duration=float(duration))
        return s


def load_scenario(name_or_path) -> Scenario:
    """Load a scenario by name (``paper-3.1-constant`` ...) or YAML path."""
    name = str(name_or_path)
    p = find_config(name if name.endswith((".yaml", ".yml")) else f"{name}.yaml")
    src = f"{p.name}: "
    root = Section(load_yaml(p), "", src).section("scenario")
    base = p.parent
    gains_file = root.string("gains", DEFAULT_GAINS)
    gp = find_config(gains_file, base)
    ctrl = read_controller(Section(load_yaml(gp), "", f"{gp.name}: ").section("controller"))
    ctrl = replace(read_controller(root.section("controller", {}), ctrl), source=str(gp))
    plant = root.section("plant", {})
    damping = None
    if plant.has("structural_damping_factor"):
        damping = plant.number("structural_damping_factor", nonnegative=True)
    init = root.section("initial_state", {})
    x0 = np.concatenate([init.vector("theta", 2, [0.0, 0.0], unit="angle"),
                         init.vector("delta", 4, [0.0] * 4),
                         init.vector("dtheta", 2, [0.0, 0.0]),
                         init.vector("ddelta", 4, [0.0] * 4)])
    robot_file = str(find_config(root.string("robot", DEFAULT_ROBOT), base))
    traj = root.section("trajectory")  # validated when built (flexarm_controller.trajectories)
    scen = Scenario(name=root.string("name", p.stem), duration=root.number("duration", positive=True),
                    robot_file=robot_file, plant_damping_factor=damping,
                    max_substep=plant.number("max_substep", 1e-4, positive=True),
                    controller=ctrl, trajectory=traj.data, x0=x0, source=str(p),
                    description=root.string("description", ""))
    scen.plant_model()  # validate the robot file now
    return scen


def scenario_to_dict(scen: Scenario) -> dict:
    """A complete scenario file for ``scen`` (gains inline), readable by `load_scenario`."""
    c = scen.controller
    ctrl = {"law": c.law, "discretization": c.discretization, "rate": c.rate_hz,
            "K_p": list(c.K_p), "Lambda": list(c.Lambda), "eps": list(c.eps),
            "beta": list(c.beta)}
    if c.D_Delta is not None:
        ctrl["D_Delta"] = list(c.D_Delta)
    else:
        ctrl["D_Delta_factor"] = c.D_Delta_factor
    if c.model_damping_factor is not None:
        ctrl["model_damping_factor"] = c.model_damping_factor
    plant = {"max_substep": scen.max_substep}
    if scen.plant_damping_factor is not None:
        plant["structural_damping_factor"] = scen.plant_damping_factor
    x0 = [float(v) for v in scen.x0]
    return {"scenario": {
        "name": scen.name, "description": scen.description, "duration": scen.duration,
        "robot": scen.robot_file, "gains": str(find_config(DEFAULT_GAINS)),
        "plant": plant, "controller": ctrl, "trajectory": scen.trajectory,
        "initial_state": {"theta": {"value": x0[0:2], "unit": "rad"}, "delta": x0[2:6],
                          "dtheta": x0[6:8], "ddelta": x0[8:12]}}}
