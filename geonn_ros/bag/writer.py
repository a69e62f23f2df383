"""BagWriter: a rosbag2-compatible MCAP file through the mcap library's Writer."""
from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from .common import (
    DEFAULT_CHUNK_SIZE,
    MESSAGE_ENCODING,
    METADATA_NAME,
    PROFILE,
    ROS_DISTRO,
    ROSBAG2_METADATA_NAME,
    ROSBAG2_METADATA_VERSION,
    SCHEMA_ENCODING,
    BagError,
)
from .definitions import message_definition, normalize_type_name, type_description_hash
from .qos import Qos, _as_qos_list, _dump_yaml, serialize_qos_profiles

if TYPE_CHECKING:  # typing.Self is Python >= 3.11; the package supports 3.10
    from typing import Self

def _library_string() -> str:
    try:
        from importlib.metadata import version
        mcap_version = version('mcap')
    except Exception:  # noqa: BLE001 - only cosmetic
        mcap_version = 'unknown'
    return f'geonn_ros.bag; mcap-python {mcap_version}'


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

    def add_topic(self, name: str, type_name: str, qos: Any = None, metadata: dict[str, str] | None = None) -> None:
        """Register ``name`` with message type ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``).

        ``qos`` is a :class:`Qos`, an ``rclpy.qos.QoSProfile`` or a list of them (the offered
        profiles; default ``[Qos()]``). ``metadata``: more channel metadata (str -> str) beside
        rosbag2's two keys. Registering the same topic and type again is a no-op; another type
        raises :class:`BagError`.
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
                      'topic_type_hash': type_hash, **_check_metadata(metadata)})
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


