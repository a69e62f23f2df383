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

Modules: :mod:`.common` (errors, names), :mod:`.definitions` (message definitions, type hash,
message classes), :mod:`.qos`, :mod:`.writer`, :mod:`.reader`.
"""
from __future__ import annotations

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
    BagSummaryWarning,
    BagTruncatedWarning,
    BagWarning,
    cdr_leading_stamp_ns,
)
from .definitions import message_class, message_definition, normalize_type_name, type_description_hash
from .qos import DURATION_INFINITE, Qos, serialize_qos_profiles
from .reader import BagMessage, BagReader, DecodedMessage, open_bag
from .writer import BagWriter

_message_class = message_class  # the name callers used before the split

__all__ = [
    'DEFAULT_CHUNK_SIZE',
    'DURATION_INFINITE',
    'MESSAGE_ENCODING',
    'METADATA_NAME',
    'PROFILE',
    'ROSBAG2_METADATA_NAME',
    'ROSBAG2_METADATA_VERSION',
    'ROS_DISTRO',
    'SCHEMA_ENCODING',
    'BagError',
    'BagMessage',
    'BagReader',
    'BagSummaryWarning',
    'BagTruncatedWarning',
    'BagWarning',
    'BagWriter',
    'DecodedMessage',
    'cdr_leading_stamp_ns',
    'Qos',
    'message_class',
    'message_definition',
    'normalize_type_name',
    'open_bag',
    'serialize_qos_profiles',
    'type_description_hash',
]
