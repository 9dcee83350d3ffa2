"""/flexarm/arm_markers serialized without rclpy objects (`markers.MarkerArrayCodec`): the bytes
are exactly what an independent serializer (rosbags, its Jazzy typestore) gives for the
MarkerArray of the module docstring, for several states, scales, frames and stamps, with one
codec reused (nothing of an earlier message stays in a later one); they read back to the arm's
points (`ArmShape`, arm_shape with its set-up cached, gives arm_shape's bits); and they equal what the offline simulator recorded before (rclpy's `marker_array`
through mcap_io.serialize), so run.mcap files keep their bytes."""
from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from flexarm_msgs_cfg import markers
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_msgs_cfg.shape import ArmShape, arm_shape

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types
STATES = [np.zeros(6),
          np.array([-np.pi / 2, 0.3, 1e-3, -2e-4, 3e-4, -1e-5]),
          np.array([2.1, -1.7, -4e-3, 5e-4, -2e-3, 7e-4]),
          np.array([-0.0, 1e-12, 0.02, -0.01, 0.015, 0.003])]
STAMPS = [0, 1, 999_999_999, 1_000_000_000, 1_734_400_123_456_789, 2 ** 31 * 10 ** 9 - 1]


@pytest.fixture(scope="module")
def model():
    return load_scenario("paper-3.2-sine").plant_model()


def reference(model, q, stamp_ns, frame, scale, n=20) -> bytes:
    """rosbags' serialize_cdr of the MarkerArray the module docstring describes."""
    p1, p2, rigid = markers.arm_points(model, q, scale, n)
    stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9)
    hdr = T["std_msgs/msg/Header"]
    u8 = np.zeros(0, np.uint8)
    out = []
    pieces = ((T["visualization_msgs/msg/Marker"].LINE_STRIP, p1, markers.LINK_WIDTH),
              (T["visualization_msgs/msg/Marker"].LINE_STRIP, p2, markers.LINK_WIDTH),
              (T["visualization_msgs/msg/Marker"].SPHERE_LIST,
               np.vstack([p1[0], p1[-1], p2[-1]]), 3 * markers.LINK_WIDTH),
              (T["visualization_msgs/msg/Marker"].LINE_STRIP, rigid, markers.LINK_WIDTH / 3))
    for i, (kind, pts, width) in enumerate(pieces):
        out.append(T["visualization_msgs/msg/Marker"](
            header=hdr(stamp=stamp, frame_id=frame), ns=markers.NAMESPACE, id=i, type=kind,
            action=0,
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
            scale=T["geometry_msgs/msg/Vector3"](x=width, y=width, z=width),
            color=T["std_msgs/msg/ColorRGBA"](*markers.COLORS[i]),
            lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
            frame_locked=False,
            points=[T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
                    for x, y in pts],
            colors=[], texture_resource="",
            texture=T["sensor_msgs/msg/CompressedImage"](
                header=hdr(stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                           frame_id=""), format="", data=u8),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=u8),
            mesh_use_embedded_materials=False))
    msg = T["visualization_msgs/msg/MarkerArray"](markers=out)
    return bytes(STORE.serialize_cdr(msg, "visualization_msgs/msg/MarkerArray"))


@pytest.mark.parametrize("frame", ["world", "base_link_of_a_longer_frame"])
def test_codec_bytes_are_rosbags_serialization_for_every_state_and_stamp(model, frame):
    codec = markers.MarkerArrayCodec(frame)
    for q in STATES:
        for scale in (1.0, 250.0):
            for stamp in STAMPS:
                got = codec.encode(model, q, stamp, scale)
                assert got == reference(model, q, stamp, frame, scale), (q, scale, stamp)


def test_codec_bytes_read_back_to_the_arms_points_and_stamp(model):
    codec = markers.MarkerArrayCodec("world")
    q, stamp = STATES[2], 1_734_400_123_456_789
    msg = STORE.deserialize_cdr(codec.encode(model, q, stamp, 100.0),
                                "visualization_msgs/msg/MarkerArray")
    p1, p2, rigid = markers.arm_points(model, q, 100.0)
    want = (p1, p2, np.vstack([p1[0], p1[-1], p2[-1]]), rigid)
    assert [m.id for m in msg.markers] == [0, 1, 2, 3]
    for m, pts in zip(msg.markers, want):
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == divmod(stamp, 10 ** 9)
        assert m.header.frame_id == "world" and m.ns == markers.NAMESPACE
        got = np.array([(p.x, p.y, p.z) for p in m.points])
        np.testing.assert_array_equal(got[:, :2], pts)
        assert not got[:, 2].any()
    # link 2 starts at link 1's deformed tip, the spheres sit on the joints and the tip
    np.testing.assert_allclose(want[1][0], want[0][-1], atol=1e-12)


def test_codec_bytes_equal_what_the_offline_simulator_recorded_before(model):
    """rclpy's MarkerArray through mcap_io.serialize (the recorded bytes until now)."""
    pytest.importorskip("visualization_msgs.msg")
    from flexarm_tools.recording.mcap_io import serialize
    codec = markers.MarkerArrayCodec("world")
    for q in STATES:
        for stamp in (0, 33_000_000, 1_734_400_123_456_789):
            assert codec.encode(model, q, stamp, 1.0) == serialize(
                markers.marker_array(model, q, stamp, "world", 1.0))


@pytest.mark.parametrize("n", [20, 2, 7])
def test_arm_shape_cached_gives_arm_shapes_bits(model, n):
    """Random states over the whole circle, deflections from 1e-9 m to 0.1 m, signed zeros."""
    rng = np.random.default_rng(n)
    f = ArmShape(model, n)
    qs = [np.array([0.0, -0.0, 0.0, -0.0, 0.0, -0.0])] + [
        np.concatenate([rng.uniform(-2 * np.pi, 2 * np.pi, 2),
                        rng.normal(size=4) * 10.0 ** rng.uniform(-9, -1)]) for _ in range(300)]
    for q in qs:
        want, got = arm_shape(model, q, n), f(q)
        for w, g in zip(want, got):
            assert g.shape == (n, 2) and g.tobytes() == w.tobytes(), q
