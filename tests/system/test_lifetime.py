"""Every process a script starts ends with it, whatever ends the script (issue 12, item 2).

* the mechanism (flexarm_tools.ops.lifetime): a child started with `lifetime.popen` gets its
  death signal when its parent is SIGKILLed; one whose parent died before the signal was armed
  does not start at all;
* ``kill -9`` of ``scripts/run`` (real time with the recorder, lock-step with the in-process
  logger): within 2 s no process of the run is left, looked up by the PIDs the launcher wrote
  (DIR/pids.json) and by the process tree taken just before the kill (not by name), and the
  recording is complete or recoverable (``python -m flexarm_tools.recording.mcap_io recover``);
* Ctrl-C (SIGINT) of ``scripts/run``: every node stops cleanly (exit 0, no traceback), the
  launcher exits 130, nothing is left.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from flexarm_tools.ops import lifetime

from conftest import RT_PERIOD_NS, RT_RATE, rt_samples

pytestmark = pytest.mark.timeout(600)

GRACE_S = 2.0            # the bound: no survivor 2 s after the kill
START_S = 300.0          # generous: scripts/setup, numba caches, a loaded machine


def survivors(procs: dict, within: float = GRACE_S) -> dict:
    """{pid: start time} of ``procs`` still alive after ``within`` s (polled)."""
    end = time.monotonic() + within
    while True:
        left = {p: s for p, s in procs.items() if lifetime.alive(p, s)}
        if not left or time.monotonic() > end:
            return left
        time.sleep(0.05)


def describe(pids) -> str:
    out = []
    for p in pids:
        try:
            out.append(f"{p}: " + Path(f"/proc/{p}/cmdline").read_bytes()
                       .replace(b"\0", b" ").decode(errors="replace")[:200])
        except OSError:
            out.append(f"{p}: gone")
    return "\n".join(out)


def kill_all(procs) -> None:
    """Clean-up of a failed test: SIGKILL what is left (by PID, only ours)."""
    for p, s in procs.items():
        if lifetime.alive(p, s):
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass


# ---------------------------------------------------------------------------- the mechanism
PARENT = textwrap.dedent("""
    import signal, subprocess, sys, time
    from flexarm_tools.ops import lifetime
    p = lifetime.popen([sys.executable, "-c", "import time; time.sleep(120)"],
                       int(sys.argv[1]), start_new_session=True)
    print(p.pid, flush=True)
    time.sleep(120)
""")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_tied_child_dies_with_its_killed_parent(sig):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(int(sig))],
                              stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    procs = {child: None}
    try:
        deadline = time.monotonic() + 30
        # the wrapper has exec'd the sleeper (same PID) and armed the death signal
        while "time.sleep(120)" not in Path(f"/proc/{child}/cmdline").read_bytes().decode():
            assert time.monotonic() < deadline
            time.sleep(0.02)
        procs = {child: lifetime.start_time(child)}
        ppid = [ln for ln in Path(f"/proc/{child}/status").read_text().splitlines()
                  if ln.startswith("PPid:")]
        assert ppid == [f"PPid:\t{parent.pid}"]          # the parent is the tool, no shell
        parent.kill()                                       # SIGKILL: no handler runs
        parent.wait(30)
        assert not survivors(procs), describe(procs)
    finally:
        kill_all(procs)
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_a_child_whose_parent_is_already_gone_does_not_start(tmp_path):
    """The parent died between fork and prctl (simulated: the wrapper is told another parent):
    no death signal would ever come, so the wrapper exits instead of running the command."""
    marker = tmp_path / "ran"
    cmd = lifetime.tied_command(["touch", str(marker)], signal.SIGTERM, parent=1)
    r = subprocess.run(cmd, timeout=60)
    assert r.returncode == 128 + signal.SIGTERM
    assert not marker.exists()
    r = subprocess.run(lifetime.tied_command(["touch", str(marker)]), timeout=60)
    assert r.returncode == 0 and marker.exists()


# ---------------------------------------------------------------------------- scripts/run
def start_run(repo_root, out: Path, domain: int, *args: str) -> subprocess.Popen:
    """scripts/run (bash exec's python: the PID is the launcher's) at the real-time tests'
    rate, waiting until the plant runs."""
    p = subprocess.Popen(["bash", str(repo_root / "scripts" / "run"), "--scenario",
                          "paper-3.2-sine", "--rate", repr(RT_RATE), "--discretization",
                          "sampled",
                          "--domain-id", str(domain), "--out", str(out), *args],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + START_S
    pids = {}
    while "plant" not in pids or not _plant_started(out):
        if p.poll() is not None or time.monotonic() > deadline:
            p.kill()
            raise AssertionError(f"scripts/run did not get the plant running:\n"
                                 f"{p.communicate()[0]}")
        time.sleep(0.2)
        try:
            pids = json.loads((out / "pids.json").read_text())
        except (OSError, ValueError):
            pids = {}
    assert pids["launcher"] == p.pid
    return p


def _plant_started(out: Path) -> bool:
    try:
        return "starting" in (out / "plant.log").read_text(errors="replace")
    except OSError:
        return False


def run_tree(p: subprocess.Popen, out: Path) -> dict:
    """Every process of the run: the PIDs the launcher wrote and its process tree."""
    pids = json.loads((out / "pids.json").read_text())
    tree = lifetime.descendants(p.pid)
    written = {pid for name, pid in pids.items() if name != "launcher"}
    assert written <= set(tree), (pids, tree)     # the nodes are the launcher's own children
    assert len(written) == (3 if "recorder" in pids else 2), pids
    return tree


def recorded_states(path: Path) -> list:
    from rosbags.highlevel import AnyReader
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == "/joint_states"]
        return [reader.deserialize(raw, c.msgtype).header.stamp
                for c, _, raw in reader.messages(connections=conns)]


def test_kill_9_of_scripts_run_leaves_nothing_and_a_recoverable_recording(
        repo_root, tmp_path, ros_domain_id):
    out = tmp_path / "rt"
    p = start_run(repo_root, out, ros_domain_id, "--mode", "realtime", "--duration", "60")
    tree = {}
    try:
        time.sleep(3.0)                          # a few seconds recorded (> 2 chunk intervals)
        tree = run_tree(p, out)
        p.kill()                                 # SIGKILL of the launcher
        p.wait(30)
        left = survivors(tree)
        assert not left, f"alive {GRACE_S:g} s after kill -9 of scripts/run:\n{describe(left)}"
    finally:
        kill_all(tree)
        if p.poll() is None:
            p.kill()
            p.wait()
    mcap = out / "run.mcap"
    fixed = tmp_path / "recovered.mcap"
    r = subprocess.run([sys.executable, "-m", "flexarm_tools.recording.mcap_io", "recover",
                        str(mcap), str(fixed)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    stamps = recorded_states(fixed)
    # 3 s at RT_RATE were running: the states of those seconds, in order, one a period (the
    # real-time plant stamps its ticks by the wall clock: about a period apart)
    assert len(stamps) > rt_samples(1.0)
    ns = [s.sec * 10**9 + s.nanosec for s in stamps]
    assert all(b > a for a, b in zip(ns, ns[1:]))
    assert (ns[-1] - ns[0]) / (len(ns) - 1) == pytest.approx(RT_PERIOD_NS, rel=0.05)
    # the recorder got SIGTERM (its death signal) and closed the file itself: complete as is
    assert len(recorded_states(mcap)) == len(stamps)
    assert "Traceback" not in (out / "recorder.log").read_text(errors="replace")


def test_kill_9_of_a_lockstep_run_without_recorder_leaves_nothing(
        repo_root, tmp_path, ros_domain_id):
    """Lock-step, run.csv from the in-process logger (--no-record): the other way the
    launcher runs; its nodes wait on each other, none on the dead launcher."""
    out = tmp_path / "ls"
    p = start_run(repo_root, out, ros_domain_id, "--mode", "lockstep", "--duration", "600",
                  "--no-record")
    tree = {}
    try:
        time.sleep(2.0)
        tree = run_tree(p, out)
        p.kill()
        p.wait(30)
        left = survivors(tree)
        assert not left, f"alive {GRACE_S:g} s after kill -9 of scripts/run:\n{describe(left)}"
    finally:
        kill_all(tree)
        if p.poll() is None:
            p.kill()
            p.wait()


def test_ctrl_c_of_scripts_run_stops_every_node_cleanly(repo_root, tmp_path, ros_domain_id):
    out = tmp_path / "int"
    p = start_run(repo_root, out, ros_domain_id, "--mode", "realtime", "--duration", "60")
    tree = {}
    try:
        time.sleep(2.0)
        tree = run_tree(p, out)
        p.send_signal(signal.SIGINT)             # what Ctrl-C in the terminal sends it
        text = p.communicate(timeout=120)[0]
        assert not survivors(tree, 0.0), describe(tree)
    finally:
        kill_all(tree)
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, text
    assert "Traceback" not in text, text
    info = json.loads((out / "run_info.json").read_text())
    assert info["error"] == "interrupted"
    assert info["exit_codes"] == {"plant": 0, "controller": 0, "recorder": 0}, info
    for name in ("plant", "controller", "recorder"):
        assert "Traceback" not in (out / f"{name}.log").read_text(errors="replace"), name
    # complete without recover: more than the first of the two seconds it ran
    assert len(recorded_states(out / "run.mcap")) > rt_samples(1.0)


# ---------------------------------------------------------------------------- every launcher
# For each script that starts processes: started with small arguments, polled until its
# children run (ready(out, tree) on its process tree), SIGKILLed; no process of the tree taken
# just before the kill may be alive 2 s later. scripts/run is above (with its recording);
# check_driver, replay, simulate and plot start no process (bash exec's Python); ros2run exec's
# the node (the script's PID is the node's, it has no child).
def _cmdlines(tree: dict) -> list:
    out = []
    for p in tree:
        try:
            out.append(Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ")
                       .decode(errors="replace"))
        except OSError:
            pass
    return out


def _running(*names, count: int = 1):
    """ready(): each of ``names`` in the command line of ``count`` processes of the tree."""
    def ready(out, tree):
        lines = _cmdlines(tree)
        return all(sum(n in ln for ln in lines) >= count for n in names)
    return ready


def _sweep_ready(out, tree):
    """Both workers are up (Dask spawns them: multiprocessing's spawn_main) and computing."""
    return _running("spawn_main", count=2)(out, tree) and _rows(out / "sweep.csv") >= 1


def _rows(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except OSError:
        return 0


def _demo_ready(out, tree):
    return _running("plant_node", "controller_node", "recorder_node")(out, tree) \
        and _plant_started(out / "demo")


LAUNCHERS = {
    # the three real-time nodes of a soak (recorder, controller, plant)
    "soak": (lambda out, d: ["soak", "--duration", "20", "--out", str(out / "soak"),
                             "--domain-id", str(d)],
             _running("recorder_node", "controller_node", "plant_node")),
    # bench's ROS group: controller and plant nodes
    "bench-ros": (lambda out, d: ["bench", "--only", "ros", "--quick", "--json",
                                  str(out / "bench.json")],
                  _running("plant_node", "controller_node")),
    # bench's sweep group: killed as the LocalClusters' worker processes are spawned (before
    # Dask's own watch of the parent runs in them)
    "bench-sweep": (lambda out, d: ["bench", "--only", "sweep", "--quick", "--json",
                                    str(out / "bench.json")],
                    _running("spawn_main")),
    # a sweep on a LocalCluster of two workers, killed while they start, and while they compute
    # (tasks enough to be running at the kill)
    "sweep-starting": (lambda out, d: ["sweep", "--scenario", "paper-3.2-constant", "--param",
                                       "eps=1e-6:1e-4:400:log", "--workers", "2",
                                       "--out", str(out)],
                       _running("spawn_main")),
    "sweep": (lambda out, d: ["sweep", "--scenario", "paper-3.2-constant", "--param",
                              "eps=1e-6:1e-4:400:log", "--workers", "2", "--out", str(out)],
              _sweep_ready),
    # demo: scripts/run (launcher and nodes) as a child of the demo script
    "demo": (lambda out, d: ["demo", "--mode", "realtime", "--duration", "60",
                             "--domain-id", str(d)],
             _demo_ready),
}


@pytest.mark.parametrize("name", list(LAUNCHERS))
def test_kill_9_of_a_launcher_leaves_no_descendant(name, repo_root, tmp_path, ros_domain_id):
    argv, ready = LAUNCHERS[name]
    argv = argv(tmp_path, ros_domain_id)
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros_domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", FLEXARM_DEMO_OUT=str(tmp_path / "demo"))
    log = open(tmp_path / "launcher.log", "w")
    p = subprocess.Popen(["bash", str(repo_root / "scripts" / argv[0]), *argv[1:]], env=env,
                         stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path)
    tree = {}
    try:
        deadline = time.monotonic() + START_S
        while not ready(tmp_path, lifetime.descendants(p.pid)):
            if p.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"scripts/{argv[0]}: its children did not start "
                                     f"(exit {p.poll()}):\n"
                                     f"{(tmp_path / 'launcher.log').read_text()[-3000:]}")
            time.sleep(0.1)
        tree = lifetime.descendants(p.pid)
        assert tree
        p.kill()                                   # SIGKILL of the script
        p.wait(30)
        left = survivors(tree)
        assert not left, (f"alive {GRACE_S:g} s after kill -9 of scripts/{argv[0]}:\n"
                          f"{describe(left)}")
    finally:
        kill_all(tree)
        kill_all(lifetime.descendants(p.pid) if p.poll() is None else {})
        if p.poll() is None:
            p.kill()
            p.wait()
        log.close()


def test_scripts_ros2run_execs_the_node(repo_root, ros_domain_id):
    """ros2run leaves nothing to kill: it exec's the node (the script's PID is the node's, no
    child of its own), so a kill of it is a kill of the node."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros_domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    p = subprocess.Popen(["bash", str(repo_root / "scripts" / "ros2run"), "flexarm_controller",
                          "controller_node"], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + START_S
        while "controller_node" not in " ".join(_cmdlines({p.pid: None})):
            assert p.poll() is None and time.monotonic() < deadline, p.poll()
            time.sleep(0.1)
        tree = lifetime.descendants(p.pid)
        p.kill()
        p.wait(30)
        assert not survivors(tree), describe(tree)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
