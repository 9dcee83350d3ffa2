"""`soak.mcap_counts` (scripts/soak's and the fault tests' "recorded" counts) read through the
project's one reader (`recording.reader.topic_counts` + `reader.messages`), on files written
by the project's writer (`mcap_io.BagWriter`), without ROS:

* a closed file: per topic the messages written (a registered topic without any: 0) and under
  ``__iterated__`` all of them read back; the same counts rosbags' reader gives;
* an unfinished file (the recorder killed: no summary, no footer): `RecordingError` naming the
  file, "truncated" and the `recover` command; the recovered file counts the messages of
  every finished chunk.
"""
from __future__ import annotations

import pytest

from flexarm_msgs_cfg import cdr
from flexarm_tools.ops.soak import mcap_counts
from flexarm_tools.recording import mcap_io, reader

# topic -> messages written (0: registered, never written)
PLAN = {"/joint_states": 7, "/flexarm/elastic_states": 7, "/flexarm/effort_command": 5,
        "/flexarm/desired_state": 0}


def write(path, plan=PLAN, finish=True):
    """A file with ``plan``'s messages, interleaved over the topics in log-time order, small
    chunks (several per file); ``finish`` False: the open chunk is flushed, then the file is
    abandoned as a killed recorder leaves it. Returns the writer's own counts."""
    w = mcap_io.BagWriter(path, chunk_size=400, compression="none")
    for topic in plan:
        w.add_topic(topic, "sensor_msgs/msg/JointState")
    t = 1_000
    for k in range(max(plan.values())):
        for topic, n in plan.items():
            if k < n:
                w.write(topic, cdr.encode_joint_state(k, ("joint1",), [float(k)]), t, k)
                t += 1
    if finish:
        w.close()
    else:
        w.flush()
        w.abort()
    return w.counts


def test_counts_are_what_was_written(tmp_path):
    path = tmp_path / "run.mcap"
    written = write(path)
    assert written == PLAN                        # the writer's own tally: the plan
    counts = mcap_counts(path)
    assert counts == {**PLAN, "__iterated__": sum(PLAN.values())}


def test_counts_agree_with_rosbags(tmp_path):
    """The counts rosbags' AnyReader gave (what mcap_counts read before): the same meaning."""
    from rosbags.highlevel import AnyReader
    path = tmp_path / "run.mcap"
    write(path)
    expected = {}
    with AnyReader([path]) as rd:
        for conn in rd.connections:
            expected[conn.topic] = expected.get(conn.topic, 0) + conn.msgcount
        expected["__iterated__"] = sum(1 for _ in rd.messages())
    assert mcap_counts(path) == expected


def test_unfinished_file_is_refused_and_recovers(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, finish=False)
    with pytest.raises(reader.RecordingError, match="truncated.*recover") as err:
        mcap_counts(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    fixed = tmp_path / "fixed.mcap"
    n = mcap_io.recover(path, fixed)
    assert n == sum(PLAN.values())                # every chunk was finished before the kill
    counts = mcap_counts(fixed)
    assert counts["__iterated__"] == n
    # recover() registers the topics that have messages (a channel without any is not copied)
    assert {t: c for t, c in counts.items() if t != "__iterated__"} == \
        {t: c for t, c in PLAN.items() if c}


def test_cut_file_counts_only_finished_chunks(tmp_path):
    """A file cut inside its data (out of disk space): refused; recovered, fewer messages."""
    path = tmp_path / "run.mcap"
    write(path)
    chunks = sorted(c.chunk_start_offset for c in reader.open_summary(path)[1].chunk_indexes)
    assert len(chunks) >= 3
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:chunks[len(chunks) // 2] + 10])   # inside a chunk
    with pytest.raises(reader.RecordingError, match="truncated"):
        mcap_counts(cut)
    fixed = tmp_path / "fixed.mcap"
    n = mcap_io.recover(cut, fixed)
    assert 0 < n < sum(PLAN.values())
    assert mcap_counts(fixed)["__iterated__"] == n == sum(
        c for t, c in reader.topic_counts(fixed).items())


def test_file_without_statistics_is_counted_by_reading(tmp_path):
    """Another writer's file with a summary but no statistics record (mcap's
    ``use_statistics=False``): the messages are counted as read, every channel listed."""
    from mcap.writer import Writer
    path = tmp_path / "nostats.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, use_statistics=False)
        w.start(profile="ros2")
        sid = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", b"")
        ids = {t: w.register_channel(t, "cdr", sid) for t in PLAN}
        for topic, n in PLAN.items():
            for k in range(n):
                w.add_message(ids[topic], k, b"\0\1\0\0", k)
        w.finish()
    assert reader.open_summary(path)[1].statistics is None
    assert mcap_counts(path) == {**PLAN, "__iterated__": sum(PLAN.values())}
