"""flexarm_tools.recording.mcap_io and flexarm_tools.recording.recorder_node: rosbag2-compatible MCAP files.

Files are checked with two independent readers: ``rosbags`` (AnyReader, types registered from
the embedded definitions; its CDR deserializer rejects records of the wrong size) and mcap's
own reader (layout: profile, encodings, summary, statistics, chunk compression, metadata).

Runs with only PYTHONPATH=<repo>/flexarm_tools (plus the venv); uses the project's
``ros_domain_id`` fixture when the conftest provides it, else ROS_DOMAIN_ID of the environment.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import Point  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap.records import Chunk, Message  # noqa: E402
from mcap.stream_reader import StreamReader, breakup_chunk  # noqa: E402
from rclpy.qos import (QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile,  # noqa: E402
                       QoSReliabilityPolicy)
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.interfaces import QosDurability, QosHistory, QosReliability  # noqa: E402
from rosbags.rosbag2.metadata import parse_qos  # noqa: E402
from rosbags.typesys import get_types_from_msg  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from flexarm_tools.ops import lifetime  # noqa: E402  (children die with the test process)
from flexarm_tools.recording import mcap_io  # noqa: E402
from flexarm_tools.recording.mcap_io import (BagWriter, message_definition, qos_yaml,  # noqa: E402
                                   recover, serialize, type_hash)

TOOLS_SRC = Path(mcap_io.__file__).resolve().parents[2]
SEPARATOR = "=" * 80


# ------------------------------------------------------------------------------ helpers
def joint_state(i: int, n: int = 2, with_rates: bool = True) -> JointState:
    m = JointState()
    m.header.stamp.sec = 100 + i // 1000
    m.header.stamp.nanosec = (i % 1000) * 1_000_000 + 7
    m.header.frame_id = "base"
    m.name = [f"joint{j + 1}" for j in range(n)]
    m.position = [0.5 * i + j for j in range(n)]
    if with_rates:
        m.velocity = [-0.25 * i] * n
        m.effort = [1.5 + j for j in range(n)]
    return m


def float_array(i: int) -> Float64MultiArray:
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label="tau", size=2, stride=2)]
    m.data = [float(i), -float(i)]
    return m


def clock(i: int) -> Clock:
    m = Clock()
    m.clock.sec = 5 + i
    m.clock.nanosec = 123
    return m


def diagnostics(i: int) -> DiagnosticArray:
    m = DiagnosticArray()
    m.header.stamp.sec = 7 + i
    m.status = [DiagnosticStatus(level=DiagnosticStatus.WARN, name=f"flexarm_plant{k}",
                                 message="ok" * k, hardware_id="sim",
                                 values=[KeyValue(key="step", value=str(i))])
                for k in range(2)]
    return m


def markers(i: int) -> MarkerArray:
    m = MarkerArray()
    for k in range(2):
        mk = Marker()
        mk.header.frame_id = "world"
        mk.ns = "arm"
        mk.id = k
        mk.type = Marker.LINE_STRIP
        mk.scale.x = 0.01
        mk.color.a = 1.0
        mk.points = [Point(x=float(j), y=float(i)) for j in range(k + 2)]
        mk.text = "link" * k
        m.markers.append(mk)
    return m


SAMPLES = {   # topic: (type, message factory)
    "/joint_states": ("sensor_msgs/msg/JointState", joint_state),
    "/effort_controller/commands": ("std_msgs/msg/Float64MultiArray", float_array),
    "/clock": ("rosgraph_msgs/msg/Clock", clock),
    "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", diagnostics),
    "/flexarm/arm_markers": ("visualization_msgs/msg/MarkerArray", markers),
}


def mcap_messages(path: Path) -> list:
    with open(path, "rb") as f:
        return [(channel.topic, message) for _, channel, message in make_reader(f).iter_messages()]


def rosbags_read(path: Path) -> tuple[dict, dict]:
    """({topic: connection}, {topic: [(log_time, message)]}) read with rosbags."""
    with AnyReader([path]) as reader:
        connections = {c.topic: c for c in reader.connections}
        messages: dict = {}
        for connection, timestamp, raw in reader.messages():
            messages.setdefault(connection.topic, []).append(
                (timestamp, reader.deserialize(raw, connection.msgtype)))
    return connections, messages


@pytest.fixture
def domain_id(request) -> int:
    """This test's ROS domain: the conftest's ``ros_domain_id`` if present, else the env's."""
    try:
        return request.getfixturevalue("ros_domain_id")
    except pytest.FixtureLookupError:
        return int(os.environ.get("ROS_DOMAIN_ID", "91"))


@pytest.fixture
def sub_env(domain_id) -> dict:
    """Environment of recorder/publisher subprocesses: sources of flexarm_tools first."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(TOOLS_SRC)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


# ------------------------------------------------------------------------------ definitions
def test_message_definition_has_every_dependency_once():
    text = message_definition("sensor_msgs/msg/JointState")
    assert text.startswith((Path(mcap_io._share_directory("sensor_msgs"))
                            / "msg" / "JointState.msg").read_text())
    assert f"\n{SEPARATOR}\nMSG: std_msgs/Header\n" in text
    assert f"\n{SEPARATOR}\nMSG: builtin_interfaces/Time\n" in text
    assert text.count("MSG: builtin_interfaces/Time") == 1

    text = message_definition("visualization_msgs/msg/MarkerArray")
    deps = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert len(deps) == len(set(deps))
    assert {"visualization_msgs/Marker", "std_msgs/Header", "builtin_interfaces/Time",
            "builtin_interfaces/Duration", "geometry_msgs/Pose", "geometry_msgs/Point",
            "std_msgs/ColorRGBA", "sensor_msgs/CompressedImage",
            "visualization_msgs/UVCoordinate", "visualization_msgs/MeshFile"} <= set(deps)
    types = get_types_from_msg(text, "visualization_msgs/msg/MarkerArray")
    assert "visualization_msgs/msg/Marker" in types


def test_message_definition_errors():
    with pytest.raises(LookupError):
        message_definition("no_such_pkg_xyz/msg/Thing")
    with pytest.raises(ValueError):
        message_definition("JointState")


def test_type_hash_from_installed_json():
    assert type_hash("sensor_msgs/msg/JointState").startswith("RIHS01_")
    assert type_hash("no_such_pkg_xyz/msg/Thing") == ""


def test_qos_yaml_is_rosbag2_v9():
    default = yaml.safe_load(qos_yaml())
    assert list(default[0]) == ["history", "depth", "reliability", "durability", "deadline",
                                "lifespan", "liveliness", "liveliness_lease_duration",
                                "avoid_ros_namespace_conventions"]
    assert default[0]["history"] == "keep_last" and default[0]["depth"] == 10
    assert default[0]["reliability"] == "reliable" and default[0]["durability"] == "volatile"
    assert default[0]["deadline"] == {"sec": 0, "nsec": 0}

    from rclpy.duration import Duration
    profile = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=QoSReliabilityPolicy.BEST_EFFORT,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL,
                         lifespan=Duration(seconds=10, nanoseconds=5))
    (qos,) = parse_qos(qos_yaml(profile))
    assert qos.history == QosHistory.KEEP_LAST and qos.depth == 1000
    assert qos.reliability == QosReliability.BEST_EFFORT
    assert qos.durability == QosDurability.TRANSIENT_LOCAL
    assert (qos.lifespan.sec, qos.lifespan.nsec) == (10, 5)
    assert len(parse_qos(qos_yaml([profile, profile]))) == 2


# ------------------------------------------------------------------------------ exact CDR
EXACT_CASES = [
    joint_state(3), joint_state(4, n=2, with_rates=False), joint_state(0, n=0),
    float_array(1), Float64MultiArray(), clock(2), diagnostics(3), DiagnosticArray(),
    markers(4), MarkerArray(),
]


@pytest.mark.parametrize("msg", EXACT_CASES, ids=lambda m: type(m).__name__)
def test_serialize_is_exact_cdr(msg):
    """rosbags checks the CDR size; rclpy gets the same message back."""
    from rosbags.typesys import Stores, get_typestore
    data = serialize(msg)
    assert len(data) <= len(serialize_message(msg))
    assert deserialize_message(data, type(msg)) == msg
    module = type(msg).__module__.split(".")[0]
    typestore = get_typestore(Stores.ROS2_JAZZY)
    typestore.deserialize_cdr(data, f"{module}/msg/{type(msg).__name__}")


def test_serialize_equals_the_projects_own_encoder():
    """rosbags' bytes = flexarm_msgs_cfg.cdr's independent encoder (zero padding, exact end)."""
    from std_msgs.msg import Empty
    from flexarm_msgs_cfg import cdr
    for i in range(4):
        msg = joint_state(i, n=i % 3, with_rates=i % 2 == 0)
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        assert serialize(msg) == cdr.encode_joint_state(
            stamp, list(msg.name), msg.position, msg.velocity, msg.effort, frame_id="base")
    assert serialize(clock(3)) == cdr.encode_clock(8 * 10**9 + 123)
    assert serialize(Empty()) == b"\x00\x01\x00\x00\x00"


def test_serialize_message_is_not_exact():
    """What serialize avoids: over-long output for empty float64[]."""
    msg = joint_state(4, n=2, with_rates=False)
    assert len(serialize_message(msg)) > len(serialize(msg))


def test_serialize_equals_raw_subscription(domain_id):
    """Byte equality with what a raw subscriber receives (fresh publishers: each sample gets
    a fresh, zeroed DDS payload, so the padding bytes are defined too)."""
    from rclpy.context import Context
    cases = [(JointState, [joint_state(i, n=i % 3, with_rates=i % 2 == 0) for i in range(5)]),
             (Float64MultiArray, [float_array(1), Float64MultiArray()]),
             (Clock, [clock(1), clock(2)]),
             (DiagnosticArray, [diagnostics(1), diagnostics(2), DiagnosticArray()]),
             (MarkerArray, [markers(1), markers(2), MarkerArray()])]
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        node = rclpy.create_node("serialize_test", context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        received: dict = {}
        publishers = {}
        for msg_type, msgs in cases:
            topic = f"/serialize_{msg_type.__name__}"
            publishers[msg_type] = node.create_publisher(msg_type, topic, len(msgs) + 10)
            node.create_subscription(
                msg_type, topic, lambda data, t=msg_type: received.setdefault(t, []).append(data),
                len(msgs) + 10, raw=True)
        deadline = time.monotonic() + 10
        while (any(p.get_subscription_count() == 0 for p in publishers.values())
               and time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.05)
        for msg_type, msgs in cases:
            for msg in msgs:
                publishers[msg_type].publish(msg)
        deadline = time.monotonic() + 10
        while (sum(map(len, received.values())) < sum(len(m) for _, m in cases)
               and time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.05)
        for msg_type, msgs in cases:
            raw = received.get(msg_type, [])
            assert len(raw) == len(msgs), msg_type
            for msg, data in zip(msgs, raw):
                assert serialize(msg) == bytes(data), (msg_type.__name__, msg)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


# ------------------------------------------------------------------------------ BagWriter
def write_sample_bag(path: Path, count: int = 20, **kwargs) -> dict:
    """Write `count` messages of each SAMPLES topic; return {topic: [(log, pub, msg)]}."""
    written: dict = {}
    with BagWriter(path, **kwargs) as writer:
        for topic, (type_name, _) in SAMPLES.items():
            writer.add_topic(topic, type_name)
        for i in range(count):
            for k, (topic, (_, make)) in enumerate(SAMPLES.items()):
                msg = make(i)
                log_time = 1_700_000_000_000_000_000 + i * 1_000_000 + k
                publish_time = 1_000_000_000 + i
                writer.write(topic, serialize(msg), log_time, publish_time)
                written.setdefault(topic, []).append((log_time, publish_time, msg))
    return written


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_bag_writer_read_by_rosbags(tmp_path, compression):
    path = tmp_path / "run.mcap"
    written = write_sample_bag(path, compression=compression)
    connections, messages = rosbags_read(path)
    assert set(connections) == set(SAMPLES)
    for topic, (type_name, _) in SAMPLES.items():
        connection = connections[topic]
        assert connection.msgtype == type_name
        assert connection.msgcount == len(written[topic])
        assert connection.ext.serialization_format == "cdr"
        (qos,) = connection.ext.offered_qos_profiles
        assert qos.reliability == QosReliability.RELIABLE
        assert qos.durability == QosDurability.VOLATILE
        assert [t for t, _ in messages[topic]] == [t for t, _, _ in written[topic]]
    for (_, msg), (_, _, sent) in zip(messages["/joint_states"], written["/joint_states"]):
        assert list(msg.name) == list(sent.name)
        assert list(msg.position) == list(sent.position)
        assert list(msg.velocity) == list(sent.velocity)
        assert list(msg.effort) == list(sent.effort)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (
            sent.header.stamp.sec, sent.header.stamp.nanosec)
    assert [list(m.data) for _, m in messages["/effort_controller/commands"]] == [
        list(s.data) for _, _, s in written["/effort_controller/commands"]]
    assert [m.clock.sec for _, m in messages["/clock"]] == [
        s.clock.sec for _, _, s in written["/clock"]]
    assert [m.status[1].message for _, m in messages["/diagnostics"]] == ["ok"] * 20
    assert [len(m.markers[1].points) for _, m in messages["/flexarm/arm_markers"]] == [3] * 20


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_bag_writer_mcap_layout(tmp_path, compression):
    path = tmp_path / "run.mcap"
    written = write_sample_bag(path, compression=compression, chunk_size=2000)
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        stats = summary.statistics
        assert stats.message_count == 5 * 20
        assert stats.channel_count == 5 and stats.schema_count == 5
        assert len(summary.chunk_indexes) > 1
        assert {ci.compression for ci in summary.chunk_indexes} == {compression}
        assert all(ci.message_index_length > 0 for ci in summary.chunk_indexes)
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
            assert schema.data.decode() == message_definition(schema.name)
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            assert summary.schemas[channel.schema_id].name == SAMPLES[channel.topic][0]
            assert yaml.safe_load(channel.metadata["offered_qos_profiles"])[0]["depth"] == 10
            assert channel.metadata["topic_type_hash"].startswith("RIHS01_")
            assert stats.channel_message_counts[channel.id] == 20
        (metadata,) = list(reader.iter_metadata())
    assert metadata.name == "rosbag2"
    assert metadata.metadata["ROS_DISTRO"] == "jazzy"
    info = yaml.safe_load(metadata.metadata["serialized_metadata"])
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == 100 and info["ros_distro"] == "jazzy"
    assert info["relative_file_paths"] == ["run.mcap"]
    assert info["starting_time"]["nanoseconds_since_epoch"] == stats.message_start_time
    assert info["duration"]["nanoseconds"] == stats.message_end_time - stats.message_start_time
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert topics["/joint_states"]["message_count"] == 20
    assert topics["/joint_states"]["topic_metadata"]["offered_qos_profiles"][0]["history"] \
        == "keep_last"
    stored = sorted((t, m.log_time, m.publish_time, m.data) for t, m in mcap_messages(path))
    assert stored == sorted((t, log, pub, serialize(msg))
                            for t, rows in written.items() for log, pub, msg in rows)


def test_bag_writer_stores_bytes_unchanged(tmp_path):
    path = tmp_path / "raw.mcap"
    payloads = [serialize(joint_state(i)) for i in range(5)]
    with BagWriter(path) as writer:
        writer.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        for i, data in enumerate(payloads):
            writer.write("/joint_states", data, 10 + i, 5 + i)
    assert [m.data for _, m in mcap_messages(path)] == payloads


def test_bag_writer_flushes_by_age_and_size(tmp_path):
    """What a kill -9 would leave (a copy of the open file, recovered) follows both bounds."""
    path = tmp_path / "bounded.mcap"

    def recoverable() -> int:
        copy = tmp_path / "copy.mcap"
        shutil.copy(path, copy)
        return recover(copy, tmp_path / "recovered.mcap")

    data = serialize(joint_state(1))
    writer = BagWriter(path, chunk_size=10_000, chunk_interval=0.2)
    writer.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    writer.write("/joint_states", data, 1, 1)
    assert writer.flush_if_due() is False
    assert recoverable() == 0
    time.sleep(0.25)
    assert writer.flush_if_due() is True          # age bound, without further messages
    assert recoverable() == 1
    per_chunk = 10_000 // (len(data) + 31) + 1      # message records of one full chunk
    for i in range(per_chunk):                      # size bound
        writer.write("/joint_states", data, 2 + i, 2 + i)
    assert recoverable() == 1 + per_chunk
    writer.close()
    writer.close()                                  # idempotent
    assert len(mcap_messages(path)) == 1 + per_chunk


# ------------------------------------------------------------------------------ recover
def test_recover_truncated_file_at_any_point(tmp_path):
    """Cut anywhere, recover() keeps exactly the messages of the chunks that are complete."""
    path = tmp_path / "full.mcap"
    write_sample_bag(path, count=40, chunk_size=1500)
    full = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk_ends = sorted(ci.chunk_start_offset + ci.chunk_length for ci in summary.chunk_indexes)
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    per_chunk = [sum(isinstance(r, Message) for r in breakup_chunk(c)) for c in chunks]
    assert len(per_chunk) == len(chunk_ends) > 3 and sum(per_chunk) == 5 * 40
    cut_points = sorted({0, 5, 8, 40, len(full) // 3, len(full) // 2, len(full) - 9,
                         len(full)} | {e - 1 for e in chunk_ends} | set(chunk_ends))
    for cut in cut_points:
        src = tmp_path / f"cut_{cut}.mcap"
        dst = tmp_path / f"fixed_{cut}.mcap"
        src.write_bytes(full[:cut])
        expected = sum(n for n, end in zip(per_chunk, chunk_ends) if end <= cut)
        assert recover(src, dst) == expected, cut
        connections, messages = rosbags_read(dst)
        assert sum(len(v) for v in messages.values()) == expected
        for topic, connection in connections.items():
            assert connection.msgtype == SAMPLES[topic][0]
            assert connection.ext.offered_qos_profiles
        with open(dst, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary().statistics.message_count == expected
            (metadata,) = list(reader.iter_metadata())
        info = yaml.safe_load(metadata.metadata["serialized_metadata"])
        assert info["message_count"] == expected


def test_recover_refuses_in_place(tmp_path):
    path = tmp_path / "x.mcap"
    write_sample_bag(path, count=1)
    with pytest.raises(ValueError):
        recover(path, path)


# ------------------------------------------------------------------------------ recorder
def test_recorder_publish_time_from_cdr():
    """The stamp is read from the raw CDR of stamped types only; 0 (lock-step t_0) is kept."""
    import struct
    from rcl_interfaces.msg import Log
    from flexarm_tools.recording.recorded_topics import has_leading_stamp, message_class, stamp_ns
    assert message_class("sensor_msgs/msg/JointState") is JointState
    assert all(has_leading_stamp(t) for t in (JointState, DiagnosticArray, Clock, Log))
    assert not any(has_leading_stamp(t) for t in (Float64MultiArray, MarkerArray))
    fallback = 123
    assert stamp_ns(serialize(joint_state(1)), fallback) == 100 * 10**9 + 1_000_007
    assert stamp_ns(serialize(clock(2)), fallback) == 7 * 10**9 + 123
    assert stamp_ns(serialize(JointState()), fallback) == 0
    negative = JointState()
    negative.header.stamp.sec = -5
    assert stamp_ns(serialize(negative), fallback) == fallback
    big_endian = b"\x00\x00\x00\x00" + struct.pack(">iI", 3, 4)
    assert stamp_ns(big_endian, fallback) == 3 * 10**9 + 4


PUBLISHER = r"""
import sys, time
import rclpy
from rclpy.qos import QoSProfile, DurabilityPolicy
from sensor_msgs.msg import JointState

count, rate, stamp_mode = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
wait_for_reader, linger = sys.argv[4] == "wait", float(sys.argv[5])
rclpy.init()
node = rclpy.create_node("test_js_publisher")
pub = node.create_publisher(JointState, "/joint_states",
                            QoSProfile(depth=1000, durability=DurabilityPolicy.TRANSIENT_LOCAL))
deadline = time.monotonic() + 20
while wait_for_reader and pub.get_subscription_count() == 0 and time.monotonic() < deadline:
    time.sleep(0.02)
time.sleep(0.2)
start = time.monotonic()
for i in range(count):
    m = JointState()
    if stamp_mode == "wall":
        now = time.time_ns()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(now, 1_000_000_000)
    else:
        m.header.stamp.sec, m.header.stamp.nanosec = 100 + i // 1000, (i % 1000) * 1_000_000
    m.name = ["joint1", "joint2"]
    m.position = [float(i), -float(i)]
    m.velocity = [0.5, 0.25]
    m.effort = [1.0, 2.0]
    pub.publish(m)
    if rate > 0:
        delay = start + (i + 1) / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
print("published", count, flush=True)
time.sleep(linger)
pub.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
node.destroy_node()
rclpy.shutdown()
"""


def start_recorder(path: Path, env: dict, *extra: str) -> subprocess.Popen:
    """Recorder of /joint_states and /clock; its stderr (the ROS log) goes to <path>.log."""
    with open(path.with_suffix(".log"), "w") as log:
        return lifetime.popen(
            [sys.executable, "-m", "flexarm_tools.recording.recorder_node", "--topics",
             "/joint_states:sensor_msgs/msg/JointState", "/clock:rosgraph_msgs/msg/Clock",
             *extra], env=env, stdout=subprocess.PIPE, stderr=log, text=True)


def wait_until_recording(path: Path, topic: str, timeout: float = 30.0) -> None:
    """Wait for the recorder's "recording <topic>" log line (DDS discovery may take s)."""
    deadline = time.monotonic() + timeout
    while f"recording {topic} " not in path.with_suffix(".log").read_text():
        assert time.monotonic() < deadline, f"recorder did not subscribe {topic}"
        time.sleep(0.05)


def run_publisher(env: dict, count: int, rate: float, stamp_mode: str = "index",
                  wait: bool = True, wait_for_reader: bool = True, linger: float = 0.0):
    """Publish `count` JointStates (transient-local) at `rate` Hz (0: at once), optionally
    after a reader matched; keep the publisher `linger` s; wait for the end if `wait`."""
    proc = lifetime.popen(
        [sys.executable, "-c", PUBLISHER, str(count), str(rate), stamp_mode,
         "wait" if wait_for_reader else "nowait", str(linger)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if wait:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        assert f"published {count}" in out
    return proc


def stop(proc: subprocess.Popen, sig: int, path: Path) -> tuple[str, str]:
    """Send `sig` to the recorder of `path`; return its stdout and log."""
    proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return out, path.with_suffix(".log").read_text()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_recorder_signal_leaves_complete_file(tmp_path, sub_env, sig):
    path = tmp_path / "run.mcap"
    count = 3000
    recorder = start_recorder(path, sub_env, "--ros-args", "-p", f"output:={path}")
    try:
        run_publisher(sub_env, count, rate=3000)
    finally:
        out, err = stop(recorder, sig, path)
    assert recorder.returncode == 0, err
    assert "Traceback" not in err
    assert f"/joint_states: {count}" in out
    assert "/clock: 0" in out
    connections, messages = rosbags_read(path)
    assert connections["/joint_states"].msgtype == "sensor_msgs/msg/JointState"
    (qos,) = connections["/joint_states"].ext.offered_qos_profiles
    assert qos.durability == QosDurability.TRANSIENT_LOCAL
    rows = messages["/joint_states"]
    assert [m.position[0] for _, m in rows] == [float(i) for i in range(count)]
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == count
        assert [m.name for m in reader.iter_metadata()] == ["rosbag2"]
    times = [(m.log_time, m.publish_time) for _, m in mcap_messages(path)]
    assert [pub for _, pub in times] == [
        (100 + i // 1000) * 1_000_000_000 + (i % 1000) * 1_000_000 for i in range(count)]
    assert all(abs(log - time.time_ns()) < 600e9 for log, _ in times)


def test_recorder_stalled_counts_every_message_it_lost(tmp_path, sub_env):
    """A recorder stopped (SIGSTOP) while 5000 messages go by a writer that keeps 1000 cannot
    get them all; what it misses it reports (DDS sample lost): recorded + lost = published,
    in the log, the summary and the file's metadata, and what it has is in order."""
    from flexarm_msgs_cfg.dds_env import DDS_PROFILE, PROFILES_ENV, SOCKET_BUFFER_BYTES
    from flexarm_tools.ops.soak import reported_lost
    path = tmp_path / "stalled.mcap"
    count = 5000
    # the recorder with the nodes' profile but 64 KiB socket buffers: the nodes' 8 MiB hold all
    # 5000 datagrams of the stall, and what is tested here is the accounting of a loss
    small = tmp_path / "small_buffers.xml"
    small.write_text(Path(DDS_PROFILE).read_text().replace(str(SOCKET_BUFFER_BYTES), "65536"))
    recorder = start_recorder(path, {**sub_env, PROFILES_ENV: str(small)}, "-o", str(path))
    try:
        # it publishes 0.2 s after the recorder's reader matched, for 2.5 s
        publisher = run_publisher(sub_env, count, rate=2000, wait=False)
        wait_until_recording(path, "/joint_states")
        time.sleep(0.5)
        recorder.send_signal(signal.SIGSTOP)
        try:
            assert publisher.stdout.readline().startswith(f"published {count}")
        finally:
            recorder.send_signal(signal.SIGCONT)
        publisher.communicate(timeout=60)
        time.sleep(1.0)          # the repairs of what is still in the writer's history
    finally:
        recorder.send_signal(signal.SIGCONT)
        out, log = stop(recorder, signal.SIGINT, path)
    assert recorder.returncode == 0, log
    _, messages = rosbags_read(path)
    got = [int(m.position[0]) for _, m in messages["/joint_states"]]
    lost = reported_lost(path)["/joint_states"]
    assert lost > 0 and len(got) + lost == count, (len(got), lost)
    assert got == sorted(set(got)) and set(got) <= set(range(count))
    assert f"/joint_states: {len(got)} ({lost} lost)" in out
    assert "messages lost in the middleware" in log
    assert reported_lost(path)["/clock"] == 0


def test_recorder_started_late_gets_transient_local_history(tmp_path, sub_env):
    """A recorder started after the publisher still gets its (transient-local) samples."""
    path = tmp_path / "late.mcap"
    publisher = run_publisher(sub_env, 500, rate=0, wait=False, wait_for_reader=False,
                              linger=60.0)
    try:
        assert publisher.stdout.readline().startswith("published 500")
        recorder = start_recorder(path, sub_env, "-o", str(path))
        wait_until_recording(path, "/joint_states")
        time.sleep(1.0)
        out, err = stop(recorder, signal.SIGTERM, path)
    finally:
        publisher.kill()
        publisher.wait(timeout=10)
    assert recorder.returncode == 0, err
    assert "/joint_states: 500" in out
    _, messages = rosbags_read(path)
    assert [m.position[0] for _, m in messages["/joint_states"]] == [float(i) for i in range(500)]


def test_recorder_on_a_full_disk_says_one_line_and_exits_2(tmp_path, sub_env):
    """A recording onto a full disk (/dev/full: every write ENOSPC) stops at its first chunk
    with one line naming the file and the error, exit code 2, no traceback."""
    log = tmp_path / "full.log"
    recorder = start_recorder(tmp_path / "full.mcap", sub_env, "-o", "/dev/full",
                              "--chunk-interval", "0.2")
    try:
        run_publisher(sub_env, 500, rate=1000)
        recorder.communicate(timeout=60)
    finally:
        if recorder.poll() is None:
            recorder.kill()
    text = log.read_text()
    ours = [ln for ln in text.splitlines() if ln.startswith("flexarm_recorder:")]
    assert recorder.returncode == 2, text
    assert "Traceback" not in text and len(ours) == 1, text
    assert ours[0].startswith("flexarm_recorder: cannot write /dev/full (No space left on "
                              "device): recording stopped"), ours


def test_recorder_bad_topic_parameter_is_one_line_exit_2(tmp_path, sub_env):
    recorder = start_recorder(tmp_path / "bad.mcap", sub_env, "-o", str(tmp_path / "bad.mcap"),
                              "--ros-args", "-p", "topics:=['joint_states']")
    recorder.communicate(timeout=60)
    text = (tmp_path / "bad.log").read_text()
    assert recorder.returncode == 2 and text == (
        "flexarm_recorder: topics: topic 'joint_states' is not of the form "
        "name:pkg/msg/Type\n"), text


def test_recorder_kill9_then_recover(tmp_path, sub_env):
    """kill -9 during a steady stream: everything received more than 1.1 chunk intervals
    before the kill survives (recover), and the recovered file is complete."""
    path = tmp_path / "killed.mcap"
    interval = 0.5
    recorder = start_recorder(path, sub_env, "-o", str(path), "--chunk-interval", str(interval))
    publisher = run_publisher(sub_env, 20000, rate=1000, stamp_mode="wall", wait=False)
    try:
        wait_until_recording(path, "/joint_states")
        time.sleep(3.0)
        killed_at = time.time_ns()
        recorder.kill()
        recorder.wait(timeout=10)
    finally:
        publisher.kill()
        publisher.wait(timeout=10)
        if recorder.poll() is None:
            recorder.kill()
    fixed = tmp_path / "fixed.mcap"
    count = recover(path, fixed)
    assert count > 1000
    from flexarm_tools.recording.reader import order_problems
    assert order_problems(fixed) == []
    _, messages = rosbags_read(fixed)
    rows = messages["/joint_states"]
    assert len(rows) == count
    positions = [m.position[0] for _, m in rows]
    assert positions == [float(i) for i in range(int(positions[0]), int(positions[0]) + count)]
    last_log = rows[-1][0]
    margin_ns = 0.3e9   # scheduling slack on a loaded test machine
    assert killed_at - last_log <= 1.1 * interval * 1e9 + margin_ns


def test_recorder_kill9_after_idle_loses_nothing(tmp_path, sub_env):
    """With no further messages, the open chunk is still written within 1.1 intervals."""
    path = tmp_path / "idle.mcap"
    recorder = start_recorder(path, sub_env, "-o", str(path), "--chunk-interval", "0.3")
    try:
        run_publisher(sub_env, 500, rate=0)
        time.sleep(1.0)
    finally:
        recorder.kill()
        recorder.wait(timeout=10)
    copy = tmp_path / "copy.mcap"
    shutil.copy(path, copy)
    assert recover(copy, tmp_path / "fixed.mcap") == 500
