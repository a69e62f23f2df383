"""BagReader: a crash-tolerant reader of ros2-profile MCAP files (no ROS needed to read bytes).

Why not the ``mcap`` library's readers (mcap 1.6; measured with ``bench/bench_bag.py --messages
100000 --cpu-time``, 84-byte PoseStamped payloads, CPU time):

- ``make_reader`` (the seeking reader) needs the summary section: on a file cut before its
  footer (a recorder killed with SIGKILL) it reads garbage as a footer and fails (a
  ``UnicodeDecodeError``); it never checks the summary CRC; and it is ~6x slower
  (~132,000 against ~770,000 msgs/s, both in log-time order).
- ``StreamReader`` (sequential, CRC-validating) stops with ``EndOfFile`` at a cut and so loses the
  complete messages of a chunk that was being written (the salvage below keeps them); it yields
  records in file order (log-time order is left to the caller) and is ~2.5x slower
  (~305,000 msgs/s).

What this module does itself, then: one pass over the top-level records (skipping chunk bodies),
chunk CRC checks, the summary CRC check (a bad summary falls back to counting the data, with a
warning), salvage of a truncated file, and a log-time merge of overlapping chunks. The library is
used for writing (:mod:`.writer`) and for decoding with a stored schema (``mcap_ros2``).
"""
from __future__ import annotations

import functools
import heapq
import io
import os
import struct
import warnings
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, NamedTuple

import yaml

from .common import MAGIC as _MAGIC
from .common import (
    MESSAGE_ENCODING,
    METADATA_NAME,
    ROSBAG2_METADATA_NAME,
    BagError,
    BagSummaryWarning,
    BagTruncatedWarning,
    BagWarning,
)
from .definitions import message_class

if TYPE_CHECKING:  # typing.Self is Python >= 3.11; the package supports 3.10
    from typing import Self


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
_FOOTER = struct.Struct('<BQQQI')  # opcode, length, summary_start, summary_offset_start, summary_crc
_FOOTER_SIZE = _FOOTER.size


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

    def mapping(self, key, value, what: str = 'map field') -> dict:
        """A u32-length-prefixed map of ``key(buf)`` -> ``value(buf)`` entries."""
        n = self.u32()
        inner = _Buf(self.b, self.p, self.p + n)
        if inner.end > self.end:
            raise _Corrupt(f'{what} runs past the end of its record')
        out = {}
        while inner.p < inner.end:
            k = key(inner)
            out[k] = value(inner)
        self.p = inner.end
        return out

    def str_map(self) -> dict[str, str]:
        return self.mapping(_Buf.string, _Buf.string)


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
        warnings.simplefilter('always', BagWarning)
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
        self.summary_problem: str | None = None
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
        elif self.summary_problem is not None:
            warnings.warn(f'{self._name}: {self.summary_problem}', BagSummaryWarning, stacklevel=2)

    # -- structure scan ---------------------------------------------------------------------

    def _read_at(self, offset: int, n: int) -> bytes:
        self._f.seek(offset)
        return self._f.read(n)

    def _cut(self, what: str) -> None:
        self.truncated = True
        extra = f'; {self._discarded}' if self._discarded else ''
        self.problem = f'file is truncated ({what}); read up to the last complete record{extra}'

    def _trusted_summary(self) -> str | None:
        """Check the footer and the summary CRC; ``None`` when the summary can be used, else why not.

        The summary CRC covers the bytes from the summary's start up to the footer's
        ``summary_offset_start`` field (MCAP spec, Footer). A file without a footer is handled by
        the scan (truncation); a CRC of 0 means none was written.
        """
        size = self._size
        tail_at = size - _FOOTER_SIZE - len(_MAGIC)
        if tail_at < 8:
            return None
        tail = self._read_at(tail_at, _FOOTER_SIZE + len(_MAGIC))
        if tail[_FOOTER_SIZE:] != _MAGIC:
            return None
        opcode, length, summary_start, _offsets_start, crc = _FOOTER.unpack_from(tail)
        if opcode != _OP_FOOTER or length != _FOOTER_SIZE - 9 or summary_start == 0:
            return None
        if not 8 < summary_start <= tail_at:
            return f'the footer points outside the file (summary start {summary_start})'
        if crc and zlib.crc32(self._read_at(summary_start, size - len(_MAGIC) - 4 - summary_start)) != crc:
            return 'the summary section fails its CRC check'
        return None

    def _summary_unusable(self, why: str) -> None:
        self.summary_problem = f'{why}; message counts, channels and schemas come from scanning the data instead'

    def _scan(self) -> None:
        """Walk the top-level records: schemas, channels, segments, metadata, statistics.

        Records after ``DataEnd`` form the summary. Its schemas, channels and statistics are used
        only when the summary is intact (CRC, every record parses, footer and closing magic);
        otherwise :attr:`summary_problem` says why and :meth:`_full_scan` counts the data.
        """
        size = self._size
        if size == 0:
            raise BagError(f'{self._name}: empty file, not an MCAP bag')
        magic = self._read_at(0, 8)
        if magic != _MAGIC:
            if _MAGIC.startswith(magic):
                raise BagError(f'{self._name}: truncated before the MCAP header ({size} bytes)')
            raise BagError(f'{self._name}: not an MCAP file (bad magic bytes)')
        distrust = self._trusted_summary()
        pos = 8
        first = True
        statistics: dict[int, int] | None = None
        footer = False
        in_summary = False
        summary_schemas: dict[int, _Schema] = {}
        summary_channels: dict[int, _Channel] = {}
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
                if in_summary:
                    self._summary_unusable(f'invalid record opcode 0x{opcode:02x} in the summary at byte {pos}')
                    break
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
                if in_summary and distrust is None and self._read_at(size - 8, 8) == _MAGIC:
                    self._summary_unusable(f'a summary record at byte {pos} runs past the end of the file')
                    break
                if opcode == _OP_CHUNK:
                    self._partial_chunk(body_at, size)
                self._cut(f'last record, at byte {pos}, is incomplete')
                break
            if in_summary and opcode in (_OP_CHUNK, _OP_MESSAGE, _OP_METADATA, _OP_HEADER):
                self._summary_unusable(f'a data record (opcode 0x{opcode:02x}) in the summary at byte {pos}')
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
                try:
                    if opcode == _OP_HEADER:
                        self.profile, self.library = body.string(), body.string()
                    elif opcode == _OP_SCHEMA:
                        sch = _parse_schema(body)
                        (summary_schemas if in_summary else self._schemas)[sch.id] = sch
                    elif opcode == _OP_CHANNEL:
                        c = _parse_channel(body)
                        (summary_channels if in_summary else self._channels)[c.id] = c
                    elif opcode == _OP_METADATA:
                        name = body.string()
                        self._metadata.append((name, body.str_map()))
                    else:
                        statistics = self._parse_statistics(body)
                except _Corrupt as err:
                    if not in_summary:
                        raise
                    self._summary_unusable(f'a summary record at byte {pos} does not parse ({err})')
                    break
            elif opcode == _OP_DATA_END:
                if distrust is not None:
                    self._summary_unusable(distrust)
                    break
                in_summary = True
            elif opcode == _OP_FOOTER:
                footer = True
                if self._read_at(end, 8) != _MAGIC:
                    self._cut('footer is not followed by the closing magic')
                break
            first = False
            pos = end
        if loose is not None:
            self._segments.append(loose)
        if self.summary_problem is not None or self.truncated:
            return
        self._schemas.update(summary_schemas)
        self._channels.update(summary_channels)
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
        return body.mapping(_Buf.u16, _Buf.u64, 'statistics channel counts')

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
            elif opcode in (_OP_SCHEMA, _OP_CHANNEL):
                self._note_definition(opcode, body)

    def _note_definition(self, opcode: int, body) -> None:
        """A schema or channel record met in the data (the first one of an id wins)."""
        if opcode == _OP_SCHEMA:
            s = _parse_schema(_Buf(body))
            self._schemas.setdefault(s.id, s)
        else:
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
                elif opcode in (_OP_SCHEMA, _OP_CHANNEL):
                    self._note_definition(opcode, body)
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

    def time_range(self) -> tuple[int, int] | None:
        """(earliest, latest) log time [ns] of the stored messages, from the chunk headers; None if none."""
        segs = [s for s in self._segments if s.records_length]
        if not segs:
            return None
        return min(s.start_ns for s in segs), max(s.end_ns for s in segs)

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
                    cls = message_class(type_name)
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
