"""The ROS interface both nodes share (SPEC section 8): topic names, types, QoS, joint names,
node names and the schema of the node parameters. ROS-free (rclpy is imported only by `qos`).

Topic names are relative (they follow a node namespace, e.g. ``__ns:=/arm1``), except ``/clock``
and ``/diagnostics`` which are global by ROS convention; every name can be remapped with standard
ROS remapping (``--ros-args -r joint_states:=/my/joint_states``).

QoS (issue 12 item 6): a control loop wants the latest state and command, not history, so the
state and command topics are reliable, keep-last, **volatile** on both sides (`qos("data")` for
what the nodes publish, `qos("reader")` for what they subscribe): a subscriber that joins late gets
the live stream from then on, never a backlog of stale samples (a stale command or state would be
taken for a live one). The writer's depth `QOS_DEPTH` only bounds how far a matched reader may
fall behind before reliable delivery gives up on a sample (4000 samples = 4 s at 1 kHz: longer
than Fast DDS's 3 s heartbeat period, so a sample the transport dropped is still in the writer's
history when the reader hears of the gap and asks for it again; being volatile, none of it ever
goes to a late joiner); a node's reader keeps a small `READER_DEPTH` (a slow node answers the latest
states, not a queue), except the plant's command readers (`COMMAND_READER_DEPTH`): the driver
judges every command that reaches it, an old one as stale, so none goes uncounted. A recorder
matches before the plant starts (``min_subscribers``), so it still records every message. Latched
(transient-local) only where a late joiner needs the last value: the arm markers (a viewer opened
late gets the arm's latest shape). A volatile reader matches writers of either durability, so a
driver with any reliable QoS is heard.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from enum import StrEnum

from .robot import COORD_NAMES, JOINT_NAMES, MODE_NAMES

__all__ = ["JOINT_NAMES", "MODE_NAMES", "COORD_NAMES"]

# ---------------------------------------------------------------------------- nodes
PLANT_NODE = "flexarm_plant"
CONTROLLER_NODE = "flexarm_controller"
ESTIMATOR_NODE = "flexarm_estimator"      # sensors -> states (issue 9)

# ---------------------------------------------------------------------------- topics
JOINT_STATES = "joint_states"                        # plant -> controller: theta, theta', effort
ELASTIC_STATES = "flexarm/elastic_states"            # plant -> controller: delta, delta'
EFFORT_COMMAND = "flexarm/effort_command"            # controller -> plant: tau (JointState effort)
EFFORT_CONTROLLER_COMMANDS = "effort_controller/commands"   # controller: [tau1, tau2] mirror
DESIRED_STATE = "flexarm/desired_state"              # controller: q_d, q_d'
CLOCK = "/clock"                                     # plant (lock-step): simulation time
DIAGNOSTICS = "/diagnostics"                         # both: health
ARM_MARKERS = "flexarm/arm_markers"                  # plant: the deformed arm (MarkerArray)
FEEDBACK_COMMAND = "flexarm/feedback_command"        # controller -> driver: local linear feedback
# the estimator node's (issue 9; with sensors the controller reads the first two instead of
# JOINT_STATES and ELASTIC_STATES): the contract's layouts, stamps of the state samples
ESTIMATE_JOINT_STATES = "flexarm/estimate/joint_states"      # theta_hat, theta_hat'
ESTIMATE_ELASTIC_STATES = "flexarm/estimate/elastic_states"  # delta_hat, delta_hat'
ESTIMATE_COVARIANCE = "flexarm/estimate/covariance"          # P of [q, q'], cdr.CovarianceCodec


@dataclass(frozen=True)
class Topic:
    name: str
    type: str            # ROS type name pkg/msg/Type
    names: tuple = ()    # JointState names in the order the nodes write them
    fields: tuple = ()   # JointState fields carrying one value per name


TOPICS = {
    "joint_states": Topic(JOINT_STATES, "sensor_msgs/msg/JointState", JOINT_NAMES,
                          ("position", "velocity", "effort")),
    "elastic_states": Topic(ELASTIC_STATES, "sensor_msgs/msg/JointState", MODE_NAMES,
                            ("position", "velocity")),
    "effort_command": Topic(EFFORT_COMMAND, "sensor_msgs/msg/JointState", JOINT_NAMES,
                            ("effort",)),
    "effort_controller_commands": Topic(EFFORT_CONTROLLER_COMMANDS,
                                        "std_msgs/msg/Float64MultiArray"),
    "desired_state": Topic(DESIRED_STATE, "sensor_msgs/msg/JointState", COORD_NAMES,
                           ("position", "velocity")),
    "clock": Topic(CLOCK, "rosgraph_msgs/msg/Clock"),
    "diagnostics": Topic(DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray"),
    "arm_markers": Topic(ARM_MARKERS, "visualization_msgs/msg/MarkerArray"),
    # tau0 + K (x - x0) + tau_t (t - t0) for the answered state (flexarm_msgs, cdr.encode_feedback)
    "feedback_command": Topic(FEEDBACK_COMMAND, "flexarm_msgs/msg/FeedbackCommand", JOINT_NAMES),
}

# ---------------------------------------------------------------------------- QoS
# writer history of the data topics: how far a matched reliable reader may lag before samples
# are overwritten (100 lost 473 of 24,038 states under load; 1000 = 1 s still lost bursts of
# 11-377 samples in 60 s soaks: a dropped sample is asked for again only after the writer's next
# heartbeat, every 3 s in Fast DDS). 4 s at 1 kHz; volatile, so a late joiner gets none of it.
QOS_DEPTH = 4000
READER_DEPTH = 10        # a node's reader of the data topics (the ROS default depth)
# the plant's readers of the command topics: every command that arrives is judged (accepted,
# or rejected and counted by its reason: an old one as stale), none overwritten unjudged in the
# reader's history (with 10, a burst of 20 bad commands while the plant was descheduled for a
# few ms lost its oldest 10 uncounted). 100 = a 100 ms stall of a 1 kHz controller, whose
# backlog (~20 us a command) the plant judges in a few ms.
COMMAND_READER_DEPTH = 100
# the estimator node's readers of /joint_states and the sensor topics (issue 9): every sample is
# needed (each state's torque drives the prediction, each reading is a measurement), so they keep
# as much as the writers do: a stall of the node up to QOS_DEPTH samples (4 s at 1 kHz) is
# caught up in stamp order, not dropped (with READER_DEPTH 10 a 15-90 ms stall lost all but the
# newest 10 states and the filter predicted across the gap with the last torque)
ESTIMATOR_READER_DEPTH = QOS_DEPTH
MARKER_DEPTH = 10        # latched markers: a recorder lagging a few marker periods loses none
RECORDER_DEPTH = 100000  # a recorder's reader history (never overwrites what it has not taken)


def qos(kind: str = "data"):
    """rclpy QoSProfile: "data" (what the nodes publish on the state and command topics:
    reliable, keep-last QOS_DEPTH, volatile), "reader" (what the nodes subscribe with: reliable,
    keep-last READER_DEPTH, volatile), "commands" (the plant's reader of the command topics:
    like "reader", keep-last COMMAND_READER_DEPTH, so a burst is judged whole), "estimator"
    (the estimator node's readers: like "reader", keep-last ESTIMATOR_READER_DEPTH, so a stall
    is caught up, every sample used), "recorder" (a
    logging reader of the data topics: volatile like "reader", deep history, so a slow reader
    drops nothing it has received), "clock"
    (reliable keep-last 10, volatile, like Gazebo's /clock), "diagnostics" (reliable, 10,
    volatile), "markers" (reliable, keep-last MARKER_DEPTH, transient-local: latched, a viewer
    opened late still gets the arm's latest shape)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    depth = {"data": QOS_DEPTH, "reader": READER_DEPTH, "commands": COMMAND_READER_DEPTH,
             "estimator": ESTIMATOR_READER_DEPTH,
             "recorder": RECORDER_DEPTH,
             "markers": MARKER_DEPTH, "clock": 10, "diagnostics": 10}
    if kind not in depth:
        raise ValueError(f"unknown QoS kind {kind!r}")
    latched = kind == "markers"
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth[kind],
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


def msg_class(topic_key: str):
    """The rclpy message class of a topic of `TOPICS`."""
    import importlib
    pkg, _, name = TOPICS[topic_key].type.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


# ---------------------------------------------------------------------------- timing
MODES = ("lockstep", "realtime")
COMMAND_INPUTS = ("effort_command", "effort_controller", "both")
SET_ACTIVE = "~/set_active"      # std_srvs/srv/SetBool service of both nodes


def period_ns(rate_hz: float) -> int:
    """Sample period in integer ns (the same as flexarm_tools.sim.simulation.period_ns)."""
    return int(round(1e9 / rate_hz))


# ---------------------------------------------------------------------------- rejections
class Reject(StrEnum):
    """Why a node rejects a message (a driver a command, the controller a state): one kind per
    rejection counter of /diagnostics (``rejected_<kind>``, ``driver_rejected_<kind>``).
    Members are their strings, so a counter dict keyed by the strings counts them and a log
    line prints them as before."""

    NONFINITE = "nonfinite"      # a value is NaN or infinite
    LENGTH = "length"            # a field or array has the wrong length or shape
    NAMES = "names"              # the JointState names are not the joints'
    STALE = "stale"              # older than the newest accepted, too old, never published
    MALFORMED = "malformed"      # cannot be decoded (or nothing above names it)
    KIND = "kind"                # a kind of command this driver does not accept
    STAMP = "stamp"              # a feedback command's stamp is no integer >= 0
    FUTURE = "future"            # (controller) a state stamped ahead of its clock


@dataclass(frozen=True)
class Rejection:
    """A rejected command: its kind and what was wrong, for the log; ``str``: "kind: detail"
    (the line the nodes log)."""

    reason: Reject
    detail: str

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}"


# ---------------------------------------------------------------------------- parameters
# The one parameter table: type, range, unit and description of every node parameter. The nodes
# declare their ROS parameters from it (node_support.NodeParameters: typed descriptors with
# FloatingPointRange / IntegerRange, so `ros2 param describe` shows both), `Param.check`
# validates a value against it, and the table of docs/nodes.md is generated from it
# (`parameters_markdown`; tests/unit/test_params.py checks the file matches).
_INT64 = 2 ** 63 - 1


@dataclass(frozen=True)
class Param:
    """One node parameter. Ranges are in ``unit``: ``min``/``max`` inclusive, ``above``
    exclusive; for a double array they hold for every value. ``unset`` is the value meaning
    "not given" (0 = the scenario's, "" = the scenario's, [] = the scenario's / no limit): it is
    accepted whatever the range. ``length``: the number of values of a (set) double array."""

    name: str
    type: str            # "string", "double", "int", "double_array", "bool"
    default: object
    nodes: tuple         # which nodes declare it ("plant", "controller")
    description: str
    unit: str = ""
    min: float | None = None
    max: float | None = None
    above: float | None = None
    choices: tuple = ()
    length: int | None = None
    unset: object = None
    nonempty: bool = False       # a string that must not be empty
    whole_ns: bool = False       # a rate (Hz) whose period is a whole number of nanoseconds

    @property
    def kind(self) -> str:       # the earlier name of `type`
        return self.type

    # ---- validation --------------------------------------------------------------------
    def check(self, value):
        """``value`` converted to this parameter's Python type (float, int, str, bool, list of
        float) if it is valid, else `ParameterError` naming the parameter and the value."""
        from .params import ParameterError

        def bad(why: str) -> ParameterError:
            return ParameterError(f"parameter {self.name} = {_fmt(value)}: {why}")

        t, v = self.type, value
        if t == "bool":
            if not isinstance(v, bool):
                raise bad("expected a bool (true or false)")
            return v
        if t == "string":
            if self.choices and _is_number(v):
                v = str(v)              # -p law:=3.1 arrives as a double
            if not isinstance(v, str):
                raise bad("expected a string")
            v = v.strip()
            if self.nonempty and not v:
                raise bad("must not be empty")
            if self.choices and v not in self.choices:
                raise bad(f"not one of {list(self.choices)}")
            return v
        if t in ("double", "int"):
            if not _is_number(v) or not math.isfinite(v):
                raise bad(f"expected a finite {'double' if t == 'double' else 'integer'}"
                          f"{self._in_unit()}")
            if t == "int":
                if v != int(v):
                    raise bad("expected an integer")
                v = int(v)
            else:
                v = float(v)
            if self.unset is not None and v == self.unset:
                return v
            why = self._range_violation(v)
            if why:
                raise bad(why)
            return v
        if t == "double_array":
            if v is None:
                return []
            if isinstance(v, (str, bytes, bool)) or _is_number(v):
                raise bad(f"expected a list of {self.length or ''} numbers".replace("  ", " "))
            try:
                vals = list(v)
            except TypeError:
                raise bad("expected a list of numbers") from None
            if not vals and self.unset == []:
                return []
            if not all(_is_number(x) for x in vals):
                raise bad("expected numbers")
            if self.length is not None and len(vals) != self.length:
                raise bad(f"expected {self.length} values, got {len(vals)}")
            for i, x in enumerate(vals):
                if not math.isfinite(x):
                    raise bad(f"[{i}] must be finite")
                why = self._range_violation(float(x))
                if why:
                    raise bad(f"[{i}] {why}")
            return [float(x) for x in vals]
        raise AssertionError(t)

    def _in_unit(self) -> str:
        return f" ({self.unit})" if self.unit else ""

    def _range_violation(self, x: float) -> str:
        u = f" {self.unit}" if self.unit else ""
        if self.above is not None and not x > self.above:
            return f"must be > {self.above:g}{u}{self._unset_text()}"
        if self.min is not None and x < self.min:
            return f"must be >= {self.min:g}{u}{self._unset_text()}"
        if self.max is not None and x > self.max:
            return f"must be <= {self.max:g}{u}"
        if self.whole_ns and abs(1e9 / x - round(1e9 / x)) > 1e-6:
            return "does not give a whole number of nanoseconds per sample"
        return ""

    def _unset_text(self) -> str:
        return f" (or {_md_value(self.unset)})" if self.unset not in (None, [], "") else ""

    # ---- description -------------------------------------------------------------------
    def range_text(self) -> str:
        """The range in words (docs, ``additional_constraints`` of the descriptor)."""
        parts = []
        if self.choices:
            parts.append("one of " + ", ".join(f"`{c}`" if c else "`''`" for c in self.choices))
        lo = (f"> {self.above:g}" if self.above is not None else
              f">= {self.min:g}" if self.min is not None else "")
        hi = f"<= {self.max:g}" if self.max is not None else ""
        if lo or hi:
            parts.append(", ".join(x for x in (lo, hi) if x))
        if self.whole_ns:
            parts.append("a whole number of ns per sample")
        if self.length is not None:
            parts.insert(0, f"{self.length} values")
        if self.unset is not None:
            parts.append(f"or {_md_value(self.unset)}")
        if self.nonempty:
            parts.append("not empty")
        return "; ".join(parts)

    def descriptor(self):
        """The rcl_interfaces ParameterDescriptor: static type, read-only, the range as
        FloatingPointRange (double, double array) or IntegerRange (int)."""
        from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                        ParameterType)
        types = {"string": ParameterType.PARAMETER_STRING,
                 "double": ParameterType.PARAMETER_DOUBLE,
                 "int": ParameterType.PARAMETER_INTEGER,
                 "double_array": ParameterType.PARAMETER_DOUBLE_ARRAY,
                 "bool": ParameterType.PARAMETER_BOOL}
        unit = f" [{self.unit}]" if self.unit else ""
        d = ParameterDescriptor(name=self.name, type=types[self.type],
                                description=self.description + unit,
                                additional_constraints=self.range_text(), read_only=True,
                                dynamic_typing=False)
        lo = self.above if self.above is not None else self.min
        if isinstance(self.unset, (int, float)) and lo is not None:
            lo = min(lo, self.unset)
        if self.type in ("double", "double_array") and (lo is not None or self.max is not None):
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo if lo is not None else -sys.float_info.max),
                to_value=float(self.max if self.max is not None else sys.float_info.max),
                step=0.0)]
        if self.type == "int" and (lo is not None or self.max is not None):
            d.integer_range = [IntegerRange(
                from_value=int(lo if lo is not None else -_INT64 - 1),
                to_value=int(self.max if self.max is not None else _INT64), step=1)]
        return d


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _fmt(v) -> str:
    return repr([float(x) if _is_number(x) else x for x in v]) if isinstance(
        v, (list, tuple)) or type(v).__name__ in ("ndarray", "array") else repr(v)


_BOTH = ("plant", "controller")
_RATE_MAX = 1e6          # Hz (= scenario.RATE_MAX): a 1 us period
_DURATION_MAX = 9.2e9    # s (= scenario.DURATION_MAX): int64 nanosecond stamps
PARAMETERS = (
    Param("scenario", "string", "paper-3.1-constant", _BOTH,
          "scenario name (paper-3.1-constant ...) or path of a scenario YAML (the files of "
          "scripts/simulate)", nonempty=True),
    Param("mode", "string", "lockstep", _BOTH,
          "lockstep (deterministic, sim time) or realtime (wall clock)", choices=MODES),
    Param("rate", "double", 0.0, _BOTH, "control rate; 0 = the scenario's", unit="Hz",
          min=1.0, max=_RATE_MAX, unset=0.0, whole_ns=True),
    Param("discretization", "string", "", ("controller",),
          "direct or sampled; empty = the scenario's", choices=("", "direct", "sampled")),
    Param("law", "string", "", ("controller",), "control law 3.1 or 3.2; empty = the scenario's",
          choices=("", "3.1", "3.2")),
    Param("duration", "double", 0.0, ("plant",),
          "simulated time; 0 = the scenario's; the plant stops after it", unit="s",
          above=0.0, max=_DURATION_MAX, unset=0.0),
    Param("K_p", "double_array", [], ("controller",), "diag(K_p) of (3.49); [] = the scenario's",
          above=0.0, length=6, unset=[]),
    Param("Lambda", "double_array", [], ("controller",),
          "diag(Lambda) of (3.50); [] = the scenario's", unit="1/s", above=0.0, length=6,
          unset=[]),
    Param("eps", "double_array", [], ("controller",), "eps_ij of (3.56); [] = the scenario's",
          unit="m^2/s^2", above=0.0, length=4, unset=[]),
    Param("beta", "double_array", [], ("controller",), "beta_ij of (3.56); [] = the scenario's",
          unit="1/s", min=0.0, length=4, unset=[]),
    Param("D_Delta", "double_array", [], ("controller",),
          "diag(D_Delta) of (3.57); [] = the scenario's", unit="N s/m", min=0.0, length=4,
          unset=[]),
    Param("initial_theta", "double_array", [], ("plant",), "theta(0); [] = the scenario's",
          unit="rad", min=-2 * math.pi, max=2 * math.pi, length=2, unset=[]),
    Param("initial_delta", "double_array", [], ("plant",),
          "delta(0), within the robot's delta_bound; [] = the scenario's", unit="m",
          min=-1.0, max=1.0, length=4, unset=[]),
    Param("initial_dtheta", "double_array", [], ("plant",), "theta'(0); [] = the scenario's",
          unit="rad/s", min=-100.0, max=100.0, length=2, unset=[]),
    Param("initial_ddelta", "double_array", [], ("plant",), "delta'(0); [] = the scenario's",
          unit="m/s", min=-100.0, max=100.0, length=4, unset=[]),
    Param("state_timeout", "double", 1.0, ("plant",),
          "lock-step: time without an answer after which the plant re-publishes the current "
          "state", unit="s", above=0.0, max=3600.0),
    Param("min_subscribers", "int", 1, ("plant",),
          "the plant starts when each state topic has this many subscriptions (e.g. 2 = "
          "controller + recorder); lock-step also waits for the controller's command publisher "
          "(and needs >= 1), real time does not (0 = start at once)", min=0, max=1000),
    Param("exit_at_end", "bool", True, ("plant",), "exit after `duration` (else idle until stopped)"),
    Param("command_timeout", "double", 0.01, ("plant",),
          "real-time mode: the age (from its publication) beyond which a plain effort answering "
          "a state is stale and rejected (a feedback command: beyond hold_timeout, if longer; "
          "docs/hardware.md); without a fresh command the torque "
          "is kept for hold_timeout, then ramped to zero over ramp_time", unit="s", above=0.0,
          max=60.0),
    Param("effort_limit", "double_array", [30.0, 10.0], ("plant",),
          "|tau_i| clamped to these 2 values (the simulated motors' rating, about 2-3x what the "
          "report's runs ask); [] = no limit", unit="N m", above=0.0, length=2, unset=[]),
    Param("command_input", "string", "effort_command", ("plant",),
          "which command topic the plant obeys: effort_command (flexarm/effort_command, "
          "stamped), effort_controller (effort_controller/commands, Float64MultiArray, "
          "real-time only) or both", choices=COMMAND_INPUTS),
    Param("max_lag", "double", 0.002, ("plant",),
          "real-time mode: a tick later than this (a stall of the machine) drops the lost wall "
          "time (simulated time slips behind the clock) instead of integrating the backlog with "
          "stale commands", unit="s", above=0.0, max=10.0),
    Param("accept", "string", "both", ("plant",),
          "which command kinds the plant applies: effort (plain torques), feedback (the local "
          "linear feedback of flexarm/feedback_command, evaluated at every tick with the "
          "plant's own state and clock) or both (for one state the feedback command wins)",
          choices=("effort", "feedback", "both")),
    Param("hold_timeout", "double", 0.25, ("plant",),
          "real-time mode: the last command (a feedback command: its local law) is kept this "
          "long without a fresh one (a plain effort at most 10 ms); then the torque ramps to "
          "zero over ramp_time", unit="s", min=0.0, max=60.0),
    Param("ramp_time", "double", 0.5, _BOTH,
          "a stop ramps the torque to zero over this time (plant: after hold_timeout without a "
          "fresh command, on ~/set_active false; controller: its stops and deactivation, on "
          "the command topics, driven by the states it receives); 0 = at once", unit="s",
          min=0.0, max=60.0),
    Param("feedback_command", "bool", True, ("controller",),
          "publish flexarm/feedback_command (tau0, x0, K, tau_t of each answered state) beside "
          "the plain effort commands (off with predict_periods > 0)"),
    Param("stale_periods", "int", 50, ("controller",),
          "real-time mode: no new state for this many sample periods -> stop commanding (zero "
          "torque once, then silence) until states come again", min=1, max=1_000_000),
    Param("resume_samples", "int", 10, ("controller",),
          "real-time mode: consecutive valid states after a self-resetting stop (stale, "
          "non-finite, stamps backwards) before commanding resumes", min=1, max=1_000_000),
    Param("preflight", "string", "warn", ("controller",),
          "the pre-flight stability check at start-up (one-sample spectral radius of the "
          "sampled loop over the controller's model at the initial state and the target "
          "equilibrium, docs/analysis.md): warn (log a warning naming a stable rate), strict "
          "(refuse to start, exit code 2) or off", choices=("warn", "strict", "off")),
    Param("predict_periods", "int", 0, ("controller",),
          "real-time mode: answer the state the controller's model predicts this many sample "
          "periods ahead under the commands still in flight (delay compensation of plain "
          "effort commands for a driver that applies them from their arrival on: 1); 0 = off; "
          "> 0 turns the feedback command off; lock-step ignores it", min=0, max=10),
    Param("v_max", "double", 10.0, ("controller",),
          "|q'| (Euclidean norm of the 6 velocities) above which the controller stops, latched "
          "(the v_m of Satz 3.1)", unit="rad/s, m/s", above=0.0, max=1e4),
    Param("delta_bound", "double", 0.0, ("controller",),
          "max |delta_ij| above which the controller stops, latched (Eigenschaft 2.1); 0 = the "
          "robot file's delta_bound", unit="m", above=0.0, max=1.0, unset=0.0),
    Param("marker_rate", "double", 30.0, ("plant",),
          "rate of flexarm/arm_markers (the deformed arm as MarkerArray, every "
          "round(rate / marker_rate)-th sample, stamped like it); 0 = off", unit="Hz",
          min=0.0, max=1000.0),
    Param("marker_scale", "double", 1.0, ("plant",),
          "deflections x this in flexarm/arm_markers (1 = true size)", above=0.0, max=1000.0),
    Param("marker_frame", "string", "world", ("plant",), "frame_id of flexarm/arm_markers",
          nonempty=True),
    Param("sensors", "string", "", ("plant",),
          "sensor mode (issue 9): also publish the readings of this sensor file (ideal, "
          "realistic or a path) on flexarm/sensors/* (docs/estimator.md); empty = off"),
    Param("start_active", "bool", True, ("plant", "controller"),
          "start active (plant: torque enabled; controller: commanding); else wait for "
          "~/set_active (std_srvs/SetBool) true"),
    Param("sched_priority", "int", 50, _BOTH,
          "real-time mode: run the node's threads SCHED_FIFO at this priority (1..99), as "
          "ros2_control's controller manager does, but Fast DDS's asynchronous writer thread "
          "(it polls a mutex); where not permitted a warning and normal scheduling; 0 = "
          "normal scheduling", min=0, max=99),
    Param("stats_file", "string", "", _BOTH,
          "write the run's statistics (plant: timing, latency, missed periods, counters; "
          "controller: counters, faults) as JSON here at the end; empty = none"),
)


def parameter(name: str) -> Param:
    """The `Param` of ``name``."""
    for p in PARAMETERS:
        if p.name == name:
            return p
    raise KeyError(name)


def parameters_markdown() -> str:
    """The parameter table of docs/nodes.md, generated from `PARAMETERS`."""
    rows = ["| parameter | node | type | default | unit | range | meaning |",
            "|---|---|---|---|---|---|---|"]
    for p in PARAMETERS:
        node = "both" if set(p.nodes) == set(_BOTH) else ", ".join(p.nodes)
        typ = f"double[{p.length}]" if p.type == "double_array" else p.type
        default = "`''`" if p.default == "" else f"`{_md_value(p.default)}`"
        cells = [f"`{p.name}`", node, typ, default, p.unit, p.range_text(), p.description]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows) + "\n"


DOCS_BEGIN = "<!-- parameters: generated from contract.PARAMETERS by " \
    "`python -m flexarm_msgs_cfg.contract docs/nodes.md`; do not edit -->"
DOCS_END = "<!-- parameters: end -->"


def docs_with_parameters(text: str) -> str:
    """``text`` (docs/nodes.md) with the block between DOCS_BEGIN and DOCS_END regenerated."""
    i, j = text.find(DOCS_BEGIN), text.find(DOCS_END)
    if i < 0 or j < i:
        raise ValueError("the parameter table markers are missing")
    return text[:i] + DOCS_BEGIN + "\n" + parameters_markdown() + text[j:]


def _md_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(f"{x:g}" for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


# parameters rclpy itself declares (never refused as unknown)
ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")


def default(name: str):
    """The default value of parameter ``name``."""
    for p in PARAMETERS:
        if p.name == name:
            return p.default
    raise KeyError(name)


def parameters_of(node: str) -> tuple:
    return tuple(p for p in PARAMETERS if node in p.nodes)


if __name__ == "__main__":     # regenerate the parameter table of docs/nodes.md
    import pathlib
    for _f in sys.argv[1:]:
        _p = pathlib.Path(_f)
        _p.write_text(docs_with_parameters(_p.read_text(encoding="utf-8")), encoding="utf-8")
