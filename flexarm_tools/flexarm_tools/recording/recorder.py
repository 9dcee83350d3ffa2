"""What the recorder decides, ROS-free (recorder_node.py wires it to rclpy; tested without DDS).

`Recording` holds the messages taken from the readers and writes them into one MCAP file
(`mcap_io.BagWriter`) in log-time order: a batch writes only what was received before it began
(``cut``), sorted by log time; a log time older than the last one written (the middleware stamps
reception on its own threads, a rare race) is written as the last one and counted, so no log
time goes back in the file and chunks do not overlap (what ``mcap doctor`` checks). Chunks are
finished by size and age (``chunk_interval``, looked at after every batch), so a ``kill -9``
loses at most the last ``chunk_interval`` plus a batch. It counts what the middleware reports
lost per topic (a warning line each time, the metadata record ``flexarm_recorder`` at the end),
and ends with the summary lines (messages per topic).

A write that fails (a full disk: ENOSPC, any OSError) stops the recording: the file is closed
as it is, holding every chunk finished before (``mcap_io recover`` makes it complete; the
launcher does so), nothing more is written over it, and `RecordingStopped` carries the one line
to print; the recorder then exits with `EXIT_WRITE_FAILED`.

`run_batches` is the recorder's loop: a batch every ``POLL_PERIOD_S``, never a wake-up per
message (so it competes as little as possible with the nodes it records), and a last batch
after the stop signal. `parse_args` is its command line.
"""
from __future__ import annotations

import argparse
import bisect
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from flexarm_tools.cli_args import OneLineParser
from flexarm_tools.recording.mcap_io import BagWriter
from flexarm_tools.recording.reader import METADATA_NAME
from flexarm_tools.recording.recorded_topics import DEFAULT_TOPICS, Every, parse_topic, stamp_ns

POLL_PERIOD_S = 0.005
LOST_CHECK_PERIOD_S = 0.5
LOST_METADATA_NAME = 'flexarm_recorder'
NAME = 'flexarm_recorder'       # the node's name; the prefix of its lines
EXIT_BAD_INPUT = 2              # an option, parameter or file refused at start-up
EXIT_WRITE_FAILED = 2           # the file could not be written on (full disk): stopped


class RecordingStopped(Exception):
    """The recording stopped because its file could not be written; ``str``: the one line."""


def _by_log_time(message: tuple) -> int:
    return message[2]


class Recording:
    """One MCAP file being recorded: the messages held, written in log-time order, counted.

    :param output: the file name as given (the summary line names it so).
    :param topics: the topics recorded, in the order of the summary.
    :param now_ns: the clock of a message without a ``received_timestamp`` (wall time, ns).
    :raises OSError: the file cannot be created.
    """

    def __init__(self, output: str, topics: Sequence[str], chunk_size: int = 1 << 20,
                 chunk_interval: float = 1.0, compression: str = 'zstd',
                 metadata: Optional[Dict[str, str]] = None,
                 now_ns: Callable[[], int] = time.time_ns):
        self.output = output
        self.topics = list(topics)
        self.lost: Dict[str, int] = {}      # messages the middleware reports lost, per topic
        self.clamped_log_times = 0
        self.failure = ''                   # the line of a failed write ('' while recording)
        self.closed = False
        self._held: list = []               # (topic, cdr, log time, publish time) not written
        self._last_log_time = 0
        self._clock_ns = now_ns
        self._lost_every = Every(LOST_CHECK_PERIOD_S)
        self.writer = BagWriter(output, chunk_size=chunk_size, compression=compression,
                                chunk_interval=chunk_interval)
        if metadata:
            self._guarded(self.writer.add_metadata, METADATA_NAME, metadata)

    # -------------------------------------------------------------------- writes, guarded
    def _guarded(self, write, *args):
        """``write(*args)``; an OSError stops the recording (`RecordingStopped`)."""
        if self.failure:
            raise RecordingStopped(self.failure)
        try:
            return write(*args)
        except OSError as exc:
            raise self._stop(exc) from None

    def _stop(self, exc: OSError) -> RecordingStopped:
        """A write failed: close the file as it is (its finished chunks stay readable), drop
        what is held, and say so in one line."""
        self.writer.abort()
        self._held.clear()
        self.failure = (
            f'{NAME}: cannot write {self.output} ({exc.strerror or exc}): recording stopped; '
            f'the file keeps every chunk finished before (complete it with '
            f'python -m flexarm_tools.recording.mcap_io recover {self.output} DST)')
        return RecordingStopped(self.failure)

    def add_topic(self, topic: str, type_name: str, offered: Sequence) -> None:
        """A topic subscribed: its schema and channel (``offered``: the publishers' QoS)."""
        self._guarded(self.writer.add_topic, topic, type_name, offered)

    # -------------------------------------------------------------------- messages
    def receiver(self, topic: str, stamped: bool) -> Callable[[bytes, dict], None]:
        """The raw subscription's callback of ``topic``: ``(cdr, info)`` held with its log time
        (``info['received_timestamp']``, else now) and publish time (the CDR's leading stamp
        if ``stamped``, else the log time)."""
        hold = self._held.append
        clock_ns = self._clock_ns

        def on_message(cdr: bytes, info: dict) -> None:
            received = info.get('received_timestamp') or clock_ns()
            hold((topic, cdr, received, stamp_ns(cdr, received) if stamped else received))
        return on_message

    def write_received(self, cut: Optional[int]) -> None:
        """End of a batch: write what was received up to ``cut`` (None: all) and finish the
        open chunk if it is older than the chunk interval."""
        self._write_ordered(cut)
        self._guarded(self.writer.flush_if_due)

    def _write_ordered(self, cut: Optional[int]) -> None:
        """Write the held messages received up to ``cut`` (None: all), sorted by log time.

        Log times never go back in the file: a message received before the last one written
        is written with the last log time. So every chunk's time range starts where the
        previous one ended.
        """
        waiting = self._held
        if not waiting:
            return
        waiting.sort(key=_by_log_time)      # stable: per topic, the order of reception
        n = len(waiting) if cut is None else bisect.bisect_right(waiting, cut, key=_by_log_time)
        if self.failure:
            raise RecordingStopped(self.failure)
        write, last = self.writer.write, self._last_log_time
        try:
            for topic, cdr, log_time, publish_time in waiting[:n]:
                if log_time < last:
                    log_time = last
                    self.clamped_log_times += 1
                last = log_time
                write(topic, cdr, log_time, publish_time)
        except OSError as exc:
            raise self._stop(exc) from None
        self._last_log_time = last
        del waiting[:n]

    # -------------------------------------------------------------------- losses
    def lost_due(self, now: float) -> bool:
        """Time to take the readers' message_lost counts (every ``LOST_CHECK_PERIOD_S``)?"""
        return self._lost_every.due(now)

    def count_lost(self, topic: str, change: int) -> str:
        """Add what a reader's message_lost status counted since the last look; the warning
        line to log ('' if nothing was lost)."""
        if change <= 0:
            return ''
        self.lost[topic] = self.lost.get(topic, 0) + change
        return (f'{topic}: {change} messages lost in the middleware (DDS sample lost; '
                f'{self.lost[topic]} in all)')

    # -------------------------------------------------------------------- the end
    def finish(self) -> List[str]:
        """Write what is held, close the file complete and indexed; the summary lines
        (none after a failed write: the file was closed as it was then)."""
        if self.failure or self.closed:
            return []
        self._write_ordered(None)
        if self.lost:       # a complete recording keeps rosbag2's metadata only
            self._guarded(self.writer.add_metadata, LOST_METADATA_NAME, {
                f'lost:{topic}': str(self.lost.get(topic, 0)) for topic in self.topics})
        self._guarded(self.writer.close)
        self.closed = True
        counts = self.writer.counts
        lines = [f'{NAME}: {sum(counts.values())} messages in {self.output}'
                 f'; {sum(self.lost.values())} lost in the middleware']
        for topic in self.topics:
            lost = self.lost.get(topic, 0)
            lines.append(f'  {topic}: {counts.get(topic, 0)}' + (f' ({lost} lost)' if lost
                                                                  else ''))
        return lines


def run_batches(poll: Callable[[], object], running: Callable[[], bool],
                period_s: float = POLL_PERIOD_S, clock: Callable[[], float] = time.monotonic,
                sleep: Callable[[float], None] = time.sleep) -> None:
    """``poll()`` once a ``period_s`` while ``running()`` (batches also under load: taking
    messages as they trickle in would wake the recorder per message and compete with the
    nodes it records), then once more: what arrived up to the stop."""
    while running():
        t0 = clock()
        poll()
        rest = period_s - (clock() - t0)
        if rest > 0:
            sleep(rest)
    poll()


# ------------------------------------------------------------------------ command line
def sched_priority(text: str) -> int:
    """argparse type of --sched-priority: an integer 0..99."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f'{text!r} is not an integer 0..99')
    return value


def parse_args(args: Sequence[str]) -> argparse.Namespace:
    parser = OneLineParser(
        prog=NAME, description='Record topics into one rosbag2-style MCAP file.')
    parser.add_argument('-o', '--output', default='run.mcap', help='output .mcap file')
    parser.add_argument('--topics', nargs='+', type=parse_topic,
                        default=list(DEFAULT_TOPICS), metavar='NAME:TYPE',
                        help='topics to record (default: the flexarm topics)')
    parser.add_argument('--chunk-interval', type=float, default=1.0,
                        help='seconds after which an open chunk is written (kill -9 bound)')
    parser.add_argument('--chunk-size', type=int, default=1 << 20,
                        help='bytes after which an open chunk is written')
    parser.add_argument('--compression', choices=('zstd', 'lz4', 'none'), default='zstd')
    parser.add_argument('--sched-priority', type=sched_priority, default=0, metavar='N',
                        help='run the recorder SCHED_FIFO at N (1..99, where permitted; '
                             'default 0: normal scheduling)')
    parser.add_argument('--scenario', metavar='FILE',
                        help='scenario file of the run (e.g. the run directory\'s resolved '
                             'scenario.yaml): recorded complete in the metadata record '
                             f'{METADATA_NAME!r}, for plot and replay')
    return parser.parse_args(args)


def open_recording(output: str, topics: Sequence[str], options: argparse.Namespace,
                   scenario_file: Optional[str] = None) -> Recording:
    """The `Recording` of the command line, with the scenario's metadata record if given.

    :raises ValueError: one line naming the option or file and what is wrong (bad input).
    """
    metadata = None
    if scenario_file:
        from flexarm_msgs_cfg.scenario import load_scenario
        from flexarm_tools.recording.reader import scenario_metadata
        try:
            metadata = scenario_metadata(load_scenario(scenario_file))
        except OSError as exc:
            raise ValueError(f'--scenario {scenario_file}: {exc.strerror or exc}') from None
    try:
        return Recording(output, topics, chunk_size=options.chunk_size,
                         chunk_interval=options.chunk_interval,
                         compression=options.compression, metadata=metadata)
    except OSError as exc:
        raise ValueError(f'output {output}: cannot be written ({exc.strerror or exc})') from None
    except RecordingStopped as exc:
        raise ValueError(str(exc).removeprefix(f'{NAME}: ')) from None
    except ValueError as exc:       # BagWriter's: the compression or a chunk bound
        raise ValueError(f'--chunk-size {options.chunk_size}, --chunk-interval '
                         f'{options.chunk_interval}, --compression {options.compression}: '
                         f'{exc}') from None
