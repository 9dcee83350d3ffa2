"""check_driver: does a running driver (real arm or simulated plant) keep the flexarm contract?

    scripts/check_driver [--duration S] [--rate HZ] [--sim-time] [--json PATH] [--namespace NS]
                         [--commands [--test-torque NM]] [--ros-args -r joint_states:=/my/js ...]

Passive by default: it only subscribes (and reads the ROS graph); it never publishes a command.
It listens to the two state topics for ``--duration`` seconds and reports point by point (PASS /
WARN / FAIL / SKIP, each with the measured value) what docs/hardware.md requires. With
``--commands`` it then sends a few small test commands of each kind the driver takes and checks
the apply rule, the hold and the soft stop (check_commands.py: <kind>.apply, .hold, .ramp,
feedback.evaluation):

  <topic>.topic     exactly one publisher, of type sensor_msgs/msg/JointState
  <topic>.qos       the publisher matches the controller's reader (reliable) and is volatile
                    (transient-local: WARN, a late joiner is sent stale history)
  <topic>.samples   messages arrive (and are well-formed CDR)
  <topic>.names     names exactly joint1, joint2 / link1_mode1 ... link2_mode2, in that order
  <topic>.lengths   position (and effort on joint_states) has one value per name
  <topic>.velocity  velocity has one value per name (elastic: empty is a WARN: the controller
                    then estimates delta' by a backward difference)
  <topic>.finite    every value is finite
  <topic>.stamps    header.stamp strictly increasing (and non-zero)
  <topic>.rate      stamp rate (and, in real time, delivery rate) within --rate-tol of --rate
  <topic>.jitter    p99 of |stamp interval - median interval| within --jitter-tol periods;
                    intervals longer than 1.5 median intervals (lost samples) <= 1 %
  <topic>.latency   receive time - stamp (p50, p99, min): stamps are the ROS time of the sample
                    (SKIP with --sim-time)
  pairing           joint_states and elastic_states carry the same stamps
  command_input     someone subscribes flexarm/effort_command (JointState),
                    effort_controller/commands (Float64MultiArray) or flexarm/feedback_command
                    (flexarm_msgs/msg/FeedbackCommand), QoS compatible with the controller's writer
  diagnostics       /diagnostics is published, with a rejected_commands counter (WARN if not)
  clock             (--sim-time only) /clock is published (WARN if not)

Exit code: 0 if nothing FAILs (WARNs allowed), 1 otherwise, 2 on a usage error.
Per-message work while listening is an append of the serialized bytes and the middleware's
timestamps; everything is decoded (flexarm_msgs_cfg.cdr) after the listening window.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES

from ..cli_args import OneLineParser

PASS, WARN, FAIL, SKIP = "PASS", "WARN", "FAIL", "SKIP"
JOINT_STATE_TYPE = contract.TOPICS["joint_states"].type
STATE_TOPICS = ("joint_states", "elastic_states")
EXPECTED_NAMES = {"joint_states": tuple(JOINT_NAMES), "elastic_states": tuple(MODE_NAMES)}
READER_DEPTH = 100_000        # the checker's history: never overwrites what it has not taken
GAP_FACTOR = 1.5              # an interval > 1.5 median intervals is a lost sample
MAX_GAP_FRACTION = 0.01
MIN_SAMPLES = 10
MIN_PAIRING = 0.99
DISCOVERY_GRACE = 1.5          # s to wait for the other state topic once one is seen


@dataclass
class Check:
    id: str
    status: str
    measured: str
    requirement: str
    detail: str = ""


@dataclass
class TopicCapture:
    key: str
    name: str                      # fully resolved topic name
    publishers: list = field(default_factory=list)
    data: list = field(default_factory=list)        # serialized messages
    recv: list = field(default_factory=list)        # received_timestamp [ns] (middleware)
    src: list = field(default_factory=list)         # source_timestamp [ns] (writer)
    seq: list = field(default_factory=list)         # publication sequence number
    reader_reliable: bool = True

    def on_message(self, data, info) -> None:
        self.data.append(data)
        self.recv.append(info.get("received_timestamp") or time.time_ns())
        self.src.append(info.get("source_timestamp") or 0)
        self.seq.append(info.get("publication_sequence_number") or 0)


# ------------------------------------------------------------------------------ formatting
def _fmt_ms(x_ns: float) -> str:
    return f"{x_ns * 1e-6:.3f} ms"


def _fmt_us(x_ns: float) -> str:
    return f"{x_ns * 1e-3:.0f} us"


def _fmt_lat(ms: float) -> str:
    return f"{ms:.3f} ms" if abs(ms) < 1e4 else f"{ms * 1e-3:.6g} s"


def _pct(a, q) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def _policy(p) -> str:
    return getattr(p, "name", str(p)).lower()


def _endpoint(info) -> str:
    ns = info.node_namespace or "/"
    return (ns.rstrip("/") + "/" + info.node_name) if info.node_name else "?"


def _qos_text(q) -> str:
    return f"{_policy(q.reliability)}, {_policy(q.durability)}"


# ------------------------------------------------------------------------------ graph checks
def check_topic(cap: TopicCapture) -> Check:
    req = f"exactly one publisher of {cap.name}, type {JOINT_STATE_TYPE}"
    pubs = cap.publishers
    if not pubs:
        return Check(f"{cap.key}.topic", FAIL, f"no publisher of {cap.name}", req)
    types = sorted({p.topic_type for p in pubs})
    nodes = ", ".join(_endpoint(p) for p in pubs)
    measured = f"{len(pubs)} publisher(s) ({nodes}), type {', '.join(types)}"
    if types != [JOINT_STATE_TYPE]:
        return Check(f"{cap.key}.topic", FAIL, measured, req)
    if len(pubs) > 1:
        return Check(f"{cap.key}.topic", FAIL, measured, req,
                     "several writers interleave their samples: the controller sees stamps "
                     "jump back and forth")
    return Check(f"{cap.key}.topic", PASS, measured, req)


def check_qos(cap: TopicCapture) -> Check:
    """Reliable (else the controller's reliable reader does not match); volatile, as the
    contract says: a transient-local writer still matches, but replays its history to a late
    joiner (stale states taken for live ones), so it is a WARN."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    reader = contract.qos("reader")
    req = (f"compatible with the controller's reader ({_qos_text(reader)}, keep-last "
           f"{reader.depth}): a reliable writer, volatile (keep-last, small depth)")
    if not cap.publishers:
        return Check(f"{cap.key}.qos", FAIL, "no publisher", req)
    bad, warn, measured = [], [], []
    for p in cap.publishers:
        q = p.qos_profile
        measured.append(f"{_qos_text(q)} ({_endpoint(p)})")
        if q.reliability != ReliabilityPolicy.RELIABLE:
            bad.append(f"reliability {_policy(q.reliability)}: the controller's reliable reader "
                       "does not match it")
        if q.durability == DurabilityPolicy.TRANSIENT_LOCAL:
            warn.append("transient-local: a subscriber that joins late is sent a backlog of "
                        "stale states (the contract is volatile)")
    st = FAIL if bad else WARN if warn else PASS
    return Check(f"{cap.key}.qos", st, "; ".join(measured), req, "; ".join(bad + warn))


def check_command_input(node, cmd_topic: str, arr_topic: str, fb_topic: str = "") -> Check:
    """Someone must read the commands, with a QoS the controller's writer (reliable, volatile)
    matches: any reliability, but not transient-local durability."""
    from rclpy.qos import DurabilityPolicy
    writer = contract.qos("data")
    fb_type = contract.TOPICS["feedback_command"].type
    req = (f"a subscription of {cmd_topic} ({JOINT_STATE_TYPE}), {arr_topic} "
           f"(std_msgs/msg/Float64MultiArray) or {fb_topic} ({fb_type}); the controller's "
           f"writer is {_qos_text(writer)}")
    found, bad = [], []
    for topic, typ in ((cmd_topic, JOINT_STATE_TYPE),
                       (arr_topic, contract.TOPICS["effort_controller_commands"].type),
                       (fb_topic, fb_type)):
        if not topic:
            continue
        for s in node.get_subscriptions_info_by_topic(topic):
            what = f"{_endpoint(s)} on {topic} ({_qos_text(s.qos_profile)})"
            if s.topic_type != typ:
                bad.append(f"{what}: type {s.topic_type}, expected {typ}")
            elif s.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL:
                bad.append(f"{what}: durability transient_local never matches the controller's "
                           "volatile writer")
            else:
                found.append(what)
    if found:
        return Check("command_input", PASS, "; ".join(found), req, "; ".join(bad))
    if bad:
        return Check("command_input", FAIL, "; ".join(bad), req)
    return Check("command_input", FAIL, "nobody subscribes a command topic", req,
                 "the driver would never receive a torque")


# ------------------------------------------------------------------------------ data checks
@dataclass
class Decoded:
    n: int = 0
    malformed: int = 0
    first_malformed: str = ""
    names_bad: int = 0
    names_order: int = 0          # same names, other order
    first_names: tuple = ()
    len_bad: dict = field(default_factory=dict)       # field -> count of messages
    len_first: dict = field(default_factory=dict)     # field -> "k values for m names"
    vel_empty: int = 0
    nonfinite: int = 0
    first_nonfinite: str = ""
    stamps: np.ndarray = None
    recv: np.ndarray = None
    src: np.ndarray = None
    seq: np.ndarray = None


def decode_capture(cap: TopicCapture) -> Decoded:
    """Decode every captured message and count what is wrong with it."""
    exp = EXPECTED_NAMES[cap.key]
    n_exp = len(exp)
    joint = cap.key == "joint_states"
    d = Decoded()
    stamps, keep = [], []
    for i, buf in enumerate(cap.data):
        try:
            rec = cdr.decode_joint_state(buf)
        except cdr.CdrError as exc:
            d.malformed += 1
            d.first_malformed = d.first_malformed or str(exc)
            continue
        keep.append(i)
        stamps.append(rec.stamp_ns)
        if rec.names != exp:
            d.names_bad += 1
            if sorted(rec.names) == sorted(exp):
                d.names_order += 1
            d.first_names = d.first_names or rec.names
        m = len(rec.names)
        for f in ("position", "velocity", "effort"):
            k = len(getattr(rec, f))
            if f == "velocity" and k == 0 and not joint:
                d.vel_empty += 1
                continue
            if f == "effort" and not joint and k == 0:
                continue
            if k != n_exp or k != m:
                d.len_bad[f] = d.len_bad.get(f, 0) + 1
                d.len_first.setdefault(f, f"{k} values for {m} names")
        if not (np.isfinite(rec.position).all() and np.isfinite(rec.velocity).all()
                and np.isfinite(rec.effort).all()):
            d.nonfinite += 1
            if not d.first_nonfinite:
                for f in ("position", "velocity", "effort"):
                    a = getattr(rec, f)
                    bad = np.flatnonzero(~np.isfinite(a))
                    if len(bad):
                        j = int(bad[0])
                        nm = rec.names[j] if j < m else f"#{j}"
                        d.first_nonfinite = f"{f}[{nm}] = {a[j]!r}"
                        break
    d.n = len(keep)
    idx = np.array(keep, dtype=np.int64)
    d.stamps = np.array(stamps, dtype=np.int64)
    d.recv = np.asarray(cap.recv, dtype=np.int64)[idx] if len(idx) else np.empty(0, np.int64)
    d.src = np.asarray(cap.src, dtype=np.int64)[idx] if len(idx) else np.empty(0, np.int64)
    d.seq = np.asarray(cap.seq, dtype=np.int64)[idx] if len(idx) else np.empty(0, np.int64)
    return d


def data_checks(cap: TopicCapture, d: Decoded, opts) -> list[Check]:
    key = cap.key
    exp = EXPECTED_NAMES[key]
    joint = key == "joint_states"
    out = []
    total = len(cap.data)
    # samples
    req = f">= {MIN_SAMPLES} well-formed sensor_msgs/JointState messages in {opts.duration:g} s"
    lost = 0
    if d.n >= 2 and (d.seq > 0).all():
        steps = np.diff(d.seq)
        lost = int(np.clip(steps - 1, 0, None).sum())
    measured = f"{total} received, {d.malformed} malformed"
    if lost:
        measured += f", {lost} lost between writer and checker (sequence numbers)"
    if not cap.reader_reliable:
        measured += " (best-effort reader: the writer is best-effort)"
    if d.malformed:
        out.append(Check(f"{key}.samples", FAIL, measured, req,
                         f"first malformed: {d.first_malformed}"))
    elif d.n < MIN_SAMPLES:
        out.append(Check(f"{key}.samples", FAIL, measured, req,
                         "no data: the remaining checks of this topic cannot run"))
        return out
    else:
        out.append(Check(f"{key}.samples", PASS, measured, req))
    if d.n == 0:
        return out
    # names
    req = f"name == {list(exp)} (this order) in every message"
    if d.names_bad:
        what = "same names in another order" if d.names_order == d.names_bad else "wrong names"
        out.append(Check(f"{key}.names", FAIL,
                         f"{what} in {d.names_bad}/{d.n} messages, e.g. {list(d.first_names)}",
                         req))
    else:
        out.append(Check(f"{key}.names", PASS, f"{list(exp)} in all {d.n} messages", req))
    # lengths
    fields = "position, effort" if joint else "position (effort empty or one per name)"
    req = f"{fields}: one value per name ({len(exp)})"
    len_bad = {f: c for f, c in d.len_bad.items() if f != "velocity"}
    if len_bad:
        meas = "; ".join(f"{f}: {d.len_first[f]} in {c}/{d.n} messages" for f, c in len_bad.items())
        out.append(Check(f"{key}.lengths", FAIL, meas, req))
    else:
        out.append(Check(f"{key}.lengths", PASS, f"{len(exp)} values per field in all {d.n} "
                         "messages", req))
    # velocity
    if joint:
        req = "velocity theta' [rad/s]: one value per name"
    else:
        req = ("velocity delta' [m/s]: one value per name (empty allowed: the controller then "
               "differentiates delta)")
    if "velocity" in d.len_bad:
        out.append(Check(f"{key}.velocity", FAIL, f"velocity: {d.len_first['velocity']} in "
                         f"{d.len_bad['velocity']}/{d.n} messages", req))
    elif d.vel_empty:
        st = WARN if d.vel_empty == d.n else FAIL
        out.append(Check(f"{key}.velocity", st, f"velocity empty in {d.vel_empty}/{d.n} "
                         "messages", req,
                         "the controller estimates delta' as the backward difference of "
                         "consecutive delta samples divided by their stamp difference: noisier "
                         "(sensor noise amplified by the rate) and half a sample late; an empty "
                         "velocity in only some messages is not allowed"))
    else:
        out.append(Check(f"{key}.velocity", PASS, f"{len(exp)} values in all {d.n} messages",
                         req))
    # finite
    req = "every position, velocity and effort value finite (no NaN, no Inf)"
    if d.nonfinite:
        out.append(Check(f"{key}.finite", FAIL, f"non-finite values in {d.nonfinite}/{d.n} "
                         f"messages, first: {d.first_nonfinite}", req))
    else:
        out.append(Check(f"{key}.finite", PASS, f"all finite in {d.n} messages", req))
    # stamps
    s = d.stamps
    req = "header.stamp strictly increasing from message to message, never zero"
    steps = np.diff(s)
    back = np.flatnonzero(steps <= 0)
    zero = int((s == 0).sum())
    if len(back) or zero:
        meas = f"{len(back)} of {len(steps)} steps not increasing"
        if len(back):
            j = int(back[0])
            meas += f" (first: {s[j] * 1e-9:.9f} s -> {s[j + 1] * 1e-9:.9f} s)"
        if zero:
            meas += f", {zero} zero stamps"
        out.append(Check(f"{key}.stamps", FAIL, meas, req,
                         "the controller takes an older stamp for a restart of the arm"))
    else:
        out.append(Check(f"{key}.stamps", PASS, f"{len(steps)} steps, all increasing", req))
    # rate
    period = 1e9 / opts.rate
    req = f"{opts.rate:g} Hz +- {100 * opts.rate_tol:g} % (stamps" + \
        ("" if opts.sim_time else "; and delivery on the receiver's clock") + ")"
    span = float(s.max() - s.min()) if d.n >= 2 else 0.0
    rate_st = (d.n - 1) * 1e9 / span if span > 0 else float("nan")
    meas = f"{rate_st:.1f} Hz (stamps)"
    ok = math.isfinite(rate_st) and abs(rate_st / opts.rate - 1) <= opts.rate_tol
    if not opts.sim_time:
        rspan = float(d.recv[-1] - d.recv[0]) if d.n >= 2 else 0.0
        rate_rx = (d.n - 1) * 1e9 / rspan if rspan > 0 else float("nan")
        meas += f", {rate_rx:.1f} Hz (delivered)"
        ok = ok and math.isfinite(rate_rx) and abs(rate_rx / opts.rate - 1) <= opts.rate_tol
    out.append(Check(f"{key}.rate", PASS if ok else FAIL, meas, req))
    # jitter
    req = (f"p99 |interval - median| <= {opts.jitter_tol:g} period "
           f"({_fmt_us(opts.jitter_tol * period)}); intervals > {GAP_FACTOR:g} median (lost samples) <= {100 * MAX_GAP_FRACTION:g} %")
    if len(steps):
        med = float(np.median(steps))
        dev = np.abs(steps - med)
        p99 = _pct(dev, 99)
        gaps = int((steps > GAP_FACTOR * med).sum()) if med > 0 else len(steps)
        meas = (f"median interval {_fmt_ms(med)}, p99 deviation {_fmt_us(p99)}, max "
                f"{_fmt_us(float(dev.max()))}, {gaps} gaps of {len(steps)}")
        ok = p99 <= opts.jitter_tol * period and gaps <= MAX_GAP_FRACTION * len(steps)
        out.append(Check(f"{key}.jitter", PASS if ok else FAIL, meas, req))
    # latency
    req = (f"receive time - stamp: p50 <= {opts.latency_p50_ms:g} ms, p99 <= "
           f"{opts.latency_p99_ms:g} ms, min >= -{opts.future_ms:g} ms (stamps are the ROS time "
           "at which the sample was taken)")
    if opts.sim_time:
        out.append(Check(f"{key}.latency", SKIP, "--sim-time: stamps are simulation time", req))
    else:
        lat = (d.recv - d.stamps).astype(float) * 1e-6
        p50, p99, mn = _pct(lat, 50), _pct(lat, 99), float(lat.min())
        meas = (f"p50 {_fmt_lat(p50)}, p99 {_fmt_lat(p99)}, min {_fmt_lat(mn)}, max "
                f"{_fmt_lat(float(lat.max()))}")
        if (d.src > 0).all():
            pub = (d.src - d.stamps).astype(float) * 1e-6
            meas += f" (stamp -> publish p50 {_fmt_lat(_pct(pub, 50))})"
        detail = ""
        if abs(p50) > 1e3:
            detail = (f"stamps are {p50 * 1e-3:.1f} s off the receiver's clock: not ROS time "
                      "(steady/boot clock? another machine without clock sync?)")
        elif mn < -opts.future_ms:
            detail = "stamps in the future: the driver's clock runs ahead of the receiver's"
        ok = p50 <= opts.latency_p50_ms and p99 <= opts.latency_p99_ms and mn >= -opts.future_ms
        out.append(Check(f"{key}.latency", PASS if ok else FAIL, meas, req, detail))
    return out


def check_pairing(dj: Decoded | None, de: Decoded | None) -> Check:
    req = (f">= {100 * MIN_PAIRING:g} % of the joint_states stamps (in the window both topics "
           "cover) also stamp an elastic_states message")
    if dj is None or de is None or dj.n == 0 or de.n == 0:
        return Check("pairing", FAIL, "needs samples of both state topics", req)
    lo = max(dj.stamps.min(), de.stamps.min())
    hi = min(dj.stamps.max(), de.stamps.max())
    js = dj.stamps[(dj.stamps >= lo) & (dj.stamps <= hi)]
    if len(js) == 0:
        return Check("pairing", FAIL, "the stamp ranges of the two topics do not overlap", req)
    matched = int(np.isin(js, de.stamps).sum())
    frac = matched / len(js)
    meas = f"{matched}/{len(js)} = {100 * frac:.1f} %"
    detail = ""
    if frac < MIN_PAIRING:
        # typical offset between the streams (nearest elastic stamp)
        es = np.sort(de.stamps)
        j = np.clip(np.searchsorted(es, js), 1, len(es) - 1)
        near = np.where(np.abs(es[j] - js) < np.abs(es[j - 1] - js), es[j], es[j - 1])
        detail = (f"median offset elastic - joint {_fmt_us(float(np.median(near - js)))}: both "
                  "topics of one sample must carry the identical stamp (the controller pairs "
                  "them by stamp)")
    return Check("pairing", PASS if frac >= MIN_PAIRING else FAIL, meas, req, detail)


def check_diagnostics(pubs, msgs) -> Check:
    req = ("/diagnostics (diagnostic_msgs/msg/DiagnosticArray) published at >= 1 Hz, with the "
           "counters rejected_commands and command_timeouts")
    if not pubs:
        return Check("diagnostics", WARN, "no publisher of /diagnostics", req,
                     "rejected and timed-out commands stay invisible")
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message
    statuses, keys = {}, set()
    for buf in msgs:
        try:
            arr = deserialize_message(buf, DiagnosticArray)
        except Exception:
            continue
        for st in arr.status:
            lvl = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
            statuses[st.name] = (lvl, st.message)
            keys.update(kv.key for kv in st.values)
    nodes = ", ".join(_endpoint(p) for p in pubs)
    if not msgs:
        return Check("diagnostics", WARN, f"publisher(s) {nodes}, but no message in the window",
                     req)
    lv = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
    meas = f"{len(msgs)} messages; " + "; ".join(
        f"{name}: {lv.get(l, l)} '{m}'" for name, (l, m) in sorted(statuses.items()))
    missing = [k for k in ("rejected_commands", "command_timeouts") if k not in keys]
    if missing:
        return Check("diagnostics", WARN, meas, req, f"no status has the key(s) {missing}")
    return Check("diagnostics", PASS, meas, req)


# ------------------------------------------------------------------------------ running
def _build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="check_driver",
        description="Listen to a running flexarm driver (or the simulated plant) and check it "
                    "against the hardware contract of docs/hardware.md. Sends nothing, unless "
                    "--commands.",
        epilog="Topic names follow --namespace and standard remapping after --ros-args.")
    p.add_argument("--duration", type=float, default=5.0, help="listening time in s (default 5)")
    p.add_argument("--rate", type=float, default=1000.0, help="expected state rate in Hz "
                   "(the control rate; default 1000)")
    p.add_argument("--sim-time", action="store_true",
                   help="stamps are simulation time (/clock): no latency, no delivery-rate check")
    p.add_argument("--json", metavar="PATH", help="write the report as JSON to PATH")
    p.add_argument("--namespace", default="", help="the driver's namespace (e.g. /arm1)")
    p.add_argument("--wait", type=float, default=5.0,
                   help="s to wait for the state publishers to appear (default 5)")
    p.add_argument("--rate-tol", type=float, default=0.05, help="relative rate tolerance "
                   "(default 0.05)")
    p.add_argument("--jitter-tol", type=float, default=0.2, help="p99 stamp-interval deviation "
                   "allowed, in periods (default 0.2)")
    p.add_argument("--latency-p50-ms", type=float, default=None,
                   help="largest p50 of receive time - stamp in ms (default 1 period)")
    p.add_argument("--latency-p99-ms", type=float, default=None,
                   help="largest p99 of receive time - stamp in ms (default 5 periods)")
    p.add_argument("--future-ms", type=float, default=0.5,
                   help="stamps may lie this far ahead of the receiver's clock (default 0.5 ms)")
    p.add_argument("--commands", action="store_true",
                   help="active: after listening, send a few small test commands of each kind "
                        "the driver takes and check the apply rule, hold and soft stop (the arm "
                        "moves a little)")
    p.add_argument("--test-torque", type=float, default=0.3,
                   help="N m of the test commands (default 0.3)")
    p.add_argument("--hold-timeout", type=float, default=0.1,
                   help="s, if the driver's /diagnostics do not say (hold_timeout_s; default 0.1)")
    p.add_argument("--ramp-time", type=float, default=0.5,
                   help="s, if the driver's /diagnostics do not say (ramp_time_s; default 0.5)")
    p.add_argument("--effort-hold-timeout", type=float, default=0.01,
                   help="s a plain effort is held, if the driver's /diagnostics do not say "
                        "(effort_hold_timeout_s; default 0.01)")
    p.add_argument("--clock-horizon", type=float, default=0.02,
                   help="s after which the driver stops the clock term of a feedback command, "
                        "if its /diagnostics do not say (clock_horizon_s; default 0.02; "
                        "-1: none)")
    p.add_argument("--quiet", action="store_true", help="print only the verdict line")
    return p


def _qos_for_reader(publishers):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
    # volatile: the live stream only (a transient-local writer would replay its history,
    # which would spoil the rate and latency numbers); compatible with either writer durability
    return reliable, QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=READER_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE)


def run_check(opts, ros_args=None) -> dict:
    """Listen, check, return the report (a dict, see `main`)."""
    import rclpy
    from rclpy.node import Node
    from flexarm_msgs_cfg.node_support import WaitLoop

    rclpy.init(args=["check_driver"] + (ros_args or []))
    try:
        kw = {"namespace": opts.namespace} if opts.namespace else {}
        node = Node("flexarm_check_driver", **kw)
        resolve = node.resolve_topic_name
        caps = {k: TopicCapture(k, resolve(contract.TOPICS[k].name)) for k in STATE_TOPICS}
        diag_topic = resolve(contract.DIAGNOSTICS)
        cmd_topic = resolve(contract.EFFORT_COMMAND)
        arr_topic = resolve(contract.EFFORT_CONTROLLER_COMMANDS)
        loop = WaitLoop(node)

        # 1. discovery: until both state topics have a publisher, or DISCOVERY_GRACE s after
        #    the first one appeared, or --wait is over (a topic that appears later is still
        #    subscribed and its data counted)
        t_end = time.monotonic() + opts.wait
        while True:
            for c in caps.values():
                c.publishers = node.get_publishers_info_by_topic(c.name)
            now = time.monotonic()
            if any(c.publishers for c in caps.values()):
                t_end = min(t_end, now + DISCOVERY_GRACE)
            if all(c.publishers for c in caps.values()) or now >= t_end:
                break
            loop.spin_once(50_000_000)
        time.sleep(0.2)      # let the rest of the graph (diagnostics, command readers) settle

        # 2. subscribe (best-effort only if the writer is best-effort, so its data is still seen)
        for c in caps.values():
            c.reader_reliable, q = _qos_for_reader(c.publishers)
            loop.subscribe(c.key, c.name, q, c.on_message)
        diag_msgs = []
        loop.subscribe("diagnostics", diag_topic, contract.qos("diagnostics"),
                       lambda data, info: diag_msgs.append(data))

        # 3. listen for --duration s from the first state sample
        t0 = time.monotonic()
        first = None
        while True:
            now = time.monotonic()
            if first is None and any(c.data for c in caps.values()):
                first = now
            if first is not None and now - first >= opts.duration:
                break
            if first is None and now - t0 >= opts.duration + opts.wait:
                break
            loop.spin_once(20_000_000)
        listened = (time.monotonic() - first) if first is not None else 0.0

        # 4. the graph once more (the end state counts; publishers that appeared late too)
        for c in caps.values():
            pubs = node.get_publishers_info_by_topic(c.name)
            if pubs:
                c.publishers = pubs
        diag_pubs = node.get_publishers_info_by_topic(diag_topic)
        clock_pubs = node.get_publishers_info_by_topic(contract.CLOCK)
        fb_topic = resolve(contract.FEEDBACK_COMMAND)
        command = check_command_input(node, cmd_topic, arr_topic, fb_topic)
        probes = _run_probes(node, loop, caps, diag_msgs, opts, {
            "feedback_command": fb_topic, "effort_command": cmd_topic,
            "effort_controller_commands": arr_topic}) if opts.commands else {}
        node.destroy_node()
    finally:
        try:
            rclpy.shutdown()
        except Exception:
            pass

    checks: list[Check] = []
    decoded = {}
    for k, c in caps.items():
        checks.append(check_topic(c))
        checks.append(check_qos(c))
        d = decode_capture(c)
        decoded[k] = d
        checks += data_checks(c, d, opts)
    checks.append(check_pairing(decoded.get("joint_states"), decoded.get("elastic_states")))
    checks.append(command)
    checks.append(check_diagnostics(diag_pubs, diag_msgs))
    if opts.commands:
        from .check_commands import analyse
        period = contract.period_ns(opts.rate)
        for kind in ("effort", "feedback"):
            if kind not in probes:
                checks += [Check(c, SKIP, f"the driver does not subscribe {kind} commands", "")
                           for c in (f"{kind}.apply", f"{kind}.hold", f"{kind}.ramp")
                           + (("feedback.evaluation",) if kind == "feedback" else ())]
                continue
            sent, js_data, hold, ramp, horizon = probes[kind]
            checks += analyse(kind, sent, js_data, period, hold, ramp, horizon)
    if opts.sim_time:
        checks.append(Check("clock", PASS if clock_pubs else WARN,
                            f"{len(clock_pubs)} publisher(s) of /clock",
                            "a simulated driver publishes /clock (rosgraph_msgs/msg/Clock)"))
    n_fail = sum(c.status == FAIL for c in checks)
    n_warn = sum(c.status == WARN for c in checks)
    return {
        "result": FAIL if n_fail else PASS,
        "fails": n_fail, "warnings": n_warn,
        "settings": {"duration_s": opts.duration, "listened_s": round(listened, 3),
                     "rate_hz": opts.rate, "sim_time": opts.sim_time,
                     "rate_tol": opts.rate_tol, "jitter_tol_periods": opts.jitter_tol,
                     "latency_p50_ms": opts.latency_p50_ms, "latency_p99_ms": opts.latency_p99_ms,
                     "topics": {k: c.name for k, c in caps.items()},
                     "commands": opts.commands,
                     "ros_domain_id": _domain()},
        "checks": [asdict(c) for c in checks],
    }


def _diag_value(msgs, key: str):
    """The newest value of ``key`` in the /diagnostics received (float), else None."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message
    for buf in reversed(msgs):
        try:
            arr = deserialize_message(buf, DiagnosticArray)
        except Exception:
            continue
        for st in arr.status:
            for kv in st.values:
                if kv.key == key:
                    try:
                        return float(kv.value)
                    except ValueError:
                        return None
    return None


def _run_probes(node, loop, caps, diag_msgs, opts, topics) -> dict:
    """``--commands``: {kind: (probes sent, joint_states received, hold s, ramp s)}."""
    from .check_commands import Prober, kinds_taken
    taken = kinds_taken(node, topics)
    hold = _diag_value(diag_msgs, "hold_timeout_s")
    ramp = _diag_value(diag_msgs, "ramp_time_s")
    hold = opts.hold_timeout if hold is None else hold
    ramp = opts.ramp_time if ramp is None else ramp
    horizon = _diag_value(diag_msgs, "clock_horizon_s")
    horizon = opts.clock_horizon if horizon is None else horizon
    horizon = None if horizon < 0 else horizon
    effort_hold = _diag_value(diag_msgs, "effort_hold_timeout_s")
    effort_hold = opts.effort_hold_timeout if effort_hold is None else effort_hold
    prober = Prober(node, loop, caps["joint_states"], contract.period_ns(opts.rate),
                    opts.test_torque, warmup_s=ramp + 1.0)
    out = {}
    for kind in ("effort", "feedback"):
        if kind in taken:
            prober.wait_idle(hold + ramp + 3.0)   # (the hold of an effort: the shorter one)
            held = min(hold, effort_hold) if kind == "effort" else hold
            sent = prober.probe(kind, *taken[kind], spacing_s=min(0.02, max(held / 2, 0.002)))
            prober.spin(hold + ramp + 0.5)
            out[kind] = (sent, list(caps["joint_states"].data),
                         min(hold, effort_hold) if kind == "effort" else hold, ramp, horizon)
    return out


def _domain():
    import os
    return os.environ.get("ROS_DOMAIN_ID", "0")


def format_report(rep: dict) -> str:
    s = rep["settings"]
    lines = [f"check_driver: {s['listened_s']:.1f} s on {s['topics']['joint_states']}, "
             f"{s['topics']['elastic_states']} (ROS_DOMAIN_ID {s['ros_domain_id']}, expected "
             f"{s['rate_hz']:g} Hz, {'sim time' if s['sim_time'] else 'real time'})"]
    w = max(len(c["id"]) for c in rep["checks"])
    for c in rep["checks"]:
        lines.append(f"{c['status']:4}  {c['id']:<{w}}  {c['measured']}")
        if c["status"] in (FAIL, WARN):
            lines.append(f"{'':4}  {'':<{w}}  required: {c['requirement']}")
            if c["detail"]:
                lines.append(f"{'':4}  {'':<{w}}  {c['detail']}")
    lines.append(verdict(rep))
    return "\n".join(lines)


def verdict(rep: dict) -> str:
    n = len(rep["checks"])
    fails = [c["id"] for c in rep["checks"] if c["status"] == FAIL]
    txt = f"result: {rep['result']} ({n - len(fails)}/{n} checks without FAIL, " \
          f"{rep['warnings']} WARN)"
    if fails:
        txt += ": FAIL " + ", ".join(fails)
    return txt


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i:]
    parser = _build_parser()
    opts = parser.parse_args(argv)
    for name in ("duration", "rate", "wait", "rate_tol", "jitter_tol", "latency_p50_ms",
                 "latency_p99_ms", "future_ms", "test_torque", "hold_timeout", "ramp_time"):
        v = getattr(opts, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {v}")
    period_ms = 1e3 / opts.rate
    if opts.latency_p50_ms is None:
        opts.latency_p50_ms = period_ms
    if opts.latency_p99_ms is None:
        opts.latency_p99_ms = 5 * period_ms
    if opts.json:          # checked before the check runs: a bad path is one line, not lost work
        try:
            with open(opts.json, "a", encoding="utf-8"):
                pass
        except OSError as exc:
            print(f"check_driver: --json {opts.json}: cannot be written "
                  f"({exc.strerror or exc})", file=sys.stderr)
            return 2
    from ..precheck import checkpoint
    checkpoint()                     # first use: the input is checked (precheck.py)
    try:
        rep = run_check(opts, ros_args)
    except KeyboardInterrupt:
        return 130
    if opts.json:
        with open(opts.json, "w", encoding="utf-8") as fh:
            json.dump(rep, fh, indent=1)
    print(verdict(rep) if opts.quiet else format_report(rep))
    return 1 if rep["result"] == FAIL else 0


if __name__ == "__main__":
    sys.exit(main())
