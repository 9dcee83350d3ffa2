"""scripts/soak: a long real-time run of both nodes with recording, checked for leaks and loss.

    scripts/soak [--duration 600] [--load] [--rate 1000] [--controller-rate HZ]
                 [--command feedback|effort] [--sensors ideal|realistic|FILE]
                 [--scenario paper-3.2-sine]
                 [--discretization sampled] [--out DIR] [--domain-id N] [--json PATH]

``scripts/soak --duration 600 --load`` is the figure of issue 8 (real time that keeps the arm
under control): the driver (plant) at 1 kHz, the controller at 500 Hz (`CONTROLLER_RATE_MAX`:
a 1 kHz Python controller and plant use up 2 cores; the default and the check of
--controller-rate are scripts/run's, launcher.py), recording, one busy process per core the
whole run.

Starts, from the colcon install space, the recorder (flexarm_tools recorder_node, DIR/run.mcap),
the controller and the plant (``mode: realtime``), each its own process, in a ROS domain of the
run's own (loopback-only DDS). The plant starts only when the controller and the recorder read
its state topics and the recorder reads the controller's topics, and runs ``--duration`` s of
simulated time (its own parameter ``duration``). Meanwhile the resident memory (RSS) of every
process is sampled once per second. At the end the controller and the recorder are stopped with
SIGINT, the recording is read back (`recording.reader`) and one JSON summary is printed:

  rss_mb          per node: at the end of the warm-up (10 s, or 1/6 of a shorter run), at the
                  end, the maximum, growth = end - warm-up
  messages        per topic: published (the nodes' own counts, their stats_file), recorded (in
                  the MCAP), lost = published - recorded, reported_lost (what the
                  recorder's middleware reported lost: DDS sample-lost events; the recorder
                  runs SCHED_FIFO one below the nodes)
  latency_ms      the plant's latency from a state's tick to the receipt of its command
                  (p50, p90, p99, max), missed_fraction (periods without a fresh command)
  plant, controller  their counters (rejections, timeouts, clamps, faults, stops, resumes)
  control         kept (bool): no latched stop of the controller (overspeed, deflection), no
                  soft stop of the plant for want of commands (command_timeouts), no plant
                  error; kept_s: the time it was kept (to the first of those; /diagnostics,
                  1 s resolution); latched_stops
  theta_error     RMS over [warm-up, end] of |theta - theta_d| (rad, joint_states against
                  desired_state of the same stamp, from the recording), the same of the lock-step
                  run (the offline simulator: lock-step equals it to the bit) and their ratio;
                  multi-rate: of the same loop offline without latency (the command path,
                  controller at its rate), and single_rate_*: against the lock-step run at the
                  driver's rate
  load            --load: the busy processes (one per core, started and stopped by the soak)
  exit_codes      every process (0 = clean stop)
  ok              no message lost, every process stopped cleanly, the plant completed
  issue8          the target of issue 8: control kept for the whole run, theta error RMS <=
                  2 x the lock-step run's, 0 messages lost (a verdict line on stderr too)

``--sensors FILE`` (issue 9): as scripts/run --sensors, the plant in sensor mode (readings on
flexarm/sensors/*; its driver evaluates a feedback command on its own estimate from its own
sensors, `flexarm_plant.driver_estimate`), the estimator node between it and the
controller (which reads the estimates, flexarm/estimate/*); the estimator runs like the nodes
(SCHED_FIFO, ``sched_priority``). The summary then has

  estimator       sensors, rows (state samples after the warm-up), rows_with_estimate and
                  their fraction, RMS estimation error per coordinate (estimate against the true
                  state of the same stamp, from the recording), the estimator's exit code
  theta_error     the reference is then the lock-step run on the same sensors (the offline loop
                  on estimates, `observed_loop`, which lock-step equals to the bit);
                  lockstep_true_state_rms_rad: the lock-step run on the true state

Exit code 0 if ok, else 1. `Rig` and `Probe` are the building blocks (tests/ros/test_faults.py uses
them to inject faults into the same set-up).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from flexarm_msgs_cfg import contract

from ..cli_args import OneLineParser
from . import lifetime
# the controller's rate, shared with scripts/run (its default and its check)
from .launcher import (CONTROLLER_RATE_MAX, controller_rate_error,  # noqa: F401
                       controller_rate_for, default_controller_rate, recorder_priority)

REPO_ROOT = Path(__file__).resolve().parents[3]
# flexarm_msgs: the interface package (generated Python module and libraries)
PACKAGES = ("flexarm_msgs", "flexarm_msgs_cfg", "flexarm_plant", "flexarm_controller",
            "flexarm_tools")
STATE_TOPICS = ("/" + contract.JOINT_STATES, "/" + contract.ELASTIC_STATES)
# (flexarm/feedback_command is not in the recorder's topics: not waited for, not counted)
COMMAND_TOPICS = ("/" + contract.EFFORT_COMMAND, "/" + contract.EFFORT_CONTROLLER_COMMANDS,
                  "/" + contract.DESIRED_STATE)
# the estimator node's (issue 9): the controller reads these instead of STATE_TOPICS
ESTIMATOR_NODE = contract.ESTIMATOR_NODE
ESTIMATE_TOPICS = ("/" + contract.ESTIMATE_JOINT_STATES, "/" + contract.ESTIMATE_ELASTIC_STATES)
ERROR_RATIO_TARGET = 2.0       # issue 8: theta error RMS <= 2 x the lock-step run's
START_TIMEOUT = 180.0


# ---------------------------------------------------------------------------- environment
def find_root() -> Path:
    env = os.environ.get("FLEXARM_ROOT")
    for cand in ([Path(env)] if env else []) + [REPO_ROOT, Path.cwd()]:
        if (cand / "ros_ws").is_dir():
            return cand
    return REPO_ROOT


def node_env(root: Path, domain_id: int, base: dict | None = None) -> dict:
    """``base`` (default os.environ) with the colcon install space on the paths, loopback-only
    DDS and the domain (what `source ros_ws/install/setup.bash` + scripts/env.sh set)."""
    env = dict(os.environ if base is None else base)
    inst = root / "ros_ws" / "install"
    pyver = f"python{sys.version_info.major}.{sys.version_info.minor}"
    prefixes = [str(inst / p) for p in reversed(PACKAGES) if (inst / p).is_dir()]

    def prepend(var, entries):
        old = [p for p in env.get(var, "").split(os.pathsep) if p]
        env[var] = os.pathsep.join(list(entries) + [p for p in old if p not in entries])
    prepend("AMENT_PREFIX_PATH", prefixes)
    prepend("PYTHONPATH", [f"{p}/lib/{pyver}/site-packages" for p in prefixes])
    prepend("LD_LIBRARY_PATH", [str(inst / "flexarm_msgs" / "lib")])   # its type support
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("NUMBA_CACHE_DIR", str(root / ".venv" / "numba_cache"))
    return env


def executable(root: Path, pkg: str, exe: str) -> list[str]:
    path = root / "ros_ws" / "install" / pkg / "lib" / pkg / exe
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: run scripts/setup")
    return [str(path)]


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process in MB (VmRSS of /proc/PID/status), None if gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


# ---------------------------------------------------------------------------- processes
class Proc:
    """A node process (its own session, output in DIR/<name>.log), SIGTERMed by the kernel if
    this process dies first, however (lifetime.popen)."""

    def __init__(self, name: str, argv: list[str], env: dict, logdir: Path):
        self.name = name
        self.argv = argv
        self.log = logdir / f"{name}.log"
        self.fh = open(self.log, "a")
        self.p = lifetime.popen(argv, signal.SIGTERM, env=env, stdout=self.fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
        self.pid = self.p.pid
        self.returncode = None

    def alive(self) -> bool:
        return self.p.poll() is None

    def text(self) -> str:
        if not self.fh.closed:
            self.fh.flush()
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def rss(self) -> float | None:
        return rss_mb(self.pid) if self.alive() else None

    def send(self, sig) -> None:
        if self.alive():
            self.p.send_signal(sig)

    def kill9(self) -> int:
        """SIGKILL (no chance to clean up), then reap."""
        if self.alive():
            self.p.kill()
        self.returncode = self.p.wait()
        self.fh.close()
        return self.returncode

    def stop(self, sig=signal.SIGINT, timeout: float = 30.0) -> int:
        """``sig``, then SIGKILL after ``timeout`` s; returns the exit code (-9 if killed)."""
        if self.alive():
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self.returncode = self.p.returncode
        if not self.fh.closed:
            self.fh.close()
        return self.returncode

    def wait(self, timeout: float) -> int | None:
        try:
            self.returncode = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        if not self.fh.closed:
            self.fh.close()
        return self.returncode


# ---------------------------------------------------------------------------- probe
class Probe:
    """An in-process rclpy node (its own context, the rig's domain): the ROS graph, raw
    subscriptions, /diagnostics, publishers for fault injection, ~/set_active calls."""

    def __init__(self, domain_id: int, name: str = "flexarm_probe"):
        import rclpy
        import rclpy.signals
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from flexarm_msgs_cfg.node_support import WaitLoop
        from flexarm_msgs_cfg.dds_env import dds_environment
        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        # the nodes' transport (no shared-memory port the nodes could lose; docs/nodes.md);
        # takes effect if this is the process's first participant
        dds_environment(os.environ)
        rclpy.init(args=[], context=self.ctx, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = Node(name, context=self.ctx, start_parameter_services=False,
                         enable_rosout=False)
        self.client_node = Node(name + "_client", context=self.ctx,
                                start_parameter_services=False, enable_rosout=False)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.client_node)
        self.loop = WaitLoop(self.node)
        self.messages: dict[str, list] = {}      # key -> [(receipt time.time_ns(), bytes)]
        self.diag: dict[str, list] = {}          # status name -> [(time, level, message, values)]
        self._clients = {}

    # -- graph
    def readers(self, topic: str, node_name: str | None = None) -> int:
        subs = self.node.get_subscriptions_info_by_topic(topic)
        return sum(1 for s in subs if node_name is None or s.node_name == node_name)

    def writers(self, topic: str, node_name: str | None = None) -> int:
        pubs = self.node.get_publishers_info_by_topic(topic)
        return sum(1 for s in pubs if node_name is None or s.node_name == node_name)

    # -- subscriptions
    def watch(self, key: str, topic_key: str, topic: str | None = None, qos=None) -> list:
        """Record the raw messages of a topic (``topic_key`` of contract.TOPICS)."""
        store = self.messages.setdefault(key, [])
        self.loop.subscribe(topic_key, topic or contract.TOPICS[topic_key].name,
                            qos or contract.qos("recorder"),
                            lambda data, info: store.append((time.time_ns(), data)))
        return store

    def watch_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.serialization import deserialize_message

        def on_diag(data, info):
            arr = deserialize_message(data, DiagnosticArray)
            for st in arr.status:
                lvl = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
                self.diag.setdefault(st.name, []).append(
                    (time.time_ns(), lvl, st.message, {kv.key: kv.value for kv in st.values}))
        self.loop.subscribe("diagnostics", contract.DIAGNOSTICS, contract.qos("diagnostics"),
                            on_diag)

    def last_diag(self, node: str):
        """(level, message, values) of the newest /diagnostics status of /<node>, or None."""
        h = self.diag.get("/" + node.lstrip("/"))
        return h[-1][1:] if h else None

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.loop.spin_once(int(left * 1e9))

    def spin_until(self, cond, timeout: float, what: str = "condition") -> float:
        """Spin until ``cond()``; returns the seconds it took; TimeoutError after ``timeout``."""
        t0 = time.monotonic()
        while not cond():
            if time.monotonic() - t0 > timeout:
                raise TimeoutError(f"{what}: not reached within {timeout:g} s")
            self.loop.spin_once(20_000_000)
        return time.monotonic() - t0

    # -- injection and services
    def publisher(self, topic_key: str, topic: str | None = None, qos=None):
        return self.node.create_publisher(contract.msg_class(topic_key),
                                          topic or contract.TOPICS[topic_key].name,
                                          qos or contract.qos("data"))

    def set_active(self, node: str, active: bool, timeout: float = 30.0):
        """Call /<node>/set_active (std_srvs/SetBool); returns the response."""
        from std_srvs.srv import SetBool
        name = f"/{node.lstrip('/')}/set_active"
        cli = self._clients.get(name)
        if cli is None:
            cli = self._clients[name] = self.client_node.create_client(SetBool, name)
        if not cli.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {name} not available within {timeout:g} s")
        fut = cli.call_async(SetBool.Request(data=bool(active)))
        self.executor.spin_until_future_complete(fut, timeout_sec=timeout)
        if not fut.done():
            raise TimeoutError(f"no answer from {name} within {timeout:g} s")
        return fut.result()

    def close(self) -> None:
        try:
            self.executor.shutdown()
            self.client_node.destroy_node()
            self.node.destroy_node()
        finally:
            self.rclpy.shutdown(context=self.ctx)


# ---------------------------------------------------------------------------- the rig
class Rig:
    """Recorder, controller and plant (real time) as processes in one domain, with a `Probe`."""

    def __init__(self, out: Path, domain_id: int, scenario: str = "paper-3.2-sine",
                 rate: float = 1000.0, discretization: str = "sampled", duration: float = 30.0,
                 plant: dict | None = None, controller: dict | None = None,
                 root: Path | None = None, sensors: str | None = None,
                 estimator: dict | None = None):
        """``sensors``: the plant in sensor mode and the estimator node between it and the
        controller (as scripts/run --sensors); ``estimator``: its extra parameters."""
        self.root = root or find_root()
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.domain_id = domain_id
        self.env = node_env(self.root, domain_id)
        self.mcap = self.out / "run.mcap"
        self.plant_stats = self.out / "plant_stats.json"
        self.controller_stats = self.out / "controller_stats.json"
        common = {"scenario": scenario, "mode": "realtime", "rate": float(rate)}
        self.plant_params = {**common, "duration": float(duration),
                             "stats_file": str(self.plant_stats), **(plant or {})}
        self.controller_params = {**common, "discretization": discretization,
                                  "stats_file": str(self.controller_stats), **(controller or {})}
        self.sensors = sensors
        self.estimator_params = None
        if sensors:
            # the driver evaluates a feedback command on its own estimate (launcher.write_params)
            self.plant_params.update(sensors=sensors)
            self.estimator_params = {**common, "sensors": sensors, **(estimator or {})}
        self.procs: dict[str, Proc] = {}
        self.probe = Probe(domain_id)
        self._n = {}

    def _params_file(self, name: str, params: dict) -> Path:
        k = self._n[name] = self._n.get(name, 0) + 1
        node = {"plant": contract.PLANT_NODE, "controller": contract.CONTROLLER_NODE,
                "estimator": ESTIMATOR_NODE}[name]
        path = self.out / f"{name}_params_{k}.yaml"
        path.write_text(yaml.safe_dump({node: {"ros__parameters": params}}, sort_keys=False))
        return path

    def start_recorder(self, *extra: str) -> Proc:
        p = Proc("recorder", executable(self.root, "flexarm_tools", "recorder_node")
                 + ["-o", str(self.mcap), *recorder_priority(self.plant_params), *extra],
                 self.env, self.out)
        self.procs["recorder"] = p
        return p

    def _start_node(self, name: str, pkg: str, exe: str, params: dict, *ros_args: str) -> Proc:
        f = self._params_file(name, params)
        p = Proc(name, executable(self.root, pkg, exe)
                 + ["--ros-args", "--params-file", str(f), *ros_args], self.env, self.out)
        self.procs[name] = p
        return p

    def start_controller(self, **params) -> Proc:
        # with sensors the controller, unchanged, reads the estimator's states
        remap = ["-r", f"{contract.JOINT_STATES}:={contract.ESTIMATE_JOINT_STATES}",
                 "-r", f"{contract.ELASTIC_STATES}:={contract.ESTIMATE_ELASTIC_STATES}"] \
            if self.sensors else []
        return self._start_node("controller", "flexarm_controller", "controller_node",
                                {**self.controller_params, **params}, *remap)

    def start_estimator(self, **params) -> Proc:
        return self._start_node("estimator", "flexarm_controller", "estimator_node",
                                {**self.estimator_params, **params})

    def start_plant(self, **params) -> Proc:
        return self._start_node("plant", "flexarm_plant", "plant_node",
                                {**self.plant_params, **params})

    def wait_recording(self, topics, timeout: float = START_TIMEOUT) -> None:
        """Until the recorder subscribes every topic of ``topics`` (it does once it has seen a
        publisher), so nothing published from then on is missed."""
        rec = self.procs.get("recorder")

        def ready():
            if rec is not None and not rec.alive():
                raise RuntimeError(f"the recorder exited:\n{rec.text()}")
            return all(self.probe.readers(t, "flexarm_recorder") >= 1 for t in topics)
        self.probe.spin_until(ready, timeout, f"the recorder subscribing {list(topics)}")

    def wait_readers(self, topics, node_name: str, timeout: float = START_TIMEOUT) -> None:
        self.probe.spin_until(lambda: all(self.probe.readers(t, node_name) >= 1 for t in topics),
                              timeout, f"{node_name} subscribing {list(topics)}")

    def start_all(self, record: bool = True, plant: dict | None = None,
                  controller: dict | None = None) -> None:
        """Recorder, controller, plant; the plant once the recorder reads the controller's
        topics (so the recording is complete from the first sample)."""
        if record:
            self.start_recorder()
        if self.sensors:
            est = self.start_estimator()
            self.wait_readers(STATE_TOPICS, ESTIMATOR_NODE)
            if not est.alive():
                raise RuntimeError(f"the estimator exited:\n{est.text()}")
        ctrl = self.start_controller(**(controller or {}))
        self.wait_readers(ESTIMATE_TOPICS if self.sensors else STATE_TOPICS,
                          contract.CONTROLLER_NODE)
        if record:
            self.wait_recording(COMMAND_TOPICS + (ESTIMATE_TOPICS if self.sensors else ()))
        if not ctrl.alive():
            raise RuntimeError(f"the controller exited:\n{ctrl.text()}")
        # the state topics' readers: the controller, or with sensors the estimator; + recorder
        self.start_plant(min_subscribers=2 if record else 1, **(plant or {}))

    def stop_all(self, timeout: float = 30.0) -> dict:
        """SIGINT to every process still running (plant first, recorder last)."""
        for name in ("plant", "estimator", "controller", "recorder"):
            p = self.procs.get(name)
            if p is not None and p.returncode is None:
                p.stop(signal.SIGINT, timeout)
        return {n: p.returncode for n, p in self.procs.items()}

    def close(self) -> None:
        for p in self.procs.values():
            if p.alive():
                p.kill9()
        self.probe.close()


# ---------------------------------------------------------------------------- reading back
def mcap_counts(path: Path) -> dict:
    """Messages per topic in a recording (its statistics record: `reader.topic_counts`) and,
    under ``__iterated__``, the messages actually read back to the file's end; a file that
    cannot be read (truncated, damaged) raises `reader.RecordingError`."""
    from flexarm_tools.recording import reader
    counts = reader.topic_counts(path)
    counts["__iterated__"] = sum(1 for _ in reader.messages(path))
    return counts


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}


def published_counts(plant: dict, ctrl: dict) -> dict:
    """Messages each node says it published, per recorded topic."""
    js = plant.get("published_states")
    out = {"/" + contract.JOINT_STATES: js, "/" + contract.ELASTIC_STATES: js}
    for key, topic in (("published_effort_command", contract.EFFORT_COMMAND),
                       ("published_effort_controller_commands",
                        contract.EFFORT_CONTROLLER_COMMANDS),
                       ("published_desired_state", contract.DESIRED_STATE)):
        out["/" + topic] = ctrl.get(key)
    return out


def reported_lost(path: Path) -> dict:
    """{topic: messages the recorder's middleware reported lost} (its metadata record; {} for
    a recording without one)."""
    from flexarm_tools.recording.reader import metadata
    from flexarm_tools.recording.recorder import LOST_METADATA_NAME
    rec = metadata(path).get(LOST_METADATA_NAME, {})
    return {k.partition(":")[2]: int(v) for k, v in rec.items() if k.startswith("lost:")}


def compare(published: dict, recorded: dict, reported: dict | None = None) -> dict:
    """Per topic: published (the node's count), recorded (in the file), lost (the
    difference) and reported_lost (what the recorder's middleware said it lost)."""
    msgs = {}
    for topic, n in published.items():
        r = recorded.get(topic, 0)
        msgs[topic] = {"published": n, "recorded": r,
                       "lost": None if n is None else int(n) - int(r),
                       "reported_lost": (reported or {}).get(topic, 0)}
    return msgs


# ---------------------------------------------------------------------------- load, control
BUSY = "while True:\n    pass\n"


def start_load(n: int | None = None) -> list:
    """One busy process per core (``n``: how many; default os.cpu_count()), at normal
    priority, each tied to this process (it dies with it, lifetime.popen)."""
    n = (os.cpu_count() or 1) if n is None else n
    return [lifetime.popen([sys.executable, "-c", BUSY], signal.SIGKILL,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True) for _ in range(n)]


def stop_load(procs: list) -> list:
    """Stop the busy processes; their exit codes (-9: killed, as asked)."""
    for p in procs:
        if p.poll() is None:
            p.kill()
    return [p.wait() for p in procs]


def control_lost_at(diag: dict, t0_ns: int):
    """(seconds after ``t0_ns`` of the first loss of control, its reason), or (None, "")
    from the /diagnostics history of a `Probe`: a latched stop of the controller, a soft stop
    of the plant for want of commands, a plant error."""
    events = []
    for (lvl_t, lvl, msg, vals) in diag.get("/" + contract.CONTROLLER_NODE, []):
        if vals.get("latched") == "True":
            events.append((lvl_t, f"latched controller stop: {vals.get('fault')}"))
            break
    for (t, lvl, msg, vals) in diag.get("/" + contract.PLANT_NODE, []):
        if int(vals.get("command_timeouts", 0) or 0) > 0:
            events.append((t, "the plant ran out of commands (soft stop)"))
            break
        if lvl == 2:
            events.append((t, f"plant: {msg}"))
            break
    if not events:
        return None, ""
    t, why = min(events)
    return max(0.0, (t - t0_ns) * 1e-9), why


def theta_error_rms(mcap: Path, warmup_s: float) -> tuple[float, int]:
    """(RMS of |theta - theta_d| over the samples after ``warmup_s``, their number) from a
    recording: joint_states against desired_state of the same stamp."""
    import numpy as np
    from flexarm_tools.recording.runlog import records_from_mcap, topic_key
    theta, theta_d = {}, {}
    for r in records_from_mcap(mcap):
        key = topic_key(r.topic)            # (a topic name or its contract key)
        if key == "joint_states" and len(r.position) >= 2:
            theta[r.stamp_ns] = r.position[:2]
        elif key == "desired_state" and len(r.position) >= 2:
            theta_d[r.stamp_ns] = r.position[:2]
    stamps = sorted(set(theta) & set(theta_d))
    if not stamps:
        return float("nan"), 0
    t0 = stamps[0] + int(warmup_s * 1e9)
    err = np.array([theta[s] - theta_d[s] for s in stamps if s >= t0]).reshape(-1, 2)
    if not len(err):
        return float("nan"), 0
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))), len(err)


def lockstep_theta_error_rms(scenario: str, rate: float, discretization: str, duration: float,
                             warmup_s: float, sensors: str | None = None,
                             controller_rate: float | None = None,
                             command: str = "feedback") -> float:
    """The same of the lock-step run at the plant's rate (the offline simulator, which
    lock-step equals to the bit); with ``sensors`` the lock-step run on estimates (the offline
    loop on that sensor file's estimates, `observed_loop.simulate_observed`, which lock-step
    through the estimator node equals, tests/ros/test_estimator_node.py). With a
    ``controller_rate`` below ``rate`` (multi-rate): the same loop without latency, the
    offline command path (each answer acts from the tick of its sample on, as in lock-step;
    ``command`` as sent), its error taken at the controller's samples, where the real-time
    run's is (desired_state has their stamps)."""
    import numpy as np
    from flexarm_msgs_cfg.scenario import load_scenario
    from flexarm_tools.sim.simulation import COL, simulate
    scen = load_scenario(scenario).with_overrides(duration=duration, rate_hz=rate,
                                                  discretization=discretization)
    every = 1
    if controller_rate and controller_rate < rate and not sensors:
        from flexarm_tools.sim.command_path import CommandPath, rates, run_command_path
        path = CommandPath(command=command, controller_rate_hz=controller_rate)
        every = rates(scen, path)[2]
        res = run_command_path(scen, path)
        if res.error:
            raise RuntimeError(f"the multi-rate reference run: {res.error}")
        log = res.log
    elif sensors:
        from flexarm_tools.sim.observed_loop import simulate_observed
        from flexarm_tools.sim.observer import make_observer
        res = simulate_observed(scen, make_observer(sensors, scen))
        if res.error:
            raise RuntimeError(f"the lock-step run on estimates: {res.error}")
        log = res.log
    else:
        log = simulate(scen).log
    keep = log[:, COL["t"]] >= warmup_s
    keep &= np.arange(len(log)) % every == 0
    err = log[keep][:, [COL["theta1"], COL["theta2"]]] - \
        log[keep][:, [COL["theta_d1"], COL["theta_d2"]]]
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))) if len(err) else float("nan")


_STATE_NAMES = ("theta1", "theta2", "delta11", "delta12", "delta21", "delta22",
                "dtheta1", "dtheta2", "ddelta11", "ddelta12", "ddelta21", "ddelta22")


def estimate_error(mcap: Path, warmup_s: float) -> dict:
    """The estimator's figures from a recording (one pass, arrays only: a 600 s run has 600 000
    samples per topic): of the state samples after ``warmup_s`` how many have an estimate
    (flexarm/estimate/joint_states and elastic_states of the same stamp), and the RMS of
    estimate - true state per coordinate over those."""
    from array import array
    import numpy as np
    from flexarm_msgs_cfg import cdr
    from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES
    from flexarm_tools.recording.reader import messages
    which = {"/" + contract.JOINT_STATES: ("js", JOINT_NAMES),
             "/" + contract.ELASTIC_STATES: ("es", MODE_NAMES),
             "/" + contract.ESTIMATE_JOINT_STATES: ("ejs", JOINT_NAMES),
             "/" + contract.ESTIMATE_ELASTIC_STATES: ("ees", MODE_NAMES)}
    stamps = {k: array("q") for k, _ in which.values()}
    values = {k: array("d") for k, _ in which.values()}
    for _schema, channel, message in messages(mcap, topics=list(which)):
        key, names = which[channel.topic]
        try:
            r = cdr.decode_joint_state(message.data)
            pos = cdr.reorder_by_name(r.names, r.position, names, "position")
            vel = cdr.reorder_by_name(r.names, r.velocity, names, "velocity")
        except cdr.CdrError:
            continue
        stamps[key].append(r.stamp_ns)
        values[key].extend(pos)
        values[key].extend(vel)

    def state(kj, ke):
        """(sorted stamps with both halves, their states [theta, delta, theta', delta'])."""
        sj, se = (np.frombuffer(stamps[k], np.int64) for k in (kj, ke))
        vj = np.frombuffer(values[kj]).reshape(-1, 4)
        ve = np.frombuffer(values[ke]).reshape(-1, 8)
        both, ij, ie = np.intersect1d(sj, se, return_indices=True)
        return both, np.hstack([vj[ij, :2], ve[ie, :4], vj[ij, 2:], ve[ie, 4:]])
    t, x = state("js", "es")
    te, xe = state("ejs", "ees")
    if not len(t):
        return {"rows": 0, "rows_with_estimate": 0, "fraction": float("nan"), "rms": {}}
    keep = t >= t[0] + int(warmup_s * 1e9)
    t, x = t[keep], x[keep]
    have = np.isin(t, te)
    err = xe[np.searchsorted(te, t[have])] - x[have]
    rms = {n: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, n in enumerate(_STATE_NAMES)} \
        if have.any() else {}
    return {"rows": int(len(t)), "rows_with_estimate": int(have.sum()),
            "fraction": round(float(have.mean()), 6) if len(t) else float("nan"),
            "rms": rms, "estimates_recorded": int(len(te))}


# ---------------------------------------------------------------------------- the soak
def run_soak(out: Path, domain_id: int, duration: float = 600.0, rate: float = 1000.0,
             scenario: str = "paper-3.2-sine", discretization: str = "sampled",
             warmup: float | None = None, node_params: dict | None = None,
             say=lambda m: None, load: bool = False, controller_rate: float | None = None,
             command: str = "feedback", sensors: str | None = None) -> dict:
    """One soak run; returns the summary (see the module docstring). ``node_params``: extra
    parameters of the nodes (e.g. sched_priority); ``load``: one busy process per core;
    ``controller_rate``: the controller slower than the plant (multi-rate); ``command``:
    feedback (the plant takes the feedback command only, ``accept: feedback``: as a driver
    that takes it would, it does not also read every plain effort) or effort (plain effort
    only);
    ``sensors``: a sensor file, the estimator node between the sensors and the controller
    (the plant's driver evaluates a feedback command on its own estimate)."""
    warmup = min(10.0, duration / 6.0) if warmup is None else warmup
    plant_p, ctrl_p = dict(node_params or {}), dict(node_params or {})
    if command == "effort":
        plant_p["accept"], ctrl_p["feedback_command"] = "effort", False
    else:   # the feedback command only: the plant neither reads nor judges the efforts
        plant_p.setdefault("accept", "feedback")
    controller_rate = controller_rate_for("realtime", rate, controller_rate or None,
                                          discretization)
    if controller_rate != rate:
        ctrl_p["rate"] = controller_rate
    est_p = {k: v for k, v in (node_params or {}).items() if k == "sched_priority"}
    rig = Rig(out, domain_id, scenario, rate, discretization, duration,
              plant=plant_p, controller=ctrl_p, sensors=sensors, estimator=est_p)
    rss: dict[str, list] = {}
    error = ""
    t_run = None
    t_run_ns = time.time_ns()
    busy = []
    try:
        if load:
            busy = start_load()
            say(f"load: {len(busy)} busy processes (one per core)")
        rig.probe.watch_diagnostics()
        from flexarm_msgs_cfg.dds_env import socket_buffer_shortfall
        short = socket_buffer_shortfall(os.environ)   # the probe set the nodes' profile
        if short:
            say(f"WARNING: {short}")
        say(f"starting (ROS_DOMAIN_ID={domain_id}, {out})")
        rig.start_all(record=True)
        plant = rig.procs["plant"]

        def running():
            d = rig.probe.last_diag(contract.PLANT_NODE)
            if not plant.alive():
                raise RuntimeError(f"the plant exited at start-up:\n{plant.text()}")
            return d is not None and int(d[2].get("sample", 0)) > 0
        rig.probe.spin_until(running, START_TIMEOUT, "the plant running")
        t_run, t_run_ns = time.monotonic(), time.time_ns()
        say(f"running {duration:g} s")
        next_sample = t_run
        while plant.alive():
            now = time.monotonic()
            if now >= next_sample:
                next_sample += 1.0
                for name, p in rig.procs.items():
                    r = p.rss()
                    if r is not None:
                        rss.setdefault(name, []).append((now - t_run, r))
            if now - t_run > duration + START_TIMEOUT:
                error = f"the plant still running {duration + START_TIMEOUT:g} s after its start"
                break
            rig.probe.spin(0.2)
        plant.wait(30.0)
    except (RuntimeError, TimeoutError) as exc:
        error = str(exc)
    finally:
        load_codes = stop_load(busy)
        codes = rig.stop_all()
        logs = {n: p.text() for n, p in rig.procs.items()}
        lost_at, lost_why = control_lost_at(rig.probe.diag, t_run_ns)
        rig.close()
    plant_stats, ctrl_stats = read_json(rig.plant_stats), read_json(rig.controller_stats)
    try:
        recorded = mcap_counts(rig.mcap)
        reported = reported_lost(rig.mcap)
        mcap_error = ""
    except Exception as exc:       # a broken recording is a result, not a crash
        recorded, reported, mcap_error = {}, {}, repr(exc)
    messages = compare(published_counts(plant_stats, ctrl_stats), recorded, reported)
    lost = sum(m["lost"] for m in messages.values() if m["lost"] is not None)

    def rss_summary(series):
        if not series:
            return {}
        at_warm = [r for t, r in series if t >= warmup] or [series[-1][1]]
        start, end = at_warm[0], series[-1][1]
        return {"start": round(start, 2), "end": round(end, 2),
                "max": round(max(r for _, r in series), 2), "growth": round(end - start, 2),
                "first": round(series[0][1], 2), "samples": len(series)}
    lat = plant_stats.get("latency_ms", {})
    tracebacks = [n for n, t in logs.items() if "Traceback" in t]
    ok = (not error and not mcap_error and lost == 0 and not tracebacks
          and all(c == 0 for c in codes.values()) and bool(plant_stats.get("completed"))
          and all(m["published"] is not None for m in messages.values()))
    keys_p = ("published_states", "accepted_commands", "rejected_commands", "rejected_stale",
              "command_timeouts", "clamped_commands", "missed_periods", "rebases", "slipped_s",
              "late_ticks", "stop_torque_step_max", "accepted_feedback", "accepted_effort",
              "held_ticks", "error")
    sim_s = (plant_stats.get("samples") or 1) / rate - 1.0 / rate
    latched = int(ctrl_stats.get("fault_overspeed") or 0) + \
        int(ctrl_stats.get("fault_deflection") or 0)
    kept = (lost_at is None and latched == 0 and not int(plant_stats.get("command_timeouts") or 0)
            and not plant_stats.get("error") and bool(plant_stats.get("completed")))
    if not kept and lost_at is None:
        lost_why = lost_why or plant_stats.get("error") or "latched stop or command timeout"
    control = {"kept": kept, "kept_s": round(sim_s if kept else (lost_at or 0.0), 1),
               "duration_s": duration, "latched_stops": latched, "lost_because": lost_why}
    err_rt, n_err = theta_error_rms(rig.mcap, warmup) if not mcap_error else (float("nan"), 0)
    say(f"the reference: the same loop offline ({duration:g} s of simulated time; a multi-rate "
        "loop takes minutes, it runs tick by tick in Python)")
    try:
        err_ls = lockstep_theta_error_rms(scenario, rate, discretization, duration, warmup,
                                          sensors, controller_rate, command)
        err_true = lockstep_theta_error_rms(scenario, rate, discretization, duration,
                                            warmup) if sensors else err_ls
        err_single = lockstep_theta_error_rms(scenario, rate, discretization, duration,
                                              warmup, sensors) \
            if controller_rate < rate else err_ls
    except Exception as exc:     # a reference that cannot run is reported, not a crash
        err_ls = err_true = err_single = float("nan")
        error = error or f"lock-step reference: {exc!r}"
    ratio = err_rt / err_ls if err_ls > 0 else float("nan")
    theta_error = {"rms_rad": err_rt, "samples": n_err, "lockstep_rms_rad": err_ls,
                   "ratio": ratio, "target_ratio": ERROR_RATIO_TARGET}
    if controller_rate < rate and not sensors:   # multi-rate: also the driver's rate
        theta_error.update(reference=f"the same loop offline without latency (controller "
                                     f"{controller_rate:g} Hz, driver {rate:g} Hz)",
                           single_rate_lockstep_rms_rad=err_single,
                           single_rate_ratio=err_rt / err_single if err_single > 0
                           else float("nan"))
    estimator = None
    if sensors:
        theta_error["lockstep_true_state_rms_rad"] = err_true
        try:
            estimator = {"sensors": sensors, **estimate_error(rig.mcap, warmup)}
        except Exception as exc:    # a broken recording is a result, not a crash
            estimator = {"sensors": sensors, "error": repr(exc)}
        estimator["exit_code"] = codes.get("estimator")
    issue8 = bool(kept and lost == 0 and ratio <= ERROR_RATIO_TARGET)
    keys_c = ("answered", "rejected_states", "superseded_states", "stops", "resumes",
              "fault_stale", "fault_nonfinite", "fault_stamp_backwards", "fault_overspeed",
              "fault_deflection", "fault", "latched", "error")
    return {
        "scenario": scenario, "rate_hz": rate, "discretization": discretization,
        "duration_s": duration, "warmup_s": warmup, "ros_domain_id": domain_id,
        "node_params": dict(node_params or {}),
        "wall_s": round(time.monotonic() - t_run, 1) if t_run else None,
        "rss_mb": {n: rss_summary(s) for n, s in rss.items()},
        "messages": messages, "lost": lost,
        "recorded_total": recorded.get("__iterated__"), "mcap": str(rig.mcap),
        "mcap_error": mcap_error,
        "latency_ms": {k: lat.get(k) for k in ("p50", "p90", "p99", "max")},
        "missed_fraction": plant_stats.get("missed_fraction"),
        "plant": {k: plant_stats.get(k) for k in keys_p},
        "controller": {k: ctrl_stats.get(k) for k in keys_c},
        "control": control, "theta_error": theta_error,
        "load": {"busy_processes": len(busy), "exit_codes": load_codes},
        "command": command, "controller_rate_hz": controller_rate,
        "exit_codes": codes, "tracebacks": tracebacks, "error": error, "ok": ok,
        "issue8": issue8, **({"estimator": estimator} if sensors else {}),
    }


def main(argv=None) -> int:
    ap = OneLineParser(prog="scripts/soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="s of real time (default 600)")
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate in Hz (1000)")
    ap.add_argument("--scenario", default="paper-3.2-sine")
    ap.add_argument("--discretization", default="sampled", choices=("sampled", "direct"))
    ap.add_argument("--out", default=None, help="run directory (default: a new one in /tmp)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID (default: the exported one, else a free private "
                         "one, as scripts/run)")
    ap.add_argument("--sched-priority", type=int, default=None,
                    help="SCHED_FIFO priority of both nodes (1..99, if permitted; 0 = normal "
                         "scheduling; default: the nodes' default, 50)")
    ap.add_argument("--load", action="store_true",
                    help="one busy process per core for the whole run (started and stopped by "
                         "the soak)")
    ap.add_argument("--controller-rate", type=float, default=None,
                    help="Hz of the controller, at most --rate (multi-rate; default: the "
                         f"highest rate <= {CONTROLLER_RATE_MAX:g} Hz that divides --rate, "
                         "500 Hz for the 1 kHz driver: a 1 kHz Python controller and plant "
                         "use up 2 cores)")
    ap.add_argument("--command", choices=("feedback", "effort"), default="feedback",
                    help="feedback: the plant takes only the controller's feedback command "
                         "(default); effort: plain effort commands only")
    ap.add_argument("--sensors", default=None, metavar="NAME|FILE",
                    help="the plant publishes sensor readings (ideal, realistic or a sensor "
                         "file) and the estimator node turns them into the states the "
                         "controller reads, as scripts/run --sensors (docs/estimator.md)")
    ap.add_argument("--json", default=None, help="also write the summary here")
    args = ap.parse_args(argv)
    for name in ("duration", "rate"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            ap.error(f"--{name} must be a finite number > 0, got {v:g}")
    if args.controller_rate is not None:
        why = controller_rate_error(args.controller_rate, args.rate)
        if why:
            print(f"soak: --controller-rate {args.controller_rate:g}: {why}", file=sys.stderr)
            return 2
    from flexarm_msgs_cfg.params import ParameterError
    from flexarm_msgs_cfg.scenario import load_scenario
    try:   # the file and the overrides, once, before three nodes start (each would refuse them)
        scen = load_scenario(args.scenario).with_overrides(
            duration=args.duration, rate_hz=args.rate, discretization=args.discretization,
            prefix="--")
        if args.sensors:   # the sensor file and its observability, as scripts/run
            from ..sim.observer import make_observer
            make_observer(args.sensors, scen)
    except ParameterError as exc:
        print(f"soak: {exc}", file=sys.stderr)
        return 2
    from ..precheck import checkpoint
    checkpoint()                     # first use: the input is checked (precheck.py)
    import tempfile
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="flexarm-soak-"))
    from .launcher import DomainLock          # the same lock files: never a run's domain
    lock = DomainLock(args.domain_id)
    try:
        summary = run_soak(out, lock.domain_id, args.duration, args.rate, args.scenario,
                           args.discretization,
                           node_params={"sched_priority": args.sched_priority}
                           if args.sched_priority is not None else None,
                           say=lambda m: print(f"soak: {m}", file=sys.stderr, flush=True),
                           load=args.load, controller_rate=args.controller_rate,
                           command=args.command, sensors=args.sensors)
    finally:
        lock.release()
    text = json.dumps(summary, indent=1, default=str)
    (out / "soak.json").write_text(text)
    if args.json:
        Path(args.json).write_text(text)
    print(text)
    print(verdict(summary), file=sys.stderr)
    return 0 if summary["ok"] else 1


def verdict(s: dict) -> str:
    """One line: what the soak shows (issue 8's target)."""
    c, e = s["control"], s["theta_error"]
    load = f", {s['load']['busy_processes']} busy processes" if s["load"]["busy_processes"] \
        else ", no load"
    head = (f"soak: control kept for {c['kept_s']:g} of {c['duration_s']:g} s" if c["kept"]
            else f"soak: control LOST after {c['kept_s']:g} s ({c['lost_because']})")
    rates = (f"driver {s['rate_hz']:g} Hz, controller {s['controller_rate_hz']:g} Hz" if
             s["controller_rate_hz"] != s["rate_hz"] else f"{s['rate_hz']:g} Hz")
    head += f" ({rates})"
    single = ""
    if "single_rate_ratio" in e:
        single = (f"; {e['single_rate_ratio']:.2f} x the lock-step run at {s['rate_hz']:g} Hz "
                  f"({e['single_rate_lockstep_rms_rad']:.3g})")
    est = s.get("estimator")
    on = ""
    if est is not None:
        on = (f"; on estimates ({est['sensors']}): {est.get('rows_with_estimate')} of "
              f"{est.get('rows')} rows with an estimate" if "rows" in est else
              f"; on estimates ({est['sensors']}): {est.get('error')}")
    return (f"{head}{load}{on}; theta error RMS {e['rms_rad']:.3g} rad = {e['ratio']:.2f} x "
            f"{'the same loop offline' if single else 'lock-step'}"
            f"{' on estimates' if est is not None else ''} "
            f"({e['lockstep_rms_rad']:.3g}; target <= {e['target_ratio']:g}){single}; "
            f"{s['lost']} messages lost; issue 8 target "
            f"{'MET' if s['issue8'] else 'NOT met'}")


if __name__ == "__main__":
    sys.exit(main())
