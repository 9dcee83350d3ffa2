"""The ROS nodes as processes (from the colcon install space): parameters refused with name and
value, either start order, clean stop on SIGINT/SIGTERM, real-time mode tracks.

No wall-clock asserts: every wait is a generous timeout on a condition.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flexarm_msgs_cfg.scenario import load_scenario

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
        self.p = subprocess.Popen(exe(installed, *which) + ["--ros-args"] + args, env=env,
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
    (PLANT, ["-p", "rat:=1000.0"], "rat", "1000.0"),
    (PLANT, ["-p", "rate:=3.0e-7"], "rate", "3e-07"),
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
    p.wait_for_text("waiting for the controller" if which == PLANT else "ready:")
    assert p.stop(signal.SIGTERM) == 0, p.text()
    assert "Traceback" not in p.text()


# ---------------------------------------------------------------------------- real-time
def test_realtime_tracks(repo_root, ros_domain_id, tmp_path):
    """2 s at 1 kHz, sampled, wall clock: the arm follows the step like the offline run."""
    out = tmp_path / "rt"
    r = subprocess.run(["bash", str(repo_root / "scripts" / "run"), "--scenario",
                        "paper-3.1-constant", "--mode", "realtime", "--rate", "1000",
                        "--discretization", "sampled", "--duration", "2", "--out", str(out),
                        "--domain-id", str(ros_domain_id)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    info = json.loads((out / "run_info.json").read_text())
    st = info["plant_stats"]
    assert st["completed"] and st["periods"] == 2000
    log = np.loadtxt(out / "run.csv", delimiter=",", skiprows=1, ndmin=2)
    assert len(log) > 200 and np.all(np.isfinite(log))
    assert np.all(np.diff(log[:, 0]) > 0)
    # the offline run of the same scenario, at the rows' times
    from flexarm_tools.simulation import simulate
    scen = load_scenario("paper-3.1-constant").with_overrides(
        duration=2.0, rate_hz=1000.0, discretization="sampled")
    ref = simulate(scen).log
    k = np.round(log[:, 0] / 1e-3).astype(int)
    assert k.max() <= 2000
    theta_err0 = abs(ref[0, 1] - ref[0, 13])                     # 45 degrees
    err_rt = np.abs(log[:, 1:3] - log[:, 13:15]).max(axis=1)     # |theta - theta_d|
    # it converges: the last second's tracking error well below the initial one ...
    late = log[:, 0] >= 1.5
    assert err_rt[late].max() < 0.4 * theta_err0, err_rt[late].max()
    # ... and follows the offline trajectory (stale commands and timing change it a little)
    assert np.abs(log[:, 1:3] - ref[k, 1:3]).max() < 0.05
    assert np.abs(log[:, 3:7]).max() < 0.2                       # elastic coordinates bounded
    assert sys.platform  # (no wall-clock assert: latency figures are for scripts/bench)
