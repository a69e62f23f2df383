"""What every part of the bag package shares: errors, the ros2 profile's names and constants."""
from __future__ import annotations

import struct

from ..units import NS_PER_S

PROFILE = 'ros2'
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
METADATA_NAME = 'geonn_ros'
ROSBAG2_METADATA_NAME = 'rosbag2'
ROSBAG2_METADATA_VERSION = 9  # Jazzy: QoS policies serialized by name
ROS_DISTRO = 'jazzy'
DEFAULT_CHUNK_SIZE = 1024 * 1024  # rosbag2_storage_mcap's order of magnitude (mcap default 768 KiB)

MAGIC = b'\x89MCAP0\r\n'


class BagError(ValueError):
    """A bag cannot be read or written; the message is one line naming the file."""


class BagWarning(UserWarning):
    """A bag that can be read, with a problem worth a line on stderr."""


class BagSummaryWarning(BagWarning):
    """The summary section is damaged (e.g. fails its CRC); counts come from scanning the data."""


class BagTruncatedWarning(BagWarning):
    """The bag ends before its summary (e.g. the recorder was killed); data up to the cut is read."""



_STAMP_LE, _STAMP_BE = struct.Struct('<iI'), struct.Struct('>iI')


def cdr_leading_stamp_ns(data: bytes | memoryview) -> int | None:
    """builtin_interfaces/Time at the start of a CDR payload (a header stamp, ``Clock.clock``) [ns].

    ``None`` when the payload is too short or the nanoseconds are out of range.
    """
    if len(data) < 12:
        return None
    sec, nanosec = (_STAMP_LE if data[1] & 1 else _STAMP_BE).unpack_from(data, 4)
    if nanosec >= NS_PER_S:
        return None
    return sec * NS_PER_S + nanosec
