"""MCAP recording library laid out like rosbag2's MCAP storage (ROS 2 Jazzy).

Files written by :class:`BagWriter` follow rosbag2's MCAP storage layout, for ``ros2 bag``,
Foxglove and ``rosbags``:

* header profile ``ros2``;
* one schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``, data the
  full definition text with every nested dependency (see :func:`message_definition`);
* one channel per topic: message encoding ``cdr``, metadata ``offered_qos_profiles``
  (rosbag2's YAML, see :func:`qos_yaml`) and ``topic_type_hash`` (RIHS01);
* messages carry the CDR bytes unchanged, log time = receive time, publish time =
  source time;
* chunked, chunk-compressed data section with message indexes, a ``rosbag2`` metadata
  record (``serialized_metadata`` + ``ROS_DISTRO``), statistics and summary.

Crash safety: the open chunk is finished and handed to the OS whenever it holds
``chunk_size`` bytes or its first message was written ``chunk_interval`` seconds ago
(checked on every write and by :meth:`BagWriter.flush_if_due`).  After ``kill -9``
every finished chunk is on disk; :func:`recover` rewrites such a file into a complete
one.

:func:`serialize` gives the CDR bytes a raw subscriber receives for an rclpy message
(``rosbags``' serializer; ``rclpy.serialization.serialize_message`` can not be used for
that: its buffer has uninitialized alignment padding and may be over-long).
"""

import functools
import importlib.util
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Union

import numpy as np
import yaml
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

__all__ = [
    'BagWriter',
    'message_definition',
    'qos_yaml',
    'RecoveryError',
    'recover',
    'recover_in_place',
    'serialize',
    'type_hash',
]

ROS_DISTRO = 'jazzy'
LIBRARY = 'flexarm mcap_io'
ROSBAG2_METADATA_VERSION = 9

_NS_PER_S = 1_000_000_000
# Message record: opcode u8 + length u64 + channel u16 + sequence u32 + 2 x time u64.
_MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
_DEFINITION_SEPARATOR = '=' * 80 + '\n'
_PRIMITIVE_MSG_TYPES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'))


# --------------------------------------------------------------------------------------
# Message definitions

def _split_type_name(type_name: str):
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into ``(pkg, subfolder, Type)``."""
    parts = type_name.split('/')
    if len(parts) == 2:
        return parts[0], 'msg', parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise ValueError(f'invalid ROS type name {type_name!r} (expected pkg/msg/Type)')


def _prefix_candidates(package: str) -> Iterator[Path]:
    """Install prefixes that may hold ``share/<package>``, most specific first."""
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            yield Path(prefix)
    # Python package location: <prefix>/lib/pythonX.Y/site-packages/<package>/.
    spec = importlib.util.find_spec(package)
    if spec is not None and spec.origin:
        yield from Path(spec.origin).resolve().parents
    for prefix in (os.environ.get('VIRTUAL_ENV'), sys.prefix):
        if prefix:
            yield Path(prefix)


@functools.lru_cache(maxsize=None)
def _share_directory(package: str) -> Path:
    """Locate the installed ``share/<package>`` directory.

    Uses ``AMENT_PREFIX_PATH`` when set (sourced ROS install), else the prefix of the
    package's Python module, ``$VIRTUAL_ENV`` and ``sys.prefix`` (pip-installed ROS).
    """
    for prefix in _prefix_candidates(package):
        share = prefix / 'share' / package
        if (share / 'package.xml').is_file():
            return share
    raise LookupError(f'share directory of ROS package {package!r} not found')


def _definition_dependencies(text: str, package: str) -> List[str]:
    """Return the sorted non-primitive field types (``pkg/Type``) used in a .msg text."""
    dependencies = set()
    for line in text.splitlines():
        tokens = line.split('#', 1)[0].split()
        if len(tokens) < 2:
            continue
        field_type = tokens[0].split('[', 1)[0].split('<', 1)[0]
        if field_type in _PRIMITIVE_MSG_TYPES:
            continue
        if '/' not in field_type:
            field_type = f'{package}/{field_type}'
        dependencies.add(field_type)
    return sorted(dependencies)


@functools.lru_cache(maxsize=None)
def _msg_file_text(type_name: str) -> str:
    package, subfolder, name = _split_type_name(type_name)
    return (_share_directory(package) / subfolder / f'{name}.msg').read_text(encoding='utf-8')


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Return the ``ros2msg`` schema text of a message type, as rosbag2 writes it.

    The text of ``share/<pkg>/msg/<Type>.msg`` is followed by each transitive
    dependency exactly once (depth first, dependencies of one file in sorted order),
    each introduced by a line of 80 ``=`` and a ``MSG: pkg/Type`` line.

    :param type_name: e.g. ``'sensor_msgs/msg/JointState'``.
    :raises LookupError: if the package is not installed.
    :raises FileNotFoundError: if the package has no such ``.msg`` file.
    """
    seen = set()

    def expand(name: str) -> str:
        package = _split_type_name(name)[0]
        text = _msg_file_text(name)
        parts = [text]
        for dependency in _definition_dependencies(text, package):
            if dependency not in seen:
                seen.add(dependency)
                parts.append(f'\n{_DEFINITION_SEPARATOR}MSG: {dependency}\n')
                parts.append(expand(dependency))
        return ''.join(parts)

    return expand(type_name)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """Return the RIHS01 type description hash of a message type ('' if unavailable).

    Read from the ``share/<pkg>/msg/<Type>.json`` generated by
    rosidl_generator_type_description.
    """
    package, subfolder, name = _split_type_name(type_name)
    full_name = f'{package}/{subfolder}/{name}'
    try:
        path = _share_directory(package) / subfolder / f'{name}.json'
        description = json.loads(path.read_text(encoding='utf-8'))
    except (LookupError, OSError, ValueError):
        return ''
    for entry in description.get('type_hashes', ()):
        if entry.get('type_name') == full_name:
            return entry.get('hash_string', '')
    return ''


# --------------------------------------------------------------------------------------
# QoS

def _duration_dict(duration) -> Dict[str, int]:
    sec, nsec = divmod(duration.nanoseconds, _NS_PER_S)
    return {'sec': sec, 'nsec': nsec}


def _qos_dict(profile) -> dict:
    return {
        'history': profile.history.short_key,
        'depth': profile.depth,
        'reliability': profile.reliability.short_key,
        'durability': profile.durability.short_key,
        'deadline': _duration_dict(profile.deadline),
        'lifespan': _duration_dict(profile.lifespan),
        'liveliness': profile.liveliness.short_key,
        'liveliness_lease_duration': _duration_dict(profile.liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(profile.avoid_ros_namespace_conventions),
    }


def _default_qos():
    from rclpy.qos import (QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile,
                           QoSReliabilityPolicy)
    return QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=10,
                      reliability=QoSReliabilityPolicy.RELIABLE,
                      durability=QoSDurabilityPolicy.VOLATILE)


def _qos_dicts(profiles) -> List[dict]:
    if profiles is None:
        profiles = [_default_qos()]
    elif not isinstance(profiles, (list, tuple)):
        profiles = [profiles]
    return [_qos_dict(profile) for profile in profiles]


def _dump_yaml(data) -> str:
    return yaml.safe_dump(data, default_flow_style=False, sort_keys=False)


def qos_yaml(profile=None) -> str:
    """Return rosbag2's (Jazzy, metadata version 9) ``offered_qos_profiles`` YAML.

    :param profile: an ``rclpy.qos.QoSProfile``, a sequence of them (one per offering
        publisher), or ``None`` for the default reliable / keep-last(10) / volatile.
    :return: a YAML sequence with history, depth, reliability, durability, deadline,
        lifespan, liveliness, liveliness_lease_duration ({sec, nsec}) and
        avoid_ros_namespace_conventions per profile.
    """
    return _dump_yaml(_qos_dicts(profile))


# --------------------------------------------------------------------------------------
# CDR serialization of rclpy messages (rosbags' serializer)

# rosbags' sequence/array element dtypes for rosidl base types
_BASE_DTYPES = {
    'bool': 'bool', 'byte': 'uint8', 'char': 'uint8', 'int8': 'int8', 'uint8': 'uint8',
    'int16': 'int16', 'uint16': 'uint16', 'int32': 'int32', 'uint32': 'uint32',
    'int64': 'int64', 'uint64': 'uint64', 'float32': 'float32', 'float64': 'float64',
}


@functools.lru_cache(maxsize=1)
def _typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def _ros_type_name(msg) -> str:
    return f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"


def _to_rosbags(value, typename: str):
    """The rosbags dataclass of an rclpy message (fields by the typestore's definition)."""
    return _converter(typename)(value)


@functools.lru_cache(maxsize=None)
def _converter(typename: str):
    """A function rclpy message -> rosbags message of ``typename``, its field conversions
    resolved once per type (a MarkerArray has ~100 nested messages)."""
    from rosbags.typesys.store import Nodetype
    store = _typestore()
    cls = store.types[typename]
    fields = []
    for name, (kind, detail) in store.fielddefs[typename][1]:
        if kind == Nodetype.BASE:
            fields.append((name, _base_converter(detail[0])))
        elif kind == Nodetype.NAME:
            fields.append((name, _Lazy(detail)))
        else:
            (elem_kind, elem_detail), _size = detail
            if elem_kind == Nodetype.NAME:
                sub = _Lazy(elem_detail)
                fields.append((name, lambda v, sub=sub: [sub(e) for e in v]))
            elif elem_detail[0] == 'string':
                fields.append((name, list))
            else:
                fields.append((name, _array_converter(elem_detail[0])))

    def convert(value):
        # std_msgs/Empty's placeholder member is not in rclpy: 0
        return cls(**{name: fn(getattr(value, name, 0)) for name, fn in fields})
    return convert


class _Lazy:
    """The converter of a nested type, looked up on first use (types may be recursive)."""

    def __init__(self, typename: str):
        self.typename = typename
        self.fn = None

    def __call__(self, value):
        if self.fn is None:
            self.fn = _converter(self.typename)
        return self.fn(value)


def _base_converter(base: str):
    if base in ('byte', 'char'):      # rclpy's byte: b'\x01', char: 'a'; rosbags': ints
        return lambda v: v[0] if isinstance(v, bytes) else (ord(v) if isinstance(v, str) else v)
    return lambda v: v


def _array_converter(base: str):
    dtype = _BASE_DTYPES[base]

    def convert(v):
        if base in ('byte', 'char') and len(v) and isinstance(v[0], bytes):
            v = b''.join(v)
        if isinstance(v, (bytes, bytearray)):
            return np.frombuffer(v, dtype=np.uint8).copy()
        return np.asarray(v, dtype=dtype)
    return convert


def serialize(msg) -> bytes:
    """The CDR bytes (little endian) of an rclpy message, as a raw subscriber receives them.

    Serialized by ``rosbags`` (its typestore of ROS 2 Jazzy): alignment padding zero and the
    buffer exactly as long as the data.  ``rclpy.serialization.serialize_message`` can not
    be recorded as it is: it leaves padding uninitialized and returns an over-long buffer
    (e.g. +8 bytes for a JointState without velocity/effort).
    """
    typename = _ros_type_name(msg)
    return bytes(_typestore().serialize_cdr(_to_rosbags(msg, typename), typename))


# --------------------------------------------------------------------------------------
# Writer

_COMPRESSION = {
    'zstd': CompressionType.ZSTD,
    'lz4': CompressionType.LZ4,
    'none': CompressionType.NONE,
}


@dataclass
class _Topic:
    channel_id: int
    type_name: str
    qos: List[dict]
    type_hash: str
    count: int = 0


class BagWriter:
    """Write one rosbag2-compatible ``.mcap`` file from raw CDR messages.

    :param path: output file (``.mcap``); parent directory must exist.
    :param chunk_size: a chunk is finished once its messages reach this many bytes.
    :param compression: ``'zstd'`` (default), ``'lz4'`` or ``'none'`` chunk compression.
    :param chunk_interval: seconds; a chunk is also finished once its first message is
        this old (wall clock), so a ``kill -9`` loses at most the messages written in
        the last ``chunk_interval`` seconds (plus the period at which
        :meth:`flush_if_due` is called when no messages arrive) and at most
        ``chunk_size`` bytes of them. ``None``: chunks by size only (no clock read per
        message; an offline file whose bytes must not depend on the machine's speed).

    Not thread-safe: call all methods from one thread.
    """

    def __init__(self, path: Union[str, os.PathLike], chunk_size: int = 1 << 20,
                 compression: str = 'zstd', chunk_interval: Optional[float] = 1.0):
        if compression not in _COMPRESSION:
            raise ValueError(f'compression must be one of {sorted(_COMPRESSION)}')
        if chunk_size <= 0 or (chunk_interval is not None and chunk_interval <= 0):
            raise ValueError('chunk_size and chunk_interval must be positive')
        self.path = Path(path)
        self.chunk_size = chunk_size
        self.chunk_interval = chunk_interval
        self._interval_ns = None if chunk_interval is None else int(chunk_interval * _NS_PER_S)
        self._stream = open(self.path, 'wb')
        # Chunks are finished by this class (size/age bounds + stream flush), never by
        # mcap's own size check, so that every finished chunk reaches the OS at once.
        self._writer = Writer(self._stream, chunk_size=1 << 62,
                              compression=_COMPRESSION[compression])
        self._writer.start(profile='ros2', library=LIBRARY)
        self._topics: Dict[str, _Topic] = {}
        self._schemas: Dict[str, int] = {}
        self._pending_bytes = 0
        self._pending_since = 0
        self._start_ns: Optional[int] = None
        self._end_ns = 0
        self._closed = False

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    @property
    def counts(self) -> Dict[str, int]:
        """Messages written so far, per topic."""
        return {name: topic.count for name, topic in self._topics.items()}

    def add_topic(self, name: str, type_name: str, qos_profile=None, *,
                  definition: Optional[str] = None,
                  topic_type_hash: Optional[str] = None) -> int:
        """Register a topic (MCAP schema + channel) and return its channel id.

        :param name: topic name, e.g. ``'/joint_states'``.
        :param type_name: ``pkg/msg/Type``.
        :param qos_profile: offered QoS: ``rclpy.qos.QoSProfile``, a sequence of them,
            ``None`` (default reliable/keep-last/volatile) or an already serialized
            ``offered_qos_profiles`` YAML string.
        :param definition: schema text; default :func:`message_definition`.
        :param topic_type_hash: RIHS01 hash; default :func:`type_hash`.
        """
        if name in self._topics:
            raise ValueError(f'topic {name!r} already added')
        if isinstance(qos_profile, str):
            qos_text = qos_profile
            qos = yaml.safe_load(qos_text) or []
        else:
            qos = _qos_dicts(qos_profile)
            qos_text = _dump_yaml(qos)
        if topic_type_hash is None:
            topic_type_hash = type_hash(type_name)
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            text = message_definition(type_name) if definition is None else definition
            schema_id = self._writer.register_schema(
                name=type_name, encoding='ros2msg', data=text.encode('utf-8'))
            self._schemas[type_name] = schema_id
        channel_id = self._writer.register_channel(
            topic=name, message_encoding='cdr', schema_id=schema_id,
            metadata={'offered_qos_profiles': qos_text, 'topic_type_hash': topic_type_hash})
        self._topics[name] = _Topic(channel_id, type_name, qos, topic_type_hash)
        return channel_id

    def write(self, topic: str, cdr_bytes: bytes, log_time_ns: int,
              publish_time_ns: int) -> None:
        """Append one serialized message of a registered topic.

        :param cdr_bytes: CDR data exactly as received (encapsulation header included).
        :param log_time_ns: receive time, ns since the Unix epoch.
        :param publish_time_ns: source time (header stamp), ns.
        """
        entry = self._topics[topic]
        timed = self._interval_ns is not None
        now = time.monotonic_ns() if timed else 0
        if not self._pending_bytes:
            self._pending_since = now
        self._writer.add_message(entry.channel_id, log_time_ns, cdr_bytes, publish_time_ns)
        entry.count += 1
        if self._start_ns is None or log_time_ns < self._start_ns:
            self._start_ns = log_time_ns
        if log_time_ns > self._end_ns:
            self._end_ns = log_time_ns
        self._pending_bytes += len(cdr_bytes) + _MESSAGE_RECORD_OVERHEAD
        if (self._pending_bytes >= self.chunk_size
                or timed and now - self._pending_since >= self._interval_ns):
            self.flush()

    def add_metadata(self, name: str, data: Dict[str, str]) -> None:
        """Write an MCAP metadata record (the ``rosbag2`` record is written by close())."""
        self._writer.add_metadata(name, data)

    def flush_if_due(self) -> bool:
        """Finish the open chunk if it is older than ``chunk_interval``; True if done.

        Call periodically (e.g. from a timer) so that the age bound also holds when no
        further messages arrive.
        """
        if self._pending_bytes and self._interval_ns is not None and (
                time.monotonic_ns() - self._pending_since >= self._interval_ns):
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Finish the open chunk (if any) and hand everything to the OS."""
        self._writer.flush()
        self._pending_bytes = 0

    def abort(self) -> None:
        """Close the file without finishing it (after a write error); never raises."""
        self._closed = True
        try:
            self._stream.close()
        except OSError:
            pass

    def close(self, sync: bool = False) -> None:
        """Write the rosbag2 metadata record, summary, statistics and indexes; close
        (``sync``: and wait until the data is on disk, fsync).

        Idempotent.
        """
        if self._closed:
            return
        self._closed = True
        self.flush()
        self._writer.add_metadata('rosbag2', {
            'serialized_metadata': self._rosbag2_metadata(),
            'ROS_DISTRO': ROS_DISTRO,
        })
        self._writer.finish()
        if sync:
            self._stream.flush()
            os.fsync(self._stream.fileno())
        self._stream.close()

    def _rosbag2_metadata(self) -> str:
        """rosbag2 ``BagMetadata`` (version 9) as YAML, like rosbag2 writes it."""
        start = self._start_ns or 0
        duration = self._end_ns - start if self._start_ns is not None else 0
        total = sum(topic.count for topic in self._topics.values())
        file_name = self.path.name
        return _dump_yaml({
            'version': ROSBAG2_METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': total,
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': name,
                        'type': topic.type_name,
                        'serialization_format': 'cdr',
                        'offered_qos_profiles': topic.qos,
                        'type_description_hash': topic.type_hash,
                    },
                    'message_count': topic.count,
                }
                for name, topic in self._topics.items()
            ],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [file_name],
            'files': [{
                'path': file_name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': total,
            }],
            'custom_data': {},
            'ros_distro': ROS_DISTRO,
        })


# --------------------------------------------------------------------------------------
# Recovery

def _intact_records(stream) -> Iterator[object]:
    """Yield the records of an MCAP stream up to the first damaged one.

    Chunks are decompressed and CRC-checked as a whole, so a chunk cut by a crash
    yields nothing.
    """
    records = StreamReader(stream, validate_crcs=True).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except Exception:  # noqa: BLE001 - any parse failure marks the damaged tail
            return
        yield record


class RecoveryError(ValueError):
    """recover() could not write a complete file (one line: the file and why)."""


_MAGIC = b'\x89MCAP0\r\n'


def recover(src: Union[str, os.PathLike], dst: Union[str, os.PathLike],
            compression: str = 'zstd') -> int:
    """Rewrite a possibly truncated MCAP file (e.g. after ``kill -9``) completely.

    Every message of every intact chunk of ``src`` is copied with its times to a new
    indexed file ``dst`` with summary, statistics and a regenerated ``rosbag2``
    metadata record; schemas, channel metadata (QoS, type hash) and the other metadata
    records (the scenario) are kept as recorded.  Works on complete files too.  The same
    job as ``mcap recover`` of the MCAP CLI, keeping rosbag2's layout.

    :return: the number of messages recovered.
    :raises RecoveryError: ``src`` is no MCAP file (an empty or cut one gives 0), or ``dst`` could not be written (e.g. a
        full disk: ENOSPC); a partly written ``dst`` is removed.
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError('recover() needs a destination different from the source')
    try:
        with open(src, 'rb') as stream:
            head = stream.read(len(_MAGIC))
    except OSError as exc:
        raise RecoveryError(f'{src}: cannot be read ({exc.strerror or exc})') from None
    if not _MAGIC.startswith(head[:len(_MAGIC)]):    # (a cut header is a truncated file)
        raise RecoveryError(f'{src}: not an MCAP file, nothing to recover')
    writer = None
    try:
        with open(src, 'rb') as stream:
            writer = BagWriter(dst, compression=compression)
            recovered = _copy_intact(src, stream, writer)
            writer.close(sync=True)
    except OSError as exc:
        _discard(writer, dst)
        raise RecoveryError(f'{dst}: could not be written ({exc.strerror or exc}); '
                            f'{src} is left as it was') from None
    except BaseException:
        _discard(writer, dst)
        raise
    return recovered


def _discard(writer: Optional['BagWriter'], dst: Path) -> None:
    """Close and remove a partly written recovery output, ignoring further errors."""
    if writer is not None:
        writer.abort()
    try:
        dst.unlink()
    except OSError:
        pass


def _copy_intact(src: Path, stream, writer: 'BagWriter') -> int:
    schemas: Dict[int, Schema] = {}
    channels: Dict[int, Channel] = {}
    topics: Dict[int, str] = {}
    recovered = 0
    for record in _intact_records(stream):
        if isinstance(record, Schema):
            schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            channels.setdefault(record.id, record)
        elif isinstance(record, Message):
            topic = topics.get(record.channel_id)
            if topic is None:
                topic = _recover_topic(writer, channels[record.channel_id], schemas)
                topics[record.channel_id] = topic
            writer.write(topic, record.data, record.log_time, record.publish_time)
            recovered += 1
        elif isinstance(record, Metadata) and record.name != 'rosbag2':
            writer.add_metadata(record.name, record.metadata)
        elif isinstance(record, Header) and record.profile != 'ros2':
            raise RecoveryError(f'{src}: MCAP profile {record.profile!r}, expected ros2')
    return recovered


def is_complete(path: Union[str, os.PathLike]) -> bool:
    """True if ``path`` is a closed MCAP file whose summary can be read (nothing to recover)."""
    from mcap.reader import make_reader
    try:
        with open(path, 'rb') as fh:
            if fh.read(len(_MAGIC)) != _MAGIC:
                return False
            fh.seek(-len(_MAGIC), os.SEEK_END)
            if fh.read(len(_MAGIC)) != _MAGIC:
                return False
            fh.seek(0)
            return make_reader(fh).get_summary() is not None
    except Exception:  # noqa: BLE001 - whatever fails to parse is not complete
        return False


def recover_in_place(path: Union[str, os.PathLike]) -> dict:
    """Make ``path`` a complete file if it is not (the recorder died): never raises.

    The repaired file is written beside it (``<name>.recovering.mcap``), synced, and only then
    renamed over ``path``; if that fails (a full disk, ...), the partial file is removed and
    ``path`` left as it was, so a recording is never replaced by less than it held.
    Returns {"recovered": bool, "messages": int or None, "error": str ("" if none)}.
    """
    p = Path(path)
    if not p.is_file():
        return {"recovered": False, "messages": None, "error": f"{p}: no such file"}
    if is_complete(p):
        return {"recovered": False, "messages": None, "error": ""}
    tmp = p.with_name(p.stem + '.recovering.mcap')
    try:
        count = recover(p, tmp)
        os.replace(tmp, p)
    except (RecoveryError, OSError, ValueError) as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        return {"recovered": False, "messages": None, "error": str(exc)}
    return {"recovered": True, "messages": count, "error": ""}


def _recover_topic(writer: BagWriter, channel: Channel, schemas: Dict[int, Schema]) -> str:
    schema = schemas[channel.schema_id]
    writer.add_topic(
        channel.topic, schema.name,
        channel.metadata.get('offered_qos_profiles', ''),
        definition=schema.data.decode('utf-8'),
        topic_type_hash=channel.metadata.get('topic_type_hash', ''))
    return channel.topic


def main(argv: Optional[List[str]] = None) -> int:
    """Command line: ``python -m flexarm_tools.recording.mcap_io recover SRC DST``."""
    from ..cli_args import OneLineParser
    parser = OneLineParser(prog='python -m flexarm_tools.recording.mcap_io',
                                     description='MCAP file tools.')
    commands = parser.add_subparsers(dest='command', required=True)
    repair = commands.add_parser(
        'recover', help='rewrite a truncated recording (e.g. after kill -9) completely')
    repair.add_argument('src', help='truncated .mcap file')
    repair.add_argument('dst', help='complete .mcap file to write')
    args = parser.parse_args(argv)
    try:
        count = recover(args.src, args.dst)
    except (RecoveryError, ValueError) as exc:
        print(f'recover: {exc}', file=sys.stderr)
        return 2
    print(f'{count} messages recovered from {args.src} into {args.dst}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
