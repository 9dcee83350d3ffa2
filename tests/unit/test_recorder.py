"""What the recorder decides, without DDS (flexarm_tools.recording.recorder, recorded_topics): the
topics checked at start-up, rosbag2's discovery rule, the file in log-time order with only what
was received before a batch began, the lost counts and the summary lines, the chunk age bound of
a kill -9, a full disk (one line, the file keeps every chunk finished before), the batch loop and
the command line. Messages come through the callback a raw subscription calls, with made-up
``info`` dicts and clocks; the file is read back by the mcap package, rosbags and `recover`."""
from __future__ import annotations

import errno
import os
import shutil
from types import SimpleNamespace

import pytest

from flexarm_tools.recording import mcap_io, reader
from flexarm_tools.recording.recorded_topics import (DEFAULT_TOPICS, Discovered, TopicPlan,
                                                     topic_specs)
from flexarm_tools.recording.recorder import (LOST_METADATA_NAME, NAME, Recording,
                                              RecordingStopped, open_recording, parse_args,
                                              run_batches, sched_priority)

JS, ARRAY = "sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray"
TOPICS = (("/joint_states", JS), ("/effort_controller/commands", ARRAY))


def joint_state_cdr(i: int, stamp_ns: int) -> bytes:
    from sensor_msgs.msg import JointState
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    m.name, m.position = ["joint1"], [float(i)]
    return mcap_io.serialize(m)


def array_cdr(i: int) -> bytes:
    from std_msgs.msg import Float64MultiArray
    return mcap_io.serialize(Float64MultiArray(data=[float(i)]))


def subscribed_recording(path, now_ns=lambda: 0, **kw) -> tuple[Recording, dict]:
    """A Recording of TOPICS subscribed (the callbacks by topic)."""
    rec = Recording(str(path), [t for t, _ in TOPICS], now_ns=now_ns, **kw)
    for topic, type_name in TOPICS:
        rec.add_topic(topic, type_name, None)
    return rec, {"states": rec.receiver(TOPICS[0][0], True), "arrays": rec.receiver(TOPICS[1][0], False)}


def file_messages(path) -> list[tuple[str, int, int]]:
    """(topic, log time, publish time) of every message, in file order (the mcap package)."""
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        return [(ch.topic, m.log_time, m.publish_time)
                for _, ch, m in make_reader(fh).iter_messages(log_time_order=False)]


def positions(path) -> list[float]:
    """/joint_states' position[0] of each message (rosbags: an independent reader)."""
    from rosbags.highlevel import AnyReader
    with AnyReader([path]) as rd:
        conns = [c for c in rd.connections if c.topic == "/joint_states"]
        return [rd.deserialize(raw, c.msgtype).position[0]
                for c, _, raw in rd.messages(connections=conns)]


# ------------------------------------------------------------------------------ topics
def test_the_default_topics_pass_and_a_bad_topic_is_refused_with_its_string():
    assert topic_specs([f"{n}:{t}" for n, t in DEFAULT_TOPICS]) == list(DEFAULT_TOPICS)
    for spec, why in (("joint_states", "is not of the form name:pkg/msg/Type"),
                      ("/x:nosuch_msgs/msg/T", "No module named 'nosuch_msgs'"),
                      ("/x:sensor_msgs/msg/Nope", "has no attribute 'Nope'")):
        with pytest.raises(ValueError) as exc:
            topic_specs(["/a:" + JS, spec])
        text = str(exc.value)
        assert text.startswith("topics: ") and repr(spec) in text and why in text
        assert "\n" not in text


def publisher(type_name, qos="q"):
    return SimpleNamespace(topic_type=type_name, qos_profile=qos)


def test_a_topic_is_subscribed_once_a_publisher_of_its_type_is_seen_with_their_qos():
    plan = TopicPlan([("/a", JS), ("/b", ARRAY), ("/c", JS)], period_s=0.01)
    seen = {"/a": [publisher(JS, "q1"), publisher(ARRAY, "q2"), publisher(JS, "q3")],
            "/b": [publisher(JS)], "/c": []}
    mismatch = (f"/b: publishers of type {JS}, not {ARRAY}; waiting for a {ARRAY} publisher")
    assert plan.discover(seen.get) == [Discovered("/a", JS, ("q1", "q3")),
                                       Discovered("/b", ARRAY, warning=mismatch)]
    assert plan.awaited == {"/b": ARRAY, "/c": JS} and plan.topics == ["/a", "/b", "/c"]
    assert plan.discover(seen.get) == []                # the mismatch is said once
    seen["/b"].append(publisher(ARRAY, "q4"))
    seen["/c"].append(publisher(JS, "q5"))
    assert plan.discover(seen.get) == [Discovered("/b", ARRAY, ("q4",)),
                                       Discovered("/c", JS, ("q5",))]
    assert plan.awaited == {}


def test_discovery_is_due_once_a_period_and_never_when_nothing_is_awaited():
    plan = TopicPlan([("/a", JS)], period_s=0.01)
    assert [plan.due(t) for t in (5.0, 5.005, 5.0099, 5.01, 5.011)] == [
        True, False, False, True, False]
    plan.discover(lambda _topic: [publisher(JS)])
    assert not plan.due(100.0)


# ------------------------------------------------------------------------------ the file
def test_a_batch_writes_what_came_before_it_began_in_log_time_order(tmp_path):
    """Across topics the readers are drained one after the other: the file is still in log
    time order, what came after the cut waits for the next batch, a log time that goes back
    (the middleware's race) is written as the last one and counted; publish time is the CDR's
    stamp where the type has one, else the log time; no received_timestamp: the clock."""
    path = tmp_path / "run.mcap"
    rec, on = subscribed_recording(path, now_ns=lambda: 8)
    for i, t in enumerate((5, 6, 7)):
        on["states"](joint_state_cdr(i, 1000 + i), {"received_timestamp": t})
    for i, t in enumerate((1, 2, 3, 9)):
        on["arrays"](array_cdr(i), {"received_timestamp": t})
    rec.write_received(7)
    assert rec.writer.counts == {"/joint_states": 3, "/effort_controller/commands": 3}
    on["states"](joint_state_cdr(3, 1003), {"received_timestamp": 4})     # received before 7
    on["states"](joint_state_cdr(4, 1004), {})                             # no timestamp: now = 8
    rec.write_received(10)
    assert rec.clamped_log_times == 1
    lines = rec.finish()
    arr, js = TOPICS[1][0], TOPICS[0][0]
    assert file_messages(path) == [(arr, 1, 1), (arr, 2, 2), (arr, 3, 3), (js, 5, 1000),
                                   (js, 6, 1001), (js, 7, 1002), (js, 7, 1003), (js, 8, 1004),
                                   (arr, 9, 9)]
    assert reader.order_problems(path) == [] and positions(path) == [0, 1, 2, 3, 4]
    assert lines == [f"{NAME}: 9 messages in {path}; 0 lost in the middleware",
                     f"  {js}: 5", f"  {arr}: 4"]
    assert rec.finish() == []                                      # closed once


def test_lost_messages_are_said_counted_and_recorded_in_the_metadata(tmp_path):
    from mcap.reader import make_reader
    path = tmp_path / "run.mcap"
    rec, on = subscribed_recording(path, metadata={"scenario_yaml": "x"})
    on["states"](joint_state_cdr(0, 1), {"received_timestamp": 1})
    js, arr = TOPICS[0][0], TOPICS[1][0]
    assert rec.count_lost(js, 0) == ""
    assert rec.count_lost(js, 3) == (f"{js}: 3 messages lost in the middleware (DDS sample "
                                     "lost; 3 in all)")
    assert rec.count_lost(js, 2).endswith("(DDS sample lost; 5 in all)")
    assert rec.finish() == [f"{NAME}: 1 messages in {path}; 5 lost in the middleware",
                            f"  {js}: 1 (5 lost)", f"  {arr}: 0"]
    with open(path, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert meta[LOST_METADATA_NAME] == {f"lost:{js}": "5", f"lost:{arr}": "0"}
    assert meta[reader.METADATA_NAME] == {"scenario_yaml": "x"}


def test_a_complete_recording_without_losses_keeps_rosbag2s_metadata_only(tmp_path):
    from mcap.reader import make_reader
    rec, _ = subscribed_recording(tmp_path / "run.mcap")
    rec.finish()
    with open(tmp_path / "run.mcap", "rb") as fh:
        assert [m.name for m in make_reader(fh).iter_metadata()] == ["rosbag2"]


def test_lost_counts_are_taken_once_a_period(tmp_path):
    rec, _ = subscribed_recording(tmp_path / "run.mcap")
    assert [rec.lost_due(t) for t in (3.0, 3.4, 3.5, 3.6, 4.0)] == [True, False, True, False,
                                                                    True]
    rec.finish()


def test_a_batch_finishes_a_chunk_older_than_the_interval_so_kill_9_keeps_it(tmp_path):
    """After the chunk interval, the end of a batch hands the open chunk to the OS even with no
    further message: a copy of the file as kill -9 leaves it recovers every message."""
    import time
    path = tmp_path / "run.mcap"
    rec, on = subscribed_recording(path, chunk_interval=0.05)
    for i in range(20):
        on["states"](joint_state_cdr(i, i), {"received_timestamp": 1 + i})
    rec.write_received(None)
    shutil.copy(path, tmp_path / "early.mcap")
    time.sleep(0.06)
    rec.write_received(None)
    shutil.copy(path, tmp_path / "cut.mcap")
    assert mcap_io.recover(tmp_path / "early.mcap", tmp_path / "a.mcap") == 0
    assert mcap_io.recover(tmp_path / "cut.mcap", tmp_path / "b.mcap") == 20
    rec.finish()


# ------------------------------------------------------------------------------ disk full
class FillingDisk:
    """A file on a disk with ``room`` bytes left: a write beyond it writes what fits, then
    fails with ENOSPC (as write(2) does)."""

    def __init__(self, path, room: int):
        self._file = open(path, "wb")
        self.room = room

    def write(self, data) -> int:
        fits = max(0, min(len(data), self.room))
        self._file.write(bytes(data[:fits]))
        self.room -= fits
        if fits < len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return fits

    def __getattr__(self, name):            # tell, flush, close, fileno
        return getattr(self._file, name)


def full_disk(monkeypatch, room: int):
    """BagWriter's next file is a FillingDisk."""
    monkeypatch.setattr(mcap_io, "open", lambda path, _mode: FillingDisk(path, room),
                        raising=False)


def record_one_by_one(rec, on, n: int, sizes=None) -> None:
    """Messages 0..n-1 on /joint_states, a batch each (chunk_size 1: each its own chunk)."""
    for i in range(n):
        on["states"](joint_state_cdr(i, i), {"received_timestamp": 1 + i})
        rec.write_received(None)
        if sizes is not None:
            sizes.append(os.path.getsize(rec.output))


@pytest.mark.parametrize("when", ["recording", "closing"])
def test_a_full_disk_stops_the_recording_with_one_line_and_keeps_every_finished_chunk(
        tmp_path, monkeypatch, when):
    """ENOSPC while a chunk is written, or while the summary is: RecordingStopped with one line
    naming the file, the error and how to complete it; nothing more is written; every message
    whose chunk was handed over before is in the recovered file, in order."""
    k, sizes = 7, []                          # k messages' chunks fit on the disk
    rec, on = subscribed_recording(tmp_path / "probe.mcap", chunk_size=1)
    record_one_by_one(rec, on, k + 1, sizes)  # the same bytes on a disk with room
    rec.finish()
    room = sizes[k - 1] + ((sizes[k] - sizes[k - 1]) // 2 if when == "recording" else 10)
    path = tmp_path / "run.mcap"
    full_disk(monkeypatch, room)
    rec, on = subscribed_recording(path, chunk_size=1)
    monkeypatch.undo()
    record_one_by_one(rec, on, k)
    with pytest.raises(RecordingStopped) as exc:
        if when == "recording":
            record_one_by_one(rec, on, 1)
        rec.finish()
    line = str(exc.value)
    assert line == rec.failure and "\n" not in line
    assert line.startswith(f"{NAME}: cannot write {path} (No space left on device)")
    assert f"mcap_io recover {path} DST" in line
    on["states"](joint_state_cdr(99, 99), {"received_timestamp": 99})
    with pytest.raises(RecordingStopped):
        rec.write_received(None)              # nothing is written after the failure
    assert rec.finish() == []                 # and closing says nothing more
    assert os.path.getsize(path) == room and not mcap_io.is_complete(path)
    assert mcap_io.recover(path, tmp_path / "fixed.mcap") == k
    assert positions(tmp_path / "fixed.mcap") == list(range(k))


def test_a_file_that_cannot_be_created_or_bad_options_are_refused_in_one_line(tmp_path):
    options = parse_args(["--chunk-size", "0"])
    for output, opts, why in (
            (tmp_path / "no" / "run.mcap", parse_args([]),
             f"output {tmp_path / 'no' / 'run.mcap'}: cannot be written (No such file or "
             "directory)"),
            (tmp_path / "run.mcap", options, "--chunk-size 0, --chunk-interval 1.0, "
             "--compression zstd: chunk_size and chunk_interval must be positive")):
        with pytest.raises(ValueError) as exc:
            open_recording(str(output), ["/a"], opts)
        assert str(exc.value) == why
    with pytest.raises(ValueError, match="nonexistent.yaml"):
        open_recording(str(tmp_path / "run.mcap"), ["/a"], parse_args([]),
                       str(tmp_path / "nonexistent.yaml"))


# ------------------------------------------------------------------------------ loop, options
def test_batches_are_paced_by_the_period_and_a_last_one_follows_the_stop():
    """A poll that takes 2 ms sleeps the 3 ms left of a 5 ms period, one of 7 ms none."""
    now, slept, polls = [0.0], [], []
    durations = iter([0.002, 0.007, 0.001, 0.0])

    def poll():
        polls.append(now[0])
        now[0] += next(durations)

    def sleep(s):
        slept.append(round(s, 9))
        now[0] += s
    run_batches(poll, lambda: len(polls) < 3, 0.005, clock=lambda: now[0], sleep=sleep)
    assert len(polls) == 4 and slept == [0.003, 0.004]


def test_the_command_line_defaults_and_the_priority_range():
    o = parse_args([])
    assert (o.output, o.topics, o.chunk_interval, o.chunk_size, o.compression,
            o.sched_priority, o.scenario) == ("run.mcap", list(DEFAULT_TOPICS), 1.0, 1 << 20,
                                              "zstd", 0, None)
    assert parse_args(["--topics", "/a:" + JS]).topics == [("/a", JS)]
    assert [sched_priority(s) for s in ("0", "99")] == [0, 99]
    for bad in ("-1", "100", "x"):
        with pytest.raises(Exception, match="is not an integer 0..99"):
            sched_priority(bad)
