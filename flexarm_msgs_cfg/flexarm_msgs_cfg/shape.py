"""The deformed shape of the arm in the plane, from q = [theta1, theta2, d11, d12, d21, d22].

The report (appendix 6) gives each assumed mode phi_ij only by its tip value phi_ije = phi_ij(l_i)
and tip slope phi'_ije = phi'_ij(l_i), not as a function of x. So the deflection of link i,
w_i(x) = sum_j phi_ij(x) delta_ij, is drawn as the cubic Hermite polynomial on [0, l_i] with

    w_i(0) = 0,  w_i'(0) = 0                       (clamped at the hub, as the assumed modes of
                                                    De Luca & Siciliano are)
    w_i(l_i)  = phi_i1e  delta_i1 + phi_i2e  delta_i2
    w_i'(l_i) = phi'_i1e delta_i1 + phi'_i2e delta_i2

i.e. with s = x / l_i:  w_i(x) = w_i(l_i) (3 s^2 - 2 s^3) + l_i w_i'(l_i) (s^3 - s^2).
This is exact at the hub and at the tip (the only points the model's equations use) and a smooth
interpolation in between; the true mode shapes may differ between hub and tip.

Frames (angles from the x axis, counter-clockwise; gravity along -y, so theta1 = -90 deg is the
arm hanging down):
- link 1 lives in the frame rotated by theta1 at the origin: its point at x is (x, w_1(x));
- link 2 starts at link 1's deformed tip (l_1, w_1(l_1)) and lives in the frame rotated by
  theta1 + w_1'(l_1) + theta2 -- the second joint sits on the tangent of link 1's tip, consistent
  with the t3 = phi'_11e delta11 + phi'_12e delta12 coupling in H; its point at x is (x, w_2(x)).
The deflection is drawn perpendicular to the undeformed link, as in the linear assumed-modes
model (no foreshortening), and link 2 is turned by the small-angle tangent w_1'(l_1) itself (the
drawn curve's tangent there is atan(w_1'(l_1)); they differ by O(w_1'^3)).
"""
from __future__ import annotations

import numpy as np

from .robot import LinkParams, RobotModel


def hermite_deflection(l: float, w_tip, dw_tip, x):
    """(w(x), w'(x)) of the cubic with w(0) = w'(0) = 0, w(l) = w_tip, w'(l) = dw_tip.

    ``w_tip``, ``dw_tip`` broadcast against ``x`` (e.g. shape (k, 1) against (n,)).
    """
    s = np.asarray(x, float) / l
    w_tip = np.asarray(w_tip, float)
    dw_tip = np.asarray(dw_tip, float)
    w = w_tip * (3 * s ** 2 - 2 * s ** 3) + dw_tip * l * (s ** 3 - s ** 2)
    dw = w_tip * (6 * s - 6 * s ** 2) / l + dw_tip * (3 * s ** 2 - 2 * s)
    return w, dw


def tip_deflection(link: LinkParams, delta_pair):
    """(w_i(l_i), w_i'(l_i)) = (sum_j phi_ije delta_ij, sum_j phi'_ije delta_ij).

    ``delta_pair``: (..., 2), the two modal amplitudes of the link."""
    d = np.asarray(delta_pair, float)
    return d @ np.asarray(link.phi_e, float), d @ np.asarray(link.dphi_e, float)


def _rot(angle, x, y):
    c, s = np.cos(angle), np.sin(angle)
    return c * x - s * y, s * x + c * y


def arm_shape(model: RobotModel, q, n: int = 20):
    """The deformed arm: (link1_points, link2_points), each (n, 2) [m], hub to tip.

    ``q`` = [theta1, theta2, delta11, delta12, delta21, delta22] (rad, m); a stack of states
    (k, 6) gives two (k, n, 2) arrays. See the module docstring for the interpolation (cubic
    Hermite between the clamped hub and the report's tip values phi_ije, phi'_ije) and the frames
    (link 1 rotated by theta1; link 2 at link 1's deformed tip, rotated by
    theta1 + w_1'(l_1) + theta2; theta1 = -90 deg hangs down).
    """
    q = np.asarray(q, float)
    single = q.ndim == 1
    Q = np.atleast_2d(q)
    if Q.shape[-1] != 6:
        raise ValueError(f"q must have 6 entries (theta1, theta2, 4 deltas), got shape {q.shape}")
    L1, L2 = model.link1, model.link2
    th1, th2 = Q[:, 0:1], Q[:, 1:2]
    w1e, dw1e = tip_deflection(L1, Q[:, 2:4])
    w2e, dw2e = tip_deflection(L2, Q[:, 4:6])
    x1 = np.linspace(0.0, L1.l, n)
    x2 = np.linspace(0.0, L2.l, n)
    w1, _ = hermite_deflection(L1.l, w1e[:, None], dw1e[:, None], x1)
    w2, _ = hermite_deflection(L2.l, w2e[:, None], dw2e[:, None], x2)
    p1x, p1y = _rot(th1, x1[None, :], w1)
    # link 1's deformed tip, exactly (not the last interpolation point)
    ex, ey = _rot(th1, L1.l, w1e[:, None])
    a2 = th1 + dw1e[:, None] + th2
    p2x, p2y = _rot(a2, x2[None, :], w2)
    link1 = np.stack([p1x, p1y], axis=-1)
    link2 = np.stack([ex + p2x, ey + p2y], axis=-1)
    return (link1[0], link2[0]) if single else (link1, link2)


def joint_position(model: RobotModel, q):
    """Position of the second joint (link 1's deformed tip) [m]; (2,) or (k, 2)."""
    q = np.asarray(q, float)
    Q = np.atleast_2d(q)
    w1e, _ = tip_deflection(model.link1, Q[:, 2:4])
    x, y = _rot(Q[:, 0], model.link1.l, w1e)
    p = np.stack([x, y], axis=-1)
    return p[0] if q.ndim == 1 else p


def tip_position(model: RobotModel, q):
    """Position of link 2's deformed tip (the payload) [m]; (2,) for one q, (k, 2) for a stack."""
    q = np.asarray(q, float)
    Q = np.atleast_2d(q)
    w1e, dw1e = tip_deflection(model.link1, Q[:, 2:4])
    w2e, _ = tip_deflection(model.link2, Q[:, 4:6])
    ex, ey = _rot(Q[:, 0], model.link1.l, w1e)
    tx, ty = _rot(Q[:, 0] + dw1e + Q[:, 1], model.link2.l, w2e)
    p = np.stack([ex + tx, ey + ty], axis=-1)
    return p[0] if q.ndim == 1 else p


class ArmShape:
    """`arm_shape` of one state for a fixed model and ``n``, to the bit, with what depends only
    on them (the grids, the Hermite basis, the tip mode values) computed once: the plant node
    draws the arm at 30 Hz inside its 1 kHz loop, where `arm_shape` cost about a millisecond.
    The same numpy operations on the same shapes as `arm_shape` and `hermite_deflection`
    (matmul and sin/cos included), minus the unused w' and the repeated set-up."""

    def __init__(self, model: RobotModel, n: int = 20):
        self.model, self.n = model, n
        self._links = []
        for link in (model.link1, model.link2):
            x = np.linspace(0.0, link.l, n)
            s = x / link.l
            self._links.append((link.l, np.asarray(link.phi_e, float),
                                np.asarray(link.dphi_e, float), x[None, :],
                                3 * s ** 2 - 2 * s ** 3, s ** 3 - s ** 2))

    def __call__(self, q):
        """(link1_points, link2_points), each (n, 2), of one q (6 values)."""
        Q = np.asarray(q, float).reshape(1, 6)
        (l1, phi1, dphi1, x1, a1, b1), (l2, phi2, dphi2, x2, a2, b2) = self._links
        th1, th2 = Q[:, 0:1], Q[:, 1:2]
        d1, d2 = Q[:, 2:4], Q[:, 4:6]
        w1e, dw1e = d1 @ phi1, d1 @ dphi1
        w2e, dw2e = d2 @ phi2, d2 @ dphi2
        w1 = w1e[:, None] * a1 + dw1e[:, None] * l1 * b1
        w2 = w2e[:, None] * a2 + dw2e[:, None] * l2 * b2
        c1, s1 = np.cos(th1), np.sin(th1)
        link1 = np.empty((self.n, 2))
        link1[:, 0] = (c1 * x1 - s1 * w1)[0]
        link1[:, 1] = (s1 * x1 + c1 * w1)[0]
        tip = w1e[:, None]
        ex, ey = c1 * l1 - s1 * tip, s1 * l1 + c1 * tip
        ang = th1 + dw1e[:, None] + th2
        c2, s2 = np.cos(ang), np.sin(ang)
        link2 = np.empty((self.n, 2))
        link2[:, 0] = (ex + (c2 * x2 - s2 * w2))[0]
        link2[:, 1] = (ey + (s2 * x2 + c2 * w2))[0]
        return link1, link2
