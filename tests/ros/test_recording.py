"""Every run has a run.mcap: the recorder's file of a lock-step ROS run, read with rosbags (an
independent reader), holds exactly one message per step on every state, command and desired-state
topic, with the stamps and values of the run, the rosbag2 layout and QoS metadata; it carries the
same messages as the offline simulator's run.mcap for the same parameters."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from flexarm_tools.recording.runfiles import read_csv

from conftest import RT_RATE, rt_samples

pytestmark = pytest.mark.timeout(900)

DATA_TOPICS = ("/joint_states", "/flexarm/elastic_states", "/flexarm/effort_command",
               "/flexarm/desired_state", "/effort_controller/commands")


def _messages(path):
    from rosbags.highlevel import AnyReader
    with AnyReader([Path(path)]) as reader:
        conns = {c.topic: c for c in reader.connections}
        msgs = {}
        for conn, t_log, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((t_log, bytes(raw),
                                                    reader.deserialize(raw, conn.msgtype)))
    return conns, msgs


@pytest.fixture(scope="module")
def runs(tmp_path_factory, repo_root):
    """The same 2 s scenario through the nodes (recorded) and offline."""
    base = tmp_path_factory.mktemp("rec")
    args = ["--scenario", "paper-3.2-sine", "--rate", "1000", "--discretization", "sampled",
            "--duration", "2"]
    r = subprocess.run(["bash", str(repo_root / "scripts" / "run"), *args, "--out",
                        str(base / "ros")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    subprocess.run([sys.executable, "-m", "flexarm_tools.sim.cli_simulate", *args, "--out",
                    str(base / "sim"), "--quiet"], check=True, timeout=600)
    return base / "ros", base / "sim"


def test_one_message_per_step_with_the_run_stamps(runs):
    ros, _ = runs
    conns, msgs = _messages(ros / "run.mcap")
    for topic in DATA_TOPICS:
        assert len(msgs[topic]) == 2001, (topic, len(msgs[topic]))
    for topic in DATA_TOPICS[:4]:
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, _, m in msgs[topic]]
        assert stamps == [k * 10**6 for k in range(2001)], topic
    assert "/rosout" in conns and "/diagnostics" in conns
    _, data = read_csv(ros / "run.csv")
    np.testing.assert_array_equal([m.position for _, _, m in msgs["/joint_states"]], data[:, 1:3])
    np.testing.assert_array_equal([m.effort for _, _, m in msgs["/flexarm/effort_command"]],
                                  data[:, 19:21])


def test_rosbag2_layout_and_qos_metadata(runs):
    from mcap.reader import make_reader
    ros, sim = runs
    with open(ros / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "ros2"
    assert summary.statistics.message_count > 5 * 2001
    assert all(s.encoding == "ros2msg" for s in summary.schemas.values())
    assert all(c.message_encoding == "cdr" for c in summary.channels.values())
    assert summary.chunk_indexes and all(ci.compression in ("zstd", "lz4")
                                         for ci in summary.chunk_indexes)
    js = [s for s in summary.schemas.values() if s.name == "sensor_msgs/msg/JointState"][0]
    text = js.data.decode()
    assert "=" * 80 + "\nMSG: std_msgs/Header" in text
    assert "=" * 80 + "\nMSG: builtin_interfaces/Time" in text
    for ch in summary.channels.values():
        if ch.topic in DATA_TOPICS:
            qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
            assert qos and qos[0]["reliability"] in ("reliable", 1)
            # contract.qos("data"): volatile (a late joiner gets no backlog; rmw's
            # DURABILITY_VOLATILE = 2); DDS discovery does not carry the writer's history, so
            # the recorder's offered profile says "unknown" (3), never keep-all (2)
            assert qos[0]["durability"] in ("volatile", 2), (ch.topic, qos)
            assert qos[0]["history"] in ("keep_last", 1, "unknown", 3), (ch.topic, qos)
    with open(sim / "run.mcap", "rb") as fh:         # the offline file: contract.qos itself
        for ch in make_reader(fh).get_summary().channels.values():
            if ch.topic in DATA_TOPICS:
                qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
                assert [(q["reliability"], q["durability"], q["history"]) for q in qos] == [
                    ("reliable", "volatile", "keep_last")], (ch.topic, qos)
    assert "rosbag2" in meta and "serialized_metadata" in meta["rosbag2"]


def _read_with_mcap_ros2(path) -> int:
    from mcap_ros2.reader import read_ros2_messages
    return sum(1 for m in read_ros2_messages(str(path)) if m.ros_msg is not None)


def test_files_in_log_time_order_and_read_by_both_ros_readers(runs):
    """Issue 12 item 4: the recorder's file (9 topics, where the batches' log times used to go
    back 9,131 times) and the offline one: no log time going back, no overlapping chunks (the
    mcap package's reader and summary chunk indexes), every message decoded by rosbags and by
    mcap-ros2-support."""
    from flexarm_tools.recording.reader import order_problems
    for f in (runs[0] / "run.mcap", runs[1] / "run.mcap"):
        assert order_problems(f) == [], f
        _, msgs = _messages(f)
        assert _read_with_mcap_ros2(f) == sum(len(v) for v in msgs.values()) > 5 * 2001


def test_recording_carries_the_complete_scenario(runs):
    """Issue 10 item 5: scripts/run's recording and scripts/simulate's run.mcap carry the same
    complete scenario (robot, gains, trajectory inline), from which plot and replay work."""
    from flexarm_tools.recording.reader import recorded_scenario
    ros, sim = runs
    a, b = recorded_scenario(ros / "run.mcap"), recorded_scenario(sim / "run.mcap")
    assert a.to_dict() == b.to_dict()
    assert a.controller.law == "3.2" and a.controller.rate_hz == 1000.0 and a.duration == 2.0


def test_same_messages_as_the_offline_run(runs):
    """The simulator's run.mcap carries the topics, types, stamps and values the nodes publish."""
    ros, sim = runs
    c_ros, m_ros = _messages(ros / "run.mcap")
    c_sim, m_sim = _messages(sim / "run.mcap")
    for topic in DATA_TOPICS:
        assert c_ros[topic].msgtype == c_sim[topic].msgtype
        a, b = m_ros[topic], m_sim[topic]
        assert len(a) == len(b) == 2001, topic
        for (_, _, x), (_, _, y) in zip(a, b):
            if hasattr(x, "header"):
                assert (x.header.stamp.sec, x.header.stamp.nanosec) == \
                    (y.header.stamp.sec, y.header.stamp.nanosec)
                assert list(x.name) == list(y.name)
                for f in ("position", "velocity", "effort"):
                    np.testing.assert_array_equal(getattr(x, f), getattr(y, f))
            else:
                np.testing.assert_array_equal(x.data, y.data)


def test_arm_markers_show_the_deformed_arm(runs):
    """/flexarm/arm_markers: every round(1000 / 30) = 33rd state, stamped like it, in both files
    (the same bytes, up to DDS's padding); the link strips start at the hub and at link 1's deformed tip, the rigid
    strip has the link lengths, and the tip offset from the rigid arm is the deflection the
    state's delta gives (phi_ije delta_ij: the report's only values of the mode shapes)."""
    from flexarm_msgs_cfg.robot import load_robot
    ros, sim = runs
    _, m_ros = _messages(ros / "run.mcap")
    _, m_sim = _messages(sim / "run.mcap")
    topic = "/flexarm/arm_markers"
    every = 33
    assert len(m_ros[topic]) == len(range(0, 2001, every)) == len(m_sim[topic])
    for (_, a, _), (_, b, _) in zip(m_ros[topic], m_sim[topic]):
        # (DDS pads a payload to a multiple of 4 bytes with zeros)
        assert a[:len(b)] == b and a[len(b):] == bytes(len(a) - len(b)) and len(a) - len(b) < 4
    states = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: m
              for topic_ in ("/flexarm/elastic_states",) for _, _, m in m_ros[topic_]}
    joints = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: m
              for _, _, m in m_ros["/joint_states"]}
    model = load_robot()
    l1, l2 = model.link1.l, model.link2.l
    for k, (_, _, arr) in zip(range(0, 2001, every), m_ros[topic]):
        link1, link2, joints_m, rigid = arr.markers
        stamp = link1.header.stamp.sec * 10**9 + link1.header.stamp.nanosec
        assert stamp == k * 10**6 and link1.header.frame_id == "world"
        assert [m.id for m in arr.markers] == [0, 1, 2, 3]
        p1 = np.array([[p.x, p.y] for p in link1.points])
        p2 = np.array([[p.x, p.y] for p in link2.points])
        r = np.array([[p.x, p.y] for p in rigid.points])
        np.testing.assert_allclose(p1[0], [0, 0], atol=1e-15)
        np.testing.assert_allclose(p2[0], p1[-1], atol=1e-15)
        assert abs(np.linalg.norm(r[1] - r[0]) - l1) < 1e-12
        assert abs(np.linalg.norm(r[2] - r[1]) - l2) < 1e-12
        th = np.asarray(joints[stamp].position)
        d = np.asarray(states[stamp].position)
        np.testing.assert_allclose(r[1], l1 * np.array([np.cos(th[0]), np.sin(th[0])]),
                                   atol=1e-12)
        # link 1's tip: rigid tip + w_1(l_1) along the link's normal
        w1 = d[0:2] @ np.asarray(model.link1.phi_e)
        normal = np.array([-np.sin(th[0]), np.cos(th[0])])
        np.testing.assert_allclose(p1[-1], r[1] + w1 * normal, atol=1e-12)


def test_scripts_run_with_the_recorder_killed(repo_root, tmp_path, ros_domain_id):
    """kill -9 of the recorder during scripts/run: the run goes on, the launcher rewrites the
    cut run.mcap into a complete one (every finished chunk), derives the rows it holds and
    reports the run as incomplete instead of passing it off as whole."""
    import json
    import os
    import signal
    import time
    out = tmp_path / "cut"
    p = subprocess.Popen(["bash", str(repo_root / "scripts" / "run"), "--scenario",
                          "paper-3.2-sine", "--rate", "1000", "--discretization", "sampled",
                          "--duration", "8", "--domain-id", str(ros_domain_id), "--out",
                          str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while not ((out / "plant.log").exists()
                   and "starting" in (out / "plant.log").read_text(errors="replace")):
            assert p.poll() is None and time.monotonic() < deadline, p.stdout.read()
            time.sleep(0.2)
        # until the finished chunks hold > 1000 states (a copy recovered while the recorder
        # writes: on a loaded machine 3 s of lock-step gave only 571 of them)
        from flexarm_tools.recording.mcap_io import recover
        import shutil
        while True:
            assert p.poll() is None and time.monotonic() < deadline, p.stdout.read()
            snap, fixed = tmp_path / "snap.mcap", tmp_path / "snap_fixed.mcap"
            shutil.copyfile(out / "run.mcap", snap)
            recover(snap, fixed)
            _, got = _messages(fixed)
            if len(got.get("/joint_states", ())) > 1000:
                break
            time.sleep(0.5)
        pids = subprocess.run(["pgrep", "-f", f"recorder_node -o {out}/run.mcap"],
                              capture_output=True, text=True).stdout.split()
        assert len(pids) == 1, pids
        os.kill(int(pids[0]), signal.SIGKILL)
        text = p.communicate(timeout=300)[0]
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1, text                       # incomplete rows: an error, said
    info = json.loads((out / "run_info.json").read_text())
    assert info["exit_codes"] == {"plant": 0, "controller": 0, "recorder": -9}, info
    assert info["mcap"]["recovered"] and "rows" in info["error"], info
    conns, msgs = _messages(out / "run.mcap")            # complete again: rosbags reads it
    from flexarm_tools.recording.reader import order_problems
    assert order_problems(out / "run.mcap") == []
    assert _read_with_mcap_ros2(out / "run.mcap") == sum(len(v) for v in msgs.values())
    n = len(msgs["/joint_states"])
    assert 1000 < n < 8001
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
              for _, _, m in msgs["/joint_states"]]
    assert stamps == [k * 10**6 for k in range(n)]        # a prefix, nothing missing inside it
    _, data = read_csv(out / "run.csv")
    assert 1000 < len(data) <= n


def test_realtime_run_csv_keeps_every_state_sample_and_marks_commands(repo_root, tmp_path,
                                                                       ros_domain_id):
    """Issue 12 item 9: a real-time run.csv has a row for every state sample the recording
    holds (none dropped), and command_fresh = 1 exactly where the recording has the
    effort_command answering it."""
    out = tmp_path / "rt"
    r = subprocess.run(_realtime_run(repo_root, out, ros_domain_id, 2),
                       capture_output=True, text=True, timeout=600)
    assert (out / "run.csv").is_file(), r.stderr
    _rows_match_recording(out)


def _realtime_run(repo_root, out, domain, duration) -> list:
    return ["bash", str(repo_root / "scripts" / "run"), "--scenario", "paper-3.1-constant",
            "--mode", "realtime", "--rate", repr(RT_RATE), "--discretization", "sampled",
            "--duration", str(duration), "--out", str(out), "--domain-id", str(domain)]


def _rows_match_recording(out) -> np.ndarray:
    """run.csv against run.mcap: a row per recorded state sample, command_fresh = 1 exactly
    where the effort command answering it was recorded; returns run.csv's command_fresh."""
    from flexarm_tools.recording.reader import pair_by_stamp, records
    header, data = read_csv(out / "run.csv")
    assert header[-1] == "command_fresh" and set(np.unique(data[:, -1])) <= {0.0, 1.0}
    smp = pair_by_stamp(records(out / "run.mcap"))
    states = smp.where("joint_states", "elastic_states")
    answered = smp.where("desired_state", "effort_command")
    assert len(data) == states.sum() > rt_samples(1.0)
    assert int(data[:, -1].sum()) == int((states & answered).sum())
    np.testing.assert_array_equal(data[:, 1:3], smp.values["joint_states"]["position"][states])
    return data[:, -1]


def test_realtime_run_csv_marks_the_samples_a_paused_controller_did_not_answer(
        repo_root, tmp_path, ros_domain_id):
    """Issue 12 item 9 where it matters: the controller stopped (SIGSTOP) for 1 s of a
    real-time run. The plant goes on sampling; run.csv keeps those samples, marked
    command_fresh = 0, and matches the recording row for row as above."""
    import json
    import os
    import signal
    import time
    out = tmp_path / "rt"
    p = subprocess.Popen(_realtime_run(repo_root, out, ros_domain_id, 4),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while "starting" not in _text(out / "plant.log"):
            assert p.poll() is None and time.monotonic() < deadline, p.communicate()[0]
            time.sleep(0.05)
        time.sleep(1.0)                         # the loop runs: answered samples first
        ctrl = json.loads((out / "pids.json").read_text())["controller"]
        os.kill(ctrl, signal.SIGSTOP)
        try:
            time.sleep(1.0)
        finally:                # a stopped node would ignore its death signal for ever
            os.kill(ctrl, signal.SIGCONT)
        p.communicate(timeout=600)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    fresh = _rows_match_recording(out)
    # 1 s at 250 Hz is 250 samples. On SIGCONT the controller answers some of the states still
    # queued for it (late, but answered: command_fresh 1, scattered through the pause), and a
    # loaded machine leaves single samples unanswered elsewhere: 247-248 zeros in three runs
    zeros = int((fresh == 0).sum())
    assert zeros >= 0.4 * RT_RATE, f"{zeros} samples without a command"
    assert fresh.sum() >= RT_RATE, f"{fresh.sum():g} answered samples in 4 s"
    assert fresh[-int(RT_RATE // 2):].sum() > 0, "no answered sample after the pause"


def _text(path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""
