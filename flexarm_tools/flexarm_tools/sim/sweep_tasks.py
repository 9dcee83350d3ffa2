"""One task of a sweep: a run of the offline simulator and the figures that judge it.

This module is what Dask workers import (worker functions must live in an importable module):
`run_task(spec)` takes a plain dictionary (picklable, sent to any worker of any machine) and
returns a plain dictionary of results. It imports the core and the simulator, never ROS.

A task spec:
    id          int, unique in the sweep (the key of --resume)
    scenario    name or path of the base scenario (resolved by the worker, as scripts/simulate)
    overrides   dict: duration, rate_hz, discretization, law (Scenario.with_overrides)
    params      dict NAME -> value of `PARAMS` (gains, eps, beta, D_Delta)
    mismatch    dict ROBOT_ENTRY -> factor: the controller's model only (the plant keeps the
                robot file's values), e.g. {"M1": 1.1} is a controller that believes link 1 is
                10 % heavier than it is
    latency     dict of the offline command path (delay_periods, command, ...) or None

Stability verdict (``diverged``): the run stopped (the plant's H(q) lost positive definiteness,
a non-finite state, the controller's model failed) or the largest joint tracking error over the
last second exceeds DIVERGED_THETA_ERR. The report's runs stay below 1e-2 rad after 1 s. Why a
run stopped is its ``stop_reason``; ``error`` is left to the sweep for a task that gave no result
at all.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from flexarm_msgs_cfg import robot as robot_mod
from flexarm_msgs_cfg.params import ParameterError

DIVERGED_THETA_ERR = 0.05        # rad over the last second: lost tracking (about 3 degrees)

PARAMS = {
    "eps": "eps_ij of (3.56), all four",
    "beta": "beta_ij of (3.56), all four",
    "D_Delta_factor": "D_Delta = factor * sqrt(k) (3.57)",
    "K_p_theta": "K_p of the joints (3.49)",
    "K_p_delta": "K_p of the elastic coordinates (3.49)",
    "Lambda_theta": "Lambda of the joints (3.50)",
    "Lambda_delta": "Lambda of the elastic coordinates (3.50)",
    "rate": "control rate in Hz (the plant integrates at the same rate)",
}

# Entries of the robot file a draw may perturb in the controller's model: NAME -> (section, key,
# index). Link fields carry the link number (M1, Jo2), mode fields link and mode (f_mode12 is
# f_12, phi_e21 is phi_21(l_2)); the payload Mp, Jp and gravity as they are.
_LINK_SCALARS = ("rho", "l", "d", "M", "Mh", "Jo", "Jh")
_LINK_MODES = ("phi_e", "dphi_e", "v", "w", "f_mode")
ROBOT_ENTRIES = {}
for _i in (1, 2):
    for _k in _LINK_SCALARS:
        ROBOT_ENTRIES[f"{_k}{_i}"] = (f"link{_i}", _k, None)
    for _k in _LINK_MODES:
        for _j in (1, 2):
            ROBOT_ENTRIES[f"{_k}{_i}{_j}"] = (f"link{_i}", _k, _j - 1)
ROBOT_ENTRIES.update(Mp=("payload", "Mp", None), Jp=("payload", "Jp", None),
                     gravity=("robot", "gravity", None))
# A link's density scales everything that integrates it (rho, M = rho l, Jo, v_ij, w_ij) at
# once: a consistent heavier or lighter link. Scaling M1 alone leaves v, w, Jo as they were, a
# model no real link has (-5 % on M1 alone already makes the controller's H(q) indefinite at
# rest: H's smallest eigenvalue is ~1e-3).
DENSITY_FIELDS = ("rho", "M", "Jo", "v", "w")
for _i in (1, 2):
    ROBOT_ENTRIES[f"link{_i}_density"] = (f"link{_i}", DENSITY_FIELDS, None)
# groups a user can name at once
ROBOT_GROUPS = {
    "masses": ("link1_density", "link2_density", "Mh1", "Mh2", "Mp"),
    "inertias": ("Jo1", "Jo2", "Jh1", "Jh2", "Jp"),
    "stiffness": tuple(f"f_mode{i}{j}" for i in (1, 2) for j in (1, 2)),
    "modes": tuple(f"{k}{i}{j}" for k in ("phi_e", "dphi_e", "v", "w")
                   for i in (1, 2) for j in (1, 2)),
}


def perturbed_model(model, factors: dict):
    """The robot model with entries scaled by ``factors`` (NAME -> factor), constants derived
    anew (the same derivation as the robot file's)."""
    links = {"link1": model.link1, "link2": model.link2}
    pay = {"Mp": model.Mp, "Jp": model.Jp}
    gravity = model.gravity
    for name, f in factors.items():
        if name not in ROBOT_ENTRIES:
            raise ParameterError(f"mismatch: {name!r} is not a robot entry (one of "
                                 f"{sorted(ROBOT_ENTRIES)} or a group {sorted(ROBOT_GROUPS)})")
        sec, key, idx = ROBOT_ENTRIES[name]
        if sec == "payload":
            pay[key] *= f
        elif sec == "robot":
            gravity *= f
        else:
            for k in (key if isinstance(key, tuple) else (key,)):
                lp = links[sec]
                val = getattr(lp, k)
                if isinstance(val, tuple):
                    val = tuple(v * f if idx is None or j == idx else v
                                for j, v in enumerate(val))
                else:
                    val = val * f
                links[sec] = replace(lp, **{k: val})
    return robot_mod._build(model.name + "+mismatch", model.source, gravity, links["link1"],
                            links["link2"], pay["Mp"], pay["Jp"], model.structural_factor,
                            model.delta_bound)


def apply_param(scen, name: str, value: float):
    """The scenario with one swept parameter set."""
    c = scen.controller
    if name in ("eps", "beta"):
        c = replace(c, **{name: (float(value),) * 4})
    elif name == "D_Delta_factor":
        c = replace(c, D_Delta=None, D_Delta_factor=float(value))
    elif name == "rate":
        return scen.with_overrides(rate_hz=float(value))
    elif name in PARAMS:
        key, part = name.rsplit("_", 1)
        vec = list(getattr(c, key))
        for i in ((0, 1) if part == "theta" else (2, 3, 4, 5)):
            vec[i] = float(value)
        c = replace(c, **{key: tuple(vec)})
    else:
        raise ParameterError(f"--param: {name!r} is not one of {sorted(PARAMS)}")
    return replace(scen, controller=c)


def decay(t: np.ndarray, E: np.ndarray, t0: float = 5.0, width: float = 5.0):
    """(window starts, window means, sigma): exponential decay rate sigma (1/s) of the mean
    oscillation energy over windows of ``width`` from ``t0`` on (least squares on ln E)."""
    from .summary import window_mean
    ends = np.arange(t0, t[-1] - width + 1e-9, width) if len(t) else np.array([])
    means = np.array([window_mean(t, E, a, a + width) for a in ends])
    ok = means > 0
    sigma = float("nan")
    if ok.sum() >= 2:
        sigma = -float(np.polyfit(ends[ok] + width / 2, np.log(means[ok]), 1)[0])
    return ends, means, sigma


def command_path(latency: dict, seed: int = 0):
    """The offline command path (sim/command_path.py) of a task's ``latency`` entries:
    command (effort | feedback), delay_periods, late_fraction (late by 1-10 periods, as in the
    real-time issue's figures), controller_rate (Hz)."""
    from .command_path import CommandPath
    from .latency import LatencyModel
    lat = LatencyModel(delay_periods=float(latency.get("delay_periods", 0.0)),
                       jitter_periods=float(latency.get("jitter_periods", 0.0)),
                       late_fraction=float(latency.get("late_fraction", 0.0)), seed=int(seed))
    rate = latency.get("controller_rate")
    return CommandPath(command=str(latency.get("command", "effort")), latency=lat,
                       controller_rate_hz=float(rate) if rate else None)


def run_command_path(*args, **kw):
    from .command_path import run_command_path as run
    return run(*args, **kw)


def build_scenario(spec: dict):
    from flexarm_msgs_cfg.scenario import load_scenario
    scen = load_scenario(spec["scenario"]).with_overrides(**spec.get("overrides", {}))
    for name, value in spec.get("params", {}).items():
        scen = apply_param(scen, name, value)
    return scen


def run_task(spec: dict) -> dict:
    """Run one combination; returns the spec's id, its parameters and the figures."""
    from .simulation import COLUMNS, simulate
    from .summary import oscillation_energy, window_mean
    t_wall = time.perf_counter()
    scen = build_scenario(spec)
    plant_model = scen.plant_model()
    ctrl_model = None
    if spec.get("mismatch"):
        ctrl_model = perturbed_model(scen.controller_model(plant_model), spec["mismatch"])
    # a model that is no model: H(q) of the controller's model indefinite where the run starts
    lam0 = float(np.linalg.eigvalsh((ctrl_model or scen.controller_model(plant_model))
                                    .H(np.asarray(scen.x0[:6], float))).min())
    every = max(1, int(round(scen.controller.rate_hz / 1000)))
    latency = spec.get("latency")
    if latency:
        res = run_command_path(scen, command_path(latency, spec.get("seed", 0)), log_every=every,
                               controller_model=ctrl_model)
    else:
        res = simulate(scen, log_every=every, controller_model=ctrl_model)
    log = res.log
    out = {"id": spec["id"], "draw": spec.get("draw", 0),
           **{f"param_{k}": v for k, v in spec.get("params", {}).items()},
           **{f"mismatch_{k}": v for k, v in spec.get("mismatch", {}).items()},
           **{f"latency_{k}": v for k, v in (latency or {}).items()}}
    col = {c: i for i, c in enumerate(COLUMNS)}
    t = log[:, 0] if len(log) else np.zeros(0)
    err = np.abs(log[:, [col["theta1"], col["theta2"]]] - log[:, [col["theta_d1"],
                                                                   col["theta_d2"]]]) \
        if len(log) else np.zeros((0, 2))
    finite = bool(len(log)) and bool(np.all(np.isfinite(log[:, 1:21])))
    t_end = float(t[-1]) if len(t) else 0.0
    last_s = t >= t_end - 1.0
    half = t >= t_end / 2
    theta_err_last_s = float(err[last_s].max()) if last_s.any() and finite else float("inf")
    theta_err_rms = (float(np.sqrt(np.mean(err[half] ** 2))) if half.any() and finite
                     else float("inf"))
    sigma = float("nan")
    e_first = e_last = float("nan")
    if finite and len(log):
        E = oscillation_energy(log, COLUMNS, plant_model)
        if t_end >= 15.0:
            _, _, sigma = decay(t, E)
            e_first, e_last = window_mean(t, E, 5, 10), window_mean(t, E, t_end - 5, t_end)
        if spec.get("draw", 0) == 0:     # the decay plot's curve, about 10 points per second
            k = max(1, int(round(0.1 / max(t[1] - t[0], 1e-9)))) if len(t) > 1 else 1
            out["_curve"] = (t[::k].tolist(), E[::k].tolist())
    stopped = bool(res.error) or t_end < scen.duration - 1.5 / scen.controller.rate_hz
    out.update(
        diverged=bool(stopped or not finite or theta_err_last_s > DIVERGED_THETA_ERR),
        model_invalid=bool(lam0 <= 0), lambda_min_H0_controller=lam0,
        stopped=bool(stopped), stop_reason=res.error or "", t_end=t_end,
        theta_err_max_last_s=theta_err_last_s, theta_err_rms_last_half=theta_err_rms,
        decay_rate_per_s=sigma,
        half_life_s=math.log(2) / sigma if sigma > 0 else float("inf"),
        energy_5_10s=e_first, energy_last_5s=e_last,
        peak_tau1=float(np.nanmax(np.abs(log[:, col["tau1"]]))) if len(log) else float("nan"),
        peak_tau2=float(np.nanmax(np.abs(log[:, col["tau2"]]))) if len(log) else float("nan"),
        wall_s=time.perf_counter() - t_wall)
    return out


def noop_task(spec: dict) -> dict:
    """A task that does nothing (measures the engine's own cost per task)."""
    return {"id": spec["id"]}


def warm_up() -> bool:
    """Import and load the compiled kernels in this process (a worker's first task would pay
    for it otherwise): a 10 ms run."""
    run_task({"id": -1, "scenario": "paper-3.2-constant",
              "overrides": {"duration": 0.01, "rate_hz": 1000.0, "discretization": "sampled"}})
    return True
