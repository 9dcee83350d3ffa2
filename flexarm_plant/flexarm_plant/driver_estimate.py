"""The driver's own estimate x̂ in sensor mode (issue 9, item 4). ROS-free.

A driver that takes the feedback command tau = tau0 + K (x - x0) + tau_t (t - t0) (docs/hardware.md
§8) evaluates it at every tick with "its own fresh state". In sensor mode the controller's x0 is
the estimator node's estimate, and a real arm's driver has no modal state either: it has its
sensors. So the simulated driver runs the same EKF core (`flexarm_controller.estimator.Estimator`,
Gl. 2.11 driven by the applied torque, late readings replayed) inside its own process, fed by the
readings of its own sensors (the ones it publishes on flexarm/sensors/*) and by the torque it
applied, and the feedback command is evaluated on that x̂, never on the true state x.

Per sample at t_k (`read`): the sensors read the true arm (the simulated sensors are the only
place the true state enters), the readings that have arrived by t_k go to the filter, the filter
advances to t_k with the torque held over the period that ends there, and the readings are
returned for publication. The estimator node sees the same readings and the same torque (the
effort of /joint_states), so in lock-step the two estimates agree (the node orders the readings
of one stamp by the sensor schedule, this by the sensors' output: the same order) and a feedback
command evaluated at its own x0 and t0 gives tau0: lock-step on estimates stays the offline run.

An exact-state sensor file (``ideal``: every coordinate measured without noise or delay) gives
x̂ = x, as the offline observer does (`flexarm_tools.sim.observer.make_observer`).
"""
from __future__ import annotations

import time

import numpy as np

from flexarm_controller.estimator import Estimator, EstimatorError
from flexarm_msgs_cfg.robot import RobotModel
from flexarm_msgs_cfg.sensor_config import SensorConfig
from flexarm_plant.sensors import SensorSample, SensorStream
from flexarm_plant.tick import Histogram


class DriverEstimateError(RuntimeError):
    """The driver's estimator cannot go on (its model failed, or the estimate is not finite)."""


class DriverEstimate:
    """The driver's sensors and its estimator: ``read(t_ns, x_true, tau_applied)`` per sample,
    then ``x_hat`` (12) is what the driver evaluates a feedback command on."""

    def __init__(self, config: SensorConfig, plant_model: RobotModel,
                 estimator_model: RobotModel, rate_hz: float, x0, seed: int | None = None):
        self.config = config
        self.stream = SensorStream(config, plant_model, seed)
        self.channels = self.stream.channels
        self.exact = config.is_exact_state
        self.estimator = None
        if not self.exact:
            # the controller package's EKF core (ROS-free): what a real arm's driver would run
            self.estimator = Estimator(estimator_model, config, rate_hz, x_lin=x0)
        self._x0 = np.array(x0, float)
        self.x_hat = self._x0.copy()
        self.update_ns = Histogram()      # one filter update (ns), for the run's stats
        self.started = False

    @classmethod
    def from_scenario(cls, sc, config: SensorConfig, plant_model: RobotModel | None = None):
        """The estimate of scenario ``sc`` with the sensor file ``config``: the plant's sensors,
        the controller's model of the arm in the filter (as the estimator node's)."""
        pm = sc.plant_model() if plant_model is None else plant_model
        return cls(config, pm, sc.controller_model(pm), sc.controller.rate_hz, sc.x0)

    def warm_up(self, dt_ns: int) -> None:
        """Compile (or load) the filter's kernel now, not at the first tick of a real-time run
        (seconds on a cold numba cache); `read` resets the filter at the first sample."""
        if self.estimator is not None:
            self.estimator.reset(0, self._x0)
            self.estimator.update(int(dt_ns), np.zeros(2))

    def read(self, t_ns: int, x_true, tau_applied) -> list[SensorSample]:
        """Sample at ``t_ns``: the readings that have arrived by then (to publish); the filter
        advanced to t_ns with ``tau_applied`` (held over the period that ends at t_ns). The
        first call starts the filter at t_ns from x0. Raises `DriverEstimateError` where the
        filter cannot go on."""
        t_ns = int(t_ns)
        if not self.started:
            self.stream.reset(0)
            if self.estimator is not None:
                self.estimator.reset(t_ns, self._x0)
            self.started = True
        samples = self.stream.due(t_ns, x_true)
        if self.estimator is None:
            self.x_hat = np.array(x_true, float)
            return samples
        for s in samples:
            self.estimator.add(s.stamp_ns, s.channels, s.values)
        c0 = time.perf_counter_ns()
        try:
            x_hat, _ = self.estimator.update(t_ns, tau_applied)
        except EstimatorError as exc:
            raise DriverEstimateError(str(exc)) from None
        self.update_ns.add(time.perf_counter_ns() - c0)
        self.x_hat = x_hat.copy()
        return samples

    def stats(self) -> dict:
        """For the run's stats file: the sensor file, the filter's counters, its update time."""
        d = {"sensors": self.config.name, "exact_state": self.exact}
        if self.estimator is not None:
            d.update(counters=self.estimator.counter_dict(),
                     update_ms=self.update_ns.summary())
        return d
