"""Pre-flight stability check: is the sampled loop stable where this run will go? (SPEC §7)

ROS-free and plant-free (the controller package never imports the plant): the arm the loop
is closed over is a callable, by default the controller's own model (`model_arm`);
scripts/simulate and scripts/run pass the simulated plant (flexarm_tools.sim.preflight).

Before a run starts, the one-sample map of the closed loop (one controller sample, then one
period of the arm with the torque held) is linearised by finite
differences at the points the run will visit, and its spectral radius rho decides:
rho < 1 the loop is locally stable there, rho >= 1 it diverges from there. The points:

- the initial state, with delta_d = delta_d' = 0 (Gl. 3.25) and theta_d(0);
- for a constant theta_d, the closed-loop equilibrium it converges to (q = q_d,
  delta_d = -K^-1 g_delta(theta_d), Gl. 3.43-3.44);
- for any other trajectory, the quasi-static equilibria at POINTS_ALONG instants of theta_d(t).

A command delay is part of the map: its state carries the torques in flight. The delay D counts
ticks of the arm's driver, m ticks per controller sample (m = 1: one rate; the answer to sample k
then acts over period k + D); the answer to sample k acts from tick k m + D on, as the driver
applies a command from its first tick at or after its arrival (issue 8), so with m > 1 a period
of the map can hold two torques. ``predict``: the controller answers the state its model
predicts D ticks ahead under the torques in flight (`Controller.predict`, the delay compensation
of scripts/simulate --predict and the node's predict_periods). More than `MAX_IN_FLIGHT`
answers in flight are not modelled: the verdict is then "not judged" (``Verdict.not_judged``).

The limit moves with the configuration through lambda_min(H) (SPEC §7: the direct law at
10 kHz has rho = 0.99996 at the end equilibrium of theta_d = [-45 deg, 0] but 8.9 at
[-45 deg, 45 deg]), which is why it is checked per run. When
the run is unstable the check names the lowest control rate (of `CANDIDATE_RATES`) at which
every point is stable, and whether the other discretization is stable at the chosen rate.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, replace

import numpy as np

from flexarm_msgs_cfg.params import ParameterError

CANDIDATE_RATES = (100.0, 200.0, 250.0, 500.0, 1000.0, 2000.0, 2500.0, 4000.0, 5000.0, 8000.0,
                   10000.0, 12500.0, 20000.0, 25000.0, 40000.0, 50000.0, 100000.0)
POINTS_ALONG = 8
FD_STEP = 1e-7
# the most answers in flight the map carries (its state is 20 + 2 ceil(D / m) values, each point
# costs that many map evaluations and a dense eigenvalue problem of that size, an unstable
# verdict up to ~18 such sets of points): beyond it the verdict is "not judged" (`Verdict`)
MAX_IN_FLIGHT = 64


@dataclass
class Point:
    label: str
    rho: float


@dataclass
class Verdict:
    """The outcome of a check: each point's spectral radius, and advice when unstable."""
    rate_hz: float
    discretization: str
    law: str
    delay_periods: int                         # D, in driver ticks
    points: list = field(default_factory=list)
    stable_rate_hz: float | None = None        # lowest candidate rate where all points < 1
    other_discretization_stable: bool | None = None
    ticks_per_sample: int = 1                  # m: driver ticks per controller sample
    predict: bool = False                      # the answers are for the predicted state
    not_judged: str = ""                       # why there are no points: the map cannot model it

    @property
    def rho_max(self) -> float:
        return max((p.rho for p in self.points), default=float("nan"))

    @property
    def judged(self) -> bool:
        return not self.not_judged

    @property
    def stable(self) -> bool:
        """Judged stable (a verdict not judged is neither stable nor unstable: `judged`)."""
        return self.judged and self.rho_max < 1.0

    def worst(self) -> Point:
        return max(self.points, key=lambda p: p.rho)

    def message(self) -> str:
        if not self.judged:
            return f"pre-flight: not judged: {self.not_judged}"
        w = self.worst()
        m, d = self.ticks_per_sample, self.delay_periods
        head = f"pre-flight: law {self.law} {self.discretization} at {self.rate_hz:g} Hz"
        if m > 1:
            head += f" (driver at {m * self.rate_hz:g} Hz)"
        if d:
            head += f" with {d} {'driver ' if m > 1 else ''}period(s) of command delay"
            if self.predict:
                head += ", answering the state predicted over it"
        if self.stable:
            return f"{head}: stable (largest one-sample spectral radius {w.rho:.6g}, at {w.label})"
        advice = []
        if self.stable_rate_hz is not None:
            advice.append(f"stable from {self.stable_rate_hz:g} Hz" + (
                f" (driver at {m * self.stable_rate_hz:g} Hz)" if m > 1 else "") + (
                f" with the same {d} {'driver ' if m > 1 else ''}period(s) of delay" if d
                else ""))
        else:
            advice.append(f"no rate up to {CANDIDATE_RATES[-1]:g} Hz is stable")
        other = "sampled" if self.discretization == "direct" else "direct"
        if self.other_discretization_stable:
            advice.append(f"or with discretization {other} at {self.rate_hz:g} Hz")
        return (f"{head}: UNSTABLE: one-sample spectral radius {w.rho:.4g} >= 1 at {w.label}; "
                f"the loop will diverge there; {' '.join(advice)}")


def in_flight(n_delay: int, m: int = 1) -> int:
    """How many earlier answers can still be in flight at a sample: ceil(D / m)."""
    return -(-int(n_delay) // int(m))


def _held(n_delay: int, m: int, i: int) -> int:
    """Which answer acts at driver tick k m + i after sample k (0 <= i; past m for the ticks of
    later periods, as the prediction over the delay asks): r for the answer to sample k - r
    (it acts from tick (k - r) m + D on: r = ceil((D - i) / m), 0 when the current answer
    already acts)."""
    return -(-(n_delay - i) // m) if n_delay > i else 0


def _delayed_map(step, ctrl, z_aug, t, n_delay, m=1, predict=False):
    """One controller sample of the loop (``step(x, tau, dt)`` the arm over one driver tick,
    m ticks a sample) whose state also carries the ceil(n_delay / m) earlier answers still in
    flight, newest first: z = [q, q', delta_d, delta_d', torques]."""
    z = z_aug[:20]
    n_fl = in_flight(n_delay, m)
    flight = z_aug[20:].reshape(n_fl, 2)
    ctrl.reset(0.0, z[12:16], z[16:20])
    if n_delay == 0:
        tau, _, _, _ = ctrl.update(t, z[:6], z[6:12])
        return np.concatenate([step(z[:12], tau, ctrl.h), ctrl.delta_d, ctrl.delta_d_dot])
    dt = ctrl.h / m
    if predict:      # the state when this answer acts, under the answers in flight
        q, q_dot = z[:6], z[6:12]
        for i in range(n_delay):
            q, q_dot = ctrl.predict(q, q_dot, flight[_held(n_delay, m, i) - 1], dt)
        tau, _, _, _ = ctrl.update(t + n_delay * dt, q, q_dot)
    else:
        tau, _, _, _ = ctrl.update(t, z[:6], z[6:12])
    if m == 1:
        x = step(z[:12], flight[-1], ctrl.h)            # the oldest command acts now
    else:
        x = z[:12]
        for i in range(m):
            r = _held(n_delay, m, i)
            x = step(x, flight[r - 1] if r else tau, dt)
    flight = np.vstack([tau[None, :], flight[:-1]])
    return np.concatenate([x, ctrl.delta_d, ctrl.delta_d_dot, flight.ravel()])


def spectral_radius_at(step, ctrl, z0, t: float = 0.0, n_delay: int = 0, m: int = 1,
                       predict: bool = False) -> float:
    """Spectral radius of the (delayed) one-sample map's Jacobian at z0 (20 values; the torques
    in flight are those that hold z0 where it is: the controller's answer to z0)."""
    z = np.asarray(z0, float)
    if n_delay:
        ctrl.reset(0.0, z[12:16], z[16:20])
        tau, _, _, _ = ctrl.update(t, z[:6], z[6:12])
        z = np.concatenate([z, np.tile(tau, in_flight(n_delay, m))])
    cols = []
    for e in np.eye(len(z)):
        try:
            a = _delayed_map(step, ctrl, z + FD_STEP * e, t, n_delay, m, predict)
            b = _delayed_map(step, ctrl, z - FD_STEP * e, t, n_delay, m, predict)
        except Exception:  # noqa: BLE001 - the model fails next to z0: no stable loop there
            return float("inf")
        cols.append((a - b) / (2 * FD_STEP))
    J = np.column_stack(cols)
    if not np.all(np.isfinite(J)):
        return float("inf")
    return float(np.abs(np.linalg.eigvals(J)).max())


def check_points(scenario, model, traj):
    """(label, t, z) of the points a run of ``scenario`` visits (module docstring)."""
    x0 = np.asarray(scenario.x0, float)
    pts = [("the initial state", 0.0, np.concatenate([x0, np.zeros(8)]))]
    tr = np.empty(6)
    from .trajectories import KIND_CONSTANT
    if getattr(traj, "compiled", False) and traj.kind == KIND_CONSTANT:
        th = traj(0.0, tr)[:2].copy()
        pts.append((f"the end equilibrium theta_d = [{math.degrees(th[0]):.4g}, "
                    f"{math.degrees(th[1]):.4g}] deg", 0.0, equilibrium(model, th)))
    else:
        for t in np.linspace(0.0, scenario.duration, POINTS_ALONG):
            th = traj(float(t), tr)[:2].copy()
            pts.append((f"theta_d(t = {t:.3g} s) = [{math.degrees(th[0]):.4g}, "
                        f"{math.degrees(th[1]):.4g}] deg (quasi-static)", float(t),
                        equilibrium(model, th)))
    return pts


def equilibrium(model, theta_d) -> np.ndarray:
    """The closed-loop equilibrium for a constant theta_d, as z: q = q_d, delta_d = -K^-1
    g_delta (Gl. 3.43-3.44; g_delta does not depend on delta), all rates zero."""
    theta_d = np.asarray(theta_d, float)
    delta = -model.g(np.concatenate([theta_d, np.zeros(4)]))[2:] / model.K
    return np.concatenate([theta_d, delta, np.zeros(6), delta, np.zeros(4)])


def model_arm(scenario, controller_model=None):
    """(step, controller) with the controller's own model as the arm: what a controller can
    check without the plant (its model is all it knows of the arm)."""
    from .controller import Controller
    from .trajectories import trajectory_from_spec
    model = controller_model or scenario.controller_model(scenario.plant_model())
    ctrl = Controller(model, scenario.controller, trajectory_from_spec(scenario.trajectory))

    def step(x, tau, dt):
        q, q_dot = ctrl.predict(x[:6], x[6:], tau, dt)
        return np.concatenate([q, q_dot])
    return step, ctrl


def _radii(scenario, delay_periods: int, arm, m: int = 1, predict: bool = False) -> list[Point]:
    step, ctrl = arm(scenario)
    pts = check_points(scenario, ctrl.model, ctrl.trajectory)
    return [Point(label, spectral_radius_at(step, ctrl, z, t, delay_periods, m, predict))
            for label, t, z in pts]


def _ticks(name: str, value) -> int:
    """A whole number of driver ticks (2 or 2.0), else ValueError naming it: a fractional delay
    is the caller's to turn into ticks (a command acts from the first tick at or after its
    arrival: flexarm_tools.sim.preflight.delay_ticks), never truncated here (1.5 was 1)."""
    if (isinstance(value, bool) or not isinstance(value, numbers.Real)
            or not math.isfinite(value) or value != int(value)):
        raise ValueError(f"{name}: must be a whole number of driver ticks, got {value!r}")
    return int(value)


def check(scenario, delay_periods: int = 0, advise: bool = True, arm=model_arm,
          ticks_per_sample: int = 1, predict: bool = False) -> Verdict:
    """The pre-flight verdict of ``scenario`` (law, discretization and rate as configured: the
    rate is the controller's); ``arm(scenario) -> (step, controller)`` gives the arm the loop is
    closed over (default: the controller's own model; scripts/simulate passes the simulated
    plant). ``delay_periods``: the command delay D in driver ticks, ``ticks_per_sample`` m of
    them per controller sample, ``predict``: answers for the predicted state (module
    docstring). The advice keeps m and D (in periods, not seconds). More than `MAX_IN_FLIGHT`
    answers in flight (ceil(D / m)): a verdict without points, ``not_judged`` says why (the
    map's cost grows with the cube of them; it is not computed)."""
    c = scenario.controller
    d, m = _ticks("delay_periods", delay_periods), _ticks("ticks_per_sample", ticks_per_sample)
    if d < 0 or m < 1 or (predict and not d):
        raise ValueError(f"delay_periods {delay_periods!r}, ticks_per_sample "
                         f"{ticks_per_sample!r}, predict {predict!r}: need D >= 0, m >= 1, "
                         "a delay to predict over")
    if in_flight(d, m) > MAX_IN_FLIGHT:
        why = (f"{d} ticks of command delay, beyond the {MAX_IN_FLIGHT} the map models" if m == 1
               else f"{d} driver ticks of command delay ({in_flight(d, m)} controller samples "
                    f"in flight), beyond the {MAX_IN_FLIGHT} the map models")
        return Verdict(c.rate_hz, c.discretization, c.law, d, [], ticks_per_sample=m,
                       predict=bool(predict), not_judged=why)
    v = Verdict(c.rate_hz, c.discretization, c.law, d, _radii(scenario, d, arm, m, predict),
                ticks_per_sample=m, predict=bool(predict))
    if advise and not v.stable:
        for rate in CANDIDATE_RATES:
            if rate <= c.rate_hz and c.discretization == "direct":
                continue               # the direct form only gets better at higher rates
            s = scenario.with_overrides(rate_hz=rate)
            if max(p.rho for p in _radii(s, d, arm, m, predict)) < 1.0:
                v.stable_rate_hz = rate
                break
        other = "sampled" if c.discretization == "direct" else "direct"
        s = replace(scenario, controller=replace(c, discretization=other))
        v.other_discretization_stable = max(
            p.rho for p in _radii(s, d, arm, m, predict)) < 1.0
    return v


# what the node's check cannot see when it also publishes the feedback command
FEEDBACK_CAVEAT = ("; judged as plain effort held over the controller's period: a driver that "
                   "takes flexarm/feedback_command evaluates the local law at every tick of its "
                   "own, which this check does not model (scripts/simulate --command feedback "
                   "--controller-rate judges that loop at the driver's rate)")


def node_verdict(scenario, how: str, feedback: bool = False) -> tuple[str, str] | None:
    """What the controller node does with its parameter ``preflight`` = ``how``: None for
    "off"; else the `check` of the scenario as (log level, line): "info" if stable, else
    "warning", or for "strict" `ParameterError` (the node does not start). ``feedback``: the
    node publishes the feedback command too, so an unstable line says what it judged (plain
    effort at the controller's rate; a slower controller under a feedback-command driver can
    be stable where this is not: docs/nodes.md, the stability region)."""
    if how == "off":
        return None
    v = check(scenario)
    if v.stable:
        return "info", v.message()
    line = v.message() + (FEEDBACK_CAVEAT if feedback else "")
    if how == "strict":
        raise ParameterError(f"parameter preflight = 'strict': {line}")
    return "warning", line
