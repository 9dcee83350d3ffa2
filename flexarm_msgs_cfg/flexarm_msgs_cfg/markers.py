"""/flexarm/arm_markers: the deformed arm as visualization_msgs/MarkerArray (Foxglove's 3D panel,
RViz). The plant node publishes it; the offline simulator writes the same messages into run.mcap.

Markers (namespace ``flexarm``, frame ``frame_id``, in the x-y plane of that frame; gravity along
-y, so theta1 = -90 deg hangs down):

| id | type | what |
|---|---|---|
| 0 | LINE_STRIP | link 1, hub to tip, ``points`` points (blue) |
| 1 | LINE_STRIP | link 2, from link 1's deformed tip (orange) |
| 2 | SPHERE_LIST | the joints: shoulder, elbow (link 1's tip), tip of link 2 |
| 3 | LINE_STRIP | the rigid arm (deflections 0) of the same theta, for reference (grey) |

The shape between hub and tip is `flexarm_msgs_cfg.shape.arm_shape`: the cubic Hermite
polynomial through w(0) = w'(0) = 0 and the report's tip values phi_ije delta_ij, phi'_ije
delta_ij (appendix 6 gives the modes only there). ``scale`` multiplies the deflections
(1 = true size: they are millimetres in the report's runs, invisible at arm scale).

`MarkerArrayCodec` serializes the same message without rclpy objects (a CDR template with the
point counts fixed, the stamps and point coordinates written into it per message): what the
plant node publishes and the offline simulator records; `marker_array` builds the rclpy message
(tools, tests).
"""
from __future__ import annotations

import struct

import numpy as np

from .cdr import _Writer, split_stamp
from .robot import RobotModel
from .shape import ArmShape, arm_shape

NAMESPACE = "flexarm"
LINE_STRIP, SPHERE_LIST = 4, 7   # visualization_msgs/Marker's constants (no rclpy import here)
LINK_WIDTH = 0.015        # m, line width in the 3D view
COLORS = ((0.12, 0.47, 0.71, 1.0), (1.0, 0.50, 0.05, 1.0), (0.2, 0.2, 0.2, 1.0),
          (0.6, 0.6, 0.6, 0.5))


def arm_points(model: RobotModel, q, scale: float = 1.0, n: int = 20, shapes=None):
    """(link1 (n, 2), link2 (n, 2), rigid arm (3, 2)) of the arm at q, deflections x scale.
    ``shapes``: (`ArmShape` (model, n), `ArmShape` (model, 2)) to reuse (the same bits)."""
    q = np.asarray(q, float).copy()
    q[2:] *= scale
    shape_n, shape_2 = shapes or (lambda v: arm_shape(model, v, n),
                                  lambda v: arm_shape(model, v, 2))
    p1, p2 = shape_n(q)
    r = q.copy()
    r[2:] = 0.0
    r1, r2 = shape_2(r)
    return p1, p2, np.vstack([r1[0], r1[-1], r2[-1]])


def _pieces(p1, p2, rigid):
    """(type, points, width) of markers 0 ... 3."""
    return ((LINE_STRIP, p1, LINK_WIDTH), (LINE_STRIP, p2, LINK_WIDTH),
            (SPHERE_LIST, np.vstack([p1[0], p1[-1], p2[-1]]), 3 * LINK_WIDTH),
            (LINE_STRIP, rigid, LINK_WIDTH / 3))


def marker_array(model: RobotModel, q, stamp_ns: int, frame_id: str = "world",
                 scale: float = 1.0, n: int = 20):
    """visualization_msgs/MarkerArray of the arm at q (see the module docstring)."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA
    from visualization_msgs.msg import Marker, MarkerArray

    p1, p2, rigid = arm_points(model, q, scale, n)
    stamp = Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
    out = MarkerArray()
    for i, (kind, pts, width) in enumerate(_pieces(p1, p2, rigid)):
        m = Marker()
        m.header.stamp = stamp
        m.header.frame_id = frame_id
        m.ns = NAMESPACE
        m.id = i
        m.type = kind
        m.action = Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = float(width)
        m.color = ColorRGBA(r=COLORS[i][0], g=COLORS[i][1], b=COLORS[i][2], a=COLORS[i][3])
        m.points = [Point(x=float(x), y=float(y), z=0.0) for x, y in pts]
        m.frame_locked = False
        out.markers.append(m)
    return out


class MarkerArrayCodec:
    """Serialized visualization_msgs/MarkerArray of `marker_array` (XCDR1 little endian, zero
    padding: the bytes rosbags' serialize_cdr gives for that message, as the offline simulator
    recorded them), with ``frame_id`` and ``n`` points per link fixed. The template is built
    once; `encode` writes the four stamps and the points' x, y (`ArmShape`: `arm_shape` with its
    set-up done once) into a copy of it. (Building the rclpy message took ~2.8 ms at 30 Hz in
    the 1 kHz plant node, making that tick late.)

    Layout of each Marker (Jazzy): header (stamp, frame_id), ns, id, type, action, pose (7
    float64), scale (3 float64), color (4 float32), lifetime, frame_locked, points (count, then
    x y z float64 each), then the empty colors, texture_resource, texture (header, format, data),
    uv_coordinates, text, mesh_resource, mesh_file (filename, data), mesh_use_embedded_materials.
    """

    def __init__(self, frame_id: str = "world", n: int = 20):
        self.n = n
        counts = (n, n, 3, 3)
        w = _Writer()
        w.u32(len(counts))
        stamps, points = [], []
        placeholder = np.zeros((n, 2))
        for i, (kind, pts, width) in enumerate(_pieces(placeholder, placeholder,
                                                       np.zeros((3, 2)))):
            w.i32(0)                                   # header.stamp (written per message)
            stamps.append(len(w.buf) - 4)
            w.u32(0)
            w.string(frame_id)
            w.string(NAMESPACE)
            for v in (i, kind, 0):                     # id, type, action ADD
                w.i32(v)
            w.align(8)
            w.buf += struct.pack("<10d", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,   # pose
                                 *(float(width),) * 3)                       # scale
            w.align(4)
            w.buf += struct.pack("<4f", *COLORS[i])
            w.i32(0)                                   # lifetime
            w.u32(0)
            w.buf += b"\x00"                           # frame_locked
            w.u32(counts[i])                           # points
            w.align(8)
            points.append((len(w.buf), counts[i]))
            w.buf += bytes(24 * counts[i])             # z stays 0
            w.u32(0)                                   # colors
            w.string("")                               # texture_resource
            w.i32(0)                                   # texture.header
            w.u32(0)
            w.string("")
            w.string("")                               # texture.format
            w.u32(0)                                   # texture.data
            w.u32(0)                                   # uv_coordinates
            w.string("")                               # text
            w.string("")                               # mesh_resource
            w.string("")                               # mesh_file.filename
            w.u32(0)                                   # mesh_file.data
            w.buf += b"\x00"                           # mesh_use_embedded_materials
        self.template = bytes(w.buf)
        self._buf = bytearray(self.template)
        self._stamps = tuple(stamps)
        self._shapes = None                            # ArmShapes of the model last drawn
        self._xy = [np.frombuffer(self._buf, "<f8", count=3 * c, offset=o).reshape(c, 3)[:, :2]
                    for o, c in points]

    def encode(self, model: RobotModel, q, stamp_ns: int, scale: float = 1.0) -> bytes:
        """The serialized `marker_array` of the arm at q (6 values), stamped ``stamp_ns``."""
        sec, nsec = split_stamp(stamp_ns)
        for off in self._stamps:
            struct.pack_into("<iI", self._buf, off, sec, nsec)
        if self._shapes is None or self._shapes[0].model is not model:
            self._shapes = (ArmShape(model, self.n), ArmShape(model, 2))
        p1, p2, rigid = arm_points(model, q, scale, self.n, self._shapes)
        xy = self._xy
        xy[0][:] = p1
        xy[1][:] = p2
        xy[2][0], xy[2][1], xy[2][2] = p1[0], p1[-1], p2[-1]
        xy[3][:] = rigid
        return bytes(self._buf)


def marker_every(rate_hz: float, marker_rate_hz: float) -> int:
    """Publish the markers every this many samples (0: never)."""
    if marker_rate_hz <= 0:
        return 0
    return max(1, int(round(rate_hz / marker_rate_hz)))
