"""QoS of the topic contract (issue 12 item 6): state and command topics keep-last with a small
depth and volatile (a late joiner gets the live stream, no stale history); latched only where a
late joiner needs the last value (markers); a recorder's reader still matches every writer."""
from __future__ import annotations

import pytest
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
from rclpy.qos import qos_check_compatible, QoSCompatibility

from flexarm_msgs_cfg import contract
from flexarm_tools.recording.recorder_node import reader_qos


@pytest.mark.parametrize("kind, max_depth", [
    ("reader", 10),      # what a node keeps: the latest few states, not a queue
    ("commands", 1000),  # the plant's command readers: a burst judged whole, never a replay
    ("data", 5000),      # the writer's retransmission window: beyond a 3 s heartbeat period
])
def test_state_and_command_topics_are_latest_value(kind, max_depth):
    q = contract.qos(kind)
    assert q.history == HistoryPolicy.KEEP_LAST and 1 <= q.depth <= max_depth
    assert q.durability == DurabilityPolicy.VOLATILE        # never replayed to a late joiner
    assert q.reliability == ReliabilityPolicy.RELIABLE


def test_only_markers_are_latched():
    kinds = ("data", "reader", "commands", "estimator", "recorder", "clock", "diagnostics",
             "markers")
    latched = {k for k in kinds if contract.qos(k).durability == DurabilityPolicy.TRANSIENT_LOCAL}
    assert latched == {"markers"}
    with pytest.raises(ValueError):
        contract.qos("dta")


@pytest.mark.parametrize("writer, reader", [("data", "reader"), ("data", "commands"),
                                            ("data", "recorder"), ("data", "estimator"),
                                            ("markers", "reader"), ("markers", "recorder")])
def test_writers_match_the_readers(writer, reader):
    # WARNING: rcl cannot tell for policies left at system_default (liveliness); ERROR: no match
    compat, why = qos_check_compatible(contract.qos(writer), contract.qos(reader))
    assert compat != QoSCompatibility.ERROR, why


@pytest.mark.parametrize("writer", ["data", "markers", "clock", "diagnostics"])
def test_recorder_reader_matches_and_is_volatile_unless_all_latched(writer):
    offered = contract.qos(writer)
    q = reader_qos([offered])
    assert qos_check_compatible(offered, q)[0] != QoSCompatibility.ERROR
    assert q.durability == offered.durability      # volatile writers: a volatile recorder
    latched_reader = contract.qos("reader")
    latched_reader.durability = DurabilityPolicy.TRANSIENT_LOCAL
    if offered.durability == DurabilityPolicy.VOLATILE:    # what check_driver's command_input
        assert qos_check_compatible(offered, latched_reader)[0] == QoSCompatibility.ERROR


def test_estimator_reads_every_sample_the_writers_keep():
    """The estimator node needs every state sample (its torque) and every reading: its readers
    keep as much as the writers' history, so a stall of the node that the writers bridge is
    caught up, not overwritten unread (issue 9); volatile like every node's reader."""
    q = contract.qos("estimator")
    assert q.history == HistoryPolicy.KEEP_LAST and q.depth >= contract.qos("data").depth
    assert q.durability == DurabilityPolicy.VOLATILE
    assert q.reliability == ReliabilityPolicy.RELIABLE
