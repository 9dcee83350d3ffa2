"""Which topics the recorder records and when it subscribes them (no rclpy, no DDS).

`DEFAULT_TOPICS` are the flexarm topics; `topic_specs` checks ``name:pkg/msg/Type`` strings at
start-up (a bad one is refused with the string and what is wrong, not at discovery).
`TopicPlan` is rosbag2's discovery rule: a topic is subscribed once a publisher of its type is
seen, with the QoS those publishers offer; publishers of another type are warned about once.
`stamp_ns` reads a message's source stamp straight from its CDR bytes for the types whose first
field is a ``std_msgs/Header`` or a ``builtin_interfaces/Time`` (`has_leading_stamp`).
"""
from __future__ import annotations

import importlib
import struct
from dataclasses import dataclass
from typing import Callable, Dict, List, Sequence, Tuple

from rosidl_parser import definition as idl      # the generated classes' field types (no DDS)

from flexarm_tools.recording.mcap_io import message_definition

DEFAULT_TOPICS: Tuple[Tuple[str, str], ...] = (
    ('/joint_states', 'sensor_msgs/msg/JointState'),
    ('/flexarm/elastic_states', 'sensor_msgs/msg/JointState'),
    ('/flexarm/effort_command', 'sensor_msgs/msg/JointState'),
    ('/effort_controller/commands', 'std_msgs/msg/Float64MultiArray'),
    ('/flexarm/desired_state', 'sensor_msgs/msg/JointState'),
    ('/flexarm/feedback_command', 'flexarm_msgs/msg/FeedbackCommand'),
    ('/clock', 'rosgraph_msgs/msg/Clock'),
    ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'),
    ('/flexarm/arm_markers', 'visualization_msgs/msg/MarkerArray'),
    # the estimator node's (issue 9): scripts/run --sensors builds run.csv's estimate columns
    ('/flexarm/estimate/joint_states', 'sensor_msgs/msg/JointState'),
    ('/flexarm/estimate/elastic_states', 'sensor_msgs/msg/JointState'),
    ('/flexarm/estimate/covariance', 'std_msgs/msg/Float64MultiArray'),
    ('/rosout', 'rcl_interfaces/msg/Log'),
)

DISCOVERY_PERIOD_S = 0.01

_STAMPED_FIRST_FIELDS = frozenset({
    ('std_msgs', 'msg', 'Header'),
    ('builtin_interfaces', 'msg', 'Time'),
})
_STAMP_LE = struct.Struct('<iI').unpack_from
_STAMP_BE = struct.Struct('>iI').unpack_from
_NS_PER_S = 1_000_000_000


def parse_topic(spec: str) -> Tuple[str, str]:
    """Parse ``name:pkg/msg/Type`` into ``(name, type_name)``."""
    name, sep, type_name = spec.partition(':')
    if not sep or not name or type_name.count('/') != 2:
        raise ValueError(f'topic {spec!r} is not of the form name:pkg/msg/Type')
    return name, type_name


def message_class(type_name: str):
    """Import the rclpy message class of ``pkg/msg/Type`` (the generated module; no DDS)."""
    package, subfolder, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.{subfolder}'), name)


def topic_specs(specs: Sequence[str]) -> List[Tuple[str, str]]:
    """``(name, type_name)`` of each ``name:pkg/msg/Type``, its type checked now (its message
    class imports, its definition is installed), not at discovery.

    :raises ValueError: one line naming the parameter ``topics``, the string and what is wrong.
    """
    checked = []
    for spec in specs:
        try:
            name, type_name = parse_topic(spec)
            message_class(type_name)
            message_definition(type_name)
        except ValueError as exc:
            raise ValueError(f'topics: {exc}') from None
        except (ImportError, AttributeError, LookupError, OSError) as exc:
            raise ValueError(f'topics: {spec!r}: no message type {type_name} here '
                             f'({exc})') from None
        checked.append((name, type_name))
    return checked


def has_leading_stamp(msg_class) -> bool:
    """True if the CDR of this type starts with a stamp (Header or Time first field)."""
    fields = msg_class.SLOT_TYPES
    return bool(fields) and isinstance(fields[0], idl.NamespacedType) and (
        tuple(fields[0].namespaced_name()) in _STAMPED_FIRST_FIELDS)


def stamp_ns(cdr: bytes, fallback: int) -> int:
    """Read the leading ``int32 sec, uint32 nanosec`` after the encapsulation header.

    Returns ``fallback`` for a negative stamp (MCAP times are unsigned) and for a message too
    short to hold one (garbage is recorded as it came, never a crash).
    """
    if len(cdr) < 12:
        return fallback
    sec, nanosec = (_STAMP_LE if cdr[1] & 1 else _STAMP_BE)(cdr, 4)
    stamp = sec * _NS_PER_S + nanosec
    return stamp if stamp >= 0 else fallback


class Every:
    """Due at the first look and then once a ``period_s`` (on the caller's monotonic clock)."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.next = 0.0

    def due(self, now: float) -> bool:
        if now < self.next:
            return False
        self.next = now + self.period_s
        return True


@dataclass(frozen=True)
class Discovered:
    """What a look at a topic's publishers decided: subscribe it (``offered``: the QoS of the
    publishers of its type) or, once, warn about publishers of another type (``warning``)."""

    topic: str
    type_name: str
    offered: tuple = ()
    warning: str = ''


class TopicPlan:
    """The topics to record (resolved names, in the order given) and those not yet subscribed.

    ``publishers_of(topic)`` (the node's ``get_publishers_info_by_topic``) returns objects with
    ``topic_type`` and ``qos_profile``.
    """

    def __init__(self, topics: Sequence[Tuple[str, str]],
                 period_s: float = DISCOVERY_PERIOD_S):
        self.awaited: Dict[str, str] = dict(topics)      # topic -> type, not yet subscribed
        self.topics: List[str] = list(self.awaited)
        self._type_warned: set = set()
        self._looks = Every(period_s)

    def due(self, now: float) -> bool:
        """Time to look again (only while a topic is awaited)?"""
        return bool(self.awaited) and self._looks.due(now)

    def discover(self, publishers_of: Callable[[str], Sequence]) -> List[Discovered]:
        """Look at every awaited topic's publishers: those with a publisher of their type are
        no longer awaited (subscribe them); the rest wait (a type mismatch is said once)."""
        decided = []
        for topic, type_name in list(self.awaited.items()):
            publishers = publishers_of(topic)
            offered = tuple(p.qos_profile for p in publishers if p.topic_type == type_name)
            if offered:
                del self.awaited[topic]
                decided.append(Discovered(topic, type_name, offered))
            elif publishers and topic not in self._type_warned:
                self._type_warned.add(topic)
                decided.append(Discovered(topic, type_name, warning=(
                    f'{topic}: publishers of type {publishers[0].topic_type}, '
                    f'not {type_name}; waiting for a {type_name} publisher')))
        return decided
