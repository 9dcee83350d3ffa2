"""scripts/replay: the controller re-run on a log, and playback with the original timing."""
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from flexarm_msgs_cfg.params import SCENARIO_DIR
from flexarm_tools.recording.replay import controller_replay
from flexarm_tools.recording.runfiles import read_csv
from flexarm_tools.ops import lifetime  # children that die with the test process


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    subprocess.run([sys.executable, "-m", "flexarm_tools.sim.cli_simulate", "--scenario",
                    "paper-3.2-sine", "--duration", "1", "--rate", "1000", "--discretization",
                    "sampled", "--out", str(out), "--quiet"], check=True, timeout=600)
    return out


def test_controller_rerun_is_bit_exact_with_the_recorded_parameters(run_dir, tmp_path):
    r = controller_replay(run_dir / "run.mcap", None, tmp_path)
    assert r["samples"] == r["compared"] == 1001
    assert r["bit_exact"] and r["max_abs_diff"] == 0.0
    table = np.loadtxt(tmp_path / "controller_replay.csv", delimiter=",", skiprows=1)
    _, data = read_csv(run_dir / "run.csv")
    np.testing.assert_array_equal(table[:, 1:3], data[:, 19:21])
    assert (tmp_path / "controller_replay.png").stat().st_size > 1000


def test_controller_rerun_with_other_parameters_differs(run_dir, tmp_path):
    """Law 3.1 on the measurements of a law-3.2 run: what it would have done."""
    r = controller_replay(run_dir / "run.mcap", str(SCENARIO_DIR / "paper-3.1-sine.yaml"), tmp_path)
    assert not r["bit_exact"] and r["max_abs_diff"] > 1e-6


def test_cli_refuses_missing_file(tmp_path):
    r = subprocess.run([sys.executable, "-m", "flexarm_tools.recording.replay", str(tmp_path / "no.mcap")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no such file" in r.stderr


def test_playback_republishes_the_recorded_bytes(run_dir, ros_env):
    """Every recorded /joint_states message arrives, bytes unchanged, in order, at x5 speed."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from mcap.reader import make_reader
    with open(run_dir / "run.mcap", "rb") as fh:
        recorded = [bytes(m.data) for _, ch, m in make_reader(fh).iter_messages(log_time_order=True)
                    if ch.topic == "/joint_states"]
    rclpy.init()
    node = rclpy.create_node("replay_probe")
    got = []
    node.create_subscription(JointState, "/joint_states", got.append, QoSProfile(
        depth=5000, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    proc = lifetime.popen([sys.executable, "-m", "flexarm_tools.recording.replay", str(run_dir / "run.mcap"),
                             "--rate-factor", "5", "--topics", "/joint_states", "--delay", "60"],
                          env=ros_env, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 120     # up to 60 s of discovery (--delay), then 0.2 s of play
        while time.monotonic() < t_end and (proc.poll() is None or len(got) < len(recorded)):
            rclpy.spin_once(node, timeout_sec=0.05)
            if proc.poll() is not None and len(got) >= len(recorded):
                break
        for _ in range(20):
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        if proc.poll() is None:
            proc.terminate()
        err = proc.communicate(timeout=30)[1]
        node.destroy_node()
        rclpy.shutdown()
    assert proc.returncode == 0, err
    assert len(got) == len(recorded), f"{len(got)} of {len(recorded)} arrived; replay said: {err}"
    assert got == recorded
