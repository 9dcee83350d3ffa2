"""What both flexarm nodes need from rclpy, once: parameters (declared, typed, validated, refused
with name and value), a minimal single-threaded wait loop for serialized messages, clean
start-up/shutdown (SIGINT/SIGTERM: exit code 0, no traceback) and diagnostics.

Why a wait loop of our own instead of an rclpy executor: the nodes' data path is one or two raw
subscriptions whose callbacks must run in a fixed order in one thread, and every microsecond of
Python per message is a microsecond per lock-step step. `WaitLoop.spin_once` builds one rcl wait
set of the subscriptions and the node's services (parameter services keep working for
``ros2 param``), waits, and takes the serialized messages itself: measured ~3-5x the round trips
per second of ``SingleThreadedExecutor`` with the same messages, and it never hangs on shutdown
(see docs/nodes.md for the numbers). Imports rclpy: only the node modules import this.
"""
from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import replace

import numpy as np
import rclpy
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.logging import LoggingSeverity as _SEVERITY
from rclpy.signals import SignalHandlerOptions

from . import contract
from .dds_env import (CWD_PROFILE, DDS_PROFILE, PROFILES_ENV,  # noqa: F401 (re-exported)
                      PUBLICATION_MODE_ENV, dds_environment, socket_buffer_shortfall)
from .params import ParameterError, load_ros_parameters_file, params_file_arguments
from .scenario import Scenario, load_scenario

MAX_WAIT_NS = 50_000_000   # longest single wait: bounds the reaction to SIGINT/SIGTERM


# ---------------------------------------------------------------------------- stop flag
class StopFlag:
    """Set by SIGINT/SIGTERM (Python-level handlers: the waits are bounded by MAX_WAIT_NS)."""

    def __init__(self):
        self.stopped = False
        self.signal = None

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame):
        self.stopped = True
        self.signal = signum


STOP = StopFlag()


# ---------------------------------------------------------------------------- parameters
def _fmt(v) -> str:
    return repr(list(v)) if isinstance(v, (list, tuple, np.ndarray)) else repr(v)


class NodeParameters:
    """Declare this node's parameters of `contract.PARAMETERS` with their static type and range
    (`contract.Param.descriptor`: typed, read-only, FloatingPointRange / IntegerRange, so
    ``ros2 param describe`` shows both) and validate every value against the table once, at
    start-up; `ParameterError` names the parameter and the value.

    A value given on the command line or in a parameter file is checked and converted before it
    is declared (an integer for a double, ``-p rate:=1000``, is taken as 1000.0; ``-p law:=3.1``
    arrives as a double and is taken as "3.1"): a wrong value is refused with the table's words,
    not with rclpy's type error. A double array whose value is ``[]`` (which rcl reads as "not
    set") is declared with its type and no value: "not set" = the scenario's (for
    ``effort_limit``: no limit)."""

    def __init__(self, node, which: str):
        from rclpy.parameter import Parameter
        self.node = node
        self.params = {p.name: p for p in contract.parameters_of(which)}
        known = {p.name for p in contract.PARAMETERS} | set(contract.ROS_PARAMETERS)
        overrides = getattr(node, "_parameter_overrides", {}) or {}
        # A name no flexarm node knows is most likely a typo, but a parameter file shared by
        # several nodes (/**) may hold other nodes' parameters: warn, do not refuse.
        unknown = [f"{n} = {_fmt(prm.value)}" for n, prm in overrides.items()
                   if n not in known and not n.startswith("qos_overrides.")]
        if unknown:
            node.get_logger().warning(
                f"ignoring unknown parameter(s): {', '.join(unknown)} (known: "
                f"{', '.join(sorted(p.name for p in contract.PARAMETERS))})")
        self.values = {}
        for p in self.params.values():
            given = overrides[p.name].value if p.name in overrides else p.default
            value = p.check(given)
            self.values[p.name] = value
            empty_array = p.type == "double_array" and not value
            node.declare_parameter(
                p.name, Parameter.Type.DOUBLE_ARRAY if empty_array else
                (str(value) if p.type == "string" else value),
                p.descriptor(), ignore_override=True)

    def get(self, name: str):
        """The validated value of parameter ``name`` (float, int, str, bool or list of float;
        [] for a double array not set)."""
        return self.values[name]


def scenario_from_parameters(p: NodeParameters) -> tuple[Scenario, str]:
    """The scenario with every override of the node's parameters applied, and the timing mode.
    The values were validated against `contract.PARAMETERS` by `NodeParameters`; what depends on
    the scenario (the initial deflection within the robot's delta_bound) is checked here."""
    name = p.get("scenario")
    try:
        scen = load_scenario(name)
    except ParameterError as exc:
        raise ParameterError(f"parameter scenario = {name!r}: {exc}") from None
    mode = p.get("mode")
    kw = {}
    if p.get("rate"):
        kw["rate_hz"] = p.get("rate")
    for key in ("discretization", "law", "duration"):
        if key in p.params and p.get(key):
            kw[key] = p.get(key)
    scen = scen.with_overrides(**kw)
    # gains (controller)
    gains = {key: tuple(p.get(key)) for key in ("K_p", "Lambda", "eps", "beta", "D_Delta")
             if key in p.params and p.get(key)}
    if gains:
        scen = replace(scen, controller=replace(scen.controller, **gains))
    # initial state (plant)
    x0 = np.array(scen.x0, float)
    for key, sl in (("initial_theta", slice(0, 2)), ("initial_delta", slice(2, 6)),
                    ("initial_dtheta", slice(6, 8)), ("initial_ddelta", slice(8, 12))):
        if key in p.params and p.get(key):
            x0[sl] = p.get(key)
    bound = scen.robot.delta_bound
    if "initial_delta" in p.params and p.get("initial_delta") and np.abs(x0[2:6]).max() > bound:
        raise ParameterError(f"parameter initial_delta = {_fmt(p.get('initial_delta'))}: must "
                             f"be within the robot's delta_bound {bound:g} m")
    scen = replace(scen, x0=x0)
    return scen, mode


# ---------------------------------------------------------------------------- wait loop
class WaitLoop:
    """A minimal single-threaded executor for raw subscriptions (and the node's services)."""

    def __init__(self, node):
        self.node = node
        self.context = node.context
        self.subs = []          # (subscription, handler(bytes, info))
        self._ws = None
        self._sizes = None
        self._services = None

    def subscribe(self, topic_key: str, topic: str, qos, handler):
        """Raw subscription; ``handler(data: bytes, info: dict)`` runs inside `spin_once`."""
        sub = self.node.create_subscription(contract.msg_class(topic_key), topic,
                                            lambda _msg: None, qos, raw=True)
        self.subs.append((sub, handler))
        return sub

    def refresh(self) -> None:
        """Take the node's services anew at the next wait (after creating one)."""
        self._services = None

    def spin_once(self, timeout_ns: int) -> None:
        """Wait up to ``timeout_ns`` (capped at MAX_WAIT_NS) and dispatch what is ready."""
        services = self._services
        if services is None:     # the node's services (parameters, type description,
            # ~/set_active): fixed at the first wait (create services before it, or `refresh`)
            services = self._services = list(self.node.services)
        sizes = (len(self.subs), len(services))
        if sizes != self._sizes:
            self._ws = _rclpy.WaitSet(sizes[0], 0, 0, 0, sizes[1], 0, self.context.handle)
            self._sizes = sizes
        ws = self._ws
        ws.clear_entities()
        for sub, _ in self.subs:
            ws.add_subscription(sub.handle)
        for srv in services:
            ws.add_service(srv.handle)
        ws.wait(max(0, min(int(timeout_ns), MAX_WAIT_NS)))
        for sub, handler in self.subs:
            h, mt = sub.handle, sub.msg_type
            while True:
                got = h.take_message(mt, True)
                if got is None:
                    break
                handler(got[0], got[1])
        if services:
            ready = ws.get_ready_entities("service")
            if ready:
                for srv in services:
                    if srv.handle.pointer in ready:
                        self._serve(srv)

    @staticmethod
    def _serve(srv) -> None:
        got = srv.handle.service_take_request(srv.srv_type.Request)
        if got is None:
            return
        request, header = got
        if header is None:
            return
        response = srv.callback(request, srv.srv_type.Response())
        srv.send_response(response, header)

    def sleep_until(self, deadline_ns: int, clock=time.monotonic_ns) -> None:
        """Dispatch messages until the monotonic time ``deadline_ns`` (or a stop)."""
        while not STOP.stopped:
            left = deadline_ns - clock()
            if left <= 0:
                return
            self.spin_once(left)


# ---------------------------------------------------------------------------- logging
class NodeLogger:
    """A node's logger (``info``/``warning``/``error``/``debug``) that hands the line to rcutils
    directly, with the caller taken from the frame. rclpy's `RcutilsLogger.log` finds its caller
    with ``inspect.getframeinfo`` and ``os.path.realpath`` on every call, which read and stat
    the source files: 1.7-2.5 ms per line measured at load 11 (20 us this way), so at 1 kHz one
    warning cost two periods, and a stall's stop and resume lines lengthened the stall. The
    output is the same: rcutils formats it, the node's severity threshold and /rosout apply."""

    def __init__(self, logger):
        self.logger = logger           # rclpy's, for what this does not wrap
        self.name = logger.name
        self._paths = {}               # co_filename -> absolute path (as rclpy writes it)

    def _log(self, severity, text: str) -> None:
        if not _rclpy.rclpy_logging_logger_is_enabled_for(self.name, severity):
            return
        caller = sys._getframe(2)      # the frame that called info/warning/error/debug
        code = caller.f_code
        path = self._paths.get(code.co_filename)
        if path is None:
            path = self._paths[code.co_filename] = os.path.abspath(code.co_filename)
        _rclpy.rclpy_logging_rcutils_log(severity, self.name, str(text), code.co_name, path,
                                         caller.f_lineno)

    def debug(self, text: str) -> None:
        self._log(_SEVERITY.DEBUG, text)

    def info(self, text: str) -> None:
        self._log(_SEVERITY.INFO, text)

    def warning(self, text: str) -> None:
        self._log(_SEVERITY.WARN, text)

    def error(self, text: str) -> None:
        self._log(_SEVERITY.ERROR, text)


def ros_now_ns(node):
    """``now() -> int``: the node's ROS clock in ns, without rclpy's `Time` object per call
    (`Clock.now` builds one: ~10 % of the plant's tick at 1 kHz in a profile). rcl's ROS time
    is the system clock (CLOCK_REALTIME: `time.time_ns`) while no time source overrides it
    (use_sim_time, /clock), so that is read directly then: 1.1 us instead of 2.5 for rcl's
    time point object (the override is asked at every call: a parameter may switch it)."""
    from rclpy.clock_type import ClockType
    clock = node.get_clock()
    handle = clock.handle
    if clock.clock_type != ClockType.ROS_TIME:
        return lambda: handle.get_now().nanoseconds
    overridden = handle.get_ros_time_override_is_enabled
    wall = time.time_ns
    return lambda: handle.get_now().nanoseconds if overridden() else wall()


# ---------------------------------------------------------------------------- activation
def set_active_service(node, on_request):
    """The ``~/set_active`` service (std_srvs/srv/SetBool) of a flexarm node, served by
    `WaitLoop.spin_once` between two messages (no executor, no thread).
    ``on_request(active: bool) -> str`` applies the request and returns the message of the
    response (success is always True: both requests are valid in every state)."""
    from std_srvs.srv import SetBool

    def callback(request, response):
        try:
            response.message = on_request(bool(request.data))
            response.success = True
        except Exception as exc:      # never let a service request kill the node
            response.success, response.message = False, f"{type(exc).__name__}: {exc}"
        return response
    return node.create_service(SetBool, contract.SET_ACTIVE, callback)


def throttled_logger(log, period_s: float = 2.0):
    """``warn(kind, text)``: a warning at most once per ``period_s`` per kind of event (a flood
    of bad messages must not flood the log)."""
    last = {}

    def warn(kind: str, text: str) -> None:
        now = time.monotonic()
        if now - last.get(kind, -1e9) > period_s:
            last[kind] = now
            log.warning(text)
    return warn


class RateMeter:
    """Events per second between two `rate` calls (for /diagnostics)."""

    def __init__(self, clock=time.monotonic_ns):
        self.clock = clock
        self.count = 0
        self._last_count = 0
        self._last_t = clock()

    def rate(self) -> float:
        now = self.clock()
        dt = now - self._last_t
        r = (self.count - self._last_count) * 1e9 / dt if dt > 0 else 0.0
        self._last_count, self._last_t = self.count, now
        return round(r, 1)


def write_json(path: str, data: dict, who: str) -> None:
    """Write a stats file; a failure is one line on stderr, never an exception."""
    import json
    try:
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=1, default=str)
    except OSError as exc:
        print(f"{who}: cannot write stats_file {path!r}: {exc}", file=sys.stderr)


# ---------------------------------------------------------------------------- scheduling
# Fast DDS's asynchronous writer thread ("dds.asyn.*") waits for a writer's mutex by polling it
# (try_lock, then round again: FlowControllerImpl, ros2/rmw_fastrtps#666). At SCHED_FIFO it
# never lets the thread holding that mutex run: two such orphaned nodes were found spinning at
# 200 % CPU each, their main threads blocked, SIGTERM pending for 22 minutes. It stays normal.
NORMAL_THREADS = ("dds.asyn",)


def realtime_scheduling(priority: int) -> str:
    """SCHED_FIFO at ``priority`` (1..99) for every thread of this process (the DDS threads
    included) but those named in ``NORMAL_THREADS``; returns "" or why it could not be done
    (then nothing changes)."""
    import os
    if not 1 <= priority <= 99:
        return f"sched_priority {priority}: must be 1..99"
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    param = os.sched_param(priority)
    for tid in tids:
        if tid and thread_name(tid).startswith(NORMAL_THREADS):
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except (OSError, AttributeError) as exc:
            return f"SCHED_FIFO {priority} not permitted: {exc}"
    return ""


def thread_name(tid: int) -> str:
    """The name of thread ``tid`` of this process ("" when it is gone)."""
    try:
        with open(f"/proc/self/task/{tid}/comm", encoding="utf-8", errors="replace") as fh:
            return fh.read().strip()
    except OSError:
        return ""


def fine_timer_slack(ns: int = 1000) -> None:
    """Timed waits of this thread overshoot by at most ~``ns`` instead of the default 50 us
    (prctl PR_SET_TIMERSLACK; Linux only, silently nothing elsewhere)."""
    try:
        import ctypes
        ctypes.CDLL(None).prctl(29, int(ns), 0, 0, 0)
    except (OSError, AttributeError):
        pass


# ---------------------------------------------------------------------------- diagnostics
def diagnostic_array(node, stamp_ns: int, level: int, message: str, values: dict):
    """A DiagnosticArray with one status named after the node."""
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    arr = DiagnosticArray()
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    arr.header.stamp = Time(sec=sec, nanosec=nsec)
    st = DiagnosticStatus(level=bytes([level]), name=node.get_fully_qualified_name(),
                          message=message, hardware_id="flexarm")
    st.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
    arr.status = [st]
    return arr


# ---------------------------------------------------------------------------- node shell
class NodeShell:
    """What both node shells share: the rclpy node and its logger, a throttled warning,
    publishers by topic key, /diagnostics at most once per ``diag_period_ns`` (or forced),
    real-time scheduling and a quiet collector for the run, the stats file at the end."""

    def __init__(self, name: str, which: str, diag_period_ns: int = 1_000_000_000):
        from rclpy.node import Node
        self.node = Node(name)
        self.log = NodeLogger(self.node.get_logger())
        self._warn = throttled_logger(self.log)
        self.params = NodeParameters(self.node, which)
        self.loop = WaitLoop(self.node)
        self.pub_diag = self.publisher("diagnostics", contract.DIAGNOSTICS, "diagnostics")
        self.diag_period_ns = diag_period_ns
        self._next_diag = 0

    def log_at(self, level: str, text: str) -> None:
        """Log at ``level`` (info, warning, error). (One call site per severity: rclpy refuses
        a call site whose severity changes between calls.)"""
        if level == "info":
            self.log.info(text)
        elif level == "warning":
            self.log.warning(text)
        else:
            self.log.error(text)

    def publisher(self, key: str, topic: str, qos_kind: str = "data"):
        return self.node.create_publisher(contract.msg_class(key), topic, contract.qos(qos_kind))

    def diagnostics_due(self, force: bool = False) -> bool:
        now = time.monotonic_ns()
        if not force and now < self._next_diag:
            return False
        self._next_diag = now + self.diag_period_ns
        return True

    def publish_diagnostics(self, stamp_ns: int, level: int, message: str, values: dict) -> None:
        self.pub_diag.publish(diagnostic_array(self.node, stamp_ns, level, message, values))

    def prepare_run(self, realtime: bool, sched_priority: int) -> None:
        """Real time: fine timer slack and SCHED_FIFO (a warning where not permitted), and a
        warning when the kernel caps the DDS profile's socket buffers; then the start-up
        objects out of the collector's way (shorter GC pauses)."""
        if realtime:
            fine_timer_slack()
            why = realtime_scheduling(sched_priority) if sched_priority else ""
            if why:
                self.log.warning(f"{why}; running with normal scheduling")
            short = socket_buffer_shortfall(os.environ)
            if short:
                self.log.warning(short)
        import gc
        gc.collect()
        gc.freeze()

    def wait_until(self, ready, waiting: str, diagnose) -> bool:
        """Spin until ``ready()`` (True) or a stop (False); after 2 s logs ``waiting`` once;
        ``diagnose()`` between the waits."""
        t0 = time.monotonic()
        said = False
        while not STOP.stopped:
            if ready():
                return True
            if not said and time.monotonic() - t0 > 2.0:
                self.log.info(waiting)
                said = True
            diagnose()
            self.loop.spin_once(20_000_000)
        return False

    def spin_until(self, done, timeout_s: float, on_timeout, between=lambda: None) -> bool:
        """Spin until ``done()`` (True) or a stop (False); ``on_timeout()`` every ``timeout_s``
        without it, ``between()`` after each wait."""
        timeout_ns = int(timeout_s * 1e9)
        deadline = time.monotonic_ns() + timeout_ns
        while not done():
            if STOP.stopped:
                return False
            now = time.monotonic_ns()
            if now >= deadline:
                on_timeout()
                deadline = now + timeout_ns
                continue
            self.loop.spin_once(deadline - now)
            between()
        return True

    def finish(self, publishers, stats_file: str, stats: dict, who: str) -> None:
        """Flush the publishers (bounded), write the stats file, destroy the node."""
        finish_publishers(publishers, 2.0)
        if stats_file:
            write_json(stats_file, stats, who)
        self.node.destroy_node()


# ---------------------------------------------------------------------------- main
# the nodes' DDS settings live in dds_env (no rclpy import there: conftest, tools use it too)


def run_main(node_name: str, make_and_run, args=None) -> int:
    """rclpy.init without rclpy's signal handlers (ours set `STOP`), build and run the node,
    shut down cleanly. ``make_and_run(args) -> exit code``; a `ParameterError` (or an
    rclpy parameter exception) becomes one line on stderr and exit code 2, SIGINT/SIGTERM
    exit code 0."""
    STOP.install()
    try:     # rcl ignores a --params-file without a ros__parameters entry: refuse it first
        for path in params_file_arguments(sys.argv if args is None else args):
            load_ros_parameters_file(path)
    except ParameterError as exc:
        print(f"{node_name}: invalid parameter: {exc}", file=sys.stderr)
        return 2
    dds_environment(os.environ)          # read by rmw_fastrtps at rclpy.init
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # e.g. malformed --ros-args
        print(f"{node_name}: cannot initialise ROS: {exc}", file=sys.stderr)
        return 2
    try:
        return int(make_and_run(args) or 0)
    except ParameterError as exc:
        print(f"{node_name}: invalid parameter: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    except Exception as exc:
        from rclpy.exceptions import (InvalidParameterTypeException,
                                      InvalidParameterValueException, ParameterException)
        if isinstance(exc, (InvalidParameterTypeException, InvalidParameterValueException,
                            ParameterException)):
            print(f"{node_name}: invalid parameter: {exc}", file=sys.stderr)
            return 2
        from rclpy.executors import ExternalShutdownException
        if isinstance(exc, ExternalShutdownException) or STOP.stopped:
            return 0
        raise
    finally:
        try:
            if rclpy.ok():
                rclpy.shutdown()
        except Exception:
            pass


def finish_publishers(publishers, timeout_s: float = 2.0) -> bool:
    """Wait (bounded) until every reliable subscriber acknowledged what we published, so that a
    recorder gets the last samples before this process leaves the graph. True if all did."""
    from rclpy.duration import Duration
    deadline = time.monotonic() + timeout_s
    acked = True
    for pub in publishers:
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        try:
            acked = bool(pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))) and acked
        except Exception:
            acked = False
    return acked
