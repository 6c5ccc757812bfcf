"""What the ``recorder`` node records, without ROS: its parameters and the recording plan.

The node (``tethered_uav_ros.nodes.recorder``) subscribes each topic of the
:class:`RecordingPlan` with the QoS profile named there and writes the serialized messages to
a rosbag2 bag (MCAP).
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from typing import Any

from tethered_uav_ros.core.specs import Rule, check_fields, param

#: QoS profile names of ``qos_overrides`` (the node maps them to the profiles of
#: ``tethered_uav_ros.ros.qos``): best effort with a deep queue, reliable, latched.
PROFILE_NAMES = ('sensor', 'command', 'latched')

_PATH_IS_FREE = Rule('must be a path that does not exist yet (rosbags never overwrites a '
                     'bag)', lambda path: bool(path) and not os.path.exists(path))


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's parameters (all read-only: a recording is configured once).

    Attributes:
        bag_path: the bag folder to create; it must not exist yet.
        topics: topic names (relative names resolve in the node's namespace).
        types: one ``pkg/msg/Type`` per topic.
        qos_overrides: ``'<topic>=<profile>'`` entries (:data:`PROFILE_NAMES`); every other
            topic is recorded with ``sensor``.
    """

    bag_path: str = param('bag', description='bag folder to create', unit='path',
                          rules=(_PATH_IS_FREE,))
    topics: tuple[str, ...] = param((), description='topics to record', unit='topic names',
                                    ros_type='string_array')
    types: tuple[str, ...] = param((), description='message type per topic, pkg/msg/Type',
                                   unit='type names', ros_type='string_array')
    qos_overrides: tuple[str, ...] = param((), description="'<topic>=<sensor|command|latched>'"
                                           ' entries', unit='topic=profile',
                                           ros_type='string_array')

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class RecordingPlan:
    """What to record: one ``(topic, type, profile name)`` per topic, validated together."""

    bag_path: str
    topics: tuple[str, ...]
    types: tuple[str, ...]
    profiles: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.topics:
            raise ValueError(f'topics={list(self.topics)!r}: must name at least one topic')
        if len(set(self.topics)) != len(self.topics):
            raise ValueError(f'topics={list(self.topics)!r}: must not repeat a topic')
        if len(self.types) != len(self.topics):
            raise ValueError(f'types={list(self.types)!r}: must have one type per topic '
                             f'({len(self.topics)} topics)')
        if len(self.profiles) != len(self.topics):
            raise ValueError(f'profiles={list(self.profiles)!r}: must have one per topic')

    @classmethod
    def from_config(cls, config: RecorderConfig) -> RecordingPlan:
        """Build the plan; ``qos_overrides`` entries are ``'<topic>=<profile>'``."""
        overrides: dict[str, str] = {}
        for entry in config.qos_overrides:
            topic, sep, profile = entry.partition('=')
            if not sep or profile not in PROFILE_NAMES or topic not in config.topics:
                raise ValueError(f'qos_overrides={list(config.qos_overrides)!r}: entry '
                                 f"{entry!r} must be '<one of topics>=<one of "
                                 f"{list(PROFILE_NAMES)}>'")
            overrides[topic] = profile
        return cls(config.bag_path, tuple(config.topics), tuple(config.types),
                   tuple(overrides.get(topic, 'sensor') for topic in config.topics))


def message_class(type_name: str) -> Any:
    """The message class of ``'pkg/msg/Type'`` (imported from the installed package)."""
    package, sep, name = type_name.partition('/msg/')
    if not sep or not package or not name:
        raise ValueError(f"type {type_name!r}: must be written 'pkg/msg/Type'")
    try:
        return getattr(importlib.import_module(f'{package}.msg'), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'type {type_name!r}: no such installed message type') from exc
