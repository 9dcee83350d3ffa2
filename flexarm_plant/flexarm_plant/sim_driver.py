"""The simulated arm as a driver of the hardware contract (docs/hardware.md), ROS-free: the state
x and `Plant.step`, the command intake (`PlantInput`: decode, validate, which command answers
what), the command applied per tick (`DriverTick`: apply rule, local feedback, hold, ramp), the
tick clock (`TickClock`), the latency and missed-period counts and the run's statistics. The
plant node only moves messages and waits; tests drive this with made-up clocks.

Real time, as hardware: at tick k the state x_k is sampled (and published), then the torque for
the period [t_k, t_k+1] is `DriverTick.tick` at the driver's clock with x_k and t_k: a command
acts from the first tick at or after its arrival on, never on an earlier period, and a feedback
command is evaluated at every tick with the fresh state. A period is *missed* when the command
in force from its tick on does not answer the newest sample due for an answer (an older one is
held): the sample just before, or with a controller that answers every m-th sample (multi-rate;
m is found from the answered stamps, the smallest spacing of two in force one after the other)
the newest of the m samples before.
Lock-step: the answer to x_k is offered at tick k and applied over [t_k, t_k+1] (bypassing
arrival times), so a run equals the offline simulator to the bit.

One tick is three pieces, the same in every driver of it: `take_sample` (sample k: the newest
stamp, in sensor mode the readings and the driver's estimate), `choose` (the torque from this
tick on: `PlantInput.tick`, i.e. `DriverTick.tick` on ``x_driver``) and `step`/`advance` (one
period of `Plant.step` with it). Real time (`sampled` + `advance`, paced by `tick.run_ticks`):
the torque is chosen at the sample, before any answer to it can arrive. Lock-step
(`run_lockstep`): sample, wait for the answer, `choose`, step. The offline command path
(flexarm_tools.sim.command_path) runs these pieces under `run_ticks` with a simulated clock: sample,
the in-process controller's answer offered at its drawn arrival time, `choose`, step.

Sensor mode (``sensing``, a `driver_estimate.DriverEstimate`): at each sample the driver's
sensors read the arm, their readings that have arrived are kept for publication (`take_readings`)
and go to the driver's own estimator with the torque it applied; the command in force is then
evaluated on that estimate x̂ (``x_driver``), as a real arm's driver must, never on the true x.
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, fields

import numpy as np

from flexarm_msgs_cfg import contract
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import JOINT_NAMES
from flexarm_plant.command_guard import CommandGuard, PlantInput
from flexarm_plant.driver import (DEFAULT_CLOCK_HORIZON, DEFAULT_HOLD_TIMEOUT, DEFAULT_RAMP_TIME,
                                  DriverTick)
from flexarm_plant.driver_estimate import DriverEstimate, DriverEstimateError
from flexarm_plant.plant import Plant, PlantError
from flexarm_plant.tick import Histogram, LatencyTracker, TickClock

# samples whose stamps are kept for the missed-period count: a controller up to this many times
# slower than the driver is counted right (more than any supported rate ratio)
MISSED_WINDOW = 1024
COMMAND_TOPICS = (  # (topic key, name, taken with command_input, with accept)
    ("feedback_command", contract.FEEDBACK_COMMAND, contract.COMMAND_INPUTS, ("feedback", "both")),
    ("effort_command", contract.EFFORT_COMMAND, ("effort_command", "both"), ("effort", "both")),
    ("effort_controller_commands", contract.EFFORT_CONTROLLER_COMMANDS,
     ("effort_controller", "both"), ("effort", "both")))


@dataclass(frozen=True)
class PlantSettings:
    """The plant node's parameters besides the scenario's (names and units of
    contract.PARAMETERS, each value validated there by NodeParameters)."""

    state_timeout: float       # s, lock-step: re-publish the state after this long
    min_subscribers: int
    exit_at_end: bool
    sched_priority: int
    command_timeout: float     # s
    effort_limit: tuple        # N m per joint; [] given = (inf, inf): no limit
    command_input: str
    accept: str
    hold_timeout: float        # s
    ramp_time: float           # s
    stats_file: str
    marker_rate: float         # Hz
    marker_scale: float
    marker_frame: str
    max_lag: float             # s
    start_active: bool
    sensors: str

    @classmethod
    def from_parameters(cls, get, realtime: bool) -> "PlantSettings":
        """From ``get(name)`` (the validated parameter), with the checks that depend on another
        parameter (`ParameterError`)."""
        values = {f.name: get(f.name) for f in fields(cls)}
        values["effort_limit"] = tuple(values["effort_limit"]) or (math.inf,) * 2
        s = cls(**values)
        if s.min_subscribers < (0 if realtime else 1):
            raise ParameterError(f"parameter min_subscribers = {s.min_subscribers!r}: must "
                                 f"be >= {0 if realtime else 1}")
        if s.command_input == "effort_controller" and s.accept == "effort" and not realtime:
            raise ParameterError("parameter command_input = 'effort_controller': lock-step needs "
                                 "a stamped command (effort_command, both, or accept feedback)")
        return s

    def command_topics(self) -> list:
        """(key, topic name) of the command topics this plant subscribes to."""
        return [(key, topic) for key, topic, inputs, kinds in COMMAND_TOPICS
                if self.command_input in inputs and self.accept in kinds]


class SimulatedDriver:
    def __init__(self, plant: Plant, x0, dt_ns: int, nsteps: int, joint_names, effort_limit,
                 command_timeout_ns: int, max_lag_ns: int, realtime: bool, active: bool = True,
                 created_ns: int = 0, start_ns: int = 0, accept: str = "both",
                 hold_timeout_s: float = DEFAULT_HOLD_TIMEOUT,
                 ramp_time_s: float = DEFAULT_RAMP_TIME,
                 effort_hold_timeout_s: float | None = None, sensing=None,
                 clock_horizon_s: float | None = DEFAULT_CLOCK_HORIZON):
        self.plant = plant
        self.x = np.ascontiguousarray(x0, float).copy()
        self.dt_ns, self.dt, self.nsteps = dt_ns, dt_ns * 1e-9, nsteps
        self.realtime = realtime
        self.ticks = TickClock(dt_ns, max_lag_ns, start_ns)
        self.latency = LatencyTracker()
        self.work = Histogram()           # integrate + publish time of a tick
        guard = CommandGuard(tuple(joint_names), tuple(effort_limit), command_timeout_ns,
                             track_samples=realtime)
        extra = {} if effort_hold_timeout_s is None else {
            "effort_hold_timeout_ns": int(round(effort_hold_timeout_s * 1e9))}
        self.driver = DriverTick(tuple(effort_limit), accept=accept,
                                 hold_timeout_ns=int(round(hold_timeout_s * 1e9)),
                                 ramp_time_ns=int(round(ramp_time_s * 1e9)),
                                 lockstep=not realtime, clock_horizon_ns=None
                                 if clock_horizon_s is None else int(round(clock_horizon_s * 1e9)),
                                 **extra)
        self.input = PlantInput(guard, self.driver, lockstep=not realtime, active=active,
                                created_ns=created_ns)
        self.tau_applied = np.zeros(2)    # over the period that ends at the newest sample
        self.tau_next = np.zeros(2)       # from the newest sample's tick on
        self.missed = 0
        self.k = 0                        # samples taken
        self.error = ""
        self.last_stamp = 0               # stamp of the newest sample
        self._stamps = collections.deque(maxlen=MISSED_WINDOW)   # of the newest samples
        self._answered = (-1, 0)          # (stamp in force at the last tick, answer spacing ns)
        self.spent_ns = {}                # lock-step: wall time per part of a step, summed
        self.published = self.republished = 0   # joint_states (= elastic_states) messages
        self.sensing = sensing            # sensor mode: the driver's sensors and estimate
        self.readings = []                # sensor readings arrived by the newest sample

    @classmethod
    def from_scenario(cls, sc, s: PlantSettings, realtime: bool,
                      clock=time.time_ns) -> "SimulatedDriver":
        """The driver of scenario ``sc`` (samples t = 0 ... duration at its rate) with the
        node's settings; the plant's kernels compiled first (one step from x0, discarded);
        created at ``clock()`` (commands published before are an earlier run's)."""
        dt_ns = contract.period_ns(sc.controller.rate_hz)
        nsteps = int(round(sc.duration * 1e9 / dt_ns)) + 1
        plant = Plant(sc.plant_model(), sc.max_substep)
        plant.step(np.asarray(sc.x0, float), np.zeros(2), dt_ns * 1e-9)   # compile now
        sensing = None
        if s.sensors:
            from flexarm_msgs_cfg.sensor_config import load_sensors
            sensing = DriverEstimate.from_scenario(sc, load_sensors(s.sensors), plant.model)
            sensing.warm_up(dt_ns)
        return cls(plant, sc.x0, dt_ns, nsteps, JOINT_NAMES, s.effort_limit,
                   int(round(s.command_timeout * 1e9)), int(s.max_lag * 1e9), realtime,
                   active=s.start_active, created_ns=clock(), accept=s.accept,
                   hold_timeout_s=s.hold_timeout, ramp_time_s=s.ramp_time, sensing=sensing)

    @property
    def x_driver(self) -> np.ndarray:
        """The state a feedback command is evaluated on: the true x, or in sensor mode the
        driver's own estimate x̂ of the newest sample."""
        return self.x if self.sensing is None else self.sensing.x_hat

    def take_readings(self) -> list:
        """The sensor readings of the newest sample, once (a re-published state has none)."""
        out, self.readings = self.readings, []
        return out

    def _sense(self, stamp_ns: int) -> None:
        """Sensor mode: the sample's readings, and the driver's estimate advanced to it with
        the torque applied over the period that ends there."""
        if self.sensing is None or self.error:
            return
        try:
            self.readings = self.sensing.read(stamp_ns, self.x, self.tau_applied)
        except DriverEstimateError as exc:
            self.error = f"driver estimator stopped at t = {stamp_ns * 1e-9:.6f} s: {exc}"

    def step(self, tau, t_s: float) -> bool:
        """Integrate one period with ``tau``; False (and `error`) where the plant fails."""
        try:
            self.x = self.plant.step(self.x, tau, self.dt)
        except PlantError as exc:
            self.error = f"plant stopped at t = {t_s:.6f} s: {exc}"
            return False
        self.tau_applied = tau
        return True

    def message(self, topic: str, data: bytes, recv_ns: int,
                source_ns=None) -> tuple[bool, contract.Rejection | None]:
        """A serialized command received at monotonic ``recv_ns``: (taken, the guard's
        rejection or None)."""
        ok, why, stamp = self.input.take_message(topic, data, self.ticks.local(recv_ns),
                                                 source_ns, self.last_stamp)
        if ok and stamp is not None and self.realtime:
            self.latency.answered(stamp, recv_ns)
        return ok, why

    def lockstep_step(self, stamp_ns: int) -> bool:
        """Lock-step: the answer to the sample ``stamp_ns`` (taken) applied over one period."""
        if self.error:
            return False
        return self.step(self.choose(stamp_ns, stamp_ns), stamp_ns * 1e-9)

    def run_lockstep(self, publish, wait_answer, between=lambda: None,
                     clock=time.perf_counter_ns) -> None:
        """The lock-step loop: for k = 0 ... nsteps - 1, sample k is stamped k * period,
        ``publish(stamp)``, ``wait_answer(stamp) -> bool`` (False: stop) until its answer was
        taken, then one period is integrated with it (`lockstep_step`; not after the last
        sample) and ``between()``. Where the wall time goes is summed in ``spent_ns``."""
        spent = [0, 0, 0]
        for k in range(self.nsteps):
            stamp = k * self.dt_ns
            self.sampled(k, stamp, 0, 0)
            self.input.await_stamp(stamp)
            c0 = clock()
            publish(stamp)
            c1 = clock()
            if not wait_answer(stamp):
                return
            c2 = clock()
            if k == self.nsteps - 1:
                break
            if not self.lockstep_step(stamp):
                return
            between()
            for i, d in enumerate((c1 - c0, c2 - c1, clock() - c2)):
                spent[i] += d
        self.k = self.nsteps
        self.spent_ns = dict(zip(("publish_state", "wait_for_command", "integrate_and_rest"),
                                 spent))

    def advance(self, k: int, now_ns: int) -> bool:
        """Real time, tick k > 0: integrate the period that ends at it with the torque chosen
        at tick k - 1."""
        if self.error:                    # the driver's estimator stopped at the last sample
            return False
        return self.step(self.tau_next, (k - 1) * self.dt)

    def take_sample(self, k: int, stamp_ns: int) -> None:
        """Sample k is taken, stamped ``stamp_ns``: the newest sample; in sensor mode its
        readings and the driver's estimate of it (an estimator failure: `error`)."""
        self.k = k
        self.last_stamp = stamp_ns
        self._stamps.append(stamp_ns)
        self._sense(stamp_ns)

    def choose(self, now_ns: int, stamp_ns: int) -> np.ndarray:
        """The torque from this tick on (``tau_next``): the command in force at the driver's
        clock ``now_ns``, evaluated on ``x_driver`` at the sample's stamp (`PlantInput.tick`)."""
        self.tau_next = self.input.tick(now_ns, self.x_driver, stamp_ns)
        return self.tau_next

    def sampled(self, k: int, stamp_ns: int, deadline_ns: int, mono_ns: int) -> bool:
        """Sample k is taken, stamped ``stamp_ns`` (its publication follows); real time: the
        torque from this tick on. Returns whether the command timeout began at this tick."""
        self.take_sample(k, stamp_ns)
        if not self.realtime:
            return False
        now = self.ticks.local(mono_ns)
        self.input.guard.sample(stamp_ns, now)
        self.latency.published(stamp_ns, deadline_ns, mono_ns)
        self.choose(now, stamp_ns)
        if k and self._missed_at_this_tick():
            self.missed += 1
        return self.input.entered_timeout

    def _missed_at_this_tick(self) -> bool:
        """The command in force answers a sample older than the newest one due (module
        docstring); m, the controller's samples per answer, from the answers' spacing."""
        active = self.driver.active_stamp_ns
        last, spacing = self._answered
        if active > last >= 0 and (spacing == 0 or active - last < spacing):
            spacing = active - last
        self._answered = (max(active, last), spacing)
        m = max(1, min(round(spacing / self.dt_ns), len(self._stamps) - 1))
        return active < self._stamps[-1 - m]

    def run_stats(self, wall_s: float) -> dict:
        """The run's statistics (stats_file): real time, `realtime_stats`; lock-step, the wall
        time and where it went per step (``spent_ns``, summed by the node)."""
        if self.realtime:
            return self.realtime_stats()
        n = max(self.nsteps, 1)
        return {"mode": "lockstep", "samples": int(self.k), "wall_time_s": wall_s,
                "steps_per_s": self.k / wall_s if wall_s > 0 else float("nan"),
                "per_step_us": {k: v / n / 1e3 for k, v in self.spent_ns.items()}}

    def realtime_stats(self) -> dict:
        done = max(self.k - 1, 0)         # periods integrated
        return {"mode": "realtime", "samples": int(self.k), "periods": int(done),
                "missed_periods": int(self.missed),
                "missed_fraction": self.missed / done if done else float("nan"),
                **self.ticks.stats(), "latency_ms": self.latency.from_tick.summary(),
                "latency_from_publish_ms": self.latency.from_publish.summary(),
                "tick_work_ms": self.work.summary(),
                "stop_torque_step_max": self.driver.max_stop_step}

    def counters(self) -> dict:
        """The states published and the command intake's counters (/diagnostics, stats)."""
        return {"published_states": self.published, "republished_states": self.republished,
                **self.input.counters(realtime=self.realtime)}

    def final_stats(self, wall_s: float, scenario: str, rate_hz: float) -> dict:
        """The stats_file of a run that ran (`run_stats`, the counters, completed, error)."""
        extra = {} if self.sensing is None else {"driver_estimate": self.sensing.stats()}
        return {**self.run_stats(wall_s), "scenario": scenario, "rate_hz": rate_hz,
                **self.counters(), "completed": self.k >= self.nsteps, "error": self.error,
                **extra}

    def unrun_stats(self, scenario: str) -> dict:
        """The stats_file of a run that never started (stopped while waiting for its peers)."""
        return {"mode": "realtime" if self.realtime else "lockstep", "scenario": scenario,
                "samples": 0, "completed": False, "error": self.error, **self.counters()}

    def config_values(self, s: PlantSettings, scenario: str, rate_hz: float) -> dict:
        """The fixed values of /diagnostics (the run's configuration)."""
        h = self.driver.clock_horizon_ns
        return {"mode": "realtime" if self.realtime else "lockstep", "scenario": scenario,
                "rate_hz": rate_hz, "command_input": s.command_input, "accept": s.accept,
                "command_timeout_s": s.command_timeout,
                "hold_timeout_s": s.hold_timeout, "ramp_time_s": s.ramp_time,
                "clock_horizon_s": -1.0 if h is None else h * 1e-9,
                "effort_hold_timeout_s": self.driver.effort_hold_timeout_ns * 1e-9,
                "effort_limit": list(s.effort_limit), "samples": self.nsteps}

    def diagnostics(self, config: dict, rates: dict, s: PlantSettings, level=None,
                    message=None) -> tuple[int, str, dict]:
        """(level, message, values) of /diagnostics: an error (2), else the intake's status; a
        ``message`` of at least that ``level`` replaces it. ``config``: `config_values`;
        ``rates``: the measured state and command rates."""
        lv, msg = (2, self.error) if self.error else self.input.status(
            self.realtime and self.k > 0, s.hold_timeout, s.ramp_time)
        if message is not None and (level or 0) >= lv:
            lv, msg = max(lv, level or 0), message
        return lv, msg, {**config, "sample": self.k, "sim_time_s": self.k * self.dt, **rates,
                         **self.counters(), **self.diagnostic_values()}

    def diagnostic_values(self) -> dict:
        if not self.realtime:
            return {}
        lat = self.latency.from_tick
        d = {"missed_periods": self.missed, "rebases": self.ticks.rebases,
             "slipped_s": self.ticks.slipped_ns * 1e-9}
        if lat.n:
            d.update(latency_mean_ms=round(lat.total / lat.n * 1e-6, 4),
                     latency_max_ms=round(lat.max * 1e-6, 4))
        return d
