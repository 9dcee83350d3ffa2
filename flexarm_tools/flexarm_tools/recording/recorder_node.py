"""``flexarm_recorder``: record ROS 2 topics into one rosbag2-compatible ``.mcap`` file.

Usage::

    python -m flexarm_tools.recording.recorder_node -o run.mcap [--topics /a:pkg/msg/T ...]
        [--chunk-interval 1.0] [--chunk-size 1048576] [--compression zstd|lz4|none]
        [--scenario FILE] [--sched-priority N]
        [--ros-args -p output:=run.mcap -p topics:="['/a:pkg/msg/T']"]

The rclpy shell of `recorder.Recording` (the file: log-time order, chunks, lost counts, the
summary, a failed write) and `recorded_topics.TopicPlan` (which topic to subscribe when). Like
rosbag2, each topic is subscribed once a publisher of its type is discovered, with a raw
subscription (keep-last 100000; reliable and transient-local when all publishers offer it), and
its channel records the publishers' offered QoS. Messages are stored byte for byte. Log time is
the wall time the middleware received the message (rmw ``received_timestamp``, else
``time.time_ns()``); publish time is the message's source stamp read from the CDR bytes for
types whose first field is a ``std_msgs/Header`` or a ``builtin_interfaces/Time`` (a lock-step
stamp of 0 stays 0), else the log time. No executor: every ``POLL_PERIOD_S`` the recorder takes
all messages queued in its DDS readers in one batch (`recorder.run_batches`).

``--scenario FILE`` records the run's complete scenario (`reader.scenario_metadata`: metadata
record ``flexarm``), from which ``scripts/plot`` and ``scripts/replay`` rebuild the model and the
controller; scripts/run passes its resolved scenario.yaml. Messages the middleware reports lost
(DDS "sample lost", each reader's ``message_lost`` event) are logged, printed at the end and
written into the metadata record ``flexarm_recorder``: a loss is never silent.
``--sched-priority N`` runs the recorder's threads (its DDS threads included) SCHED_FIFO at N
(scripts/run and scripts/soak give it the nodes' priority - 1).

SIGINT/SIGTERM: every message already received is written, the file is closed complete and
indexed, the message count per topic is printed, exit code 0. After ``kill -9`` the file holds
every chunk finished before (chunks are finished every ``--chunk-interval``, so at most the
messages of the last ``chunk_interval + 2 POLL_PERIOD_S`` seconds, 1.01 s by default, are lost);
like a rosbag2 bag cut by a crash it needs repairing before other tools read it:
``python -m flexarm_tools.recording.mcap_io recover SRC DST`` (scripts/run does it; scripts/plot
and scripts/replay say so). A full disk (any failed write): one line, exit code 2, the file
keeps every chunk finished before. Bad input (an option, parameter or file): one line, exit 2.
"""

import os
import signal
import sys
import time
from typing import List, Sequence

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from flexarm_msgs_cfg.dds_env import dds_environment

from flexarm_tools.recording.recorded_topics import (TopicPlan, has_leading_stamp,
                                                     message_class, topic_specs)
from flexarm_tools.recording.recorder import (EXIT_BAD_INPUT, EXIT_WRITE_FAILED, NAME,
                                              RecordingStopped, open_recording, parse_args,
                                              run_batches)

# Reader history: deep enough that a momentarily slow recorder drops nothing it received.
RECORD_DEPTH = 100000


def reader_qos(offered: Sequence[QoSProfile]) -> QoSProfile:
    """Reader QoS matching all offers: keep-last ``RECORD_DEPTH``, reliable unless a
    publisher is best-effort, transient-local if every publisher is (rosbag2's rule)."""
    reliable = all(p.reliability == QoSReliabilityPolicy.RELIABLE for p in offered)
    latched = all(p.durability == QoSDurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=QoSHistoryPolicy.KEEP_LAST, depth=RECORD_DEPTH,
        reliability=(QoSReliabilityPolicy.RELIABLE if reliable
                     else QoSReliabilityPolicy.BEST_EFFORT),
        durability=(QoSDurabilityPolicy.TRANSIENT_LOCAL if latched
                    else QoSDurabilityPolicy.VOLATILE))


class Recorder(Node):
    """Node ``flexarm_recorder``: the rclpy side of a `recorder.Recording` (the file, the order,
    the counts) and a `recorded_topics.TopicPlan` (what to subscribe when).

    Parameters ``output`` (string) and ``topics`` (``name:type`` strings) default to the
    command line's (``--ros-args -p`` overrides them). Driven by :meth:`poll` (no executor):
    like rosbag2, a topic is subscribed once a publisher of the right type is discovered;
    the reader is transient-local only if every publisher offers it (so samples published
    before the recorder matched are still received) and the channel records the publishers'
    offered QoS.

    :raises ValueError: a bad parameter, option or file (one line).
    """

    def __init__(self, options):
        # No executor spins this node, so it offers no parameter services.
        super().__init__(NAME, start_parameter_services=False)
        self.output = self.declare_parameter('output', options.output).value
        specs = self.declare_parameter(
            'topics', [f'{name}:{type_name}' for name, type_name in options.topics]).value
        self.plan = TopicPlan([(self.resolve_topic_name(name), type_name)
                               for name, type_name in topic_specs(specs)])
        self.recording = open_recording(self.output, self.plan.topics, options,
                                        options.scenario)
        self._readers: list = []
        self._lost_events: list = []        # (topic, the reader's message_lost event)

    def poll(self) -> int:
        """Take every message waiting in the readers and write a batch; return how many were
        taken. Also subscribes newly discovered topics and takes the lost counts when due."""
        if self.plan.due(time.monotonic()):
            for found in self.plan.discover(self.get_publishers_info_by_topic):
                if found.warning:
                    self.get_logger().warning(found.warning)
                else:
                    self._subscribe(found.topic, found.type_name, found.offered)
        # Everything received up to `cut` is in the readers by now: that is written in log-time
        # order; what came later waits for the next batch (it may still be overtaken by
        # messages on a reader drained before it).
        cut = time.time_ns()
        taken = 0
        for subscription in self._readers:
            handle = subscription.handle
            while True:
                with handle:
                    taken_message = handle.take_message(subscription.msg_type, True)
                if taken_message is None:
                    break
                subscription.callback(*taken_message)
                taken += 1
        self.recording.write_received(cut)
        if self.recording.lost_due(time.monotonic()):
            self._check_lost()
        return taken

    def _check_lost(self) -> None:
        for topic, event in self._lost_events:
            # no executor waits on the event: its status is taken directly (rcl_take_event
            # returns the counts since the last take; no wait set is needed for that)
            with event:
                status = event.take_event()
            warning = self.recording.count_lost(
                topic, int(getattr(status, 'total_count_change', 0) or 0))
            if warning:
                self.get_logger().warning(warning)

    def _subscribe(self, topic: str, type_name: str, offered) -> None:
        msg_class = message_class(type_name)
        self.recording.add_topic(topic, type_name, offered)
        qos = reader_qos(offered)
        subscription = self.create_subscription(
            msg_class, topic, self.recording.receiver(topic, has_leading_stamp(msg_class)), qos,
            raw=True, event_callbacks=SubscriptionEventCallbacks(message_lost=lambda _s: None))
        self._readers.append(subscription)
        for handler in subscription.event_handlers:
            if handler.event_type.name.endswith('MESSAGE_LOST'):
                # rclpy's EventHandler takes its event only after a wait set said so;
                # without an executor the rcl event itself is taken (it holds the counts)
                self._lost_events.append((topic, handler._EventHandler__event))
        self.get_logger().info(
            f'recording {topic} ({type_name}, {qos.reliability.short_key}, '
            f'{qos.durability.short_key})')

    def close(self) -> None:
        """Write what is held, close the file and print the message count per topic."""
        if not (self.recording.failure or self.recording.closed):
            self._check_lost()
        for line in self.recording.finish():
            print(line, flush=True)


def main(argv: Sequence[str] = None) -> int:
    """0: stopped by SIGINT/SIGTERM, the file complete; 2: bad input, or the file could not
    be written on (one line on stderr; what was finished before stays in the file)."""
    argv = list(sys.argv if argv is None else argv)
    options = parse_args(remove_ros_args(argv)[1:])
    stop_signals: List[int] = []

    def request_stop(signum, _frame) -> None:
        stop_signals.append(signum)

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    dds_environment(os.environ)     # the nodes' DDS settings (their transport) for the recorder too
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    try:
        recorder = Recorder(options)
    except ValueError as exc:
        print(f'{NAME}: {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        return EXIT_BAD_INPUT
    if options.sched_priority:      # after rclpy.init: the DDS threads exist and get it too
        from flexarm_msgs_cfg.node_support import realtime_scheduling
        why = realtime_scheduling(options.sched_priority)
        if why:
            recorder.get_logger().warning(f'{why}; recording with normal scheduling')
    try:
        try:
            run_batches(recorder.poll, lambda: not stop_signals and rclpy.ok())
        finally:
            recorder.close()        # also after an unexpected error: the file is finished
    except RecordingStopped as exc:
        print(exc, file=sys.stderr, flush=True)
        return EXIT_WRITE_FAILED
    finally:
        recorder.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
