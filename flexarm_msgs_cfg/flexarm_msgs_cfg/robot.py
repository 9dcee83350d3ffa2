"""The robot description: appendix 6 of Arteaga Pérez (1996), Gl. (2.11)-(2.15).

    H(q) q'' + C(q, q') q' + K_e q + D q' + g(q) = u,   q = [theta1, theta2, d11, d12, d21, d22]

`load_robot` validates the YAML file once and derives every constant once (the coefficients
m_111 ... m_661, t_11 ... t_32, g_11 ... g_61, K, D). The mass matrix has the structure

    H(q) = A0 + cos(theta2) A1 + sin(theta2) * sum_k delta_k B_k        (k over the 4 modes)

(every entry of appendix 6 is of this form), so the derivatives the Christoffel symbols need are
constant matrices too. The methods of `RobotModel` are the readable numpy reference; the compiled
kernels in `flexarm_msgs_cfg.kernels` evaluate the same formulas fast and are tested against them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .params import ParameterError, Section, find_config, load_yaml

N_RIGID, N_ELASTIC = 2, 4
N = N_RIGID + N_ELASTIC
JOINT_NAMES = ("joint1", "joint2")
MODE_NAMES = ("link1_mode1", "link1_mode2", "link2_mode1", "link2_mode2")
COORD_NAMES = JOINT_NAMES + MODE_NAMES
DEFAULT_ROBOT = "robot_appendix6.yaml"


# The plant's RK4 substep: the cheapest that keeps the integration's error budget
# (tests/unit/test_plant.py): a relative energy drift of the free undamped arm <= 1e-7 per
# simulated second, and on paper-3.2-sine at 1 kHz (sampled) <= 1e-8 rad and m from a DOP853
# solution (rtol 1e-12). A third of the 1 kHz period (omega h = 0.068 on the 32.46 Hz mode) keeps
# it, half of it (2 substeps) does not; at 10 kHz the period itself (0.1 ms) is the substep.
DEFAULT_MAX_SUBSTEP = 1e-3 / 3


class KernelModel(NamedTuple):
    """The model's arrays as the compiled kernels take them (built once per `RobotModel`):
    H(q) = A0 + c2 A1 + s2 sum_k delta_k B_k, g(q) and the diagonal stiffness and damping."""
    A0: np.ndarray      # (6, 6)
    A1: np.ndarray      # (6, 6)
    B: np.ndarray       # (4, 6, 6)
    gc: np.ndarray      # (8,) gravity coefficients g11, g14, g31, g41, g32, g42, g51, g61
    K_e: np.ndarray     # (6,) diagonal of blockdiag(0, K)
    D: np.ndarray       # (6,) diagonal of D


def kernel_model(A0, A1, B, gc, K_e, D) -> KernelModel:
    """C-contiguous float64 copies of the model arrays."""
    c = np.ascontiguousarray
    return KernelModel(c(A0, float), c(A1, float), c(B, float), c(gc, float), c(K_e, float),
                       c(D, float))


@dataclass(frozen=True)
class LinkParams:
    rho: float
    l: float
    d: float
    M: float
    Mh: float
    Jo: float
    Jh: float
    EI: float
    phi_e: tuple
    dphi_e: tuple
    v: tuple
    w: tuple
    f_mode: tuple


# |phi| <= PHI_MAX along a link for the normalised assumed modes of a reasonable arm; it bounds
# the mode integrals: |v_ij| = |int rho phi dx| <= PHI_MAX rho l, |w_ij| <= PHI_MAX rho l^2, and
# the slope |phi'_ij(l)| <= PHI_MAX * SLOPE_MAX / l (SLOPE_MAX ~ the wavenumber of a high mode).
PHI_MAX, SLOPE_MAX = 10.0, 10.0
F_MODE_MAX = 1e4          # Hz: an assumed mode beyond this is not a link's bending mode
LINK_KEYS = ("rho", "l", "d", "M", "Mh", "Jo", "Jh", "EI", "phi_e", "dphi_e", "v", "w", "f_mode")


def _read_link(sec: Section) -> LinkParams:
    sec.allow(*LINK_KEYS)
    pos = dict(positive=True)
    rho = sec.number("rho", dim="linear_density", **pos)
    l = sec.number("l", dim="length", **pos, max=100.0)
    return LinkParams(
        rho=rho, l=l, d=sec.number("d", dim="length", **pos, max=l),
        M=sec.number("M", dim="mass", **pos), Mh=sec.number("Mh", dim="mass", **pos),
        Jo=sec.number("Jo", dim="inertia", **pos), Jh=sec.number("Jh", dim="inertia", **pos),
        EI=sec.number("EI", dim="rigidity", **pos),
        phi_e=tuple(sec.vector("phi_e", 2, dim="dimensionless", min=-PHI_MAX, max=PHI_MAX)),
        dphi_e=tuple(sec.vector("dphi_e", 2, dim="per_length", min=-PHI_MAX * SLOPE_MAX / l,
                                max=PHI_MAX * SLOPE_MAX / l)),
        v=tuple(sec.vector("v", 2, dim="mass", min=-PHI_MAX * rho * l, max=PHI_MAX * rho * l)),
        w=tuple(sec.vector("w", 2, dim="first_moment", min=-PHI_MAX * rho * l * l,
                           max=PHI_MAX * rho * l * l)),
        f_mode=tuple(sec.vector("f_mode", 2, dim="frequency", **pos, max=F_MODE_MAX)))


def _link_dict(L: LinkParams) -> dict:
    units = {"rho": "kg/m", "l": "m", "d": "m", "M": "kg", "Mh": "kg", "Jo": "kg*m^2",
             "Jh": "kg*m^2", "EI": "N*m^2", "phi_e": "1", "dphi_e": "1/m", "v": "kg",
             "w": "kg*m", "f_mode": "Hz"}
    out = {}
    for k in LINK_KEYS:
        v = getattr(L, k)
        out[k] = {"value": [float(x) for x in v] if isinstance(v, tuple) else float(v),
                  "unit": units[k]}
    return out


@dataclass(frozen=True)
class RobotParams:
    """The robot file as read (SI units), before any constant is derived; `model` builds the
    `RobotModel`. Kept by a `Scenario`, so a loaded scenario never re-reads the file."""

    name: str
    gravity: float
    link1: LinkParams
    link2: LinkParams
    Mp: float
    Jp: float
    structural_factor: float
    delta_bound: float
    source: str = field(default="", compare=False)   # where it was read from (informational)

    def model(self, structural_factor: float | None = None) -> "RobotModel":
        """The model with every constant derived (``structural_factor`` overrides the file's)."""
        f = self.structural_factor if structural_factor is None else float(structural_factor)
        return _build(self.name, self.source, self.gravity, self.link1, self.link2, self.Mp,
                      self.Jp, f, self.delta_bound)

    def to_dict(self) -> dict:
        """The ``robot:`` mapping of a robot file (every value with its SI unit), readable by
        `read_robot`; floats are written exactly (repr), so a round trip is bit-identical."""
        return {"name": self.name, "gravity": {"value": float(self.gravity), "unit": "m/s^2"},
                "links": {"link1": _link_dict(self.link1), "link2": _link_dict(self.link2)},
                "payload": {"Mp": {"value": float(self.Mp), "unit": "kg"},
                            "Jp": {"value": float(self.Jp), "unit": "kg*m^2"}},
                "damping": {"structural_factor": {"value": float(self.structural_factor),
                                                  "unit": "sqrt(kg)"},
                            "joint": {"value": [0.0, 0.0], "unit": "N*m*s/rad"}},
                "delta_bound": {"value": float(self.delta_bound), "unit": "m"}}


@dataclass(frozen=True)
class RobotModel:
    """Frozen model constants (cf. Pinocchio's Model): derived once, never per evaluation."""

    name: str
    source: str
    gravity: float
    link1: LinkParams
    link2: LinkParams
    Mp: float
    Jp: float
    structural_factor: float
    delta_bound: float
    coef: dict = field(repr=False)        # m_111 ..., t_11 ..., g_11 ... by their report names
    A0: np.ndarray = field(repr=False)    # (6, 6)
    A1: np.ndarray = field(repr=False)    # (6, 6)
    B: np.ndarray = field(repr=False)     # (4, 6, 6): dH/d(delta_k) = sin(theta2) B_k
    K: np.ndarray = field(repr=False)     # (4,)  k11 ... k44
    K_e: np.ndarray = field(repr=False)   # (6,)  diagonal of blockdiag(0, K)
    D: np.ndarray = field(repr=False)     # (6,)  diagonal of D
    gc: np.ndarray = field(repr=False)    # (8,)  g11, g14, g31, g41, g32, g42, g51, g61
    kernel: KernelModel = field(repr=False, compare=False)   # the arrays of the compiled kernels

    # ---- the readable numpy reference -------------------------------------------------------
    def _delta_B(self, q: np.ndarray) -> np.ndarray:
        """sum_k delta_k B_k: np.tensordot(q[2:], B, 1) written out as the one (1, 4) x (4, 36)
        product tensordot computes (the same arithmetic, bit for bit, without its per-call
        bookkeeping, a fifth of `forward_dynamics` inside solve_ivp in tests/unit/test_plant.py)."""
        return np.dot(np.asarray(q[2:]).reshape(1, -1),
                      self.B.reshape(len(self.B), -1)).reshape(N, N)

    def H(self, q: np.ndarray) -> np.ndarray:
        """Mass matrix H(q), appendix 6."""
        return self.A0 + math.cos(q[1]) * self.A1 + math.sin(q[1]) * self._delta_B(q)

    def dH(self, q: np.ndarray) -> np.ndarray:
        """T[k] = dH/dq_k, shape (6, 6, 6); H does not depend on theta1."""
        T = np.zeros((N, N, N))
        T[1] = -math.sin(q[1]) * self.A1 + math.cos(q[1]) * self._delta_B(q)
        T[2:] = math.sin(q[1]) * self.B
        return T

    def C(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """C(q, q') from the Christoffel symbols of the first kind of H (SPEC section 2):
        C_ij = sum_k 1/2 (dH_ij/dq_k + dH_ik/dq_j - dH_jk/dq_i) q'_k."""
        T = self.dH(q)  # T[k, i, j] = dH_ij / dq_k
        gamma = 0.5 * (T.transpose(1, 2, 0) + T.transpose(1, 0, 2) - T)  # [i, j, k]
        return gamma @ q_dot

    def g(self, q: np.ndarray) -> np.ndarray:
        """Gravity vector g(q) of appendix 6 (the gradient of U_g)."""
        g11, g14, g31, g41, g32, g42, g51, g61 = self.gc
        th1, th2, d11, d12, d21, d22 = q
        s1, c1 = math.sin(th1), math.cos(th1)
        s12, c12 = math.sin(th1 + th2), math.cos(th1 + th2)
        a = g31 * d11 + g41 * d12
        b = g32 * d11 + g42 * d12 + g51 * d21 + g61 * d22
        return np.array([g11 * c1 + g14 * c12 - a * s1 - b * s12,
                         g14 * c12 - b * s12,
                         g31 * c1 + g32 * c12, g41 * c1 + g42 * c12, g51 * c12, g61 * c12])

    def U_g(self, q: np.ndarray) -> float:
        """Gravitational potential, U_g = g11 s1 + g14 s12 + (g31 d11 + g41 d12) c1 + (...) c12."""
        g11, g14, g31, g41, g32, g42, g51, g61 = self.gc
        th1, th2, d11, d12, d21, d22 = q
        return (g11 * math.sin(th1) + g14 * math.sin(th1 + th2)
                + (g31 * d11 + g41 * d12) * math.cos(th1)
                + (g32 * d11 + g42 * d12 + g51 * d21 + g61 * d22) * math.cos(th1 + th2))

    def energy(self, q: np.ndarray, q_dot: np.ndarray) -> float:
        """Total energy E = 1/2 q'^T H q' + 1/2 delta^T K delta + U_g."""
        return float(0.5 * q_dot @ self.H(q) @ q_dot + 0.5 * q[2:] @ (self.K * q[2:]) + self.U_g(q))

    def forward_dynamics(self, q, q_dot, u) -> np.ndarray:
        """q'' from Gl. (2.11); raises if H is not positive definite."""
        L = np.linalg.cholesky(self.H(q))      # H = L L^T
        rhs = u - self.C(q, q_dot) @ q_dot - self.K_e * q - self.D * q_dot - self.g(q)
        return np.linalg.solve(L.T, np.linalg.solve(L, rhs))

    def with_damping(self, structural_factor: float) -> "RobotModel":
        """The same arm with another structural damping factor (d_jj = factor * sqrt(k_jj))."""
        return _build(self.name, self.source, self.gravity, self.link1, self.link2, self.Mp,
                      self.Jp, structural_factor, self.delta_bound)


def _build(name, source, gravity, L1: LinkParams, L2: LinkParams, Mp, Jp, factor, delta_bound):
    l1, l2, d2, M1, M2 = L1.l, L2.l, L2.d, L1.M, L2.M
    (p11, p12), (p21, p22) = L1.phi_e, L2.phi_e
    (dp11, dp12), (dp21, dp22) = L1.dphi_e, L2.dphi_e
    (v11, v12), (v21, v22) = L1.v, L2.v
    (w11, w12), (w21, w22) = L1.w, L2.w
    Jh1, Jo1, Jh2, Jo2, Mh2 = L1.Jh, L1.Jo, L2.Jh, L2.Jo, L2.Mh
    md = M2 * d2 + Mp * l2        # recurring (M2 d2 + Mp l2)
    J2 = Jh2 + Jo2 + Jp + Mp * l2 ** 2
    c = dict(
        t11=p11 - l1 * dp11, t12=p12 - l1 * dp12, t21=v21 + Mp * p21, t22=v22 + Mp * p22,
        t31=dp11, t32=dp12,
        m111=Jh1 + Jo1 + Jh2 + Mh2 * l1 ** 2 + Jo2 + M2 * l1 ** 2 + Jp + Mp * (l1 ** 2 + l2 ** 2),
        m112=2 * md * l1, m113=2 * md, m114=-2 * l1,
        m121=J2, m122=md * l1, m123=md, m124=-l1,
        m131=w11 + J2 * dp11 + (Mh2 + M2 + Mp) * l1 * p11, m132=md * (p11 + l1 * dp11),
        m133=-(p11 + l1 * dp11), m134=-md * (p11 * dp12 - p12 * dp11),
        m141=w12 + J2 * dp12 + (Mh2 + M2 + Mp) * l1 * p12, m142=md * (p12 + l1 * dp12),
        m143=-(p12 + l1 * dp12), m144=-md * (p12 * dp11 - p11 * dp12),
        m151=w21 + Jp * dp21 + Mp * l2 * p21, m152=(v21 + Mp * p21) * l1, m153=v21 + Mp * p21,
        m161=w22 + Jp * dp22 + Mp * l2 * p22, m162=(v22 + Mp * p22) * l1, m163=v22 + Mp * p22,
        m221=J2,
        m231=J2 * dp11, m232=md * p11, m233=-p11, m234=-md * p11,
        m241=J2 * dp12, m242=md * p12, m243=-p12, m244=-md * p12,
        m251=w21 + Jp * dp21 + Mp * l2 * p21, m261=w22 + Jp * dp22 + Mp * l2 * p22,
        m331=M1, m332=2 * md * p11 * dp11, m333=-2 * p11 * dp11,
        m341=0.0, m342=md * (p11 * dp12 + p12 * dp11), m343=-(p11 * dp12 + p12 * dp11),
        m351=(w21 + Jp * dp21 + Mp * l2 * p21) * dp11, m352=(v21 + Mp * p21) * p11,
        m353=-(v21 + Mp * p21) * p11,
        m361=(w22 + Jp * dp22 + Mp * l2 * p22) * dp11, m362=(v22 + Mp * p22) * p11,
        m363=-(v22 + Mp * p22) * p11,
        m441=M1, m442=2 * md * p12 * dp12, m443=-2 * p12 * dp12,
        m451=(w21 + Jp * dp21 + Mp * l2 * p21) * dp12, m452=(v21 + Mp * p21) * p12,
        m453=-(v21 + Mp * p21) * p12,
        m461=(w22 + Jp * dp22 + Mp * l2 * p22) * dp12, m462=(v22 + Mp * p22) * p12,
        m463=-(v22 + Mp * p22) * p12,
        m551=M2, m561=0.0, m661=M2,
    )
    g = gravity
    mtot = M2 + Mh2 + Mp
    c.update(g11=g * (M1 * L1.d + mtot * l1), g14=g * md,
             g31=g * (mtot * p11 + v11), g41=g * (mtot * p12 + v12),
             g32=g * md * dp11, g42=g * md * dp12,
             g51=g * (Mp * p21 + v21), g61=g * (Mp * p22 + v22))
    # Printed entries H_ij = m_ij1 + m_ij2 c2 + (sum of coef * linear delta term) s2, where the
    # linear terms t1, t2, t3, delta11, delta12 are expanded onto the four deltas.
    lin = {"t1": {0: c["t11"], 1: c["t12"]}, "t2": {2: c["t21"], 3: c["t22"]},
           "t3": {0: c["t31"], 1: c["t32"]}, "d11": {0: 1.0}, "d12": {1: 1.0}}
    entries = {
        (0, 0): ("m111", "m112", [("m113", "t1"), ("m114", "t2")]),
        (0, 1): ("m121", "m122", [("m123", "t1"), ("m124", "t2")]),
        (0, 2): ("m131", "m132", [("m133", "t2"), ("m134", "d12")]),
        (0, 3): ("m141", "m142", [("m143", "t2"), ("m144", "d11")]),
        (0, 4): ("m151", "m152", [("m153", "t1")]),
        (0, 5): ("m161", "m162", [("m163", "t1")]),
        (1, 1): ("m221", None, []),
        (1, 2): ("m231", "m232", [("m233", "t2"), ("m234", "t3")]),
        (1, 3): ("m241", "m242", [("m243", "t2"), ("m244", "t3")]),
        (1, 4): ("m251", None, []), (1, 5): ("m261", None, []),
        (2, 2): ("m331", "m332", [("m333", "t2")]),
        (2, 3): ("m341", "m342", [("m343", "t2")]),
        (2, 4): ("m351", "m352", [("m353", "t3")]),
        (2, 5): ("m361", "m362", [("m363", "t3")]),
        (3, 3): ("m441", "m442", [("m443", "t2")]),
        (3, 4): ("m451", "m452", [("m453", "t3")]),
        (3, 5): ("m461", "m462", [("m463", "t3")]),
        (4, 4): ("m551", None, []), (4, 5): ("m561", None, []), (5, 5): ("m661", None, []),
    }
    A0, A1, B = np.zeros((N, N)), np.zeros((N, N)), np.zeros((N_ELASTIC, N, N))
    for (i, j), (k0, k1, terms) in entries.items():
        for a, b in {(i, j), (j, i)}:
            A0[a, b] = c[k0]
            A1[a, b] = c[k1] if k1 else 0.0
            for coef_name, var in terms:
                for k, weight in lin[var].items():
                    B[k, a, b] += c[coef_name] * weight
    omega = 2 * math.pi * np.array(L1.f_mode + L2.f_mode)
    K = omega ** 2 * np.array([M1, M1, M2, M2])
    K_e = np.concatenate([np.zeros(N_RIGID), K])
    D = np.concatenate([np.zeros(N_RIGID), factor * np.sqrt(K)])
    gc = np.array([c[k] for k in ("g11", "g14", "g31", "g41", "g32", "g42", "g51", "g61")])
    for arr in (A0, A1, B, K, K_e, D, gc):
        arr.setflags(write=False)
    return RobotModel(name, source, gravity, L1, L2, Mp, Jp, factor, delta_bound,
                      c, A0, A1, B, K, K_e, D, gc, kernel_model(A0, A1, B, gc, K_e, D))


def read_robot(root: Section, source: str = "") -> RobotParams:
    """Validate a ``robot:`` mapping (units converted to SI, ranges checked)."""
    root.allow("name", "gravity", "links", "payload", "damping", "delta_bound")
    links = root.section("links").allow("link1", "link2")
    L1, L2 = _read_link(links.section("link1")), _read_link(links.section("link2"))
    pay = root.section("payload").allow("Mp", "Jp")
    damping = root.section("damping").allow("structural_factor", "joint")
    factor = damping.number("structural_factor", dim="damping_factor", nonnegative=True,
                            max=100.0)
    joint = damping.vector("joint", 2, dim="joint_damping", nonnegative=True)
    if any(joint):
        raise damping.error("joint", f"joint friction {joint!r} is not part of the report's "
                            "model (d11 = d22 = 0)")
    params = RobotParams(
        name=root.string("name", "robot"),
        gravity=root.number("gravity", dim="acceleration", nonnegative=True, max=100.0),
        link1=L1, link2=L2,
        Mp=pay.number("Mp", dim="mass", positive=True),
        Jp=pay.number("Jp", dim="inertia", positive=True),
        structural_factor=factor,
        # an elastic deflection longer than the link is outside any assumed-modes model
        delta_bound=root.number("delta_bound", dim="length", positive=True, max=max(L1.l, L2.l)),
        source=source)
    model = params.model()
    if np.linalg.eigvalsh(model.H(np.array([-math.pi / 2, 0, 0, 0, 0, 0]))).min() <= 0:
        raise ParameterError(f"{root._key('links')}: H is not positive definite at the rest "
                             "position (inconsistent mode data)")
    return params


def load_robot_params(path=DEFAULT_ROBOT) -> RobotParams:
    """Read and validate a robot file once."""
    path = find_config(path)
    return read_robot(Section(load_yaml(path), "", path.name).allow("robot").section("robot"),
                      str(path))


def load_robot(path=DEFAULT_ROBOT, structural_factor: float | None = None) -> RobotModel:
    """Load and validate a robot description; ``structural_factor`` overrides the file's D."""
    params = load_robot_params(path)
    if structural_factor is not None:
        if not (math.isfinite(structural_factor) and structural_factor >= 0):
            raise ParameterError(f"structural_factor: must be finite and >= 0, got {structural_factor!r}")
    return params.model(structural_factor)
