"""Offered QoS profiles as rosbag2 (Jazzy, metadata version 9) records them."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import yaml

from ..units import NS_PER_S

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
            return (ns // NS_PER_S, ns % NS_PER_S)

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

