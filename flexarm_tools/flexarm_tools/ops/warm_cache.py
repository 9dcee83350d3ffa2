"""Compile the nodes' kernels once, into numba's on-disk cache (scripts/setup, after colcon).

A node loads its compiled kernels from the cache at start-up (flexarm_msgs_cfg/jit.py); on a
cold cache it compiles them first, which took 150 s and more for one controller on a slow,
loaded 2-core machine (2026-12-16) — long enough for a test, or a user's launch file, to give
up waiting for it to subscribe. The entries are keyed by package, not by file path
(`flexarm_msgs_cfg.jit`), so what this compiles from the install space (scripts/setup) is what
the nodes load and also what pytest and the offline tools load from the source tree.

It goes through what the plant, controller and estimator nodes compile at start-up, without ROS:
the plant's RK4 step, the controller's pre-flight check, supervisor, law (update) and feedback
command, for both discretizations, and the estimator's EKF on the realistic sensor file.

    python -m flexarm_tools.ops.warm_cache      # prints the time it took
"""
from __future__ import annotations

import sys
import time

import numpy as np

SCENARIOS = (("paper-3.2-sine", 1000.0, "sampled"), ("paper-3.1-constant", 10000.0, "direct"))


def warm() -> float:
    """Compile (or load) every kernel a node uses at start-up; returns the seconds it took."""
    from flexarm_controller.controller import Controller
    from flexarm_controller.estimator import Estimator
    from flexarm_controller.preflight import check
    from flexarm_controller.supervisor import StateSupervisor
    from flexarm_controller.trajectories import trajectory_from_spec
    from flexarm_msgs_cfg import contract
    from flexarm_msgs_cfg.robot import N
    from flexarm_msgs_cfg.scenario import load_scenario
    from flexarm_msgs_cfg.sensor_config import load_sensors
    from flexarm_plant.plant import Plant

    t0 = time.perf_counter()
    for name, rate, discretization in SCENARIOS:
        sc = load_scenario(name).with_overrides(rate_hz=rate, discretization=discretization)
        model = sc.plant_model()
        x0 = np.asarray(sc.x0, float)
        Plant(model, sc.max_substep).step(x0, np.zeros(2), 1.0 / rate)
        ctrl = Controller(sc.controller_model(model), sc.controller,
                          trajectory_from_spec(sc.trajectory))
        check(sc)
        sup = StateSupervisor(period_ns=contract.period_ns(rate),
                              stale_periods=contract.default("stale_periods"),
                              v_max=contract.default("v_max"), delta_bound=model.delta_bound,
                              resume_samples=contract.default("resume_samples"),
                              model=ctrl.model)
        sup.observe(0, x0[:N], x0[N:], 0)
        ctrl.update(0.0, x0[:N], x0[N:])
        ctrl.feedback(0.0, x0[:N], x0[N:])
    # the estimator node's EKF (its kernels do not depend on the discretization)
    est = Estimator(sc.controller_model(model), load_sensors("realistic"), rate, x_lin=sc.x0)
    est.reset(0, sc.x0)
    est.update(contract.period_ns(rate), [0.0, 0.0])
    return time.perf_counter() - t0


def main() -> int:
    print(f"warm_cache: the nodes' kernels compiled or loaded in {warm():.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
