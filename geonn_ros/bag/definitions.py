"""Message definitions and type hashes: rosbag2_cpp's LocalMessageDefinitionSource, in Python.

The schema text is the ``.msg`` definition with every nested definition appended after a
``=====...`` / ``MSG: pkg/Type`` delimiter, resolved depth-first from the installed
``share/<pkg>/msg/*.msg`` files; the type hash (``RIHS01_...``) comes from
``share/<pkg>/msg/<Type>.json``.
"""
from __future__ import annotations

import importlib
import json
import os
import re
import sys
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import Any

from .common import BagError

_DEFINITION_DELIMITER = '=' * 80 + '\n'
#: definitions geonn_ros ships for types without a PyPI wheel (tf2_msgs/msg/TFMessage, which the
#: recorder writes as /tf), searched after every installed prefix
BUNDLED_PREFIX = Path(__file__).resolve().parents[1] / 'data'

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
    """Install prefixes to search for ``share/<pkg>``: extra, AMENT_PREFIX_PATH, this Python's, ours."""
    out: list[Path] = [Path(p) for p in extra]
    out += [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    out += [Path(sys.prefix), Path(sys.base_prefix), BUNDLED_PREFIX]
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


def message_class(type_name: str) -> Any:
    """The generated Python class of ``pkg/msg/Type`` (what rosidl_runtime_py's get_message does)."""
    pkg, ns, name = normalize_type_name(type_name).split('/')
    module = importlib.import_module(f'{pkg}.{ns}')
    return getattr(module, name)

