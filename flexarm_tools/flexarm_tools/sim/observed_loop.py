"""The offline loop with an observer between plant and controller (issue 9).

The one loop in Python (`command_path.run_command_path`) with no delay and plain effort, the
observer of `observer` in between: at each sample t_k the sensors read the true state, the
estimate at t_k is what the controller gets, and the torque is held over [t_k, t_k+1). With
`TrueStateObserver` it is the compiled loop's run bit for bit.

The log has the columns of `simulation.COLUMNS` (true state in the usual columns) followed by
`ESTIMATE_COLUMNS`: the estimate the controller used, x_hat, and the estimator's standard
deviations of delta and delta' (sqrt of the covariance's diagonal; 0 for the true state).
"""
from __future__ import annotations

import math

import numpy as np

from flexarm_msgs_cfg.scenario import Scenario

from .simulation import COLUMNS, RunResult

_STATE = ("theta1 theta2 delta11 delta12 delta21 delta22 dtheta1 dtheta2 ddelta11 ddelta12 "
          "ddelta21 ddelta22").split()
ESTIMATE_COLUMNS = tuple(f"{c}_hat" for c in _STATE) + tuple(
    f"{c}_std" for c in _STATE if "delta" in c)
OBSERVED_COLUMNS = COLUMNS + ESTIMATE_COLUMNS
STD_INDEX = np.array([i for i, c in enumerate(_STATE) if "delta" in c])   # of the _std columns


def simulate_observed(scenario: Scenario, observer, log_every: int = 1) -> RunResult:
    """Run ``scenario`` with the controller on ``observer``'s estimates: the one loop in Python
    (`command_path.run_command_path`: no delay, one rate, plain effort, the driver on the true
    state) without its runaway bound (a run ends where the plant or the estimator stops), its log
    with the estimate columns."""
    from .command_path import CommandPath, run_command_path   # it imports the columns here
    return run_command_path(scenario, CommandPath(runaway_theta_error=math.inf,
                                                  runaway_speed=math.inf),
                            observer=observer, log_every=log_every, log_estimate=True)


def estimator_summary(res: RunResult, observer) -> dict:
    """The ``estimator`` entry of summary.json: sensor file, update time, counters, and the RMS
    estimation error of every coordinate over the last half of the run."""
    log = res.log
    c = {n: i for i, n in enumerate(OBSERVED_COLUMNS)}
    half = log[:, 0] >= log[-1, 0] / 2 if len(log) else np.zeros(0, bool)
    rms = {n: float(np.sqrt(np.mean((log[half, c[f"{n}_hat"]] - log[half, c[n]]) ** 2)))
           for n in _STATE} if half.any() else {}
    out = {"sensors": observer.name, "rms_estimate_error_last_half": rms}
    us = getattr(observer, "update_us", None)
    if us:
        out["update_us_median"] = float(np.median(us))
        out["counters"] = observer.estimator.counter_dict()
        out["bias_estimate"] = observer.estimator.bias_hat.tolist()
        out["observability"] = observer.estimator.observability
    return {"estimator": out}


def ros_estimator_summary(log: np.ndarray, sensors: str) -> dict:
    """The ``estimator`` entry of a ROS run's summary.json (scripts/run --sensors; the node's
    counters stay in its process): sensor file, rows with a complete estimate, and the RMS
    estimation error of every coordinate over the last half of the run, over the rows that
    have an estimate (a real-time run may lack some: NaN in run.csv)."""
    c = {n: i for i, n in enumerate(OBSERVED_COLUMNS)}
    est = log[:, len(COLUMNS):len(OBSERVED_COLUMNS)]
    have = ~np.isnan(est).any(axis=1)
    half = have & (log[:, 0] >= log[-1, 0] / 2) if len(log) else have
    rms = {n: float(np.sqrt(np.mean((log[half, c[f"{n}_hat"]] - log[half, c[n]]) ** 2)))
           for n in _STATE} if half.any() else {}
    return {"estimator": {"sensors": sensors, "rows_with_estimate": int(have.sum()),
                          "rows": int(len(log)), "rms_estimate_error_last_half": rms}}
