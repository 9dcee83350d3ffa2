"""The offline loop with a command path: latency, multi-rate, feedback command, observer (issue 8).

The general twin of `simulation.simulate` (whose compiled loop stays the fast path for the plain,
undelayed, true-state case). The driver side of every tick is the plant node's own code: a
`SimulatedDriver` paced by `tick.run_ticks`, on a simulated clock instead of the monotonic one.
Per driver tick k, t_k = k * period (integer ns):

1. `SimulatedDriver.advance` (k > 0): ``Plant.step`` over the period that ends at t_k with the
   torque chosen at tick k - 1;
2. `SimulatedDriver.take_sample`: sample k (the driver's own sensors and estimate with
   ``driver_observer``); ``observer.measure(t_k, x_k, tau_applied)``: the controller's sensors
   see the plant (tau_applied = the torque of the period that ends at t_k, zero at k = 0);
3. every ``m``-th tick (m = driver rate / controller rate) the controller answers the state
   ``observer.estimate(t_k)`` with `Controller.update` (plain effort) or `FeedbackLaw.command`
   (feedback command), its sampled law using its own period; the answer is offered to the
   driver's `DriverTick` with the arrival time the `LatencyModel` draws for it;
4. `SimulatedDriver.choose`: ``DriverTick.tick`` gives the torque from t_k on: the command in
   force (a command acts from the first tick at or after its arrival), a feedback command
   evaluated with the driver's own fresh state (the true state, or ``driver_observer``'s
   estimate), clamped, with the soft stop when answers stop coming.

These are the calls the ROS nodes make (lock-step: 2, the answer, 4, 1 with no arrival times;
real time: 1, 2, 4 at the tick and the answer later); with no delay, one rate, plain effort and
the true state the run equals `simulate`'s compiled loop to the bit (tests/unit/test_latency.py).
Deterministic: the only randomness is the latency model's seeded generator.

Observer protocol (helper ``est``): ``reset(t0_ns, x0)``, ``measure(t_ns, x_true, tau_applied)``,
``estimate(t_ns) -> x_hat (12,)``; the default `TrueState` returns the true state.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from flexarm_controller.controller import ControllerError
from flexarm_controller.estimator import EstimatorError
from flexarm_controller.feedback import FeedbackLaw
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import JOINT_NAMES, N
from flexarm_msgs_cfg.scenario import Scenario, check_rate
from flexarm_plant.driver import DEFAULT_CLOCK_HORIZON, DEFAULT_HOLD_TIMEOUT, DEFAULT_RAMP_TIME
from flexarm_plant.driver_estimate import DriverEstimateError
from flexarm_plant.sim_driver import SimulatedDriver
from flexarm_plant.tick import run_ticks

from .latency import LatencyModel
from .observed_loop import ESTIMATE_COLUMNS, STD_INDEX
from .observer import TrueStateObserver
from .simulation import NCOL, RunResult, build, period_ns

COMMANDS = ("effort", "feedback")


# the default observer: the controller sees the true state at the tick (observer.py)
TrueState = TrueStateObserver


@dataclass(frozen=True)
class CommandPath:
    """What lies between the controller and the plant's driver."""
    command: str = "effort"                    # "effort" or "feedback"
    latency: LatencyModel = field(default_factory=LatencyModel)
    controller_rate_hz: float | None = None    # None: the driver's (the scenario's) rate
    hold_timeout: float = DEFAULT_HOLD_TIMEOUT   # s (DriverTick)
    ramp_time: float = DEFAULT_RAMP_TIME         # s
    effort_limit: tuple = (math.inf, math.inf)   # N m
    predict: bool = False      # the controller answers the state predicted over the fixed delay
    silence_after: float | None = None     # s: the controller answers nothing after this time
    stop_at: float | None = None           # s: a latched stop (DriverTick.stop) at this time
    clock_horizon: float | None = DEFAULT_CLOCK_HORIZON   # s (DriverTick; None: none)
    follow: bool = True        # tau_t follows the controller's delta_d (FeedbackLaw)
    k_at_tick: bool = False    # K, tau_t from the sampled law at the driver's period (tried: no gain)
    runaway_theta_error: float = 0.5       # rad: |theta - theta_d| beyond the initial error
                                           # plus this ends the run
    runaway_speed: float = 10.0            # |q'| beyond this ends the run (the supervisor's v_max)

    def __post_init__(self):
        if self.command not in COMMANDS:
            raise ParameterError(f"command: must be one of {', '.join(COMMANDS)}, got "
                                 f"{self.command!r}")
        for name in ("hold_timeout", "ramp_time", "clock_horizon"):
            v = getattr(self, name)
            if name == "clock_horizon" and v is None:
                continue
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name}: must be a finite number >= 0, got {v!r}")
        if self.controller_rate_hz is not None:
            check_rate(self.controller_rate_hz, "controller_rate")
        lat = self.latency
        if self.predict and (lat.jitter_periods or lat.late_fraction
                             or lat.delay_periods != int(lat.delay_periods)):
            # the prediction runs over a whole number of ticks (run_command_path): 2.5 was
            # rounded to 2 while the answer acts 3 ticks on
            raise ParameterError(f"predict: needs a fixed whole number of delay_periods (no "
                                 f"jitter, no late answers), got {lat.describe()}")

    @property
    def plain(self) -> bool:
        """Nothing the compiled fast path of `simulate` does not do."""
        return (self.command == "effort" and self.latency.is_zero and not self.predict
                and self.controller_rate_hz is None and self.silence_after is None
                and self.stop_at is None and all(math.isinf(v) for v in self.effort_limit))


@dataclass
class PathResult(RunResult):
    driver: dict = field(default_factory=dict)     # DriverTick counters at the end
    controller_samples: int = 0
    ran_away: bool = False


def rates(scenario: Scenario, path: CommandPath) -> tuple[int, int, int]:
    """(driver period ns, controller period ns, m = ticks per controller sample)."""
    dp = period_ns(scenario.controller.rate_hz)
    crate = path.controller_rate_hz or scenario.controller.rate_hz
    cp = period_ns(crate)
    if cp % dp or cp < dp:
        raise ParameterError(f"controller_rate: {crate:g} Hz must divide the plant rate "
                             f"{scenario.controller.rate_hz:g} Hz (a whole number of ticks per "
                             "controller sample)")
    return dp, cp, cp // dp


class _ObservedSensing:
    """A driver observer (the observer protocol) as `SimulatedDriver`'s ``sensing``: the two
    members the plant node's `DriverEstimate` has, ``read`` (the sensors see the arm, the
    estimate advances to the sample) and ``x_hat`` (what a feedback command is evaluated on)."""

    def __init__(self, observer, x0):
        self.observer = observer
        self.x_hat = np.array(x0, float)
        observer.reset(0, self.x_hat.copy())

    def read(self, t_ns: int, x_true, tau_applied) -> list:
        try:
            self.observer.measure(t_ns, x_true, tau_applied)
            self.x_hat = np.array(self.observer.estimate(t_ns), float)
        except EstimatorError as exc:
            raise DriverEstimateError(str(exc)) from None
        return []          # nothing is published offline


def run_command_path(scenario: Scenario, path: CommandPath, observer=None, driver_observer=None,
                     log_every: int = 1, progress: bool = False,
                     controller_model=None, log_estimate: bool = False) -> PathResult:
    """Run a scenario through the command path; one log row (simulation.COLUMNS) per
    ``log_every`` driver ticks: the true state, theta_d and delta_d in force, the torque
    applied; ``log_estimate``: then `observed_loop.ESTIMATE_COLUMNS`, the estimate the controller
    answered last and the observer's standard deviations (0 without a covariance). A run that
    leaves the stable region ends early (``ran_away``, ``error``).

    The driver side is the plant node's: a `SimulatedDriver` (real-time rules: arrival times,
    hold, ramp) paced by `tick.run_ticks` on a simulated clock (driver clock = stamp = k *
    period, no stalls); the link is the latency model, so commands go to its `DriverTick` with
    their arrival time, not through the node's bytes and `CommandGuard` (an in-process
    controller sends nothing malformed, and no earlier run's history)."""
    dp, cp, m = rates(scenario, path)
    scen_c = scenario.with_overrides(rate_hz=1e9 / cp) if m > 1 else scenario
    plant, ctrl = build(scen_c, controller_model)
    law = (FeedbackLaw(ctrl, path.follow, dp * 1e-9 if path.k_at_tick else None)
           if path.command == "feedback" else None)
    nsteps = int(round(scenario.duration * 1e9 / dp)) + 1
    x0 = np.array(scenario.x0, float)
    sim = SimulatedDriver(
        plant, x0, dp, nsteps, JOINT_NAMES, tuple(path.effort_limit),
        command_timeout_ns=dp, max_lag_ns=dp,   # the guard is not used; the clock never stalls
        realtime=True, accept=path.command, hold_timeout_s=path.hold_timeout,
        ramp_time_s=path.ramp_time, clock_horizon_s=path.clock_horizon,
        sensing=None if driver_observer is None else _ObservedSensing(driver_observer, x0))
    driver = sim.driver
    delays = path.latency.sampler(dp)
    predict_ticks = int(round(path.latency.delay_periods)) if path.predict else 0
    obs = TrueState() if observer is None else observer
    width = NCOL + (len(ESTIMATE_COLUMNS) if log_estimate else 0)
    log = np.full(((nsteps - 1) // log_every + 1, width), np.nan)
    ctrl.reset()
    obs.reset(0, x0.copy())
    dt = dp * 1e-9
    silence_ns = None if path.silence_after is None else int(round(path.silence_after * 1e9))
    stop_ns = None if path.stop_at is None else int(round(path.stop_at * 1e9))
    run = SimpleNamespace(q_d=np.concatenate([ctrl.desired(0.0)[:2], ctrl.delta_d]),
                          q_dot_d=np.zeros(N), samples=0, error="", ran_away=False, r=0,
                          stopped=False, x_hat=x0.copy())
    flight: list = []          # predict: (tick it acts from, tau) of the answers in flight
    # counted from the initial error: a step of the desired angle larger than the bound (the
    # report's paper-3.1-constant starts 45 deg off) is a start, not a runaway
    theta_err_max = np.abs(x0[:2] - ctrl.desired(0.0)[:2]).max() + path.runaway_theta_error

    def answer(k: int, t_ns: int) -> bool:
        """The controller's answer to sample k, offered at its arrival; False: it stopped."""
        try:
            run.x_hat = xh = np.asarray(obs.estimate(t_ns), float)
            q, q_dot, ta_ns = xh[:N], xh[N:], t_ns
            if predict_ticks:
                # the state when this answer will act, under the answers still in flight
                # (a feedback command as the driver evaluates it, at the predicted state)
                ta_ns = t_ns + predict_ticks * dp
                del flight[:-(predict_ticks + m + 1)]
                for j in range(k, k + predict_ticks):
                    held = [f[1] for f in flight if f[0] <= j]
                    u = held[-1] if held else sim.tau_applied
                    if not isinstance(u, np.ndarray):
                        u = u.torque(np.r_[q, q_dot], j * dp)
                    q, q_dot = ctrl.predict(q, q_dot, u, dt)
            if law is not None:
                cmd, _, run.q_d, run.q_dot_d = law.command(ta_ns, ta_ns * 1e-9, q, q_dot)
                tau_sent = cmd.tau0
            else:
                tau_sent, _, run.q_d, run.q_dot_d = ctrl.update(ta_ns * 1e-9, q, q_dot)
        except (ControllerError, EstimatorError) as exc:
            who = "controller" if isinstance(exc, ControllerError) else "estimator"
            run.error = f"{who} stopped at t = {t_ns * 1e-9:.6f} s: {exc}"
            return False
        run.samples += 1
        arrival = t_ns + delays.next()
        if predict_ticks:
            flight.append((k + predict_ticks, cmd if law is not None else np.array(tau_sent)))
        if law is not None:
            driver.offer_feedback(cmd, arrival)
        else:
            driver.offer_effort(tau_sent, arrival, stamp_ns=ta_ns)
        return True

    def sample(k: int, t_ns: int, deadline_ns: int, now_ns: int) -> None:
        """Tick k (after `SimulatedDriver.advance` integrated the period that ends at it):
        sample, answer, torque, log row; ``run.stopped`` ends the loop before the next step."""
        t = t_ns * 1e-9
        sim.take_sample(k, t_ns)
        if sim.error:                     # the driver's estimator stopped
            run.error, run.stopped = sim.error, True
            return
        try:
            obs.measure(t_ns, sim.x, sim.tau_applied)
        except EstimatorError as exc:    # e.g. more measurements than a filter sample takes
            run.error, run.stopped = f"estimator stopped at t = {t:.6f} s: {exc}", True
            return
        if k % m == 0 and (silence_ns is None or t_ns < silence_ns) and not answer(k, t_ns):
            run.stopped = True
            return
        if stop_ns is not None and t_ns >= stop_ns:
            driver.stop(t_ns, "latched stop (command path)")
        tau = sim.choose(now_ns, t_ns)
        x = sim.x
        if k % log_every == 0:
            traj = ctrl.desired(t)
            row = log[run.r]
            row[0] = t
            row[1:13] = x
            row[13:15] = traj[:2]
            row[15:19] = run.q_d[2:]
            row[19:21] = tau
            row[21:23] = traj[2:4]
            row[23:27] = run.q_dot_d[2:]
            if log_estimate:
                row[NCOL:NCOL + 2 * N] = run.x_hat
                P = getattr(obs, "covariance", None)
                row[NCOL + 2 * N:] = (0.0 if P is None else
                                      np.sqrt(np.maximum(P[STD_INDEX, STD_INDEX], 0)))
            run.r += 1
            if progress and run.r % max(1, len(log) // 20) == 0:
                print(f"\r  {100 * k / nsteps:5.1f} %", end="", file=sys.stderr, flush=True)
        th_err = np.abs(x[:2] - ctrl.desired(t)[:2]).max()
        if th_err > theta_err_max or np.abs(x[N:]).max() > path.runaway_speed:
            run.ran_away = run.stopped = True
            run.error = (f"ran away at t = {t:.6f} s: |theta - theta_d| = {th_err:.3g} rad, "
                         f"max |q'| = {np.abs(x[N:]).max():.3g}")

    clock = [0]                           # the simulated clock: each tick wakes on time

    def sleep_until(deadline_ns: int) -> None:
        clock[0] = deadline_ns
    t_wall = time.perf_counter()
    run_ticks(sim.ticks, nsteps, sleep_until=sleep_until, mono=lambda: clock[0],
              ros_now=lambda: clock[0], advance=sim.advance, sample=sample,
              stopped=lambda: run.stopped)
    if sim.error and not run.error:       # the plant stopped in `advance`
        run.error, run.ran_away = sim.error, True
    if progress:
        print(file=sys.stderr)
    wall = time.perf_counter() - t_wall
    rows = ~np.isnan(log[:, 0])
    return PathResult(scenario, log[rows], wall, nsteps, run.error, driver=driver.counters(),
                      controller_samples=run.samples, ran_away=run.ran_away)


def theta_error_last(log: np.ndarray, window: float = 1.0) -> float:
    """The largest |theta - theta_d| (rad, both joints) over the last ``window`` s of a log."""
    t = log[:, 0]
    sel = t >= t[-1] - window + 1e-12
    return float(np.abs(log[sel, 1:3] - log[sel, 13:15]).max())
