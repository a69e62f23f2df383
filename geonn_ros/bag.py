"""rosbag2-compatible MCAP recording: :class:`BagWriter` and a crash-tolerant :class:`BagReader`.

Files follow the MCAP ``ros2`` profile as ``rosbag2_storage_mcap`` (ROS 2 Jazzy) writes it:

- schema encoding ``ros2msg``; the schema text is the ``.msg`` definition with every nested
  definition appended after a ``=====...`` / ``MSG: pkg/Type`` delimiter, resolved depth-first
  from the installed ``share/<pkg>/msg/*.msg`` files exactly as ``LocalMessageDefinitionSource``
  does (rosbag2_cpp);
- message encoding ``cdr``, bytes stored unchanged;
- channel metadata ``offered_qos_profiles`` (YAML, metadata version 9: policy names as strings)
  and ``topic_type_hash`` (``RIHS01_...`` from ``share/<pkg>/msg/<Type>.json``);
- a ``rosbag2`` metadata record holding ``serialized_metadata`` (the bag info YAML that
  ``ros2 bag info`` decodes), written on :meth:`BagWriter.close`.

Our own ``geonn_ros`` metadata record (str -> str: run config, parameters) is written when the
writer opens, so even a recording whose process was killed describes itself.

The reader needs no ROS: it scans the records itself, tolerates a file cut anywhere after the
MCAP header (it reads up to the last complete record, salvaging the complete messages of a
partially written uncompressed chunk, and warns), and raises :class:`BagError` with one line
naming the file for anything that is not a readable MCAP file. ``rclpy`` is imported lazily and
only to serialize or decode message objects.
"""
from __future__ import annotations

import functools
import heapq
import importlib
import io
import json
import os
import re
import struct
import sys
import time
import warnings
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, NamedTuple

import yaml

if TYPE_CHECKING:  # typing.Self is Python >= 3.11; the package supports 3.10
    from typing import Self

__all__ = [
    'BagError',
    'BagMessage',
    'BagReader',
    'BagTruncatedWarning',
    'BagWriter',
    'DecodedMessage',
    'Qos',
    'message_definition',
    'normalize_type_name',
    'serialize_qos_profiles',
    'type_description_hash',
]

PROFILE = 'ros2'
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
METADATA_NAME = 'geonn_ros'
ROSBAG2_METADATA_NAME = 'rosbag2'
ROSBAG2_METADATA_VERSION = 9  # Jazzy: QoS policies serialized by name
ROS_DISTRO = 'jazzy'
DEFAULT_CHUNK_SIZE = 1024 * 1024  # rosbag2_storage_mcap's order of magnitude (mcap default 768 KiB)

_MAGIC = b'\x89MCAP0\r\n'
_DEFINITION_DELIMITER = '=' * 80 + '\n'


class BagError(ValueError):
    """A bag cannot be read or written; the message is one line naming the file."""


class BagTruncatedWarning(UserWarning):
    """The bag ends before its summary (e.g. the recorder was killed); data up to the cut is read."""


# --------------------------------------------------------------------------------------------
# QoS
# --------------------------------------------------------------------------------------------

#: RMW_DURATION_INFINITE as (sec, nsec), what Jazzy's rmw reports for an unbounded duration.
DURATION_INFINITE = (9223372036, 854775807)


@dataclass(frozen=True)
class Qos:
    """An offered QoS profile as rosbag2 records it (policy names as in ``rmw_qos_*_to_str``).

    The defaults are what a recorder sees for an rclpy publisher with a depth-10 reliable,
    volatile profile: DDS does not report history (``unknown``, depth 0) and reports unbounded
    durations as :data:`DURATION_INFINITE`. Durations are ``(sec, nsec)``.
    """

    history: str = 'unknown'
    depth: int = 0
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline: tuple[int, int] = DURATION_INFINITE
    lifespan: tuple[int, int] = DURATION_INFINITE
    liveliness: str = 'automatic'
    liveliness_lease_duration: tuple[int, int] = DURATION_INFINITE
    avoid_ros_namespace_conventions: bool = False

    @classmethod
    def from_rclpy(cls, profile: Any) -> Qos:
        """Convert an ``rclpy.qos.QoSProfile`` (duck-typed; rclpy is not imported)."""

        def duration(d: Any) -> tuple[int, int]:
            ns = int(d.nanoseconds)
            return (ns // 1_000_000_000, ns % 1_000_000_000)

        return cls(
            history=profile.history.name.lower(),
            depth=int(profile.depth),
            reliability=profile.reliability.name.lower(),
            durability=profile.durability.name.lower(),
            deadline=duration(profile.deadline),
            lifespan=duration(profile.lifespan),
            liveliness=profile.liveliness.name.lower(),
            liveliness_lease_duration=duration(profile.liveliness_lease_duration),
            avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
        )

    def to_dict(self) -> dict[str, Any]:
        """The profile as rosbag2 encodes it (``convert<Rosbag2QoS>::encode``, key order kept)."""

        def duration(d: tuple[int, int]) -> dict[str, int]:
            return {'sec': int(d[0]), 'nsec': int(d[1])}

        return {
            'history': self.history,
            'depth': int(self.depth),
            'reliability': self.reliability,
            'durability': self.durability,
            'deadline': duration(self.deadline),
            'lifespan': duration(self.lifespan),
            'liveliness': self.liveliness,
            'liveliness_lease_duration': duration(self.liveliness_lease_duration),
            'avoid_ros_namespace_conventions': bool(self.avoid_ros_namespace_conventions),
        }


def _as_qos_list(qos: Any) -> list[Qos]:
    if qos is None:
        return [Qos()]
    if isinstance(qos, (list, tuple)):
        return [q for item in qos for q in _as_qos_list(item)]
    if isinstance(qos, Qos):
        return [qos]
    if hasattr(qos, 'reliability') and hasattr(qos, 'liveliness_lease_duration'):
        return [Qos.from_rclpy(qos)]
    raise TypeError(f'qos must be a Qos, an rclpy QoSProfile or a list of them, not {type(qos).__name__}')


def _dump_yaml(data: Any) -> str:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)


def serialize_qos_profiles(profiles: Sequence[Qos]) -> str:
    """Channel metadata ``offered_qos_profiles`` (``serialize_rclcpp_qos_vector``, version 9)."""
    if not profiles:
        return ''
    return _dump_yaml([p.to_dict() for p in profiles])


# --------------------------------------------------------------------------------------------
# Message definitions (rosbag2_cpp LocalMessageDefinitionSource, in Python)
# --------------------------------------------------------------------------------------------

# Field types in .msg text ("foo_msgs/Bar" in "foo_msgs/Bar[] bar"); same regex as rosbag2_cpp.
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring',
})
_ROS_NAME = r'[a-zA-Z][a-zA-Z0-9_]*'
_TYPE_NAME = re.compile(rf'^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$')


def normalize_type_name(type_name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``; raise :class:`BagError` otherwise."""
    m = _TYPE_NAME.match(type_name)
    if not m:
        raise BagError(f'message type {type_name!r} is not of the form pkg/msg/Type')
    pkg, ns, name = m.groups()
    return f'{pkg}/{ns or "msg"}/{name}'


def _prefixes(extra: Sequence[str | os.PathLike] = ()) -> tuple[Path, ...]:
    """Install prefixes to search for ``share/<pkg>``: extra, AMENT_PREFIX_PATH, this Python's."""
    out: list[Path] = [Path(p) for p in extra]
    out += [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    out += [Path(sys.prefix), Path(sys.base_prefix)]
    seen: list[Path] = []
    for p in out:
        if p not in seen:
            seen.append(p)
    return tuple(seen)


def _find_interface_file(type_name: str, suffix: str, prefixes: tuple[Path, ...]) -> Path | None:
    pkg, ns, name = normalize_type_name(type_name).split('/')
    for prefix in prefixes:
        for share in (prefix / 'share' / pkg, prefix):  # a prefix may itself be a share dir
            candidate = share / ns / f'{name}{suffix}'
            if share.name == pkg and candidate.is_file():
                return candidate
    return None


@cache
def _load_msg_spec(type_name: str, prefixes: tuple[Path, ...]) -> tuple[str, tuple[str, ...]]:
    """Text of ``pkg/[msg/]Type``'s .msg file and its sorted non-primitive dependencies."""
    path = _find_interface_file(type_name, '.msg', prefixes)
    if path is None:
        searched = ', '.join(str(p / 'share') for p in prefixes)
        raise BagError(f'no .msg definition for {type_name} (searched {searched})')
    text = path.read_text(encoding='utf-8')
    package = type_name.split('/')[0]
    deps: set[str] = set()
    for m in _MSG_FIELD_TYPE.finditer(text):
        field_type = m.group(1)
        if field_type in _PRIMITIVE_TYPES:
            continue
        deps.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return text, tuple(sorted(deps))  # std::set order, as rosbag2_cpp iterates


def message_definition(type_name: str, search_prefixes: Sequence[str | os.PathLike] = ()) -> str:
    """Full ``ros2msg`` schema text of ``type_name`` with every nested definition, rosbag2 style.

    ``search_prefixes`` are install prefixes (holding ``share/<pkg>/msg``) tried before
    ``AMENT_PREFIX_PATH`` and this interpreter's prefix. Raises :class:`BagError` when a
    definition is missing.
    """
    prefixes = _prefixes(search_prefixes)
    root = normalize_type_name(type_name)
    seen: set[str] = set()

    def append_recursive(name: str, depth: int) -> str:
        if depth <= 0:
            raise BagError(f'reached max recursion depth resolving the definition of {root}')
        try:
            text, deps = _load_msg_spec(name, prefixes)
        except BagError as err:
            if name == root:
                raise
            raise BagError(f'definition of {root}: {err}') from None
        out = text
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                out += '\n' + _DEFINITION_DELIMITER + f'MSG: {dep}\n' + append_recursive(dep, depth - 1)
        return out

    return append_recursive(root, 50)


def type_description_hash(type_name: str, search_prefixes: Sequence[str | os.PathLike] = ()) -> str:
    """``RIHS01_...`` type hash from the installed ``<Type>.json``, or ``''`` if unavailable."""
    full = normalize_type_name(type_name)
    path = _find_interface_file(full, '.json', _prefixes(search_prefixes))
    if path is None:
        return ''
    try:
        doc = json.loads(path.read_text(encoding='utf-8'))
        for entry in doc.get('type_hashes', []):
            if entry.get('type_name') == full:
                return str(entry.get('hash_string', ''))
    except (OSError, ValueError, AttributeError):
        pass
    return ''


def _message_class(type_name: str) -> Any:
    """The generated Python class of ``pkg/msg/Type`` (what rosidl_runtime_py's get_message does)."""
    pkg, ns, name = normalize_type_name(type_name).split('/')
    module = importlib.import_module(f'{pkg}.{ns}')
    return getattr(module, name)


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------

def _library_string() -> str:
    try:
        from importlib.metadata import version
        mcap_version = version('mcap')
    except Exception:  # noqa: BLE001 - only cosmetic
        mcap_version = 'unknown'
    return f'geonn_ros bag.py; mcap-python {mcap_version}'


def _check_metadata(entries: dict[str, str] | None) -> dict[str, str]:
    entries = dict(entries or {})
    for k, v in entries.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise TypeError(f'metadata must map str to str; got {k!r}: {type(v).__name__}')
    return entries


@dataclass
class _Topic:
    name: str
    type_name: str
    channel_id: int
    qos: list[Qos]
    type_hash: str
    count: int = 0


class BagWriter:
    """Write a rosbag2-compatible MCAP file (one file, no ``metadata.yaml`` needed).

    Args:
        path_or_stream: file path (created or truncated; parent directories are created) or a
            seekable binary stream (e.g. ``io.BytesIO``), which is left open on :meth:`close`.
        metadata: str -> str entries for the ``geonn_ros`` metadata record, written right away.
        chunk_size: uncompressed bytes per chunk before it is written out [bytes].
        compression: ``'none'`` (rosbag2's default) or ``'lz4'``; ``'zstd'`` if ``zstandard`` is
            installed.
        flush_period_s: finish the open chunk and flush the file at least this often [s] of wall
            time (checked on each write), bounding what a SIGKILL loses; ``None`` disables it.
        search_prefixes: extra install prefixes for ``.msg`` lookup (see
            :func:`message_definition`).

    Usage::

        with BagWriter('run.mcap', {'config': cfg_yaml}) as bag:
            bag.add_topic('/agent_1/pose', 'geometry_msgs/msg/PoseStamped')
            bag.write('/agent_1/pose', cdr_bytes, log_time_ns)
    """

    def __init__(
        self,
        path_or_stream: str | os.PathLike | IO[bytes],
        metadata: dict[str, str] | None = None,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = 'none',
        flush_period_s: float | None = 1.0,
        search_prefixes: Sequence[str | os.PathLike] = (),
    ) -> None:
        from mcap.exceptions import McapError
        from mcap.writer import CompressionType, Writer

        compressions = {'none': CompressionType.NONE, 'lz4': CompressionType.LZ4,
                        'zstd': CompressionType.ZSTD}
        if compression not in compressions:
            raise BagError(f'unknown compression {compression!r} (use one of {sorted(compressions)})')
        entries = _check_metadata(metadata)
        if isinstance(path_or_stream, (str, os.PathLike)):
            self.path: Path | None = Path(path_or_stream)
            self._name = str(self.path)
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._stream: IO[bytes] = open(self.path, 'wb')  # noqa: SIM115 - closed in close()
            except OSError as err:
                raise BagError(f'{self._name}: cannot open for writing: {err.strerror or err}') from None
            self._owns_stream = True
        else:
            self.path = None
            self._name = getattr(path_or_stream, 'name', '<stream>')
            self._stream = path_or_stream
            self._owns_stream = False
        try:
            self._writer = Writer(self._stream, chunk_size=int(chunk_size),
                                  compression=compressions[compression])
        except McapError as err:  # e.g. UnsupportedCompressionError
            self._close_stream()
            raise BagError(f'{self._name}: {err}') from None
        self._writer.start(profile=PROFILE, library=_library_string())
        self._search_prefixes = tuple(search_prefixes)
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._message_count = 0
        self._start_ns: int | None = None
        self._end_ns = 0
        self._flush_period_s = flush_period_s
        self._last_flush = time.monotonic()
        self._closed = False
        if entries:
            self._writer.add_metadata(METADATA_NAME, entries)
            self._stream.flush()

    # -- topics and metadata ----------------------------------------------------------------

    def add_topic(self, name: str, type_name: str, qos: Any = None) -> None:
        """Register ``name`` with message type ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``).

        ``qos`` is a :class:`Qos`, an ``rclpy.qos.QoSProfile`` or a list of them (the offered
        profiles; default ``[Qos()]``). Registering the same topic and type again is a no-op;
        another type raises :class:`BagError`.
        """
        self._check_open()
        type_name = normalize_type_name(type_name)
        if name in self._topics:
            if self._topics[name].type_name != type_name:
                raise BagError(f'{self._name}: topic {name} already has type '
                               f'{self._topics[name].type_name}, not {type_name}')
            return
        if not name.startswith('/'):
            raise BagError(f'{self._name}: topic name {name!r} must be absolute (start with /)')
        profiles = _as_qos_list(qos)
        if type_name not in self._schemas:
            text = message_definition(type_name, self._search_prefixes)
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding=SCHEMA_ENCODING, data=text.encode('utf-8'))
        type_hash = type_description_hash(type_name, self._search_prefixes)
        channel_id = self._writer.register_channel(
            topic=name, message_encoding=MESSAGE_ENCODING, schema_id=self._schemas[type_name],
            metadata={'offered_qos_profiles': serialize_qos_profiles(profiles),
                      'topic_type_hash': type_hash})
        self._topics[name] = _Topic(name, type_name, channel_id, profiles, type_hash)

    def add_metadata(self, entries: dict[str, str], name: str = METADATA_NAME) -> None:
        """Write one more metadata record (str -> str); the reader merges records of a name."""
        self._check_open()
        self._writer.add_metadata(name, _check_metadata(entries))

    # -- messages ---------------------------------------------------------------------------

    def write(self, topic: str, data: bytes | bytearray | memoryview, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialized message, stored unchanged.

        ``log_time_ns`` is the receive time [ns] (rosbag2's ``recv_timestamp``; ``/clock`` time
        when recording sim time), ``publish_time_ns`` the send time [ns], default log time.
        """
        t = self._topics.get(topic)
        if t is None:
            self._check_open()
            raise BagError(f'{self._name}: topic {topic} was not added (call add_topic first)')
        if self._closed:
            self._check_open()
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if log_time_ns < 0 or publish_time_ns < 0:
            raise BagError(f'{self._name}: negative timestamp on {topic}')
        self._writer.add_message(channel_id=t.channel_id, log_time=log_time_ns, data=data,
                                 publish_time=publish_time_ns, sequence=t.count & 0xFFFFFFFF)
        t.count += 1
        self._message_count += 1
        if self._start_ns is None or log_time_ns < self._start_ns:
            self._start_ns = log_time_ns
        self._end_ns = max(self._end_ns, log_time_ns)
        if self._flush_period_s is not None:
            now = time.monotonic()
            if now - self._last_flush >= self._flush_period_s:
                self.flush()

    def write_msg(self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Serialize an rclpy message object with ``rclpy.serialization`` and :meth:`write` it."""
        from rclpy.serialization import serialize_message

        self.write(topic, serialize_message(msg), log_time_ns, publish_time_ns)

    def flush(self) -> None:
        """Write out the open chunk and flush the file (not fsync)."""
        self._check_open()
        self._writer.flush()
        self._last_flush = time.monotonic()

    # -- finishing --------------------------------------------------------------------------

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._message_count

    def rosbag2_metadata(self) -> dict[str, Any]:
        """The ``BagMetadata`` rosbag2 (version 9) would write for this file, as a dict."""
        start = self._start_ns or 0
        duration = self._end_ns - start if self._message_count else 0
        file_name = self.path.name if self.path is not None else 'stream.mcap'
        return {
            'version': ROSBAG2_METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': self._message_count,
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': t.name,
                        'type': t.type_name,
                        'serialization_format': MESSAGE_ENCODING,
                        'offered_qos_profiles': [q.to_dict() for q in t.qos],
                        'type_description_hash': t.type_hash,
                    },
                    'message_count': t.count,
                }
                for t in self._topics.values()
            ],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [file_name],
            'files': [{
                'path': file_name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': self._message_count,
            }],
            'custom_data': None,
            'ros_distro': ROS_DISTRO,
        }

    def close(self) -> None:
        """Write the ``rosbag2`` metadata, summary, statistics and indexes; close an owned file."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.add_metadata(ROSBAG2_METADATA_NAME, {
                'serialized_metadata': _dump_yaml(self.rosbag2_metadata()),
                'ROS_DISTRO': ROS_DISTRO,
            })
            self._writer.finish()
            self._stream.flush()
        finally:
            self._close_stream()

    def _close_stream(self) -> None:
        if self._owns_stream:
            self._stream.close()

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f'{self._name}: writer is closed')

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------

class BagMessage(NamedTuple):
    """One stored message: CDR bytes and times [ns]."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


class DecodedMessage(NamedTuple):
    """One message decoded into a message object (rclpy class or mcap_ros2 dynamic object)."""

    topic: str
    type_name: str
    msg: Any
    log_time_ns: int
    publish_time_ns: int


class _Corrupt(Exception):
    """Internal: a structural error; turned into BagError with the file name."""


@dataclass
class _Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class _Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass
class _Segment:
    """A run of records holding messages: a chunk's records, or top-level messages."""

    records_offset: int  # file offset of the (compressed) records
    records_length: int  # bytes available at records_offset
    compression: str  # '' when not compressed
    uncompressed_size: int
    uncompressed_crc: int
    start_ns: int
    end_ns: int
    order: int  # position in the file
    partial: bool = False  # cut by the end of the file; parse up to the last complete record


_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_STATISTICS, _OP_METADATA, _OP_DATA_END = 0x0B, 0x0C, 0x0F
_REC_HEAD = struct.Struct('<BQ')
_MSG_HEAD = struct.Struct('<HIQQ')
_CHUNK_HEAD = struct.Struct('<QQQI')
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')


class _Buf:
    """Bounds-checked little-endian parsing of one record body."""

    __slots__ = ('b', 'end', 'p')

    def __init__(self, b: bytes | memoryview, start: int = 0, end: int | None = None) -> None:
        self.b, self.p, self.end = b, start, len(b) if end is None else end

    def take(self, n: int) -> bytes | memoryview:
        if n < 0 or self.p + n > self.end:
            raise _Corrupt('record field runs past the end of its record')
        out = self.b[self.p:self.p + n]
        self.p += n
        return out

    def u16(self) -> int:
        return _U16.unpack(self.take(2))[0]

    def u32(self) -> int:
        return _U32.unpack(self.take(4))[0]

    def u64(self) -> int:
        return _U64.unpack(self.take(8))[0]

    def string(self) -> str:
        try:
            return bytes(self.take(self.u32())).decode('utf-8')
        except UnicodeDecodeError:
            raise _Corrupt('string field is not UTF-8') from None

    def str_map(self) -> dict[str, str]:
        n = self.u32()
        inner = _Buf(self.b, self.p, self.p + n)
        if inner.end > self.end:
            raise _Corrupt('map field runs past the end of its record')
        out: dict[str, str] = {}
        while inner.p < inner.end:
            k = inner.string()
            out[k] = inner.string()
        self.p = inner.end
        return out


def _parse_schema(body: _Buf) -> _Schema:
    sid = body.u16()
    name = body.string()
    encoding = body.string()
    data = bytes(body.take(body.u32()))
    return _Schema(sid, name, encoding, data)


def _parse_channel(body: _Buf) -> _Channel:
    cid = body.u16()
    schema_id = body.u16()
    topic = body.string()
    encoding = body.string()
    return _Channel(cid, schema_id, topic, encoding, body.str_map())


def _decompress(seg: _Segment, raw: bytes) -> bytes:
    if seg.compression == '':
        return raw
    if seg.compression == 'lz4':
        import lz4.frame
        return lz4.frame.decompress(raw)
    if seg.compression == 'zstd':
        try:
            import zstandard
            return zstandard.ZstdDecompressor().decompress(raw, max_output_size=seg.uncompressed_size)
        except ImportError:
            from backports import zstd  # type: ignore[import-not-found]
            return zstd.decompress(raw)
    raise _Corrupt(f'unsupported chunk compression {seg.compression!r}')


def open_bag(path) -> tuple['BagReader', list]:
    """BagReader(path) with the warnings it raised while opening (a truncated file's
    BagTruncatedWarning among them) returned instead of printed; BagError as BagReader raises it."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always', BagTruncatedWarning)
        reader = BagReader(path)
    return reader, list(caught)


class BagReader:
    """Read a recording written by :class:`BagWriter` (or any rosbag2/ros2-profile MCAP file).

    Opening scans the file's record structure; a file that ends early (no footer, e.g. the
    recorder was SIGKILLed) is read up to its last complete record: :attr:`truncated` is set,
    :attr:`problem` says where the file was cut, and a :class:`BagTruncatedWarning` is issued.
    An empty, non-MCAP or structurally corrupt file raises :class:`BagError`.

    Messages come in log-time order (ties in file order), like ``ros2 bag play``.
    """

    def __init__(self, path_or_stream: str | os.PathLike | IO[bytes]) -> None:
        if isinstance(path_or_stream, (str, os.PathLike)):
            self.path: Path | None = Path(path_or_stream)
            self._name = str(self.path)
            try:
                self._f: IO[bytes] = open(self.path, 'rb')  # noqa: SIM115 - closed in close()
            except OSError as err:
                raise BagError(f'{self._name}: cannot open: {err.strerror or err}') from None
            self._owns = True
        else:
            self.path = None
            self._name = getattr(path_or_stream, 'name', '<stream>')
            self._f = path_or_stream
            self._owns = False
        self.truncated = False
        self.problem: str | None = None
        self.profile = ''
        self.library = ''
        self._schemas: dict[int, _Schema] = {}
        self._channels: dict[int, _Channel] = {}
        self._segments: list[_Segment] = []
        self._metadata: list[tuple[str, dict[str, str]]] = []
        self._counts: dict[int, int] | None = None
        self._discarded = ''
        try:
            self._f.seek(0, io.SEEK_END)
            self._size = self._f.tell()
            self._scan()
            if self._counts is None:
                self._full_scan()
        except _Corrupt as err:
            self.close()
            raise BagError(f'{self._name}: corrupt MCAP file: {err}') from None
        except BagError:
            self.close()
            raise
        except OSError as err:
            self.close()
            raise BagError(f'{self._name}: cannot read: {err.strerror or err}') from None
        if self.truncated:
            warnings.warn(f'{self._name}: {self.problem}', BagTruncatedWarning, stacklevel=2)

    # -- structure scan ---------------------------------------------------------------------

    def _read_at(self, offset: int, n: int) -> bytes:
        self._f.seek(offset)
        return self._f.read(n)

    def _cut(self, what: str) -> None:
        self.truncated = True
        extra = f'; {self._discarded}' if self._discarded else ''
        self.problem = f'file is truncated ({what}); read up to the last complete record{extra}'

    def _scan(self) -> None:
        """Walk the top-level records: schemas, channels, segments, metadata, statistics."""
        size = self._size
        if size == 0:
            raise BagError(f'{self._name}: empty file, not an MCAP bag')
        magic = self._read_at(0, 8)
        if magic != _MAGIC:
            if _MAGIC.startswith(magic):
                raise BagError(f'{self._name}: truncated before the MCAP header ({size} bytes)')
            raise BagError(f'{self._name}: not an MCAP file (bad magic bytes)')
        pos = 8
        first = True
        statistics: dict[int, int] | None = None
        footer = False
        loose: _Segment | None = None  # current run of top-level messages
        while True:
            head = self._read_at(pos, 9)
            if len(head) < 9:
                if first:
                    raise BagError(f'{self._name}: truncated before the end of the MCAP header')
                self._cut(f'no footer; ends at byte {size}')
                break
            opcode, length = _REC_HEAD.unpack(head)
            if opcode == 0 or 0x10 <= opcode < 0x80:
                raise _Corrupt(f'invalid record opcode 0x{opcode:02x} at byte {pos}')
            if first and opcode != _OP_HEADER:
                raise _Corrupt('first record is not an MCAP header')
            body_at, end = pos + 9, pos + 9 + length
            complete = end <= size
            if opcode != _OP_MESSAGE and loose is not None:
                self._segments.append(loose)
                loose = None
            if not complete:
                if first:
                    raise BagError(f'{self._name}: truncated inside the MCAP header')
                if opcode == _OP_CHUNK:
                    self._partial_chunk(body_at, size)
                self._cut(f'last record, at byte {pos}, is incomplete')
                break
            if opcode == _OP_CHUNK:
                self._add_chunk(body_at, length)
            elif opcode == _OP_MESSAGE:
                if length < _MSG_HEAD.size:
                    raise _Corrupt(f'message record too short at byte {pos}')
                t = _MSG_HEAD.unpack(self._read_at(body_at, _MSG_HEAD.size))[2]
                if loose is None:
                    loose = _Segment(pos, 0, '', 0, 0, t, t, len(self._segments))
                loose.records_length = end - loose.records_offset
                loose.start_ns, loose.end_ns = min(loose.start_ns, t), max(loose.end_ns, t)
            elif opcode in (_OP_HEADER, _OP_SCHEMA, _OP_CHANNEL, _OP_METADATA, _OP_STATISTICS):
                body = _Buf(self._read_at(body_at, length))
                if opcode == _OP_HEADER:
                    self.profile, self.library = body.string(), body.string()
                elif opcode == _OP_SCHEMA:
                    s = _parse_schema(body)
                    self._schemas[s.id] = s
                elif opcode == _OP_CHANNEL:
                    c = _parse_channel(body)
                    self._channels[c.id] = c
                elif opcode == _OP_METADATA:
                    name = body.string()
                    self._metadata.append((name, body.str_map()))
                else:
                    statistics = self._parse_statistics(body)
            elif opcode == _OP_FOOTER:
                footer = True
                if self._read_at(end, 8) != _MAGIC:
                    self._cut('footer is not followed by the closing magic')
                break
            first = False
            pos = end
        if loose is not None:
            self._segments.append(loose)
        schemas_known = all(c.schema_id == 0 or c.schema_id in self._schemas for c in self._channels.values())
        if footer and statistics is not None and set(statistics) <= set(self._channels) and schemas_known:
            self._counts = statistics

    def _add_chunk(self, body_at: int, length: int) -> None:
        seg = self._chunk_segment(body_at, body_at + length)
        if seg is None or seg.records_offset + seg.records_length > body_at + length:
            raise _Corrupt(f'chunk at byte {body_at - 9} has inconsistent lengths')
        self._segments.append(seg)

    def _chunk_segment(self, body_at: int, limit: int) -> _Segment | None:
        """Parse a chunk's header; ``None`` if it does not fit before ``limit``."""
        fixed = self._read_at(body_at, _CHUNK_HEAD.size + 4)
        if len(fixed) < _CHUNK_HEAD.size + 4 or body_at + len(fixed) > limit:
            return None
        start, end, usize, crc = _CHUNK_HEAD.unpack_from(fixed)
        clen = _U32.unpack_from(fixed, _CHUNK_HEAD.size)[0]
        at = body_at + _CHUNK_HEAD.size + 4
        if at + clen + 8 > limit:
            return None
        compression = self._read_at(at, clen).decode('utf-8', errors='replace')
        rlen = _U64.unpack(self._read_at(at + clen, 8))[0]
        return _Segment(at + clen + 8, rlen, compression, usize, crc, start, end, len(self._segments))

    def _partial_chunk(self, body_at: int, size: int) -> None:
        """Keep the complete messages of an uncompressed chunk cut by the end of the file."""
        seg = self._chunk_segment(body_at, size)
        if seg is None or seg.compression != '':
            self._discarded = 'the incomplete last chunk was discarded'
            return
        seg.records_length = min(seg.records_length, size - seg.records_offset)
        seg.partial = True
        self._segments.append(seg)

    @staticmethod
    def _parse_statistics(body: _Buf) -> dict[int, int]:
        body.take(8 + 2 + 4 + 4 + 4 + 4 + 8 + 8)
        n = body.u32()
        inner = _Buf(body.b, body.p, body.p + n)
        if inner.end > body.end:
            raise _Corrupt('statistics record too short')
        counts: dict[int, int] = {}
        while inner.p < inner.end:
            cid = inner.u16()
            counts[cid] = inner.u64()
        return counts

    def _segment_records(self, seg: _Segment) -> Iterator[tuple[int, memoryview]]:
        """(opcode, body) of each complete record in a segment; checks the chunk CRC."""
        raw = self._read_at(seg.records_offset, seg.records_length)
        if len(raw) < seg.records_length:
            raise _Corrupt('file shrank while reading')
        if seg.compression:
            try:
                raw = _decompress(seg, raw)
            except _Corrupt:
                raise
            except Exception as err:  # noqa: BLE001 - any codec error means a bad chunk
                raise _Corrupt(f'chunk at byte {seg.records_offset} does not decompress: {err}') from None
        if not seg.partial and seg.uncompressed_crc and zlib.crc32(raw) != seg.uncompressed_crc:
            raise _Corrupt(f'chunk at byte {seg.records_offset} fails its CRC check')
        buf = memoryview(raw)
        pos, n = 0, len(buf)
        while pos + 9 <= n:
            opcode, length = _REC_HEAD.unpack_from(buf, pos)
            if pos + 9 + length > n:
                if seg.partial:
                    return
                raise _Corrupt(f'record inside the chunk at byte {seg.records_offset} overruns it')
            yield opcode, buf[pos + 9:pos + 9 + length]
            pos += 9 + length
        if pos != n and not seg.partial:
            raise _Corrupt(f'trailing bytes in the chunk at byte {seg.records_offset}')

    def _segment_messages(self, seg: _Segment, channels: set[int] | None) -> Iterator[tuple[int, int, int, bytes]]:
        """(log_time, publish_time, channel_id, data) of the segment's messages, file order."""
        unpack = _MSG_HEAD.unpack_from
        for opcode, body in self._segment_records(seg):
            if opcode == _OP_MESSAGE:
                if len(body) < _MSG_HEAD.size:
                    raise _Corrupt('message record too short')
                cid, _seq, log_t, pub_t = unpack(body)
                if channels is None or cid in channels:
                    yield log_t, pub_t, cid, bytes(body[_MSG_HEAD.size:])
            elif opcode == _OP_SCHEMA:
                s = _parse_schema(_Buf(body))
                self._schemas.setdefault(s.id, s)
            elif opcode == _OP_CHANNEL:
                c = _parse_channel(_Buf(body))
                self._channels.setdefault(c.id, c)

    def _full_scan(self) -> None:
        """No usable summary: read every segment for schemas, channels and message counts."""
        counts: dict[int, int] = {}
        for seg in self._segments:
            for opcode, body in self._segment_records(seg):
                if opcode == _OP_MESSAGE:
                    if len(body) < 2:
                        raise _Corrupt('message record too short')
                    cid = _U16.unpack_from(body)[0]
                    counts[cid] = counts.get(cid, 0) + 1
                elif opcode == _OP_SCHEMA:
                    s = _parse_schema(_Buf(body))
                    self._schemas.setdefault(s.id, s)
                elif opcode == _OP_CHANNEL:
                    c = _parse_channel(_Buf(body))
                    self._channels.setdefault(c.id, c)
        self._counts = counts

    # -- queries ----------------------------------------------------------------------------

    def _type_of(self, channel: _Channel) -> str:
        schema = self._schemas.get(channel.schema_id)
        return schema.name if schema is not None else ''

    def topics(self) -> dict[str, str]:
        """``{topic: 'pkg/msg/Type'}`` for every channel in the file."""
        return {c.topic: self._type_of(c) for c in self._channels.values()}

    def message_counts(self) -> dict[str, int]:
        """``{topic: number of readable messages}``, including topics without messages."""
        assert self._counts is not None
        out = {c.topic: 0 for c in self._channels.values()}
        for cid, n in self._counts.items():
            if cid in self._channels:
                out[self._channels[cid].topic] += n
        return out

    @property
    def message_count(self) -> int:
        """Total number of readable messages."""
        return sum(self.message_counts().values())

    def metadata(self, name: str = METADATA_NAME) -> dict[str, str]:
        """Entries of the metadata records called ``name`` (later records override earlier)."""
        out: dict[str, str] = {}
        for rec_name, entries in self._metadata:
            if rec_name == name:
                out.update(entries)
        return out

    def rosbag2_metadata(self) -> dict[str, Any] | None:
        """The parsed ``rosbag2`` ``serialized_metadata`` YAML, or ``None`` if absent."""
        text = self.metadata(ROSBAG2_METADATA_NAME).get('serialized_metadata')
        if text is None:
            return None
        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise BagError(f'{self._name}: rosbag2 metadata is not valid YAML: {err}') from None

    def channel_metadata(self, topic: str) -> dict[str, str]:
        """Channel metadata of ``topic`` (``offered_qos_profiles``, ``topic_type_hash``)."""
        for c in self._channels.values():
            if c.topic == topic:
                return dict(c.metadata)
        raise KeyError(topic)

    def offered_qos_profiles(self, topic: str) -> list[dict[str, Any]]:
        """The recorded offered QoS profiles of ``topic`` as dicts."""
        text = self.channel_metadata(topic).get('offered_qos_profiles', '')
        return list(yaml.safe_load(text) or []) if text else []

    def schema_text(self, type_name: str) -> str:
        """The stored message definition of ``type_name``."""
        full = normalize_type_name(type_name)
        for s in self._schemas.values():
            if s.name == full:
                return s.data.decode('utf-8')
        raise KeyError(type_name)

    # -- messages ---------------------------------------------------------------------------

    def messages(self, topics: Iterable[str] | str | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[BagMessage]:
        """Messages in log-time order, optionally only ``topics`` and ``start_ns <= t < end_ns``."""
        try:
            yield from self._messages(topics, start_ns, end_ns)
        except _Corrupt as err:
            raise BagError(f'{self._name}: corrupt MCAP file: {err}') from None

    def _messages(self, topics: Iterable[str] | str | None, start_ns: int | None,
                  end_ns: int | None) -> Iterator[BagMessage]:
        if isinstance(topics, str):
            topics = [topics]
        wanted = None if topics is None else set(topics)
        channels = {cid for cid, c in self._channels.items() if wanted is None or c.topic in wanted}
        lo = 0 if start_ns is None else int(start_ns)
        hi = 2**64 if end_ns is None else int(end_ns)
        segs = sorted((s for s in self._segments if s.end_ns >= lo and s.start_ns < hi),
                      key=lambda s: (s.start_ns, s.order))
        # Segments whose time ranges overlap are merged; others stream one at a time.
        i = 0
        while i < len(segs):
            group = [segs[i]]
            group_end = segs[i].end_ns
            i += 1
            while i < len(segs) and segs[i].start_ns <= group_end:
                group.append(segs[i])
                group_end = max(group_end, segs[i].end_ns)
                i += 1
            if len(group) == 1:
                batch = list(self._segment_messages(group[0], channels))
                if any(batch[k][0] > batch[k + 1][0] for k in range(len(batch) - 1)):
                    batch.sort(key=lambda m: m[0])  # stable: ties keep file order
                merged: Iterable[tuple[int, int, int, bytes]] = batch
            else:
                group.sort(key=lambda s: s.order)
                parts = [sorted(self._segment_messages(s, channels), key=lambda m: m[0]) for s in group]
                merged = heapq.merge(*parts, key=lambda m: m[0])
            for log_t, pub_t, cid, data in merged:
                if lo <= log_t < hi:
                    c = self._channels.get(cid)
                    if c is None:
                        raise BagError(f'{self._name}: message on unknown channel {cid}')
                    yield BagMessage(c.topic, self._type_of(c), data, log_t, pub_t)

    def __iter__(self) -> Iterator[BagMessage]:
        return self.messages()

    def decoded(self, topics: Iterable[str] | str | None = None, backend: str = 'auto',
                start_ns: int | None = None, end_ns: int | None = None) -> Iterator[DecodedMessage]:
        """Messages decoded into objects, in log-time order.

        ``backend``: ``'rclpy'`` (generated message classes + ``rclpy.serialization``),
        ``'mcap_ros2'`` (dynamic classes from the stored schema, no ROS install needed) or
        ``'auto'`` (rclpy where the message package imports, else mcap_ros2).
        """
        if backend not in ('auto', 'rclpy', 'mcap_ros2'):
            raise ValueError(f'unknown backend {backend!r}')
        decoders: dict[str, Any] = {}

        def decoder_for(type_name: str) -> Any:
            if type_name in decoders:
                return decoders[type_name]
            dec = None
            if backend in ('auto', 'rclpy'):
                try:
                    from rclpy.serialization import deserialize_message
                    cls = _message_class(type_name)
                    dec = functools.partial(_deserialize_as, deserialize_message, cls)
                except (ImportError, AttributeError, BagError):
                    if backend == 'rclpy':
                        raise BagError(f'{self._name}: no rclpy message class for {type_name}') from None
            if dec is None:
                dec = self._mcap_ros2_decoder(type_name)
            decoders[type_name] = dec
            return dec

        for m in self.messages(topics, start_ns, end_ns):
            yield DecodedMessage(m.topic, m.type_name, decoder_for(m.type_name)(m.data),
                                 m.log_time_ns, m.publish_time_ns)

    def _mcap_ros2_decoder(self, type_name: str) -> Any:
        from mcap.records import Schema
        from mcap_ros2.decoder import DecoderFactory

        s = next((s for s in self._schemas.values() if s.name == type_name), None)
        if s is None:
            raise BagError(f'{self._name}: no schema stored for {type_name}')
        schema = Schema(id=s.id, name=s.name, encoding=s.encoding, data=s.data)
        dec = DecoderFactory().decoder_for(MESSAGE_ENCODING, schema)
        if dec is None:
            raise BagError(f'{self._name}: mcap_ros2 cannot decode schema encoding {s.encoding!r}')
        return dec

    # -- lifetime ---------------------------------------------------------------------------

    def close(self) -> None:
        """Close the file if this reader opened it."""
        if self._owns and not self._f.closed:
            self._f.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _deserialize_as(deserialize, cls, data):
    return deserialize(data, cls)
