"""Offline simulation: plant and controller in one process, zero-order-hold torque.

The fast path of the one loop (docs/architecture.md, "One loop"). The loop in Python is
`command_path.run_command_path`: per tick `SimulatedDriver` (the plant node's driver: sample,
`DriverTick`, `Plant.step`) under `tick.run_ticks`, the controller's answer in between. With
no delay, one rate, plain effort and the true state that loop is: sample k, ``tau =
Controller.update(t_k, x_k)`` applied at once, log row, ``x_k+1 = Plant.step(x_k, tau, h)``.
`_loop` is that loop compiled: per sample `traj_eval`, `law.controller_step` and
`kernels.plant_step`, the compiled functions `Controller.update` and `Plant.step` are thin
wrappers of (no Python per sample; no latency, hold or ramp to model). It is held to the Python
loop bit for bit (tests/unit/test_simulation.py, tests/unit/test_latency.py), and lock-step ROS
runs to it (tests/unit/test_tick.py, tests/ros/test_ros_equivalence.py). A scenario's
trajectory is always compiled (constant, sine, table), so there is no Python twin here.

Time is kept in integer nanoseconds (t_k = k * period_ns), the way ROS stamps carry it, and
converted with ``t_ns * 1e-9`` on both sides.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np
from flexarm_msgs_cfg.jit import njit

from flexarm_controller.controller import Controller
from flexarm_controller.law import controller_step
from flexarm_controller.trajectories import trajectory_from_spec, traj_eval
from flexarm_msgs_cfg.kernels import N, OK, plant_step, status_text
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.scenario import Scenario
from flexarm_plant.plant import Plant, substeps_for

CSV_COLUMNS = ("t theta1 theta2 delta11 delta12 delta21 delta22 dtheta1 dtheta2 ddelta11 ddelta12 "
               "ddelta21 ddelta22 theta_d1 theta_d2 delta_d11 delta_d12 delta_d21 delta_d22 "
               "tau1 tau2").split()
# extra columns after the required ones: the desired rates (for /flexarm/desired_state)
EXTRA_COLUMNS = "dtheta_d1 dtheta_d2 ddelta_d11 ddelta_d12 ddelta_d21 ddelta_d22".split()
COLUMNS = tuple(CSV_COLUMNS + EXTRA_COLUMNS)
NCOL = len(COLUMNS)
COL = {name: i for i, name in enumerate(COLUMNS)}


def period_ns(rate_hz: float) -> int:
    return int(round(1e9 / rate_hz))


@dataclass
class RunResult:
    scenario: Scenario
    log: np.ndarray             # (rows, NCOL)
    wall_time: float
    steps: int
    error: str = ""             # a stop of the plant or controller, if any

    @property
    def columns(self):
        return COLUMNS


def build(scenario: Scenario, controller_model=None):
    """Plant and controller of a scenario (validated), with the trajectory. ``controller_model``
    (default: the scenario's) is the model the controller believes in (model-mismatch sweeps)."""
    pm = scenario.plant_model()
    plant = Plant(pm, scenario.max_substep)
    traj = trajectory_from_spec(scenario.trajectory)
    ctrl = Controller(controller_model or scenario.controller_model(pm), scenario.controller, traj)
    return plant, ctrl


@njit
def _row(log, r, t, x, out):
    """One log row in COLUMNS order: t, x, q_d (theta_d, delta_d), tau, q_d' (theta_d', delta_d')."""
    log[r, 0] = t
    for i in range(2 * N):
        log[r, 1 + i] = x[i]
    for i in range(N):
        log[r, 13 + i] = out.q_d[i]
        log[r, 21 + i] = out.q_dot_d[i]
    log[r, 19], log[r, 20] = out.tau[0], out.tau[1]


CHUNK_ROWS = 1 << 14        # rows per chunk handed to a sink (3.5 MB of 27 columns)
ROW_BYTES = NCOL * 8


def sample_count(scenario: Scenario) -> int:
    """Samples at t = 0, h, ..., duration; ParameterError where the integer-ns clock cannot hold
    them (a period under 1 ns, or stamps beyond int64)."""
    rate, duration = scenario.controller.rate_hz, scenario.duration
    if not (math.isfinite(rate) and rate > 0 and math.isfinite(duration) and duration >= 0):
        raise ParameterError(f"{scenario.name}: rate {rate!r} Hz and duration {duration!r} s "
                             "must be finite and positive")
    dt_ns = period_ns(rate)
    if dt_ns < 1:
        raise ParameterError(f"{scenario.name}: rate {rate:g} Hz is a period under 1 ns "
                             "(time is kept in integer ns)")
    steps = duration * 1e9 / dt_ns
    if not steps * dt_ns <= 2 ** 62:
        raise ParameterError(f"{scenario.name}: duration {duration:g} s does not fit the "
                             "integer-ns clock (at most 146 years)")
    return round(steps) + 1


def memory_available() -> int:
    """Bytes of memory available now (Linux MemAvailable; 4 GiB where unknown)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 4 << 30


def check_in_memory(scenario: Scenario, rows: int, what: str = "the log") -> None:
    """Refuse (ParameterError) a log that would take more than half the available memory."""
    need = rows * ROW_BYTES
    if need > memory_available() // 2:
        raise ParameterError(
            f"{scenario.name}: {what} of {rows:,} rows ({scenario.duration:g} s at "
            f"{scenario.controller.rate_hz:g} Hz) would need {need / 1e9:.3g} GB in memory "
            f"({memory_available() / 1e9:.3g} GB available); shorten --duration or thin "
            "with --log-rate")


def simulate(scenario: Scenario, log_every: int = 1, progress: bool = False,
             controller_model=None, path=None, sink=None) -> RunResult:
    """Run a scenario offline; one log row per ``log_every`` control samples (``controller_model``:
    see `build`). ``path`` (a command_path.CommandPath: latency, multi-rate, feedback command)
    other than the plain one runs the general loop of command_path instead of the compiled one.

    Without ``sink`` the rows are kept in memory (RunResult.log; refused with a ParameterError
    when they would not fit). With ``sink``, a callable, the rows are handed to it in chunks of
    at most CHUNK_ROWS as the run goes (the buffer is reused: copy what you keep), memory stays
    bounded whatever the duration, and RunResult.log is empty."""
    if path is not None and not path.plain:
        from .command_path import run_command_path
        return run_command_path(scenario, path, log_every=log_every, progress=progress,
                                controller_model=controller_model)
    plant, ctrl = build(scenario, controller_model)
    dt_ns = period_ns(scenario.controller.rate_hz)
    nsteps = sample_count(scenario)
    nrows = (nsteps - 1) // log_every + 1
    if sink is None:
        check_in_memory(scenario, nrows)
        log = np.full((nrows, NCOL), np.nan)
        # chunks only to print progress between them
        chunk = max(log_every, (nsteps // 20) // log_every * log_every) if progress else nsteps
    else:
        log = np.full((min(CHUNK_ROWS, nrows), NCOL), np.nan)
        chunk = len(log) * log_every
    # a chunk is a multiple of log_every samples, so chunk starts are logged samples
    ctrl.reset()
    x = np.array(scenario.x0, dtype=float)
    nsub = substeps_for(dt_ns * 1e-9, plant.max_substep)
    t0 = time.perf_counter()
    error, done, last = "", 0, 0
    while done < nsteps and not error:
        n = min(chunk, nsteps - done)
        buf = log[done // log_every:] if sink is None else log
        status, who, j = _loop(plant.model.kernel, nsub, ctrl.model.kernel, ctrl.gains,
                               ctrl.state, ctrl.trajectory.spec, x, done, n, dt_ns, log_every,
                               buf, plant.work, ctrl.work, ctrl.out)
        if status != OK:
            error = _error_text(status, who, done + j, dt_ns, x)
        done += n
        if sink is not None:
            rows = buf[~np.isnan(buf[:, 0])]
            if len(rows):
                sink(rows)
            buf[:] = np.nan
        if progress and (done - last >= nsteps // 20 or done >= nsteps):
            last = done
            _progress(done, nsteps, t0, dt_ns)
    wall = time.perf_counter() - t0
    if sink is not None:
        log = log[:0]
    return RunResult(scenario, log[~np.isnan(log[:, 0])], wall, nsteps, error)


PLANT, CONTROLLER = 1, 2     # who stopped a run (`_loop`)


@njit
def _loop(plant_model, nsub, ctrl_model, gains, state, spec, x, k0, nsteps, dt_ns, log_every,
          log, plant_work, ctrl_work, out):
    """The compiled offline loop over samples k0 ... k0 + nsteps - 1 (``x`` and the controller
    state advanced in place): per sample what `Controller.update` and `Plant.step` do, in the
    order of the Python loop with no latency (`command_path.run_command_path`). Returns
    (status, who, samples done): a kernels.Status code, PLANT or CONTROLLER."""
    xn = np.empty(2 * N)
    traj = np.empty(6)
    dt = dt_ns * 1e-9
    r = 0
    for j in range(nsteps):
        k = k0 + j
        t = (k * dt_ns) * 1e-9
        traj_eval(spec, t, traj)
        st = controller_step(ctrl_model, gains, state, t, x[:N], x[N:], traj, out, ctrl_work)
        if st != OK:
            return st, CONTROLLER, j
        if k % log_every == 0:
            _row(log, r, t, x, out)
            r += 1
        st = plant_step(plant_model, x, out.tau, dt, nsub, xn, plant_work)
        if st != OK:
            return st, PLANT, j
        for i in range(2 * N):
            x[i] = xn[i]
    return OK, 0, nsteps


def _error_text(status, who, k, dt_ns, x) -> str:
    t = k * dt_ns * 1e-9
    name = "plant" if who == PLANT else "controller's model"
    return f"run stopped at t = {t:.6f} s (sample {k}): {name}: {status_text(status, x)}"


def _progress(done, total, t0, dt_ns):
    el = time.perf_counter() - t0
    sim = done * dt_ns * 1e-9
    print(f"\r  {100 * done / total:5.1f} %  t = {sim:8.3f} s  wall {el:6.1f} s  "
          f"RTF {sim / max(el, 1e-9):7.1f}", end="", file=sys.stderr, flush=True)
    if done >= total:
        print(file=sys.stderr)
