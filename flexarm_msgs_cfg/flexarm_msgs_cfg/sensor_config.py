"""Sensor files: which sensors an arm has and how good they are (issue 9).

Shared by the sensor model of the simulated plant (`flexarm_plant.sensors`, which makes the
measurements) and the estimator (`flexarm_controller.estimator`, which undoes them), so neither
package imports the other. A file lists sensor groups; each group expands to scalar *channels*,
every one a linear function of the state x = [q, q'] (12 values):

| group            | channel per               | y (before errors)                                     |
|------------------|---------------------------|-------------------------------------------------------|
| `encoders`       | joint i                   | theta_i + offset_i                                    |
| `tip_deflection` | link i                    | w_i(l_i) = sum_j phi_ije delta_ij                     |
| `tip_slope`      | link i                    | w_i'(l_i) = sum_j phi'_ije delta_ij                   |
| `tip_gyros`      | link i                    | rate of the tip frame's angle: link 1 theta1' + w_1'(l_1)';  |
|                  |                           | link 2 theta1' + w_1'(l_1)' + theta2' + w_2'(l_2)'    |
| `modal`          | coordinate (12)           | q and q' themselves (the report's assumption)          |

(the tip frames as in `shape.py`: link 2 sits on the tangent of link 1's tip). Each group has its
own sample `rate`, a fixed `latency` (stamp = sample time, available `latency` later), white
`noise` (standard deviation per sample, or `noise_density` per sqrt(Hz) with the bandwidth
rate / 2), a constant `bias` the estimator does not know, and a `quantization` step (or, for
encoders, a `resolution` in bits per turn). An encoder's `offset` is its calibrated zero: the
raw reading carries it, and the estimator subtracts it.

The file's ``estimator`` section holds the estimator's own tuning (process noise) that goes with
these sensors. Every value is {value, unit} or a bare number in SI; an unknown key, a wrong unit
or a bad value is refused with the file, the key and the value in one line.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .params import ParameterError, find_config, load_yaml
from .robot import COORD_NAMES, N, RobotModel

SENSOR_DIR = Path(__file__).resolve().parent / "config" / "sensors"
SENSOR_FILES = ("ideal", "realistic")
GROUPS = ("encoders", "tip_deflection", "tip_slope", "tip_gyros", "modal")

# unit -> (dimension, factor to SI)
_UNITS = {
    "rad": ("angle", 1.0), "mrad": ("angle", 1e-3), "urad": ("angle", 1e-6),
    "deg": ("angle", math.pi / 180), "arcsec": ("angle", math.pi / 180 / 3600),
    "m": ("length", 1.0), "mm": ("length", 1e-3), "um": ("length", 1e-6),
    "rad/s": ("rate", 1.0), "deg/s": ("rate", math.pi / 180), "deg/h": ("rate", math.pi / 180 / 3600),
    "deg/s/sqrt(Hz)": ("rate_density", math.pi / 180), "rad/s/sqrt(Hz)": ("rate_density", 1.0),
    "m/sqrt(Hz)": ("length_density", 1.0), "um/sqrt(Hz)": ("length_density", 1e-6),
    "rad/sqrt(Hz)": ("angle_density", 1.0), "urad/sqrt(Hz)": ("angle_density", 1e-6),
    "Hz": ("frequency", 1.0), "kHz": ("frequency", 1e3),
    "s": ("time", 1.0), "ms": ("time", 1e-3), "us": ("time", 1e-6),
    "bit": ("bits", 1.0),
    "m/sqrt(s)": ("length_walk", 1.0), "um/sqrt(s)": ("length_walk", 1e-6),
    "rad/s/sqrt(s)": ("rate_walk", 1.0), "deg/s/sqrt(s)": ("rate_walk", math.pi / 180),
    "deg/h/sqrt(h)": ("rate_walk", math.pi / 180 / 3600 / 60),
    "m/s^2/sqrt(Hz)": ("accel_density", 1.0), "rad/s^2/sqrt(Hz)": ("accel_density", 1.0),
    "m/s^2": ("accel", 1.0), "rad/s^2": ("accel", 1.0),
}
# the dimension of each group's measured quantity
_MEASURED = {"encoders": "angle", "tip_deflection": "length", "tip_slope": "angle",
             "tip_gyros": "rate"}
_DENSITY = {"angle": "angle_density", "length": "length_density", "rate": "rate_density"}


@dataclass(frozen=True)
class Channel:
    """One scalar measurement y = c . x + offset + bias + noise, quantized."""

    name: str             # e.g. "joint1_encoder", "link2_tip_gyro"
    group: str
    index: int            # joint / link number - 1, or coordinate index for `modal`
    c: np.ndarray = field(repr=False)   # (12,) row of the measurement matrix
    rate_hz: float = 0.0
    latency: float = 0.0  # s
    noise: float = 0.0    # standard deviation per sample (SI)
    bias: float = 0.0
    quantum: float = 0.0  # quantization step (0: none)
    offset: float = 0.0   # known calibration offset (encoders)

    @property
    def variance(self) -> float:
        """What the estimator assumes: white noise plus uniform quantization (q^2 / 12)."""
        return self.noise ** 2 + self.quantum ** 2 / 12.0

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))

    @property
    def latency_ns(self) -> int:
        return int(round(self.latency * 1e9))


@dataclass(frozen=True)
class EstimatorTuning:
    """Process noise of the estimator: white accelerations on the joints and on the modes
    (spectral densities, units/s^2/sqrt(Hz)), and the history it keeps for late data."""

    joint_accel_noise: float = 0.5
    modal_accel_noise: float = 2.0
    gyro_bias_std: float = 0.0      # rad/s: prior std of each gyro's bias (0: not estimated)
    gyro_bias_walk: float = 0.0     # rad/s/sqrt(s): its random walk
    deflection_bias_std: float = 0.0    # m: prior std of each tip deflection sensor's bias
    deflection_bias_walk: float = 0.0   # m/sqrt(s)
    history: float = 0.05           # s of states/covariances kept for late measurements
    max_delta_std: float = 1e-3     # m: observability criterion (steady-state std of each delta)


@dataclass(frozen=True)
class SensorConfig:
    """A validated sensor file: groups as read, channels built against a robot model."""

    name: str
    source: str
    seed: int
    groups: dict                  # group name -> dict of SI values (see _read_group)
    tuning: EstimatorTuning

    def channels(self, model: RobotModel) -> list[Channel]:
        """The scalar channels of this file for ``model`` (rows use its phi_ije, phi'_ije)."""
        out = []
        phi = (model.link1.phi_e, model.link2.phi_e)
        dphi = (model.link1.dphi_e, model.link2.dphi_e)
        for g in GROUPS:
            if g not in self.groups:
                continue
            p = self.groups[g]
            items = p["joints"] if g == "encoders" else p["links"] if g != "modal" else range(2 * N)
            for k, i in enumerate(items):
                c = np.zeros(2 * N)
                if g == "encoders":
                    c[i] = 1.0
                    name = f"joint{i + 1}_encoder"
                elif g == "tip_deflection":
                    c[2 + 2 * i: 4 + 2 * i] = phi[i]
                    name = f"link{i + 1}_tip_deflection"
                elif g == "tip_slope":
                    c[2 + 2 * i: 4 + 2 * i] = dphi[i]
                    name = f"link{i + 1}_tip_slope"
                elif g == "tip_gyros":
                    c[N + 0] = 1.0
                    c[N + 2: N + 4] = dphi[0]
                    if i == 1:
                        c[N + 1] = 1.0
                        c[N + 4: N + 6] = dphi[1]
                    name = f"link{i + 1}_tip_gyro"
                else:
                    c[i] = 1.0
                    name = (COORD_NAMES[i] if i < N else COORD_NAMES[i - N] + "_rate")
                c.setflags(write=False)
                out.append(Channel(name, g, int(i), c, p["rate"], p["latency"], p["noise"][k],
                                   p["bias"][k], p["quantum"], p["offset"][k]))
        return out

    @property
    def is_exact_state(self) -> bool:
        """Every coordinate and rate measured without error, at every sample, without delay:
        the estimate is the measurement (the limit of any estimator as the noise goes to 0)."""
        p = self.groups.get("modal")
        return (p is not None and p["rate"] == math.inf and p["latency"] == 0.0
                and not any(p["noise"]) and not any(p["bias"]) and p["quantum"] == 0.0)

    @property
    def max_latency(self) -> float:
        return max((p["latency"] for p in self.groups.values()), default=0.0)


def channel_topic(channel: "Channel") -> str:
    """The topic a driver in sensor mode publishes a channel on (docs/estimator.md): encoders
    together as sensor_msgs/JointState, each link sensor on its own (geometry_msgs/PointStamped
    for a deflection, Vector3Stamped for a slope, sensor_msgs/Imu for a gyro)."""
    if channel.group == "encoders":
        return "flexarm/sensors/joint_encoders"
    return f"flexarm/sensors/{channel.name}"


class GroupClock:
    """When a sensor group is read: at its nominal times t0 + k * period, at the first loop
    sample at or after each (period 0: every sample); a reading stamped s arrives at s + latency.
    Shared by the simulated sensors and by an estimator that must know which readings to wait
    for (lock-step)."""

    def __init__(self, period_ns: int, latency_ns: int, t0_ns: int = 0):
        self.period_ns, self.latency_ns = int(period_ns), int(latency_ns)
        self.next_ns = int(t0_ns)

    def due(self, t_ns: int) -> bool:
        """Whether the group is read at loop sample t_ns (advances the clock if so)."""
        if t_ns < self.next_ns:
            return False
        nxt = self.next_ns + self.period_ns
        self.next_ns = nxt if nxt > t_ns else t_ns + self.period_ns
        return True


def group_clocks(channels, t0_ns: int = 0) -> dict:
    """{group: GroupClock} of the channels' groups, in `GROUPS` order."""
    out = {}
    for g in GROUPS:
        ch = [c for c in channels if c.group == g]
        if ch:
            c = ch[0]
            out[g] = GroupClock(0 if math.isinf(c.rate_hz) else c.period_ns, c.latency_ns, t0_ns)
    return out


# ---------------------------------------------------------------------------------- reading
class _Reader:
    def __init__(self, src: str):
        self.src = src

    def fail(self, key: str, msg: str):
        raise ParameterError(f"{self.src}: {key}: {msg}")

    def keys(self, data, key: str, allowed) -> None:
        if not isinstance(data, dict):
            self.fail(key, f"expected a mapping, got {data!r}")
        for k in data:
            if k not in allowed:
                self.fail(f"{key}.{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def quantity(self, data, key: str, dim: str, *, nonneg=True, positive=False, length=None,
                 allow_inf=False):
        """A number (or list of ``length``) in SI: {value, unit} with a unit of ``dim``, or bare."""
        v, scale = data, 1.0
        if isinstance(v, dict):
            self.keys(v, key, ("value", "unit"))
            if "value" not in v:
                self.fail(key, f"missing 'value' in {v!r}")
            u = v.get("unit")
            if u not in _UNITS or _UNITS[u][0] != dim:
                ok = sorted(n for n, (d, _) in _UNITS.items() if d == dim)
                self.fail(f"{key}.unit", f"{u!r} is not a unit of {dim} ({', '.join(ok)})")
            scale = _UNITS[u][1]
            v = v["value"]
        vals = v if isinstance(v, (list, tuple)) else [v]
        if length is not None and isinstance(v, (list, tuple)) and len(vals) != length:
            self.fail(key, f"expected {length} values, got {v!r}")
        out = []
        for x in vals:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                if allow_inf and x in ("inf", ".inf"):
                    x = math.inf
                else:
                    self.fail(key, f"expected a number, got {x!r}")
            try:
                x = float(x)
            except OverflowError:    # a YAML integer beyond the float range (1 and 400 zeros)
                if not allow_inf:
                    self.fail(key, f"must be finite, got {x!r}")
                x = math.inf if x > 0 else -math.inf
            if math.isnan(x) or (math.isinf(x) and not allow_inf):
                self.fail(key, f"must be finite, got {x!r}")
            if positive and not x > 0:
                self.fail(key, f"must be > 0, got {x!r}")
            if nonneg and x < 0:
                self.fail(key, f"must be >= 0, got {x!r}")
            out.append(x * scale)
        if length is None:
            return out[0]
        return out * length if len(out) == 1 else out


_GROUP_KEYS = ("joints", "links", "rate", "latency", "noise", "noise_density", "bias",
               "quantization", "resolution", "offset", "part")


def _read_group(r: _Reader, g: str, data) -> dict:
    key = f"sensors.{g}"
    r.keys(data, key, _GROUP_KEYS)
    if g == "modal":
        dim = None
        n, members = 2 * N, list(range(2 * N))
    else:
        dim = _MEASURED[g]
        which = "joints" if g == "encoders" else "links"
        other = "links" if which == "joints" else "joints"
        if other in data:
            r.fail(f"{key}.{other}", f"not a key of {g} (use {which})")
        members = data.get(which, [1, 2])
        if (not isinstance(members, list) or not members or len(set(members)) != len(members)
                or any(m not in (1, 2) or isinstance(m, bool) for m in members)):
            r.fail(f"{key}.{which}", f"expected a list of distinct numbers from [1, 2], got {members!r}")
        members = [m - 1 for m in members]
        n = len(members)
    p = {"joints" if g == "encoders" else "links": members}
    if "rate" not in data:
        r.fail(f"{key}.rate", "missing key")
    p["rate"] = r.quantity(data["rate"], f"{key}.rate", "frequency", positive=True,
                           allow_inf=g == "modal")
    p["latency"] = r.quantity(data.get("latency", 0.0), f"{key}.latency", "time")

    def per_channel(name, d):
        if name not in data:
            return [0.0] * n
        if g == "modal":
            v = data[name]
            if (v.get("value") if isinstance(v, dict) else v) not in (0, 0.0):
                r.fail(f"{key}.{name}", f"modal coordinates are the ideal case: only 0 is "
                       f"allowed, got {v!r}")
            return [0.0] * n
        return r.quantity(data[name], f"{key}.{name}", d, nonneg=name != "bias"
                          and name != "offset", length=n)

    if "noise" in data and "noise_density" in data:
        r.fail(f"{key}.noise_density", "give noise or noise_density, not both")
    if "noise_density" in data and g != "modal":
        nd = per_channel("noise_density", _DENSITY[dim])
        if p["rate"] == math.inf:
            r.fail(f"{key}.rate", "noise_density needs a finite rate")
        p["noise"] = [x * math.sqrt(p["rate"] / 2.0) for x in nd]   # bandwidth = Nyquist
    else:
        p["noise"] = per_channel("noise", dim)
    p["bias"] = per_channel("bias", dim)
    p["offset"] = [0.0] * n
    if "offset" in data:
        if g != "encoders":
            r.fail(f"{key}.offset", "only encoders have a calibrated offset (use bias)")
        p["offset"] = per_channel("offset", dim)
    if "resolution" in data and "quantization" in data:
        r.fail(f"{key}.resolution", "give resolution or quantization, not both")
    if "resolution" in data:
        if g != "encoders":
            r.fail(f"{key}.resolution", "bits per turn are for encoders (use quantization)")
        bits = r.quantity(data["resolution"], f"{key}.resolution", "bits", positive=True)
        if bits != int(bits) or bits > 40:
            r.fail(f"{key}.resolution", f"expected a whole number of bits <= 40, got {bits!r}")
        p["quantum"] = 2 * math.pi / 2 ** int(bits)
    elif "quantization" in data and g != "modal":
        p["quantum"] = r.quantity(data["quantization"], f"{key}.quantization", dim)
    else:
        p["quantum"] = 0.0
    if "part" in data and not isinstance(data["part"], str):
        r.fail(f"{key}.part", f"expected a string, got {data['part']!r}")
    return p


def _read_tuning(r: _Reader, data) -> EstimatorTuning:
    key = "sensors.estimator"
    r.keys(data, key, ("joint_accel_noise", "modal_accel_noise", "gyro_bias_std",
                       "gyro_bias_walk", "deflection_bias_std", "deflection_bias_walk",
                       "history", "max_delta_std"))
    d = EstimatorTuning()
    return EstimatorTuning(
        joint_accel_noise=r.quantity(data.get("joint_accel_noise", d.joint_accel_noise),
                                     f"{key}.joint_accel_noise", "accel_density", positive=True),
        modal_accel_noise=r.quantity(data.get("modal_accel_noise", d.modal_accel_noise),
                                     f"{key}.modal_accel_noise", "accel_density", positive=True),
        gyro_bias_std=r.quantity(data.get("gyro_bias_std", 0.0), f"{key}.gyro_bias_std", "rate"),
        gyro_bias_walk=r.quantity(data.get("gyro_bias_walk", 0.0), f"{key}.gyro_bias_walk",
                                  "rate_walk"),
        deflection_bias_std=r.quantity(data.get("deflection_bias_std", 0.0),
                                       f"{key}.deflection_bias_std", "length"),
        deflection_bias_walk=r.quantity(data.get("deflection_bias_walk", 0.0),
                                        f"{key}.deflection_bias_walk", "length_walk"),
        history=r.quantity(data.get("history", d.history), f"{key}.history", "time",
                           positive=True),
        max_delta_std=r.quantity(data.get("max_delta_std", d.max_delta_std),
                                 f"{key}.max_delta_std", "length", positive=True))


def load_sensors(name_or_path="ideal") -> SensorConfig:
    """Load a sensor file by name (``ideal``, ``realistic``) or path; validated once."""
    name = str(name_or_path)
    cand = SENSOR_DIR / f"{name}.yaml"
    p = cand if cand.is_file() else find_config(name)
    r = _Reader(p.name)
    root = load_yaml(p)
    r.keys(root, "", ("sensors",))
    if "sensors" not in root:
        r.fail("sensors", "missing key")
    s = root["sensors"]
    r.keys(s, "sensors", ("name", "description", "seed", "estimator") + GROUPS)
    seed = s.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        r.fail("sensors.seed", f"expected a non-negative integer, got {seed!r}")
    groups = {g: _read_group(r, g, s[g]) for g in GROUPS if g in s}
    if not groups:
        r.fail("sensors", "no sensor group (one of: " + ", ".join(GROUPS) + ")")
    if "modal" in groups and len(groups) > 1:
        r.fail("sensors.modal", "the modal (ideal) group measures everything: use it alone")
    tuning = _read_tuning(r, s.get("estimator", {}))
    if tuning.history <= max(p["latency"] for p in groups.values()):
        r.fail("sensors.estimator.history", f"{tuning.history!r} s must exceed the largest "
               "latency, or late measurements are lost")
    return SensorConfig(str(s.get("name", p.stem)), str(p), int(seed), groups, tuning)
