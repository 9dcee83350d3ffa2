"""Fixed-layout CDR codec for the messages of the topic contract (no rclpy needed).

The nodes publish and subscribe *serialized* messages (rclpy ``Publisher.publish(bytes)`` and
``create_subscription(..., raw=True)``), so per-message work stays off the Python object layer.
A JointState whose names are fixed has a fixed byte layout (XCDR1 "plain CDR", little endian,
as Fast DDS writes it for ROS 2 Jazzy):

    offset  0  encapsulation  00 01 00 00           (CDR_LE; 00 00 = CDR_BE)
    data    0  header.stamp.sec      int32          (data offsets count from byte 4)
            4  header.stamp.nanosec  uint32
            8  header.frame_id       uint32 length (incl. NUL), bytes, NUL
               name                  uint32 count, then per name: align 4, uint32 length, bytes, NUL
               position              align 4, uint32 count, [align 8, float64 * count]
               velocity, effort      the same

so `JointStateCodec` precomputes a template once and per message writes only the stamp and the
doubles into it (`encode`), and parses with fixed offsets after checking every structural byte
(`decode`: length, encapsulation, frame_id, names, counts; alignment padding is not compared,
Fast DDS leaves it uninitialised). A message that does not have the expected layout goes through
the general parser `decode_joint_state`, which accepts any valid JointState (either byte order,
any frame_id, names in any order or with extra joints) and raises `CdrError` with the reason if
the message is malformed or lacks the expected names/values. Nothing here ever crashes on bad
input: every failure is a `CdrError`.

Also: `encode_clock` (rosgraph_msgs/Clock) and `Float64ArrayCodec` (std_msgs/Float64MultiArray
with an empty layout, the ros2_control JointGroupEffortController input), `CovarianceCodec` (a
Float64MultiArray covariance carrying its estimate's stamp).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .contract import Reject

ENCAP_CDR_BE = b"\x00\x00"
ENCAP_CDR_LE = b"\x00\x01"
_HDR = 4                 # encapsulation header length; CDR alignment is relative to its end
_NS = 1_000_000_000
_INT32_MIN, _INT32_MAX = -2 ** 31, 2 ** 31 - 1
_MAX_SEQ = 1 << 20       # sanity bound on a sequence length in a received message

JOINT_STATE_FIELDS = ("position", "velocity", "effort")


class CdrError(ValueError):
    """A serialized message cannot be used; the message says why. ``reason`` names the kind (a
    `contract.Reject`, the nodes' rejection counters): ``malformed`` here, ``names``
    (`NamesError`) and ``length`` (`LengthError`) in the subclasses."""

    reason = Reject.MALFORMED


def split_stamp(stamp_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of a stamp in integer nanoseconds (nanosec in [0, 1e9), like rclpy Time)."""
    sec, nsec = divmod(int(stamp_ns), _NS)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise CdrError(f"stamp {stamp_ns} ns does not fit builtin_interfaces/Time (int32 sec)")
    return sec, nsec


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time (the nodes' time: t = ns * 1e-9)."""
    return sec * _NS + nanosec


# ------------------------------------------------------------------------------- writing
class _Writer:
    """Little-endian CDR writer (padding written as zeros); records offsets of double arrays."""

    def __init__(self):
        self.buf = bytearray(ENCAP_CDR_LE + b"\x00\x00")
        self.padding = []        # (start, end) of alignment padding (other writers: any bytes)

    def align(self, n: int) -> None:
        pad = (-(len(self.buf) - _HDR)) % n
        if pad:
            self.padding.append((len(self.buf), len(self.buf) + pad))
        self.buf += b"\x00" * pad

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<I", v)

    def i32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<i", v)

    def string(self, s: str) -> None:
        b = s.encode("utf-8")
        self.u32(len(b) + 1)
        self.buf += b + b"\x00"

    def doubles(self, values) -> int:
        """A sequence<float64>; returns the byte offset of the first double (or -1 if empty)."""
        values = list(values)
        self.u32(len(values))
        if not values:
            return -1
        self.align(8)
        off = len(self.buf)
        self.buf += struct.pack(f"<{len(values)}d", *values)
        return off


def encode_joint_state(stamp_ns: int, names: Sequence[str], position=(), velocity=(), effort=(),
                       frame_id: str = "") -> bytes:
    """Serialize a sensor_msgs/JointState (general, slow path: tests and tools)."""
    sec, nsec = split_stamp(stamp_ns)
    w = _Writer()
    w.i32(sec)
    w.u32(nsec)
    w.string(frame_id)
    w.u32(len(names))
    for n in names:
        w.string(n)
    for arr in (position, velocity, effort):
        w.doubles(np.asarray(arr, float).ravel().tolist())
    return bytes(w.buf)


# ------------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class JointStateRecord:
    """A decoded sensor_msgs/JointState."""

    stamp_ns: int
    frame_id: str
    names: tuple
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


class _Reader:
    def __init__(self, buf):
        self.buf = memoryview(buf).cast("B") if not isinstance(buf, (bytes, bytearray)) else buf
        if len(self.buf) < _HDR:
            raise CdrError(f"truncated message: {len(self.buf)} bytes, no CDR header")
        enc = bytes(self.buf[0:2])
        if enc == ENCAP_CDR_LE:
            self.e = "<"
        elif enc == ENCAP_CDR_BE:
            self.e = ">"
        else:
            raise CdrError(f"unsupported CDR encapsulation {enc.hex()} (expected plain CDR "
                           "00 00 or 00 01)")
        self.pos = _HDR

    def align(self, n: int) -> None:
        self.pos += (-(self.pos - _HDR)) % n

    def _need(self, n: int, what: str) -> None:
        if self.pos + n > len(self.buf):
            raise CdrError(f"truncated message: {what} needs {n} bytes at offset {self.pos}, "
                           f"message has {len(self.buf)}")

    def u32(self, what: str) -> int:
        self.align(4)
        self._need(4, what)
        (v,) = struct.unpack_from(self.e + "I", self.buf, self.pos)
        self.pos += 4
        return v

    def i32(self, what: str) -> int:
        self.align(4)
        self._need(4, what)
        (v,) = struct.unpack_from(self.e + "i", self.buf, self.pos)
        self.pos += 4
        return v

    def string(self, what: str) -> str:
        n = self.u32(f"length of {what}")
        if n == 0:
            return ""          # tolerated (some writers send 0 for an empty string)
        self._need(n, what)
        raw = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        if raw[-1] != 0:
            raise CdrError(f"{what}: string not NUL-terminated")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CdrError(f"{what}: not UTF-8 ({exc})") from None

    def seq_len(self, what: str) -> int:
        n = self.u32(f"length of {what}")
        if n > _MAX_SEQ:
            raise CdrError(f"{what}: implausible sequence length {n}")
        return n

    def doubles(self, what: str) -> np.ndarray:
        n = self.seq_len(what)
        if n == 0:
            return np.empty(0)
        self.align(8)
        self._need(8 * n, what)
        a = np.frombuffer(self.buf, dtype=self.e + "f8", count=n, offset=self.pos).astype(float)
        self.pos += 8 * n
        return a


def decode_joint_state(buf) -> JointStateRecord:
    """Parse any serialized sensor_msgs/JointState; `CdrError` (with the reason) if malformed."""
    r = _Reader(buf)
    sec = r.i32("header.stamp.sec")
    nsec = r.u32("header.stamp.nanosec")
    frame_id = r.string("header.frame_id")
    names = tuple(r.string(f"name[{i}]") for i in range(r.seq_len("name")))
    arrays = [r.doubles(f) for f in JOINT_STATE_FIELDS]
    return JointStateRecord(stamp_to_ns(sec, nsec), frame_id, names, *arrays)


# ------------------------------------------------------------------------------- fixed codec
class JointStateCodec:
    """Encode/decode JointStates with fixed ``names`` and fixed fields.

    ``fields`` lists which of position/velocity/effort carry one value per name in our layout;
    the others are empty. `encode` writes into a precomputed template; `decode` returns
    ``(stamp_ns, {field: array})`` for the ``required`` fields (default: all of ``fields``),
    from any JointState holding at least those names with the required fields filled (fast
    fixed-offset path for our own layout, the general parser otherwise), else raises `CdrError`
    saying what is wrong.
    """

    def __init__(self, names: Sequence[str], fields: Sequence[str] = JOINT_STATE_FIELDS,
                 frame_id: str = "", required: Sequence[str] | None = None):
        bad = [f for f in list(fields) + list(required or ()) if f not in JOINT_STATE_FIELDS]
        if bad:
            raise ValueError(f"unknown JointState fields {bad}")
        self.names = tuple(names)
        self.fields = tuple(f for f in JOINT_STATE_FIELDS if f in fields)
        req = self.fields if required is None else tuple(required)
        self.required = tuple(f for f in JOINT_STATE_FIELDS if f in req)
        if not set(self.required) <= set(self.fields):
            raise ValueError(f"required fields {self.required} not all in fields {self.fields}")
        self.frame_id = frame_id
        n = len(self.names)
        self.n = n
        w = _Writer()
        w.i32(0)
        w.u32(0)
        w.string(frame_id)
        w.u32(n)
        for name in self.names:
            w.string(name)
        self._fixed = []           # (start, end) of structural byte ranges to compare
        self._fixed.append((_HDR + 8, len(w.buf)))   # frame_id + names
        self.offsets = {}
        for f in JOINT_STATE_FIELDS:
            w.align(4)
            start = len(w.buf)
            off = w.doubles([0.0] * n if f in self.fields else [])
            self._fixed.append((start, start + 4))    # the count
            if off >= 0:
                self.offsets[f] = off
        self.template = bytes(w.buf)
        self.size = len(self.template)
        self.padding = tuple(w.padding)
        self._buf = bytearray(self.template)
        self._view = {f: np.frombuffer(self._buf, dtype="<f8", count=n, offset=o)
                      for f, o in self.offsets.items()}
        # compare every structural byte of the fixed ranges, but no alignment padding
        mask = np.zeros(self.size, bool)
        for a, b in self._fixed:
            mask[a:b] = True
        for a, b in self.padding:
            mask[a:b] = False
        edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.view(np.int8), [0]])))
        self._fixed_bytes = [(int(a), int(b), self.template[a:b])
                             for a, b in zip(edges[::2], edges[1::2])]
        # the same comparison as one masked integer compare (the encapsulation's first two
        # bytes too): one C-level pass over the message instead of a slice per range
        mask[0:2] = True
        self._layout_mask = int.from_bytes(np.where(mask, 0xFF, 0).astype(np.uint8).tobytes(),
                                           "little")
        self._layout_ref = int.from_bytes(self.template, "little") & self._layout_mask
        # our layout's stamp and required doubles in one unpack (the bytes in between skipped)
        fmt, at = "<iI", _HDR + 8
        for f in self.required:
            fmt += f"{self.offsets[f] - at}x{n}d"
            at = self.offsets[f] + 8 * n
        self._own = struct.Struct(fmt)

    # -- encode ---------------------------------------------------------------------------
    def encode(self, stamp_ns: int, **values) -> bytes:
        """Serialized message with ``stamp_ns`` and the given fields (missing fields: zeros)."""
        sec, nsec = split_stamp(stamp_ns)
        struct.pack_into("<iI", self._buf, _HDR, sec, nsec)
        for f, view in self._view.items():
            v = values.get(f)
            view[:] = 0.0 if v is None else v
        return bytes(self._buf)

    # -- decode ---------------------------------------------------------------------------
    def is_own_layout(self, buf) -> bool:
        """True if ``buf`` has exactly this codec's layout (stamp and values may differ): its
        length, encapsulation, frame_id, names and counts, alignment padding not compared."""
        return (len(buf) == self.size
                and int.from_bytes(buf, "little") & self._layout_mask == self._layout_ref)

    def decode_own(self, buf) -> tuple[int, tuple]:
        """(stamp_ns, the ``required`` fields' values as floats, field after field) of a
        message `is_own_layout` accepted (not checked again here: a node's subscription
        checks once, then reads)."""
        v = self._own.unpack_from(buf, _HDR)
        return v[0] * _NS + v[1], v[2:]

    def decode(self, buf) -> tuple[int, dict]:
        """(stamp_ns, {field: float64 array of len(names)}) or `CdrError`."""
        if self.is_own_layout(buf):
            sec, nsec = struct.unpack_from("<iI", buf, _HDR)
            return (sec * _NS + nsec,
                    {f: np.frombuffer(buf, dtype="<f8", count=self.n, offset=self.offsets[f])
                     for f in self.required})
        return self.select(decode_joint_state(buf))

    def select(self, rec: JointStateRecord) -> tuple[int, dict]:
        """The fields of a decoded record for this codec's names (in this codec's order)."""
        idx = index_by_name(rec.names, self.names)
        return rec.stamp_ns, {f: take_by_name(getattr(rec, f), rec.names, idx, f)
                              for f in self.required}


# ------------------------------------------------------------------------------- by name
class NamesError(CdrError):
    """The names of a JointState do not give the expected joints (duplicate, missing, extra)."""

    reason = Reject.NAMES


class LengthError(CdrError):
    """A JointState field has not one value per name."""

    reason = Reject.LENGTH


def index_by_name(names: Sequence[str], wanted: Sequence[str], exact: bool = False):
    """Indices ``idx`` with ``names[idx[j]] == wanted[j]`` (None: already in that order).

    The one reorder-by-name of the project (codecs, the command guard, run logs, plots, replay):
    a JointState may list its joints in any order (and, unless ``exact``, with extra ones).
    Raises `NamesError` for duplicate or missing names (and extra ones with ``exact``).
    """
    names, wanted = tuple(names), tuple(wanted)
    if names == wanted:
        return None
    pos = {nm: i for i, nm in enumerate(names)}
    if len(pos) != len(names):
        raise NamesError(f"duplicate joint names {list(names)}")
    missing = [nm for nm in wanted if nm not in pos]
    if missing:
        raise NamesError(f"names {list(names)} lack {missing} (expected {list(wanted)})")
    if exact and len(names) != len(wanted):
        raise NamesError(f"names {list(names)}: expected exactly {list(wanted)}")
    return np.array([pos[nm] for nm in wanted], dtype=np.intp)


def take_by_name(values, names: Sequence[str], idx, what: str = "values") -> np.ndarray:
    """``values`` (one per entry of ``names``) in the order `index_by_name` gave as ``idx``;
    `LengthError` if there is not one value per name."""
    if len(values) != len(names):
        raise LengthError(f"{what} has {len(values)} values for {len(names)} names "
                          f"{list(names)}")
    a = np.asarray(values, dtype=float)
    return a if idx is None else a[idx]


def reorder_by_name(names: Sequence[str], values, wanted: Sequence[str], what: str = "values",
                    exact: bool = False) -> np.ndarray:
    """``values`` given for ``names`` as a float array in the order of ``wanted``
    (`index_by_name` + `take_by_name`: `NamesError`, `LengthError`)."""
    return take_by_name(values, names, index_by_name(names, wanted, exact), what)


# ------------------------------------------------------------------------------- others
_CLOCK = struct.Struct("<4siI")


def encode_clock(stamp_ns: int) -> bytes:
    """Serialized rosgraph_msgs/Clock."""
    sec, nsec = split_stamp(stamp_ns)
    return _CLOCK.pack(ENCAP_CDR_LE + b"\x00\x00", sec, nsec)


def decode_clock(buf) -> int:
    """Stamp (ns) of a serialized rosgraph_msgs/Clock."""
    r = _Reader(buf)
    sec = r.i32("clock.sec")
    return stamp_to_ns(sec, r.u32("clock.nanosec"))


class Float64ArrayCodec:
    """std_msgs/Float64MultiArray with an empty layout and ``n`` data values."""

    def __init__(self, n: int):
        w = _Writer()
        w.u32(0)            # layout.dim: empty sequence
        w.u32(0)            # layout.data_offset
        self.offset = w.doubles([0.0] * n)
        self.n = n
        self._buf = bytearray(w.buf)
        self._view = np.frombuffer(self._buf, dtype="<f8", count=n, offset=self.offset)

    def encode(self, values) -> bytes:
        self._view[:] = values
        return bytes(self._buf)


def decode_float64_multiarray(buf) -> tuple[list, int, np.ndarray]:
    """(dims [(label, size, stride)], data_offset, data) of a serialized Float64MultiArray."""
    r = _Reader(buf)
    dims = []
    for i in range(r.seq_len("layout.dim")):
        dims.append((r.string(f"layout.dim[{i}].label"), r.u32("size"), r.u32("stride")))
    data_offset = r.u32("layout.data_offset")
    return dims, data_offset, r.doubles("data")


COVARIANCE_LEAD = 2     # data_offset of a `CovarianceCodec` message: [stamp sec, stamp nanosec]


class CovarianceCodec:
    """std_msgs/Float64MultiArray of an n x n covariance with the stamp of the estimate it
    belongs to (the type has no header): layout.dim = [("row", n, n*n), ("col", n, n)],
    layout.data_offset = 2, data = [sec, nanosec, P row-major]. The two leading elements are
    what data_offset declares padding, so a reader of the layout finds P where it says; stamps
    pair the covariance with the estimate's JointStates even when a message is lost (pairing by
    count would shift every later row). `decode_covariance` reads it back."""

    def __init__(self, n: int):
        w = _Writer()
        w.u32(2)
        for label, size, stride in (("row", n, n * n), ("col", n, n)):
            w.string(label)
            w.u32(size)
            w.u32(stride)
        w.u32(COVARIANCE_LEAD)
        self.offset = w.doubles([0.0] * (COVARIANCE_LEAD + n * n))
        self.n = n
        self._buf = bytearray(w.buf)
        self._view = np.frombuffer(self._buf, dtype="<f8", count=COVARIANCE_LEAD + n * n,
                                   offset=self.offset)

    def encode(self, stamp_ns: int, P) -> bytes:
        sec, nsec = split_stamp(stamp_ns)
        self._view[0], self._view[1] = sec, nsec      # exact: both < 2**53
        self._view[COVARIANCE_LEAD:] = np.asarray(P, float).ravel()
        return bytes(self._buf)


def decode_covariance(buf) -> tuple[int, np.ndarray]:
    """(stamp_ns, P (n, n)) of a `CovarianceCodec` message; `CdrError` for another layout."""
    dims, off, data = decode_float64_multiarray(buf)
    if off != COVARIANCE_LEAD or len(dims) != 2 or dims[0][1] != dims[1][1] \
            or len(data) != off + dims[0][1] * dims[1][1]:
        raise LengthError(f"not a stamped covariance (data_offset {off}, dims {dims}, "
                          f"{len(data)} values)")
    n = dims[0][1]
    return stamp_to_ns(int(data[0]), int(data[1])), np.array(data[off:]).reshape(n, n)


# ------------------------------------------------------------------------------- sensor readings
# The link sensors' standard messages (flexarm_plant.sensor_messages): a std_msgs/Header, then
# only float64 fields (fixed arrays have no length in CDR), so the reading is the k-th double
# after the header. (index of the used field, doubles the type has after its header)
SENSOR_FIELDS = {
    "geometry_msgs/msg/PointStamped": (1, 3),       # point.y of point (x, y, z)
    "geometry_msgs/msg/Vector3Stamped": (2, 3),     # vector.z
    # orientation (4), orientation_covariance (9), angular_velocity (3) -> its z, ... (3, 9)
    "sensor_msgs/msg/Imu": (15, 4 + 9 + 3 + 9 + 3 + 9),
}


class StampedDoublesCodec:
    """Encode a stamped message of `SENSOR_FIELDS` (a Header, then only float64) from a
    template: per message only the stamp and the reading are written (the plant node in sensor
    mode, five readings a sample: building rclpy message objects cost ~100 us each)."""

    def __init__(self, type_name: str, frame_id: str, values):
        self.index, self.count = SENSOR_FIELDS[type_name]
        values = [float(v) for v in values]
        if len(values) != self.count:
            raise ValueError(f"{type_name}: {self.count} float64 after the header, got "
                             f"{len(values)}")
        w = _Writer()
        w.i32(0)
        w.u32(0)
        w.string(frame_id)
        w.align(8)
        self._at = len(w.buf) + 8 * self.index
        w.buf += struct.pack(f"<{self.count}d", *values)
        self._buf = bytearray(w.buf)

    def encode(self, stamp_ns: int, value: float) -> bytes:
        sec, nsec = split_stamp(stamp_ns)
        struct.pack_into("<iI", self._buf, _HDR, sec, nsec)
        struct.pack_into("<d", self._buf, self._at, value)
        return bytes(self._buf)


def decode_stamped_double(buf, index: int, count: int) -> tuple[int, float]:
    """(header stamp in ns, the ``index``-th of the ``count`` float64 after the header) of a
    serialized stamped message of `SENSOR_FIELDS` (the estimator node, per reading: a sixth of
    the time of rclpy's deserialize_message of an Imu, 14 against 84 us measured at load 7-11).
    `CdrError` if it is not that long."""
    r = _Reader(buf)
    sec = r.i32("header.stamp.sec")
    nsec = r.u32("header.stamp.nanosec")
    r.string("header.frame_id")
    r.align(8)
    r._need(8 * count, f"{count} float64 after the header")
    (v,) = struct.unpack_from(r.e + "d", r.buf, r.pos + 8 * index)
    return stamp_to_ns(sec, nsec), v


# ------------------------------------------------------------------------------- feedback command
# flexarm_msgs/msg/FeedbackCommand (flexarm_msgs/msg/FeedbackCommand.msg; contract.FEEDBACK_COMMAND):
#
#     std_msgs/Header header      stamp = the answered state's (t0), frame_id ""
#     string[] joint_names        joint1, joint2 (rows of k, entries of tau0 and tau_t)
#     string[] state_names        the 12 names of x0's entries (feedback.STATE_NAMES)
#     float64[] tau0, x0, k, tau_t   2, 12, 24 (row-major 2 x 12), 2 values
#
# With the names fixed the layout is fixed, so `FeedbackCodec` writes the stamp and the 40
# doubles into a precomputed template (as `JointStateCodec` does) and reads our own layout at
# fixed offsets; anything else goes through the general parser, which also accepts the joints
# and states listed in another order (rows/columns reordered by name).
class FeedbackCodec:
    """Encode/decode FeedbackCommand messages with fixed ``joint_names`` and ``state_names``."""

    ARRAYS = ("tau0", "x0", "k", "tau_t")

    def __init__(self, joint_names: Sequence[str], state_names: Sequence[str],
                 frame_id: str = ""):
        self.joint_names, self.state_names = tuple(joint_names), tuple(state_names)
        nj, ns = len(self.joint_names), len(self.state_names)
        self.lengths = {"tau0": nj, "x0": ns, "k": nj * ns, "tau_t": nj}
        w = _Writer()
        w.i32(0)
        w.u32(0)
        w.string(frame_id)
        for names in (self.joint_names, self.state_names):
            w.u32(len(names))
            for name in names:
                w.string(name)
        fixed = [(_HDR + 8, len(w.buf))]             # frame_id and both name lists
        self.offsets = {}
        for a in self.ARRAYS:
            w.align(4)
            fixed.append((len(w.buf), len(w.buf) + 4))  # the count
            self.offsets[a] = w.doubles([0.0] * self.lengths[a])
        self.template = bytes(w.buf)
        self.size = len(self.template)
        self.padding = tuple(w.padding)
        # structural bytes to compare on decode (alignment padding excluded: other writers
        # leave it uninitialised)
        mask = np.zeros(self.size, bool)
        for a, b in fixed:
            mask[a:b] = True
        for a, b in w.padding:
            mask[a:b] = False
        self._fixed_idx = np.flatnonzero(mask)
        self._fixed_ref = np.frombuffer(self.template, np.uint8)[self._fixed_idx]
        # the four arrays as slices of one float64 span (each count + padding is 8 bytes)
        first = self.offsets[self.ARRAYS[0]]
        self._span = (first, (self.size - first) // 8)
        self._slices = {a: slice((o - first) // 8, (o - first) // 8 + self.lengths[a])
                        for a, o in self.offsets.items()}
        self._buf = bytearray(self.template)
        self._view = {a: np.frombuffer(self._buf, dtype="<f8", count=self.lengths[a],
                                       offset=o) for a, o in self.offsets.items()}

    def encode(self, cmd) -> bytes:
        """Serialized message of a `feedback.FeedbackCommand` (K written row-major)."""
        sec, nsec = split_stamp(cmd.stamp_ns)
        struct.pack_into("<iI", self._buf, _HDR, sec, nsec)
        self._view["tau0"][:] = cmd.tau0
        self._view["x0"][:] = cmd.x0
        self._view["k"][:] = np.asarray(cmd.K, float).reshape(-1)
        self._view["tau_t"][:] = cmd.tau_t
        return bytes(self._buf)

    def is_own_layout(self, buf) -> bool:
        if len(buf) != self.size or buf[0:2] != ENCAP_CDR_LE:
            return False
        return bool((np.frombuffer(buf, np.uint8)[self._fixed_idx] == self._fixed_ref).all())

    def decode(self, buf):
        """`feedback.FeedbackCommand` (arrays copied) or `CdrError` (`NamesError`,
        `LengthError`) saying what is wrong."""
        from .feedback import FeedbackCommand
        nj, ns = len(self.joint_names), len(self.state_names)
        if self.is_own_layout(buf):
            sec, nsec = struct.unpack_from("<iI", buf, _HDR)
            # one copy of the span; the arrays are views of it (writeable, not of the buffer)
            v = np.frombuffer(buf, dtype="<f8", count=self._span[1],
                              offset=self._span[0]).astype(float)
            sl = self._slices
            return FeedbackCommand(stamp_to_ns(sec, nsec), v[sl["tau0"]], v[sl["x0"]],
                                   v[sl["k"]].reshape(nj, ns), v[sl["tau_t"]])
        r = _Reader(buf)
        sec = r.i32("header.stamp.sec")
        nsec = r.u32("header.stamp.nanosec")
        r.string("header.frame_id")
        joints = tuple(r.string(f"joint_names[{i}]") for i in range(r.seq_len("joint_names")))
        states = tuple(r.string(f"state_names[{i}]") for i in range(r.seq_len("state_names")))
        arr = {a: r.doubles(a) for a in self.ARRAYS}
        ji = index_by_name(joints, self.joint_names, exact=True)
        si = index_by_name(states, self.state_names, exact=True)
        ji = np.arange(nj) if ji is None else ji
        si = np.arange(ns) if si is None else si
        for a in self.ARRAYS:
            if len(arr[a]) != self.lengths[a]:
                raise LengthError(f"{a} has {len(arr[a])} values, expected {self.lengths[a]} "
                                  f"(for {nj} joint_names and {ns} state_names)")
        k = arr["k"].reshape(nj, ns)[np.ix_(ji, si)]
        return FeedbackCommand(stamp_to_ns(sec, nsec), arr["tau0"][ji], arr["x0"][si],
                               np.ascontiguousarray(k), arr["tau_t"][ji])


_FEEDBACK_CODEC = None


def _feedback_codec() -> FeedbackCodec:
    global _FEEDBACK_CODEC
    if _FEEDBACK_CODEC is None:
        from .feedback import STATE_NAMES
        from .robot import JOINT_NAMES
        _FEEDBACK_CODEC = FeedbackCodec(JOINT_NAMES, STATE_NAMES)
    return _FEEDBACK_CODEC


def encode_feedback(cmd) -> bytes:
    """Serialized flexarm_msgs/FeedbackCommand of a `feedback.FeedbackCommand` (joint1, joint2;
    `feedback.STATE_NAMES`). Not reentrant across threads (one template buffer)."""
    return _feedback_codec().encode(cmd)


def decode_feedback(data):
    """`feedback.FeedbackCommand` of a serialized flexarm_msgs/FeedbackCommand. Raises `CdrError`
    (with the reason) if it is malformed, `NamesError` if it does not carry exactly our joints
    and states (any order is fine), `LengthError` if an array has not its length."""
    return _feedback_codec().decode(data)
