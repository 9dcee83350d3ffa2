"""The one reader of the project's recordings: MCAP file -> records -> samples paired by stamp.

Every tool that reads a run.mcap goes through here (plot, replay, runlog / scripts/run,
soak):

* `open_mcap` / `messages`: checks the file before and while reading it and turns every way a
  file can be unusable into one `RecordingError` line naming the file and what is wrong (no such
  file, a directory, empty, not MCAP, truncated or damaged: with the `recover` command that
  repairs it, as ``ros2 bag reindex`` / ``mcap recover`` do for their files);
* `topic_counts`: messages per topic, as the file's statistics record says (soak and the
  fault tests compare them with what the nodes say they published);
* `metadata`, `recorded_scenario`: the MCAP metadata records; the complete scenario of the run
  (record ``flexarm``, key ``scenario_yaml``: `Scenario.to_dict` as YAML), from which plot and
  replay rebuild the model and the controller. A file without it is refused, never replaced by
  the default robot or a file found elsewhere;
* `records`: the JointStates of the four row topics (SPEC section 8) as `Record` tuples (and,
  on request, the estimator node's estimates and covariance);
* `pair_by_stamp`: the samples of those records paired by header stamp (`Samples`), values in
  the contract's name order (`flexarm_msgs_cfg.cdr.reorder_by_name`), with the duplicates,
  conflicts and undecodable messages counted.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np
import yaml

from flexarm_msgs_cfg import cdr, contract
from flexarm_msgs_cfg.robot import COORD_NAMES, JOINT_NAMES, MODE_NAMES

MAGIC = b"\x89MCAP0\r\n"
RECOVER = "python -m flexarm_tools.recording.mcap_io recover SRC DST"
FRESH_COLUMN = "command_fresh"     # real-time run.csv: 1 = a command answered the sample
METADATA_NAME = "flexarm"          # the project's metadata record
SCENARIO_KEY = "scenario_yaml"     # in it: the complete scenario (Scenario.to_dict, YAML)

# the four topics a sample has, by contract key, and the fields each one carries
ROW_TOPICS = ("joint_states", "elastic_states", "desired_state", "effort_command")
FIELDS = {
    "joint_states": (JOINT_NAMES, ("position", "velocity", "effort")),
    "elastic_states": (MODE_NAMES, ("position", "velocity")),
    "desired_state": (COORD_NAMES, ("position", "velocity")),
    "effort_command": (JOINT_NAMES, ("effort",)),
}

# the estimator node's topics (scripts/run --sensors), by key: run.csv's estimate columns
ESTIMATE_TOPICS = {"estimate_joint_states": contract.ESTIMATE_JOINT_STATES,
                   "estimate_elastic_states": contract.ESTIMATE_ELASTIC_STATES,
                   "estimate_covariance": contract.ESTIMATE_COVARIANCE}


class RecordingError(ValueError):
    """A file that is no usable flexarm recording (one line: the file and what is wrong)."""


def _recover_hint(path: Path) -> str:
    return f"run `{RECOVER.replace('SRC', str(path)).replace('DST', _fixed_name(path))}`"


def _fixed_name(path: Path) -> str:
    return str(path.with_name(path.stem + ".recovered.mcap"))


# ------------------------------------------------------------------------------- the file
def check_file(path) -> Path:
    """``path`` as a Path if it can be an MCAP file, else `RecordingError` saying why."""
    p = Path(path)
    if p.is_dir():
        raise RecordingError(f"{p}: is a directory, not an .mcap file")
    if not p.exists():
        raise RecordingError(f"{p}: no such file")
    try:
        size = p.stat().st_size
        with open(p, "rb") as fh:
            head = fh.read(len(MAGIC))
            if size >= 2 * len(MAGIC):
                fh.seek(-len(MAGIC), os.SEEK_END)
                tail = fh.read(len(MAGIC))
            else:
                tail = b""
    except OSError as exc:
        raise RecordingError(f"{p}: cannot be read ({exc.strerror or exc})") from None
    if size == 0:
        raise RecordingError(f"{p}: empty file (0 bytes), nothing was recorded")
    if head != MAGIC:
        raise RecordingError(f"{p}: not an MCAP file (it does not start with the MCAP magic "
                             "bytes)")
    if tail != MAGIC:
        raise RecordingError(f"{p}: truncated MCAP file (no footer: the recorder did not close "
                             f"it, e.g. killed or out of disk space); {_recover_hint(p)}")
    return p


def _damaged(p: Path, exc: Exception) -> RecordingError:
    why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return RecordingError(f"{p}: damaged MCAP file ({why}); {_recover_hint(p)}")


def open_summary(path):
    """(path, mcap Summary or None) of a checked file (`RecordingError` if damaged)."""
    from mcap.reader import make_reader
    p = check_file(path)
    try:
        with open(p, "rb") as fh:
            return p, make_reader(fh).get_summary()
    except Exception as exc:  # noqa: BLE001 - any parse failure of a file: one line
        raise _damaged(p, exc) from None


def messages(path, topics: Iterable[str] | None = None, log_time_order: bool = True):
    """(schema, channel, message) of every message (of ``topics``), log-time order;
    `RecordingError` for a file that cannot be read to its end."""
    from mcap.reader import make_reader
    p = check_file(path)
    try:
        with open(p, "rb") as fh:
            yield from make_reader(fh).iter_messages(
                topics=list(topics) if topics is not None else None,
                log_time_order=log_time_order)
    except RecordingError:
        raise
    except Exception as exc:  # noqa: BLE001 - CRC, decompression, record errors: one line
        raise _damaged(p, exc) from None


def topic_counts(path) -> dict[str, int]:
    """{topic: messages the file holds} of a checked file, every channel listed (0 for one
    without messages): the summary's statistics record (per channel, summed per topic), as
    rosbags reads it; for a file without one, every message counted while read to its end."""
    p, summary = open_summary(path)
    counts: dict[str, int] = {}
    if summary is not None:
        per_channel = summary.statistics.channel_message_counts \
            if summary.statistics is not None else None
        for cid, ch in summary.channels.items():
            counts[ch.topic] = counts.get(ch.topic, 0) + (per_channel or {}).get(cid, 0)
        if per_channel is not None:
            return counts
    for _schema, channel, _message in messages(p, log_time_order=False):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def metadata(path) -> dict:
    """{record name: {key: value}} of the MCAP metadata records (rosbag2's included)."""
    from mcap.reader import make_reader
    p = check_file(path)
    out = {}
    try:
        with open(p, "rb") as fh:
            for rec in make_reader(fh).iter_metadata():
                out.setdefault(rec.name, {}).update(rec.metadata)
    except Exception as exc:  # noqa: BLE001
        raise _damaged(p, exc) from None
    return out


def scenario_metadata(scen) -> dict:
    """The ``flexarm`` metadata record of a run of ``scen`` (strings only, as MCAP requires):
    the complete scenario and, for a quick look (``mcap info``), its name, law,
    discretization, rate and trajectory kind."""
    c = scen.controller
    return {"scenario": scen.name, "law": c.law, "discretization": c.discretization,
            "rate_hz": repr(float(c.rate_hz)), "trajectory_kind": str(scen.trajectory.kind),
            SCENARIO_KEY: yaml.safe_dump(scen.to_dict(), sort_keys=False)}


def recorded_scenario(path):
    """The `Scenario` recorded in the file's metadata; `RecordingError` if there is none."""
    from flexarm_msgs_cfg.scenario import Scenario
    p = Path(path)
    text = metadata(p).get(METADATA_NAME, {}).get(SCENARIO_KEY)
    if not text:
        raise RecordingError(f"{p}: no scenario in the MCAP metadata (record {METADATA_NAME!r}, "
                             f"key {SCENARIO_KEY!r}; scripts/run and scripts/simulate write it)")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RecordingError(f"{p}: metadata {METADATA_NAME}.{SCENARIO_KEY} is not YAML "
                             f"({str(exc).splitlines()[0]})") from None
    return Scenario.from_dict(data, f"{p} metadata {METADATA_NAME}.{SCENARIO_KEY}")


# ------------------------------------------------------------------------------- records
class Record(NamedTuple):
    """One decoded JointState message. ``topic``: a key of contract.TOPICS ("joint_states", ...)
    or a topic name ("/joint_states", ...)."""

    topic: str
    stamp_ns: int
    names: tuple
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


_NAME_TO_KEY = {}
for _k in ROW_TOPICS:
    _t = contract.TOPICS[_k].name
    _NAME_TO_KEY[_t] = _NAME_TO_KEY["/" + _t.lstrip("/")] = _NAME_TO_KEY[_k] = _k


_ESTIMATE_KEY = {}
for _k, _t in ESTIMATE_TOPICS.items():
    _ESTIMATE_KEY[_t] = _ESTIMATE_KEY["/" + _t.lstrip("/")] = _ESTIMATE_KEY[_k] = _k


def topic_key(topic: str) -> str | None:
    """contract key of a topic name or key; None for a topic samples do not use."""
    return _NAME_TO_KEY.get(topic)


def estimate_key(topic: str) -> str | None:
    """Key of `ESTIMATE_TOPICS` of a topic name or key; None for another topic."""
    return _ESTIMATE_KEY.get(topic)


def record_from_cdr(topic: str, data: bytes) -> Record:
    """Decode a serialized JointState (raises cdr.CdrError); for the key
    ``estimate_covariance`` a `cdr.CovarianceCodec` message, as a Record whose ``position``
    is the covariance's diagonal (the variances of [q, q']; names, velocity, effort empty)."""
    if topic == "estimate_covariance":
        stamp, P = cdr.decode_covariance(data)
        return Record(topic, stamp, (), np.diagonal(P).copy(), np.zeros(0), np.zeros(0))
    r = cdr.decode_joint_state(data)
    return Record(topic, r.stamp_ns, r.names, r.position, r.velocity, r.effort)


def records(path, report: dict | None = None, topics: dict | None = None,
            estimates: bool = False) -> list[Record]:
    """The JointState records of the row topics of an MCAP file, in log-time order
    (``topics``: {key: topic name} for remapped names; the records then carry the key);
    ``estimates``: also those of `ESTIMATE_TOPICS` (keyed like it; `record_from_cdr`).

    `RecordingError` if the file is unusable or holds none of the row topics (a foreign MCAP);
    messages that are no valid JointState are counted in ``report["undecodable"]``."""
    p = check_file(path)
    _, summary = open_summary(p)
    renamed = {name: key for key, name in (topics or {}).items()}
    renamed.update({"/" + name.lstrip("/"): key for name, key in list(renamed.items())})

    def key_of(topic):
        key = renamed.get(topic) or topic_key(topic)
        return key or (estimate_key(topic) if estimates else None)

    if summary is not None:
        found = sorted({ch.topic for ch in summary.channels.values()})
        if not any(key_of(t) for t in found):
            raise RecordingError(f"{p}: no flexarm topics in this MCAP (found: "
                                 f"{', '.join(found) or 'none'}; expected "
                                 f"/{contract.JOINT_STATES}, /{contract.ELASTIC_STATES}, ...)")
    out = []
    bad = 0
    for _schema, channel, message in messages(p):
        key = key_of(channel.topic)
        if key is None:
            continue
        try:
            out.append(record_from_cdr(key, message.data))
        except cdr.CdrError:
            bad += 1
    if report is not None:
        report["undecodable"] = report.get("undecodable", 0) + bad
    if not out and summary is None:
        raise RecordingError(f"{p}: no flexarm messages in this MCAP")
    return out


# ------------------------------------------------------------------------------- pairing
@dataclass
class Samples:
    """Samples paired by stamp. ``stamps`` (n,) int64 sorted: every stamp seen on a row topic;
    ``values[key][field]`` (n, len(names)) in the contract's name order, NaN where the topic
    has no message with that stamp or left the field empty; ``present[key]`` (n,) bool."""

    stamps: np.ndarray
    values: dict
    present: dict
    report: dict = field(default_factory=dict)

    def where(self, *keys: str) -> np.ndarray:
        """Rows present on all of ``keys``."""
        m = np.ones(len(self.stamps), bool)
        for k in keys:
            m &= self.present[k]
        return m


def _values(rec: Record, key: str, required) -> dict | None:
    """{field: values in the contract's order or None (empty)}; None if a required field is
    empty or the names/lengths do not fit (cdr.CdrError)."""
    names, fields = FIELDS[key]
    idx = cdr.index_by_name(rec.names, names)
    out = {}
    for f in fields:
        a = getattr(rec, f)
        if len(a) == 0:
            if f in required:
                raise cdr.LengthError(f"{rec.topic}: {f} empty")
            out[f] = None
        else:
            out[f] = cdr.take_by_name(a, rec.names, idx, f)
    return out


def _same(a: dict, b: dict) -> bool:
    return all((a[f] is None and b[f] is None) or (
        a[f] is not None and b[f] is not None and np.array_equal(a[f], b[f], equal_nan=True))
        for f in a)


def pair_by_stamp(recs: Iterable[Record], required: dict | None = None) -> Samples:
    """Pair the records of the row topics by header stamp.

    A stamp appears once per topic in a good run. A message repeated with the same stamp and
    the same values (a state re-published after a timeout, a cached answer re-sent) is counted
    as a duplicate, not doubled; the same stamp with other values is a conflict (the first is
    kept). ``required``: {key: fields that must not be empty}; a message lacking one, or whose
    names or lengths do not fit, is counted as undecodable and not used.
    """
    required = required or {}
    per_topic = {k: {} for k in ROW_TOPICS}
    report = {"messages": dict.fromkeys(ROW_TOPICS, 0), "duplicates": dict.fromkeys(ROW_TOPICS, 0),
              "conflicts": dict.fromkeys(ROW_TOPICS, 0), "undecodable": 0, "ignored": 0}
    for rec in recs:
        key = topic_key(rec.topic)
        if key is None:
            report["ignored"] += 1
            continue
        report["messages"][key] += 1
        try:
            vals = _values(rec, key, required.get(key, ()))
        except cdr.CdrError:
            report["undecodable"] += 1
            continue
        seen = per_topic[key].get(rec.stamp_ns)
        if seen is None:
            per_topic[key][rec.stamp_ns] = vals
        elif _same(seen, vals):
            report["duplicates"][key] += 1
        else:
            report["conflicts"][key] += 1
    stamps = np.array(sorted(set().union(*(set(d) for d in per_topic.values()))), dtype=np.int64)
    row = {int(s): i for i, s in enumerate(stamps)}
    values, present = {}, {}
    for key, d in per_topic.items():
        names, fields = FIELDS[key]
        values[key] = {f: np.full((len(stamps), len(names)), np.nan) for f in fields}
        present[key] = np.zeros(len(stamps), bool)
        for s, vals in d.items():
            i = row[s]
            present[key][i] = True
            for f, v in vals.items():
                if v is not None:
                    values[key][f][i] = v
    report["stamps"] = len(stamps)
    report["incomplete"] = {k: int(len(stamps) - present[k].sum()) for k in ROW_TOPICS}
    return Samples(stamps, values, present, report)



# ------------------------------------------------------------------------------- order
def order_problems(path) -> list[str]:
    """What ``mcap doctor`` says about the order of a file, from the mcap package's reader:
    log times going back in file order, and chunks whose [start, end] log-time ranges overlap
    (summary chunk indexes, in file order). [] for a file in log-time order."""
    from mcap.reader import make_reader
    p = check_file(path)
    problems = []
    with open(p, "rb") as fh:
        rd = make_reader(fh)
        back, last = 0, None
        for _s, _c, m in rd.iter_messages(log_time_order=False):
            if last is not None and m.log_time < last:
                back += 1
            last = m.log_time if last is None else max(last, m.log_time)
        if back:
            problems.append(f"{back} messages with a log time before an earlier message's")
        summary = rd.get_summary()
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset) \
            if summary is not None else []
        overlaps = sum(b.message_start_time < a.message_end_time
                       for a, b in zip(chunks, chunks[1:]))
        if overlaps:
            problems.append(f"{overlaps} chunks start before the previous chunk ends")
    return problems
