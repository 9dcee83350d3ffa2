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
"""
from __future__ import annotations

import numpy as np

from .robot import RobotModel
from .shape import arm_shape

NAMESPACE = "flexarm"
LINK_WIDTH = 0.015        # m, line width in the 3D view
COLORS = ((0.12, 0.47, 0.71, 1.0), (1.0, 0.50, 0.05, 1.0), (0.2, 0.2, 0.2, 1.0),
          (0.6, 0.6, 0.6, 0.5))


def arm_points(model: RobotModel, q, scale: float = 1.0, n: int = 20):
    """(link1 (n, 2), link2 (n, 2), rigid arm (3, 2)) of the arm at q, deflections x scale."""
    q = np.asarray(q, float).copy()
    q[2:] *= scale
    p1, p2 = arm_shape(model, q, n)
    r = q.copy()
    r[2:] = 0.0
    r1, r2 = arm_shape(model, r, 2)
    return p1, p2, np.vstack([r1[0], r1[-1], r2[-1]])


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
    pieces = ((Marker.LINE_STRIP, p1, LINK_WIDTH), (Marker.LINE_STRIP, p2, LINK_WIDTH),
              (Marker.SPHERE_LIST, np.vstack([p1[0], p1[-1], p2[-1]]), 3 * LINK_WIDTH),
              (Marker.LINE_STRIP, rigid, LINK_WIDTH / 3))
    for i, (kind, pts, width) in enumerate(pieces):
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


def marker_every(rate_hz: float, marker_rate_hz: float) -> int:
    """Publish the markers every this many samples (0: never)."""
    if marker_rate_hz <= 0:
        return 0
    return max(1, int(round(rate_hz / marker_rate_hz)))
