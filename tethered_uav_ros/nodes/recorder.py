"""Node ``recorder``: writes chosen topics to a rosbag2 bag (MCAP, metadata version 9).

Stands in for ``ros2 bag record``, which is not installable here (docs/launching.md).
Messages are taken serialized (``raw=True``: no deserialisation) and written unchanged with
``rosbags``, stamped with the node clock's receive time [ns]; ``ros2 bag`` and ``rosbags``
readers open the result. The node spins on the EventsExecutor loop (``run_node``'s
default): the executor's cost per callback, not the writing (~5 us per message with
``rosbags``), is what a recorder of ~1000 messages/s spends its CPU on
(``benchmarks/bench_recorder.py``).

Parameters (all read-only; a recording is configured once):

- ``bag_path`` (string): the bag folder to create; it must not exist yet.
- ``topics`` (string array): topic names (relative names resolve in the node's namespace;
  the bag stores the resolved names).
- ``types`` (string array, one per topic): ``pkg/msg/Type`` names such as
  ``sensor_msgs/msg/Imu``. Types are given rather than discovered from the graph so that a
  recording starts before the publishers do and a wrongly typed topic fails at start-up.
- ``qos_overrides`` (string array): ``'<topic>=<profile>'`` with profile ``sensor`` (the
  default for every topic: best effort, which also receives from reliable publishers),
  ``command`` (reliable) or ``latched`` (reliable, transient local; needed to receive what a
  latched publisher sent before the recorder started). The profile is stored in the bag as
  the offered QoS, so a replay republishes latched topics as latched.

The writer is closed in the shutdown path (``destroy_node``), which ``run_node`` reaches on
SIGINT and SIGTERM, so every message received is in the finalised bag. Per-topic counts go
to ``/diagnostics``.
"""

from __future__ import annotations

import sys
from typing import Any, Mapping

from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from tethered_uav_ros.core.health import DiagnosticsSettings
from tethered_uav_ros.ros.diagnostics import (OK, WARN, DiagnosticsPublisher, RateMeter,
                                              StartupReport)
from tethered_uav_ros.ros.parameters import ParameterError, config_entries, declare_config
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import COMMAND, LATCHED, SENSOR_BUFFERED
from tethered_uav_ros.tools.recording import RecorderConfig, RecordingPlan, message_class

#: Jazzy bag metadata version (docs/launching.md, "ROS 2 on this machine").
BAG_VERSION = 9
#: ``sensor`` subscribes with a deep queue: a recorder that is briefly late loses nothing.
PROFILES: dict[str, QoSProfile] = {'sensor': SENSOR_BUFFERED, 'command': COMMAND,
                                   'latched': LATCHED}
#: Everything ``--help`` lists.
RECORDER_PARAMETERS = config_entries(RecorderConfig) + config_entries(DiagnosticsSettings)


def bag_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile as rosbags' offered-QoS record (the policy names are shared)."""
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory[profile.history.name], depth=profile.depth,
               reliability=QosReliability[profile.reliability.name],
               durability=QosDurability[profile.durability.name], deadline=zero,
               lifespan=zero, liveliness=QosLiveliness[profile.liveliness.name],
               liveliness_lease_duration=zero, avoid_ros_namespace_conventions=False)


class RecorderNode(Node):
    """Subscribes serialized messages and appends them to one MCAP bag."""

    NODE_NAME = 'recorder'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self._writer: Writer | None = None
        config = declare_config(self, RecorderConfig)
        diagnostics = declare_config(self, DiagnosticsSettings)
        self.plan = RecordingPlan.from_config(config)
        bag_path = config.bag_path
        typestore = get_typestore(Stores.ROS2_JAZZY)
        classes = []
        for type_name in self.plan.types:
            if type_name not in typestore.fielddefs:
                raise ParameterError('types', list(self.plan.types),
                                     f'{type_name!r} is not a ROS 2 Jazzy message type')
            try:
                classes.append(message_class(type_name))
            except ValueError as exc:
                raise ParameterError('types', list(self.plan.types), str(exc)) from exc

        self.counts: dict[str, int] = {}
        self._rates: dict[str, RateMeter] = {}
        self._writer = Writer(bag_path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        for topic, type_name, cls, profile_name in zip(self.plan.topics, self.plan.types,
                                                       classes, self.plan.profiles):
            profile = PROFILES[profile_name]
            resolved = self.resolve_topic_name(topic)
            connection = self._writer.add_connection(
                resolved, type_name, typestore=typestore,
                offered_qos_profiles=[bag_qos(profile)])
            self.counts[resolved] = 0
            self._rates[resolved] = RateMeter()
            self.create_subscription(cls, resolved, self._make_callback(resolved, connection),
                                     profile, raw=True)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(), hardware_id='bag',
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('bag', self._status)
        # "recording" in this line is what scripts and tests wait for.
        self.startup = StartupReport(self, f'recording {len(self.counts)} topics to '
                                     f'{bag_path}', list(self.counts), self._diagnostics)

    def _make_callback(self, topic: str, connection: Any) -> Any:
        def on_message(data: bytes) -> None:
            if self._writer is None:
                return
            self._writer.write(connection, self.get_clock().now().nanoseconds, data)
            if not self.counts[topic]:
                self.startup.arrived(topic)
            self.counts[topic] += 1
            self._rates[topic].tick()
        return on_message

    def _status(self) -> tuple[int, str, Mapping[str, Any]]:
        values: dict[str, Any] = {'bag_path': self.plan.bag_path}
        for topic, count in self.counts.items():
            values[f'{topic} count'] = count
            values[f'{topic} rate_hz'] = self._rates[topic].rate_hz()
        silent = [topic for topic, count in self.counts.items() if count == 0]
        if silent:
            return WARN, f'no messages yet on {silent}', values
        return OK, f'recording {len(self.counts)} topics', values

    def destroy_node(self) -> None:
        """Close (finalise) the bag before the node goes away."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()
            # Printed, not logged: on SIGINT the context (and so /rosout) is already shut down.
            print(f'recorder: bag {self.plan.bag_path} closed: {self.counts}', file=sys.stderr)
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``recorder``."""
    run_node(RecorderNode, args, parameters=RECORDER_PARAMETERS)


if __name__ == '__main__':
    main()
