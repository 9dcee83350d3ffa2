"""The ROS nodes as processes (from the colcon install space): parameters refused with name and
value, either start order, clean stop on SIGINT/SIGTERM, real-time mode tracks.

No wall-clock asserts: every wait is a generous timeout on a condition.
"""
from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_tools.ops import lifetime  # children that die with the test process

from conftest import RT_RATE, rt_samples

pytestmark = pytest.mark.timeout(900)

START_TIMEOUT = 120.0     # a node is up (imports, numba cache, discovery) well within this


@pytest.fixture(scope="module")
def installed(repo_root):
    """The install space is up to date with the sources (scripts/setup: fast if nothing changed)."""
    subprocess.run(["bash", str(repo_root / "scripts" / "setup")], check=True, timeout=900,
                   env={**__import__("os").environ, "FLEXARM_SETUP_QUIET": "1"})
    return repo_root / "ros_ws" / "install"


def exe(installed: Path, pkg: str, name: str) -> list[str]:
    return [str(installed / pkg / "lib" / pkg / name)]


PLANT = ("flexarm_plant", "plant_node")
CONTROLLER = ("flexarm_controller", "controller_node")


class Proc:
    """A node process with its output in a file."""

    def __init__(self, installed, which, args, env, tmp: Path, name: str):
        self.log = tmp / f"{name}.log"
        self.fh = open(self.log, "w")
        self.p = lifetime.popen(exe(installed, *which) + ["--ros-args"] + args, env=env,
                                  stdout=self.fh, stderr=subprocess.STDOUT,
                                  start_new_session=True)

    def text(self) -> str:
        if not self.fh.closed:
            self.fh.flush()
        return self.log.read_text(errors="replace")

    def wait_for_text(self, needle: str, timeout: float = START_TIMEOUT) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if needle in self.text():
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"{needle!r} not in output (rc={self.p.poll()}):\n{self.text()}")

    def stop(self, sig=signal.SIGINT, timeout: float = 60.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            raise AssertionError(f"did not stop on {sig!r} within {timeout} s:\n{self.text()}")
        self.fh.close()
        return rc

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()
        self.fh.close()


@pytest.fixture
def procs():
    started = []
    yield started
    for p in started:
        p.kill()


# ---------------------------------------------------------------------------- parameters
BAD_PARAMETERS = [
    (PLANT, ["-p", "rate:=-5.0"], "rate", "-5.0"),
    (PLANT, ["-p", "mode:=fast"], "mode", "fast"),
    (PLANT, ["-p", "scenario:=no-such-scenario"], "scenario", "no-such-scenario"),
    (PLANT, ["-p", "duration:=abc"], "duration", "abc"),
    (PLANT, ["-p", "initial_theta:=[0.1, 0.2, 0.3]"], "initial_theta", "0.3"),
    (PLANT, ["-p", "rate:=3000.7"], "rate", "3000.7"),
    (PLANT, ["-p", "state_timeout:=0.0"], "state_timeout", "0.0"),
    (CONTROLLER, ["-p", "K_p:=[1.0, 2.0]"], "K_p", "[1.0, 2.0]"),
    (CONTROLLER, ["-p", "eps:=[1.0, 1.0, 0.0, 1.0]"], "eps", "0.0"),
    (CONTROLLER, ["-p", "discretization:=implicit"], "discretization", "implicit"),
    (CONTROLLER, ["-p", "law:=4.0"], "law", "4.0"),
]


@pytest.mark.parametrize("which,args,name,value", BAD_PARAMETERS,
                         ids=[f"{w[1]}-{a[1].split(':=')[0]}" for w, a, _, _ in BAD_PARAMETERS])
def test_invalid_parameter_refused(installed, ros_env, tmp_path, which, args, name, value):
    out = subprocess.run(exe(installed, *which) + ["--ros-args"] + args, env=ros_env,
                         capture_output=True, text=True, timeout=START_TIMEOUT)
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    assert "Traceback" not in out.stderr + out.stdout
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stderr
    assert name in lines[0] and value in lines[0], lines[0]


def test_unknown_parameter_warned(installed, ros_env, tmp_path):
    """A name no node knows (a typo, or another node's parameter in a shared file): a warning
    naming it, and the node runs."""
    p = lifetime.popen(exe(installed, *CONTROLLER) + ["--ros-args", "-p", "rat:=1000.0"],
                         env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)
    try:
        lines = []
        end = time.monotonic() + START_TIMEOUT
        while time.monotonic() < end:
            line = p.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "ready:" in line:
                break
        text = "".join(lines)
        assert "unknown parameter" in text and "rat = 1000.0" in text, text
        p.send_signal(signal.SIGINT)
        assert p.wait(60) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_invalid_parameters_file_refused(installed, ros_env, tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    scenario: paper-3.1-sine\n    Lambda: [1.0, 1.0, "
                 "-0.1, 0.1, 0.1, 0.1]\n")
    out = subprocess.run(exe(installed, *CONTROLLER) + ["--ros-args", "--params-file", str(f)],
                         env=ros_env, capture_output=True, text=True, timeout=START_TIMEOUT)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "Lambda" in out.stderr and "-0.1" in out.stderr


# ---------------------------------------------------------------------------- start order
@pytest.mark.parametrize("first", ["plant", "controller"])
def test_either_start_order(installed, ros_env, tmp_path, procs, first):
    common = ["-p", "scenario:=paper-3.2-sine", "-p", "rate:=1000.0"]
    stats = tmp_path / "stats.json"
    args = {"plant": common + ["-p", "duration:=0.3", "-p", f"stats_file:={stats}"],
            "controller": common + ["-p", "discretization:=sampled"]}
    which = {"plant": PLANT, "controller": CONTROLLER}
    ready = {"plant": "waiting for the controller", "controller": "ready:"}
    second = "controller" if first == "plant" else "plant"
    p1 = Proc(installed, which[first], args[first], ros_env, tmp_path, first)
    procs.append(p1)
    p1.wait_for_text(ready[first])          # the first one is up and waiting for its peer
    p2 = Proc(installed, which[second], args[second], ros_env, tmp_path, second)
    procs.append(p2)
    plant = p1 if first == "plant" else p2
    ctrl = p2 if first == "plant" else p1
    assert plant.p.wait(START_TIMEOUT + 300) == 0, plant.text()
    st = json.loads(stats.read_text())
    assert st["completed"] and st["samples"] == 301 and st["error"] == ""
    assert ctrl.stop(signal.SIGINT) == 0, ctrl.text()
    for p in (plant, ctrl):
        assert "Traceback" not in p.text()


# ---------------------------------------------------------------------------- signals
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_clean_stop_while_running(installed, ros_env, tmp_path, procs, sig):
    stats = tmp_path / "stats.json"
    common = ["-p", "rate:=10000.0"]
    ctrl = Proc(installed, CONTROLLER, common, ros_env, tmp_path, "controller")
    procs.append(ctrl)
    plant = Proc(installed, PLANT, common + ["-p", "duration:=10000.0", "-p",
                                             f"stats_file:={stats}"], ros_env, tmp_path, "plant")
    procs.append(plant)
    plant.wait_for_text("starting lockstep run")
    time.sleep(1.0)
    assert plant.stop(sig) == 0, plant.text()
    assert ctrl.stop(sig) == 0, ctrl.text()
    st = json.loads(stats.read_text())
    assert not st["completed"] and st["samples"] > 0
    for p in (plant, ctrl):
        assert "Traceback" not in p.text(), p.text()


@pytest.mark.parametrize("which", [PLANT, CONTROLLER], ids=["plant", "controller"])
def test_clean_stop_while_waiting_for_peer(installed, ros_env, tmp_path, procs, which):
    p = Proc(installed, which, ["-p", "mode:=realtime"], ros_env, tmp_path, which[1])
    procs.append(p)
    # real time: the plant waits for readers of its states (the controller's commands are not
    # waited for), so its line names the readers, not "the controller" (lock-step's line)
    p.wait_for_text("waiting for 1 reader(s) of each state topic" if which == PLANT
                    else "ready:")
    assert p.stop(signal.SIGTERM) == 0, p.text()
    assert "Traceback" not in p.text()


# ---------------------------------------------------------------------------- real-time
def test_realtime_tracks(repo_root, ros_domain_id, tmp_path):
    """2 s at RT_RATE (conftest: 250 Hz unless set), sampled, wall clock: the arm follows the step.

    Real time depends on the machine: the sampled law at 1 kHz tolerates up to 2 samples of
    command delay (offline: a constant 3-sample delay diverges within ~1 s). If the run stopped
    (H(q) lost, the arm left the model) while the plant measured that a large part of the
    commands came late, the machine could not serve the rate: skipped with the figures, not
    failed.
    """
    out = tmp_path / "rt"
    r = subprocess.run(["bash", str(repo_root / "scripts" / "run"), "--scenario",
                        "paper-3.1-constant", "--mode", "realtime", "--rate", repr(RT_RATE),
                        "--discretization", "sampled", "--duration", "2", "--out", str(out),
                        "--domain-id", str(ros_domain_id)],
                       capture_output=True, text=True, timeout=600)
    info = json.loads((out / "run_info.json").read_text())
    st = info["plant_stats"]
    if r.returncode != 0 and "positive definite" in st.get("error", ""):
        if st.get("missed_fraction", 0) > 0.1 or st.get("rebases", 0) > 20:
            pytest.skip(f"machine too loaded for {RT_RATE:g} Hz real time: missed "
                        f"{st.get('missed_fraction')}, rebases {st.get('rebases')}, latency "
                        f"{st.get('latency_ms')}; the arm diverged: {st['error']}")
    assert r.returncode == 0, r.stderr
    assert st["completed"] and st["periods"] == rt_samples(2.0)
    log = np.loadtxt(out / "run.csv", delimiter=",", skiprows=1, ndmin=2)
    assert len(log) > 200 and np.all(np.isfinite(log))
    assert np.all(np.diff(log[:, 0]) > 0)
    theta_err0 = abs(log[0, 1] - log[0, 13])                     # 45 degrees
    assert theta_err0 == pytest.approx(np.pi / 4)
    err = np.abs(log[:, 1:3] - log[:, 13:15]).max(axis=1)        # |theta - theta_d|
    # it converges (offline: 0.14 of the initial error at 2 s; the time column is ROS time,
    # which runs ahead of the simulated time by the machine's stalls)
    assert err[-1] < 0.4 * theta_err0, err[-1]
    assert np.all(err[log[:, 0] > 0.5] < theta_err0), err.max()   # no overshoot past the start
    assert np.abs(log[:, 3:7]).max() < 0.2                       # elastic coordinates bounded


def test_realtime_multirate_run_tracks(repo_root, ros_domain_id, tmp_path):
    """scripts/run --controller-rate (issue 8 multi-rate): 2 s of paper-3.1-constant, the plant
    (driver) at RT_RATE, the controller at half of it, sampled law at its own period, the
    feedback command evaluated by the driver at every tick. The controller answers about every
    2nd state (never more often: its rate), every state is a row of run.csv (the others marked
    command_fresh = 0), and the arm follows the step as single-rate does (the bounds of
    test_realtime_tracks; offline at 250/125 Hz with one period of delay, scripts/simulate
    --command feedback --controller-rate 125 --delay-periods 1: 0.14 of the initial error at
    2 s, elastic coordinates up to 0.154 m)."""
    out = tmp_path / "mr"
    half = RT_RATE / 2
    r = subprocess.run(["bash", str(repo_root / "scripts" / "run"), "--scenario",
                        "paper-3.1-constant", "--mode", "realtime", "--rate", repr(RT_RATE),
                        "--controller-rate", repr(half), "--discretization", "sampled",
                        "--duration", "2", "--out", str(out), "--domain-id", str(ros_domain_id)],
                       capture_output=True, text=True, timeout=600)
    info = json.loads((out / "run_info.json").read_text())
    st = info["plant_stats"]
    log = np.loadtxt(out / "run.csv", delimiter=",", skiprows=1, ndmin=2)
    fresh = log[:, -1] if len(log) else np.zeros(0)
    n_states = len(log)
    if r.returncode != 0 and "positive definite" in st.get("error", ""):
        if fresh.sum() < 0.4 * n_states or st.get("rebases", 0) > 20:
            pytest.skip(f"machine too loaded for {RT_RATE:g} Hz real time: {fresh.sum():g} of "
                        f"{n_states} states answered, rebases {st.get('rebases')}, latency "
                        f"{st.get('latency_ms')}; the arm diverged: {st['error']}")
    assert r.returncode == 0, r.stderr
    assert "controller at" in r.stderr and "answers every 2nd state" in r.stderr, r.stderr
    assert info["controller_rate_hz"] == half and info["controller_answers_every"] == 2
    params = yaml.safe_load((out / "params.yaml").read_text())
    assert params["flexarm_plant"]["ros__parameters"]["rate"] == RT_RATE
    assert params["flexarm_controller"]["ros__parameters"]["rate"] == half
    assert st["completed"] and st["periods"] == rt_samples(2.0)
    # every state a row (none dropped), the controller's answers marked
    assert n_states == rt_samples(2.0) + 1 == info["expected_rows"]
    assert np.all(np.isfinite(log)) and np.all(np.diff(log[:, 0]) > 0)
    answered = int(fresh.sum())
    assert answered <= n_states // 2 + 1, answered            # at its own rate, no faster
    assert answered >= 0.4 * n_states, answered               # about half of the states
    theta_err0 = abs(log[0, 1] - log[0, 13])                     # 45 degrees
    assert theta_err0 == pytest.approx(np.pi / 4)
    err = np.abs(log[:, 1:3] - log[:, 13:15]).max(axis=1)        # |theta - theta_d|
    assert err[-1] < 0.4 * theta_err0, err[-1]                   # it converges
    assert np.all(err[log[:, 0] > 0.5] < theta_err0), err.max()   # no overshoot past the start
    assert np.abs(log[:, 3:7]).max() < 0.2                       # elastic coordinates bounded


# ---------------------------------------------------------------------------- handshake
class FakePeer:
    """An in-process rclpy node with raw publishers/subscriptions (this test's domain)."""

    def __init__(self, domain: int, name: str):
        import rclpy
        from rclpy.node import Node
        from flexarm_msgs_cfg.node_support import WaitLoop
        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(args=[], context=self.ctx, domain_id=domain)
        self.node = Node(name, context=self.ctx, start_parameter_services=False)
        self.loop = WaitLoop(self.node)

    def pub(self, key):
        from flexarm_msgs_cfg import contract
        return self.node.create_publisher(contract.msg_class(key), contract.TOPICS[key].name,
                                          contract.qos("data"))

    def spin_until(self, cond, timeout=START_TIMEOUT):
        end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < end, "timeout"
            self.loop.spin_once(20_000_000)

    def close(self):
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


def test_plant_republishes_until_answered(installed, ros_env, ros_domain_id, tmp_path, procs):
    """A controller that ignores the first copy of a state: the plant re-publishes it after
    state_timeout, and the run completes with every sample answered once."""
    from flexarm_msgs_cfg import cdr, contract
    stats = tmp_path / "stats.json"
    peer = FakePeer(ros_domain_id, "fake_controller")
    try:
        js = cdr.JointStateCodec(contract.JOINT_NAMES)
        cmd = cdr.JointStateCodec(contract.JOINT_NAMES, ("effort",))
        pub = peer.pub("effort_command")
        seen = {}

        def on_js(data, info):
            stamp, _ = js.decode(data)
            seen[stamp] = seen.get(stamp, 0) + 1
            if stamp == 1_000_000 and seen[stamp] == 1:
                return                              # ignore the first copy of sample 1
            pub.publish(cmd.encode(stamp, effort=(0.0, 0.0)))
        peer.loop.subscribe("joint_states", contract.JOINT_STATES, contract.qos("data"), on_js)
        peer.loop.subscribe("elastic_states", contract.ELASTIC_STATES, contract.qos("data"),
                            lambda d, i: None)
        plant = Proc(installed, PLANT, ["-p", "rate:=1000.0", "-p", "duration:=0.003", "-p",
                                        "state_timeout:=0.3", "-p", f"stats_file:={stats}"],
                     ros_env, tmp_path, "plant")
        procs.append(plant)
        peer.spin_until(lambda: plant.p.poll() is not None, START_TIMEOUT + 60)
        assert plant.p.returncode == 0, plant.text()
        st = json.loads(stats.read_text())
        assert st["completed"] and st["samples"] == 4 and st["republished_states"] >= 1
        assert seen[1_000_000] >= 2 and all(seen[k * 1_000_000] >= 1 for k in range(4))
    finally:
        peer.close()


def test_controller_resends_cached_answer(installed, ros_env, ros_domain_id, tmp_path, procs):
    """A state whose stamp was answered gets the same bytes again, without advancing delta_d:
    the answer to the next state is the offline run's."""
    from flexarm_msgs_cfg import cdr, contract
    from flexarm_tools.sim.simulation import build, COL
    scen = load_scenario("paper-3.2-sine").with_overrides(rate_hz=1000.0,
                                                          discretization="sampled")
    plant_core, _ = build(scen)
    ctrl = Proc(installed, CONTROLLER, ["-p", "scenario:=paper-3.2-sine", "-p", "rate:=1000.0",
                                        "-p", "discretization:=sampled"], ros_env, tmp_path,
                "controller")
    procs.append(ctrl)
    peer = FakePeer(ros_domain_id, "fake_plant")
    try:
        js = cdr.JointStateCodec(contract.JOINT_NAMES)
        es = cdr.JointStateCodec(contract.MODE_NAMES, ("position", "velocity"))
        cmd = cdr.JointStateCodec(contract.JOINT_NAMES, ("effort",))
        des = cdr.JointStateCodec(contract.COORD_NAMES, ("position", "velocity"))
        pjs, pes = peer.pub("joint_states"), peer.pub("elastic_states")
        answers, desired = [], []
        subs = [peer.loop.subscribe("effort_command", contract.EFFORT_COMMAND,
                                    contract.qos("reader"), lambda d, i: answers.append(d)),
                peer.loop.subscribe("desired_state", contract.DESIRED_STATE,
                                    contract.qos("reader"), lambda d, i: desired.append(d))]
        # volatile topics: both directions matched before the first state, so no answer is
        # published before its reader exists
        peer.spin_until(lambda: pjs.get_subscription_count() >= 1
                        and pes.get_subscription_count() >= 1
                        and all(s.get_publisher_count() >= 1 for s in subs))

        def send(k, x):
            s = k * 1_000_000
            pjs.publish(js.encode(s, position=x[0:2], velocity=x[6:8], effort=(0.0, 0.0)))
            pes.publish(es.encode(s, position=x[2:6], velocity=x[8:12]))
        x0 = np.array(scen.x0, float)
        send(0, x0)
        peer.spin_until(lambda: len(answers) >= 1 and len(desired) >= 1)
        send(0, x0)                                   # the same state again
        peer.spin_until(lambda: len(answers) >= 2 and len(desired) >= 2)
        assert answers[1] == answers[0] and desired[1] == desired[0]
        _, tau0 = cmd.decode(answers[0])
        x1 = plant_core.step(x0, tau0["effort"], 1e-3)
        send(1, x1)
        peer.spin_until(lambda: len(answers) >= 3 and len(desired) >= 3)
        ref = simulate_rows(scen, 2)
        s1, tau1 = cmd.decode(answers[2])
        _, d1 = des.decode(desired[2])
        assert s1 == 1_000_000
        np.testing.assert_array_equal(tau1["effort"], ref[1, COL["tau1"]:COL["tau2"] + 1])
        np.testing.assert_array_equal(d1["position"], ref[1, COL["theta_d1"]:COL["delta_d22"] + 1])
    finally:
        peer.close()
    assert ctrl.stop(signal.SIGINT) == 0 and "Traceback" not in ctrl.text()


def simulate_rows(scen, n):
    from flexarm_tools.sim.simulation import simulate
    return simulate(scen.with_overrides(duration=(n - 1) * scen.controller.period)).log
