"""scripts/run: one scenario through the two ROS nodes (separate processes), logged to run.csv.

    scripts/run --scenario NAME [--mode lockstep|realtime] [--duration S] [--rate HZ]
                [--discretization direct|sampled] [--law 3.1|3.2] [--log-rate HZ]
                [--controller-rate HZ] --out DIR

1. validates the scenario and the overrides (the same options as scripts/simulate);
2. runs in the exported ROS_DOMAIN_ID (or --domain-id), so the user's own tools on that domain
   see the run; with none set, picks a private domain in `PRIVATE_DOMAINS` (81..101, inside the
   0..101 the ROS 2 docs call safe on Linux; flock-ed, so concurrent runs never share one; the
   test suite allocates 1..80), with loopback-only discovery;
3. writes DIR/params.yaml and starts, from the colcon install space (scripts/ros2run, i.e.
   ros_ws/install/<pkg>/lib/<pkg>/<exe>), ``controller_node`` and ``plant_node``;
4. records every topic into DIR/run.mcap with the recorder node (started first; the plant starts
   only when the recorder has subscribed the controller's topics and its own have
   ``min_subscribers``), so no message is lost;
5. waits for the plant to finish ``duration``, then stops the controller and the recorder
   (SIGINT, then SIGTERM, then SIGKILL after timeouts; each node's stop waits until its readers
   have acknowledged what it published);
6. writes DIR/run.csv from the recording (`runlog.rows_from_messages`: the columns and row
   convention of scripts/simulate), summary.json, scenario.yaml, run_info.json (domain, exit
   codes, message counts, plant timing statistics) and the node logs DIR/*.log.

``--controller-rate HZ`` (real time; issue 8 multi-rate): the plant (the driver) runs at the
scenario's rate, the controller at HZ, a whole number of driver periods: it answers every m-th
state, its sampled law at its own period, and the driver evaluates the feedback command it holds
at every tick. Default in real time with the sampled law: `default_controller_rate` (at most
`CONTROLLER_RATE_MAX`, 500 Hz, as scripts/soak: a 1 kHz Python controller and plant would use
up the 2 cores' real-time budget and run.csv would miss rows); with the direct law, which needs
its high rate (SPEC 7), and in lock-step the driver's rate (there the plant waits for an answer
to every state, so a slower controller is refused). The states the controller did not
answer are rows of run.csv with ``command_fresh`` = 0 (`runlog`); run_info.json has
``controller_rate_hz`` and ``controller_answers_every``.

``--sensors FILE``: the plant in sensor mode, the estimator node between it and the
controller; run.csv keeps the true state in its usual columns and adds the estimate columns of
scripts/simulate --sensors (`observed_loop.ESTIMATE_COLUMNS`, from the estimator's topics paired
with the state samples by stamp; NaN in a real-time row no estimate was stamped with).

``--no-record``: no recorder; an in-process rclpy subscriber (raw, reliable, volatile, deep
history) logs the four row topics instead. ``--csv-from logger`` with a recording: both, and
run_info says whether they give the same rows. (Deriving run.csv from the recording leaves one
reader fewer on every topic of the loop: measured, lock-step steps/s with the logger and the
recorder were 0.85 of the logger alone, see scripts/bench recorder_overhead_ratio.)

Exit code 0 if both nodes ended cleanly and (lock-step) every sample has a row; 1 otherwise;
2 for invalid arguments.
"""
from __future__ import annotations

import fcntl
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import yaml

from flexarm_msgs_cfg import contract
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.sensor_config import load_sensors

from ..cli_args import OneLineParser
from . import lifetime

REPO_ROOT = Path(__file__).resolve().parents[3]
# flexarm_msgs: the interface package (generated Python module and libraries)
PACKAGES = ("flexarm_msgs", "flexarm_msgs_cfg", "flexarm_plant", "flexarm_controller",
            "flexarm_tools")
# Private domains of the self-contained tools (scripts/run without ROS_DOMAIN_ID, bench, soak):
# inside 0..101 (the ids the ROS 2 docs call safe on Linux), above the test suite's 1..80
# (tests/conftest.py) and never 0, the default domain where a user's own nodes meet.
PRIVATE_DOMAINS = range(81, 102)
_STAMP = struct.Struct("<iI")
# The controller's default rate in real time at most this (the driver keeps its rate; scripts/run
# and scripts/soak): at 1 kHz each Python node needs 0.9-1.0 of a core (measured: /proc CPU time,
# perf: ~55 % Python, ~16 % Fast DDS), so on 2 cores the real-time threads use up the kernel's RT
# budget (95 % per second) and stall up to 50 ms about once a second ("stopped (stale)" 601 times
# in a 600 s soak, control lost after 25-29 s with and without --load; a 1 kHz scripts/run loses
# rows); at 500 Hz the controller needs half of that.
CONTROLLER_RATE_MAX = 500.0


def default_controller_rate(rate: float) -> float:
    """The highest rate <= CONTROLLER_RATE_MAX that is a whole number of driver periods (the
    driver's ``rate`` itself when it is no higher)."""
    return rate / math.ceil(rate / CONTROLLER_RATE_MAX - 1e-9)


def controller_rate_error(controller_rate: float, rate: float, mode: str = "realtime",
                          rate_name: str = "--rate") -> str | None:
    """Why a controller at ``controller_rate`` Hz cannot serve a driver at ``rate`` Hz (the
    text after the option and value), None if it can: its period must be a whole number of
    driver periods (the controller answers every m-th state, issue 8 multi-rate) and, below
    the driver's rate, the run real time (in lock-step the plant waits for an answer to every
    state and the controller answers each one, so its law would run at the wrong period)."""
    from flexarm_msgs_cfg.scenario import RATE_MIN
    c = controller_rate
    if not (math.isfinite(c) and c >= RATE_MIN):
        return f"must be at least {RATE_MIN:g} Hz and a whole number of {rate_name} periods"
    if c > rate:
        return (f"must be at most {rate_name} {rate:g} Hz (the controller cannot answer more "
                "often than the driver samples)")
    if contract.period_ns(c) % contract.period_ns(rate):
        return (f"must be a whole number of {rate_name} periods ({rate:g} Hz / {c:g} Hz is not "
                "a whole number)")
    if c != rate and mode != "realtime":
        return (f"below {rate_name} {rate:g} Hz only in real time (lock-step: the plant waits "
                "for the controller's answer to every state)")
    return None


def _nth(m: int) -> str:
    """2nd, 3rd, 4th, ... 11th, 21st."""
    suffix = "th" if 10 <= m % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(m % 10, "th")
    return f"{m}{suffix}"


def controller_rate_for(mode: str, rate: float, requested: float | None = None,
                        discretization: str = "sampled") -> float:
    """The controller's rate of a run: ``requested``, else in real time with the sampled law
    `default_controller_rate` (a newcomer's 1 kHz run then keeps its rows), else the driver's
    ``rate``: in lock-step (single-rate, bit-identical to scripts/simulate), and for the
    direct law, which needs its high rate (SPEC 7: unstable at 1 kHz)."""
    if requested is not None:
        return float(requested)
    multi = mode == "realtime" and discretization == "sampled"
    return default_controller_rate(rate) if multi else float(rate)


# ---------------------------------------------------------------------------- environment
def find_root() -> Path:
    """The repository (scripts/, ros_ws/): FLEXARM_ROOT, else this source tree."""
    env = os.environ.get("FLEXARM_ROOT")
    for cand in ([Path(env)] if env else []) + [REPO_ROOT, Path.cwd()]:
        if (cand / "ros_ws").is_dir() or (cand / "scripts" / "ros2run").is_file():
            return cand
    return REPO_ROOT


def install_env(root: Path, base: dict | None = None, domain_id: int | None = None) -> dict:
    """``base`` (default os.environ) with the colcon install space first on the paths (what
    ``source ros_ws/install/setup.bash`` does), loopback-only DDS and the domain."""
    env = dict(os.environ if base is None else base)
    inst = root / "ros_ws" / "install"
    pyver = f"python{sys.version_info.major}.{sys.version_info.minor}"

    def prepend(var, entries):
        old = [p for p in env.get(var, "").split(os.pathsep) if p]
        env[var] = os.pathsep.join(list(entries) + [p for p in old if p not in entries])
    if inst.is_dir():
        prefixes = [str(inst / p) for p in reversed(PACKAGES) if (inst / p).is_dir()]
        prepend("AMENT_PREFIX_PATH", prefixes)
        prepend("PYTHONPATH", [f"{p}/lib/{pyver}/site-packages" for p in prefixes])
        # the type support of flexarm_msgs is found through LD_LIBRARY_PATH (scripts/env.sh)
        prepend("LD_LIBRARY_PATH", [str(inst / "flexarm_msgs" / "lib")])
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    return env


def node_command(root: Path, pkg: str, exe: str, from_source: bool = False) -> list[str]:
    """argv starting ``exe`` of ``pkg``: scripts/ros2run (the install space, kept up to date),
    else ros_ws/install/<pkg>/lib/<pkg>/<exe>, else (or with from_source) ``python -m``."""
    module = {"plant_node": "flexarm_plant.plant_node",
              "controller_node": "flexarm_controller.controller_node",
              "estimator_node": "flexarm_controller.estimator_node"}.get(exe)
    if from_source and module:
        return [sys.executable, "-m", module]
    ros2run = root / "scripts" / "ros2run"
    if ros2run.is_file():
        return ["bash", str(ros2run), pkg, exe]
    installed = root / "ros_ws" / "install" / pkg / "lib" / pkg / exe
    if installed.is_file():
        return [str(installed)]
    if module:
        return [sys.executable, "-m", module]
    raise FileNotFoundError(f"no executable {exe} of {pkg} (looked for {installed})")


def exported_domain(env: dict | None = None) -> int | None:
    """The exported ROS_DOMAIN_ID (None if unset or empty); `ValueError` if it is not an id."""
    raw = (os.environ if env is None else env).get("ROS_DOMAIN_ID", "").strip()
    if not raw:
        return None
    if not raw.isdigit() or not 0 <= int(raw) <= 232:
        raise ValueError(f"ROS_DOMAIN_ID={raw!r}: must be an integer in 0..232")
    return int(raw)


def try_lock(path: str):
    """The open file of ``path`` with an exclusive flock on it (held until closed), or None if
    another process holds it."""
    fh = open(path, "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        return None
    return fh


class DomainLock:
    """The run's ROS domain: ``domain_id`` if given, else the exported ROS_DOMAIN_ID (like every
    ROS tool), else a private id in `PRIVATE_DOMAINS` that no other run of these tools uses at
    the same time (an flock in /tmp). ``honour_env=False`` skips the exported value."""

    def __init__(self, domain_id: int | None = None, honour_env: bool = True):
        self.fh = None
        if domain_id is None and honour_env:
            domain_id = exported_domain()
        self.private = domain_id is None
        if domain_id is not None:
            self.domain_id = domain_id
            return
        start = os.getpid() % len(PRIVATE_DOMAINS)
        for i in range(len(PRIVATE_DOMAINS)):
            d = PRIVATE_DOMAINS[(start + i) % len(PRIVATE_DOMAINS)]
            fh = try_lock(f"/tmp/flexarm-run-domain-{d}.lock")
            if fh is not None:
                self.fh, self.domain_id = fh, d
                return
        raise RuntimeError(f"no free ROS domain in {PRIVATE_DOMAINS}")

    def release(self) -> None:
        if self.fh is not None:
            self.fh.close()
            self.fh = None


# ---------------------------------------------------------------------------- logger
class Logger:
    """In-process raw subscriber of the row topics (its own rclpy context and domain)."""

    TOPICS = ("joint_states", "elastic_states", "desired_state", "effort_command")

    def __init__(self, domain_id: int, subscribe: bool = True, estimates: bool = False):
        """``subscribe=False``: only a window on the ROS graph (discovery), no data: when the
        recording gives run.csv, one reader fewer on every topic of the loop. ``estimates``:
        the estimator node's topics too (`reader.ESTIMATE_TOPICS`, run with --sensors)."""
        from ..recording.reader import ESTIMATE_TOPICS
        self.names = {k: contract.TOPICS[k].name for k in self.TOPICS}
        if estimates:
            self.names.update(ESTIMATE_TOPICS)
        import rclpy
        import rclpy.signals
        from rclpy.node import Node
        from flexarm_msgs_cfg.node_support import WaitLoop
        from flexarm_msgs_cfg.dds_env import dds_environment
        self.rclpy = rclpy
        self.context = rclpy.Context()
        dds_environment(os.environ)     # the nodes' transport for this reader too (docs/nodes.md)
        rclpy.init(args=[], context=self.context, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = Node("flexarm_run_logger", context=self.context,
                         start_parameter_services=False, enable_rosout=False)
        self.loop = WaitLoop(self.node)
        self.subs = {}
        self.data = {k: [] for k in self.names}
        self.stamps = {k: set() for k in self.names}
        self.last_message = time.monotonic()
        self.subscribing = subscribe
        q = self.qos()
        for key in self.names if subscribe else ():
            if key in contract.TOPICS:
                self.subs[key] = self.loop.subscribe(key, self.names[key], q,
                                                     self._handler(key))
                continue
            from sensor_msgs.msg import JointState       # the estimator's (not in TOPICS)
            from std_msgs.msg import Float64MultiArray
            mtype = Float64MultiArray if key == "estimate_covariance" else JointState
            sub = self.node.create_subscription(mtype, self.names[key], lambda _m: None, q,
                                                raw=True)
            self.loop.subs.append((sub, self._handler(key)))
            self.subs[key] = sub

    @staticmethod
    def qos():
        """contract "recorder": reliable, volatile (the nodes' data writers are volatile; the
        plant starts only when this reader is matched, so nothing is missed), deep history:
        nothing it has received is overwritten before it is taken."""
        return contract.qos("recorder")

    def readers(self, keys) -> int:
        """The fewest subscriptions (in the ROS graph) any topic of ``keys`` has."""
        return min(len(self.node.get_subscriptions_info_by_topic(self.names[k])) for k in keys)

    def matched(self, keys) -> bool:
        """True when every topic of ``keys`` has a matched publisher (without subscriptions:
        a publisher in the graph)."""
        if not self.subscribing:
            return all(self.node.count_publishers(self.names[k]) >= 1 for k in keys)
        return all(self.subs[k].get_publisher_count() >= 1 for k in keys)

    def _handler(self, key):
        from ..recording.runlog import record_from_cdr
        from flexarm_msgs_cfg.cdr import CdrError
        store, stamps = self.data[key], self.stamps[key]

        def handle(data, info):
            store.append(data)
            try:
                if key == "estimate_covariance":     # no header: the stamp in its data
                    stamps.add(record_from_cdr(key, data).stamp_ns)
                else:
                    sec, nsec = _STAMP.unpack_from(data, 4)
                    stamps.add(sec * 1_000_000_000 + nsec)
            except (struct.error, CdrError):
                pass
            self.last_message = time.monotonic()
        return handle

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            if not self.subscribing:
                time.sleep(left)
                break
            self.loop.spin_once(int(left * 1e9))

    def complete(self, n: int) -> bool:
        return all(len(s) >= n for s in self.stamps.values())

    def counts(self) -> dict:
        return {k: len(v) for k, v in self.data.items()}

    def records(self):
        from ..recording.runlog import record_from_cdr
        from flexarm_msgs_cfg.cdr import CdrError
        for key, items in self.data.items():
            for data in items:
                try:
                    yield record_from_cdr(key, data)
                except CdrError:
                    continue

    def close(self) -> None:
        try:
            self.node.destroy_node()
        finally:
            self.rclpy.shutdown(context=self.context)


# ---------------------------------------------------------------------------- processes
def stop_process(proc: subprocess.Popen, name: str, timeouts=(15.0, 5.0)) -> int:
    """SIGINT, then SIGTERM, then SIGKILL, each after a timeout; returns the exit code."""
    if proc.poll() is not None:
        return proc.returncode
    for sig, wait in ((signal.SIGINT, timeouts[0]), (signal.SIGTERM, timeouts[1])):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            break
        try:
            return proc.wait(wait)
        except subprocess.TimeoutExpired:
            print(f"run: {name} did not stop on {signal.Signals(sig).name} within {wait:g} s",
                  file=sys.stderr)
    proc.kill()
    return proc.wait()


# what a node gets when the launcher dies without stopping it (kill -9): the recorder SIGTERM,
# so it closes run.mcap (complete, as after Ctrl-C); plant and controller SIGKILL: nothing of
# theirs is left to save, and their clean stop would wait (up to 2 s) for acknowledgements of
# readers that are dying with them (a driver's command timeout unpowers the arm, docs/nodes.md)
DEATH_SIGNAL = {"recorder": signal.SIGTERM, "plant": signal.SIGKILL,
                "controller": signal.SIGKILL, "estimator": signal.SIGKILL}


def write_pids(out: Path, pids: dict) -> None:
    """DIR/pids.json: the launcher's PID and its children's (what to look for after it died)."""
    tmp = out / "pids.json.tmp"
    tmp.write_text(json.dumps({"launcher": os.getpid(), **pids}))
    os.replace(tmp, out / "pids.json")


def recorder_priority(node_params: dict) -> list[str]:
    """The recorder's arguments for running just below real-time nodes (SCHED_FIFO at their
    priority - 1): above every ordinary process, so a busy machine does not starve its DDS
    threads, and below the control loop it records. Nothing for nodes at normal scheduling."""
    prio = int(node_params.get("sched_priority", contract.default("sched_priority")))
    return ["--sched-priority", str(prio - 1)] if prio > 1 else []


def write_params(path: Path, scen, mode: str, extra_plant: dict, sensors: str | None = None,
                 controller_rate: float | None = None) -> None:
    """DIR/params.yaml of the nodes; ``controller_rate`` (Hz, below the scenario's rate, real
    time): the controller's own ``rate`` (multi-rate: it answers every m-th state and its
    sampled law uses its own period), the plant (driver) and the estimator keep the scenario's."""
    c = scen.controller
    common = {"scenario": str(scen.source or scen.name), "mode": mode, "rate": float(c.rate_hz)}
    ctrl = {"discretization": c.discretization, "law": c.law}
    if controller_rate is not None and float(controller_rate) != float(c.rate_hz):
        ctrl["rate"] = float(controller_rate)
    plant = {"duration": float(scen.duration), **extra_plant}
    doc = {"flexarm_plant": {"ros__parameters": {**common, **plant}},
           "flexarm_controller": {"ros__parameters": {**common, **ctrl}}}
    if sensors:   # issue 9: the plant publishes sensor readings, the estimator node reads them
        # the plant's driver then evaluates a feedback command on its own estimate, from its
        # own sensors (driver_estimate.py), never on the true state: it takes both kinds, as
        # without sensors (a plain effort with one period of delay runs away at 250 Hz)
        doc["flexarm_plant"]["ros__parameters"]["sensors"] = sensors
        doc[contract.ESTIMATOR_NODE] = {"ros__parameters": {**common, "sensors": sensors}}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


class _Interrupted:
    flag = False


class _StartError(Exception):
    pass


def run(scen, mode: str, out: Path, log_every: int = 1, domain_id: int | None = None,
        timeout: float | None = None, from_source: bool = False, quiet: bool = False,
        root: Path | None = None, record: bool = False, csv_source: str | None = None,
        sensors: str | None = None, controller_rate: float | None = None) -> dict:
    """Run ``scen`` through the nodes; writes the run directory; returns run_info.

    ``record``: also record DIR/run.mcap with the recorder node (flexarm_tools recorder_node);
    ``csv_source``: "mcap" (the recording; the default when recording: the in-process logger
    is then not subscribed, so the loop's publishers serve one reader fewer) or "logger" (the
    in-process logger; with a recording too, run_info says whether the two give the same
    rows). ``controller_rate``: the controller's rate in Hz (`controller_rate_for`: None = in
    real time `default_controller_rate`, in lock-step the scenario's rate)."""
    if csv_source is None:
        csv_source = "mcap" if record else "logger"
    if csv_source == "mcap" and not record:
        raise ValueError("csv_source='mcap' needs record=True")
    from ..recording import runfiles
    from ..recording import runlog
    from ..recording.reader import ESTIMATE_TOPICS
    import numpy as np
    root = root or find_root()
    out.mkdir(parents=True, exist_ok=True)
    c = scen.controller
    period = contract.period_ns(c.rate_hz)
    nsteps = int(round(scen.duration * 1e9 / period)) + 1
    crate = controller_rate_for(mode, c.rate_hz, controller_rate, c.discretization)
    why = controller_rate_error(crate, c.rate_hz, mode)
    if why:
        raise ValueError(f"controller_rate {crate:g}: {why}")
    answer_every = contract.period_ns(crate) // period    # m: it answers every m-th state
    if timeout is None:
        timeout = 120.0 + (nsteps / 200.0 if mode == "lockstep" else 2 * scen.duration)
    lock = DomainLock(domain_id)
    dom = lock.domain_id
    env = install_env(root, domain_id=dom)
    env["FLEXARM_NO_SETUP"] = "1"        # scripts/run ran scripts/setup already
    stats_file = out / "plant_stats.json"
    if stats_file.exists():
        stats_file.unlink()
    params = out / "params.yaml"
    use_logger = csv_source == "logger"
    readers = int(use_logger) + int(record)          # besides the controller
    write_params(params, scen, mode, {"stats_file": str(stats_file),
                                      "min_subscribers": 1 + readers}, sensors, crate)
    mcap = out / "run.mcap"
    if record and mcap.exists():
        mcap.unlink()
    info = {"scenario": scen.name, "mode": mode, "rate_hz": c.rate_hz, "law": c.law,
            "discretization": c.discretization, "duration": scen.duration,
            "expected_samples": nsteps, "log_every": log_every, "ros_domain_id": dom,
            "controller_rate_hz": crate, "controller_answers_every": answer_every}
    say = (lambda *a: None) if quiet else (lambda m: print(f"run: {m}", file=sys.stderr))
    rates = f"{c.discretization} at {c.rate_hz:g} Hz"
    if answer_every > 1:
        rates = (f"{c.discretization}, driver at {c.rate_hz:g} Hz, controller at {crate:g} Hz "
                 "(answers every "
                 f"{_nth(answer_every)} state" + (
                     f"; the real-time default above {CONTROLLER_RATE_MAX:g} Hz, a 1 kHz "
                     "Python controller and plant use up 2 cores: --controller-rate "
                     f"{c.rate_hz:g} runs single-rate)" if controller_rate is None else ")"))
    say(f"{scen.name}, law {c.law}, {rates}, {scen.duration:g} s, "
        f"{mode}; ROS_DOMAIN_ID={dom}")

    def on_signal(signum, frame):
        _Interrupted.flag = True
    old = {s: signal.signal(s, on_signal)
           for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    _Interrupted.flag = False
    logger = Logger(dom, subscribe=use_logger, estimates=bool(sensors))
    procs = {}
    t_start = time.monotonic()
    error = ""
    try:
        def start(name, cmd):
            # a session of its own (a terminal's Ctrl-C reaches the launcher only, which stops
            # the nodes in order), tied to this process (lifetime.popen: the node gets
            # DEATH_SIGNAL[name] if the launcher dies, even by SIGKILL)
            fh = open(out / f"{name}.log", "w")
            procs[name] = (lifetime.popen(cmd, DEATH_SIGNAL[name], env=env, stdout=fh,
                                          stderr=subprocess.STDOUT, cwd=os.getcwd(),
                                          start_new_session=True), fh)
            write_pids(out, {n: p.pid for n, (p, _) in procs.items()})
            return procs[name][0]

        def start_node(name, pkg, exe, extra=()):
            return start(name, node_command(root, pkg, exe, from_source)
                         + ["--ros-args", "--params-file", str(params), *extra])
        # The controller first, and the plant only when the logger (and the recorder) have
        # discovered the controller's publishers (the plant itself waits for them on its own
        # topics: min_subscribers), so they get every message from the first one on.
        if record:      # the run's complete scenario goes into the recording's metadata
            # real time: just below the nodes' SCHED_FIFO
            start("recorder", node_command(root, "flexarm_tools", "recorder_node")
                  + ["-o", str(mcap), "--scenario", str(runfiles.write_scenario(out, scen)),
                     *(recorder_priority({}) if mode == "realtime" else [])])
        remap = ()
        if sensors:   # the controller, unchanged, reads the estimator's states
            start_node("estimator", "flexarm_controller", "estimator_node")
            remap = ("-r", f"{contract.JOINT_STATES}:={contract.ESTIMATE_JOINT_STATES}",
                     "-r", f"{contract.ELASTIC_STATES}:={contract.ESTIMATE_ELASTIC_STATES}")
        ctrl = start_node("controller", "flexarm_controller", "controller_node", remap)
        # with sensors also the estimator's topics: their first estimates are recorded too
        watched = ("effort_command", "desired_state") + (
            tuple(ESTIMATE_TOPICS) if sensors else ())
        while not (logger.matched(watched) and logger.readers(watched) >= readers):
            logger.spin(0.05)
            if ctrl.poll() is not None:
                error = f"controller exited at start-up (code {ctrl.returncode})"
                break
            if _Interrupted.flag or time.monotonic() - t_start > timeout:
                error = "interrupted" if _Interrupted.flag else \
                    f"the controller's topics not discovered within {timeout:g} s"
                break
        if error:
            raise _StartError(error)
        plant = start_node("plant", "flexarm_plant", "plant_node")
        while plant.poll() is None:
            logger.spin(0.05)
            if ctrl.poll() is not None:
                error = f"controller exited early (code {ctrl.returncode})"
                break
            if _Interrupted.flag:
                error = "interrupted"
                break
            if time.monotonic() - t_start > timeout:
                error = f"timeout after {timeout:g} s"
                break
        # let the logger drain what the plant and the controller published
        # (without it, the nodes' stops do that for the recorder: each waits until its
        # readers have acknowledged every message, docs/nodes.md)
        drain_end = time.monotonic() + 30.0
        while use_logger and time.monotonic() < drain_end and not _Interrupted.flag:
            if mode == "lockstep" and logger.complete(nsteps):
                break
            if time.monotonic() - logger.last_message > (2.0 if mode == "lockstep" else 0.5):
                break
            logger.spin(0.05)
    except _StartError:
        pass
    finally:
        codes = {}
        for name in ("plant", "estimator", "controller", "recorder"):
            if name in procs:
                proc, fh = procs[name]
                codes[name] = stop_process(proc, name)
                fh.close()
        logger.spin(0.0)
        counts = logger.counts()
        records = list(logger.records())
        logger.close()
        lock.release()
        for s, h in old.items():
            signal.signal(s, h)
    wall = time.monotonic() - t_start
    info.update(exit_codes=codes, messages=counts, wall_time_s=wall)
    if not error:
        if codes.get("plant") != 0:
            error = f"plant exited with code {codes.get('plant')}"
        elif codes.get("controller") not in (0, None):
            error = f"controller exited with code {codes.get('controller')}"
        elif codes.get("estimator") not in (0, None):   # the loop ran on no estimates
            error = f"estimator exited with code {codes.get('estimator')} (see estimator.log)"
    try:
        info["plant_stats"] = json.loads(stats_file.read_text())
    except (OSError, ValueError):
        info["plant_stats"] = {}
    if info["plant_stats"].get("error"):
        error = error or info["plant_stats"]["error"]
    origin = 0 if mode == "lockstep" else None
    fresh = mode == "realtime"      # real time: rows without a command kept, marked
    estimates = bool(sensors)   # the estimate columns after the usual ones (runlog)
    log, rep = runlog.rows_from_messages(records, period, log_every, origin_ns=origin,
                                         command_fresh=fresh, estimates=estimates,
                                         answer_every=answer_every)
    info["rows"] = rep
    if record:
        try:
            recovered = False
            if codes.get("recorder") != 0 and mcap.exists():
                # the recorder died (kill -9, a crash, a full disk): rewrite what it finished
                # into a complete file in place, never over it with less (mcap_io)
                from ..recording.mcap_io import recover_in_place
                fix = recover_in_place(mcap)
                recovered = fix["recovered"]
                say(f"the recorder exited with code {codes.get('recorder')}: " + (
                    f"{mcap} recovered (messages after its last finished chunk are lost)"
                    if recovered else fix["error"] or f"{mcap} was complete"))
            mlog, mrep = runlog.rows_from_messages(
                runlog.records_from_mcap(mcap, estimates=estimates), period, log_every,
                origin_ns=origin, command_fresh=fresh, estimates=estimates,
                answer_every=answer_every)
            info["mcap"] = {"file": str(mcap), "rows": mrep, "recovered": recovered,
                            "same_rows_as_logger": bool(
                                mlog.shape == log.shape
                                and np.array_equal(mlog, log, equal_nan=True))}
            if csv_source == "mcap":
                log, info["rows"] = mlog, mrep
                if not use_logger:
                    del info["mcap"]["same_rows_as_logger"]
                    info["messages"] = {k: v for k, v in mrep["messages"].items()}
        except Exception as exc:      # a missing or broken recording: reported, not fatal
            info["mcap"] = {"file": str(mcap), "error": repr(exc)}
            if csv_source == "mcap":
                error = error or f"no rows from {mcap}: {exc!r}"
    info["csv_source"] = csv_source
    expected_rows = (nsteps - 1) // log_every + 1
    info["expected_rows"] = expected_rows
    if mode == "lockstep" and not error and len(log) != expected_rows:
        error = f"{len(log)} rows, expected {expected_rows} (incomplete: {rep['incomplete']})"
    info["error"] = error
    missing = expected_rows - len(log) if mode == "realtime" and not error else 0
    info["samples_missing"] = max(missing, 0)
    extra, extra_summary = (), None
    if estimates:
        from ..sim.observed_loop import ESTIMATE_COLUMNS, ros_estimator_summary
        extra = ESTIMATE_COLUMNS
        if len(log):
            extra_summary = ros_estimator_summary(log, sensors)
    if len(log):
        runfiles.write_run(out, scen, log, error=error, extra_columns=extra,
                           extra_summary=extra_summary)
    else:
        runfiles.write_csv(out / "run.csv", log, extra)
    (out / "run_info.json").write_text(json.dumps(info, indent=1, default=str))
    if error:
        say(f"ERROR: {error}")
        for name in ("plant", "estimator", "controller"):
            t = _tail(out / f"{name}.log")
            if t:
                print(f"--- {name}.log (last lines) ---\n{t}", file=sys.stderr)
    else:
        ps = info["plant_stats"]
        extra = ""
        if mode == "lockstep" and ps.get("steps_per_s"):
            extra = f", {ps['steps_per_s']:.0f} steps/s"
        elif mode == "realtime" and ps.get("latency_ms"):
            extra = (f", latency p50 {ps['latency_ms']['p50']:.3f} ms, p99 "
                     f"{ps['latency_ms']['p99']:.3f} ms, missed {ps['missed_fraction']:.2e}")
            if answer_every > 1 and "unanswered" in info["rows"]:
                # multi-rate: the plant's missed periods include the states not due
                n = info["rows"].get("rows", len(log))
                extra += (f" (the controller at {crate:g} Hz answered "
                          f"{n - info['rows']['unanswered']} of {n} states, every "
                          f"{_nth(answer_every)} is due)")
        say(f"{len(log)} rows in {wall:.1f} s wall{extra}; wrote {out}/run.csv, summary.json, "
            "run_info.json")
        line = missing_rows_warning(len(log), expected_rows, info["rows"].get("messages", {}),
                                    "run.mcap" if csv_source == "mcap" else
                                    "the launcher's logger")
        if line:
            say(line)
    return info


def missing_rows_warning(rows: int, expected: int, received: dict, source: str) -> str | None:
    """Real time: the line that says run.csv lacks samples (a state sample that ``source``
    never received cannot be a row, marked or not), or None when none is missing."""
    if rows >= expected:
        return None
    got = ", ".join(f"{k} {v}" for k, v in received.items())
    return (f"WARNING: run.csv has {rows} of the {expected} rows expected: {source} did not "
            f"receive the other samples (it got {got or 'no messages'}); the machine did not "
            "keep up with this rate (recorder.log counts the losses; README, 'Not done / "
            "known limits')")


def _controller_rate_refusal(args, rate: float) -> int | None:
    """2 (after the one line) if --controller-rate cannot serve a driver at ``rate``."""
    why = controller_rate_error(args.controller_rate, rate, args.mode)
    if why:
        print(f"run: --controller-rate {args.controller_rate:g}: {why}", file=sys.stderr)
        return 2
    return None


def main(argv=None) -> int:
    from ..sim.cli_simulate import resolve, scenario_arguments
    p = OneLineParser(
        prog="scripts/run",
        description="Run a flexarm scenario through the ROS 2 nodes (plant and controller as "
                    "separate processes) and write run.csv like scripts/simulate.")
    scenario_arguments(p)
    p.add_argument("--mode", choices=contract.MODES, default="lockstep",
                   help="lockstep: deterministic, equals scripts/simulate; realtime: wall clock")
    p.add_argument("--domain-id", type=int, metavar="N",
                   help="ROS_DOMAIN_ID (default: the exported ROS_DOMAIN_ID, else a free "
                        f"private one in {PRIVATE_DOMAINS.start}..{PRIVATE_DOMAINS.stop - 1})")
    p.add_argument("--timeout", type=float, metavar="S", help="give up after S seconds wall")
    p.add_argument("--from-source", action="store_true",
                   help="start the nodes from the source tree (python -m) instead of the "
                        "colcon install space")
    p.add_argument("--no-record", dest="record", action="store_false",
                   help="do not record DIR/run.mcap (by default the recorder node records every "
                        "topic, rosbag2-compatible)")
    p.add_argument("--csv-from", choices=("logger", "mcap"), default=None,
                   help="run.csv from run.mcap (default when recording: no extra subscriber "
                        "in the loop) or from an in-process logger (default with --no-record; "
                        "with a recording, run_info.json says whether both give the same rows)")
    p.add_argument("--sensors", metavar="NAME|FILE",
                   help="the plant publishes sensor readings (flexarm/sensors/*) and the "
                        "estimator node turns them into the states the controller reads "
                        "(docs/estimator.md)")
    p.add_argument("--controller-rate", type=float, metavar="HZ",
                   help="the controller's rate, a whole number of --rate periods (multi-rate, "
                        "real time only: the plant drives at --rate, the controller answers "
                        "every m-th state with its sampled law at its own period; default in "
                        f"real time: the highest such rate <= {CONTROLLER_RATE_MAX:g} Hz, 500 "
                        "Hz for a 1 kHz driver, as scripts/soak: a 1 kHz Python controller and "
                        "plant use up 2 cores; lock-step: --rate)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.csv_from == "mcap" and not args.record:
        print("run: --csv-from mcap needs the recording (drop --no-record)", file=sys.stderr)
        return 2
    # the options first, then the files (the first-use check judges these without numpy)
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        print(f"run: --timeout: must be a finite number of seconds > 0, got {args.timeout!r}",
              file=sys.stderr)
        return 2
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        print(f"run: --domain-id {args.domain_id}: must be in 0..232", file=sys.stderr)
        return 2
    try:
        exported_domain()
    except ValueError as exc:
        print(f"run: {exc}", file=sys.stderr)
        return 2
    if args.controller_rate is not None and args.rate is not None:
        # against --rate before the scenario is loaded (a first use judges this without the
        # setup); an invalid --rate is left to the scenario's check, which names it
        from flexarm_msgs_cfg.scenario import check_rate
        try:
            check_rate(args.rate, "--rate")
        except ParameterError:
            pass
        else:
            refused = _controller_rate_refusal(args, args.rate)
            if refused:
                return refused
    try:
        if args.sensors:
            load_sensors(args.sensors)
        scen, every = resolve(args)
        if args.sensors:   # the file and its observability, before any node starts
            from ..sim.observer import make_observer
            make_observer(args.sensors, scen)
    except ParameterError as exc:
        print(f"run: {exc}", file=sys.stderr)
        return 2
    if args.controller_rate is not None:     # against the driver's rate of the resolved run
        refused = _controller_rate_refusal(args, scen.controller.rate_hz)
        if refused:
            return refused
    from ..precheck import checkpoint
    checkpoint()                     # first use: the input is checked (precheck.py)
    from ..sim import preflight
    note = ""
    if args.mode == "realtime":
        # the plant takes both kinds and the controller node publishes the feedback command
        # (contract: accept, feedback_command): the driver's loop at every tick is judged
        crate = controller_rate_for(args.mode, scen.controller.rate_hz, args.controller_rate,
                                    scen.controller.discretization)
        note = preflight.driver_feedback_note(
            ["the real-time delay"] + ([f"the controller's {crate:g} Hz"]
                                       if crate != scen.controller.rate_hz else []))
    refused = preflight.run_check(scen, args, "run", note=note)
    if refused:
        return refused
    try:
        info = run(scen, args.mode, Path(args.out), every, args.domain_id, args.timeout,
                   args.from_source, args.quiet, record=args.record, csv_source=args.csv_from,
                   sensors=args.sensors, controller_rate=args.controller_rate)
    except OSError as exc:
        # a full disk or an unwritable --out: the nodes are stopped (run's finally), what was
        # recorded is kept; one line instead of a traceback
        print(f"run: {exc.filename or args.out}: {exc.strerror or exc}; the recording so far "
              f"is kept in {args.out} (see run_info.json if written)", file=sys.stderr)
        return 2
    if info["error"] == "interrupted":
        return 130
    return 1 if info["error"] else 0


if __name__ == "__main__":
    sys.exit(main())
