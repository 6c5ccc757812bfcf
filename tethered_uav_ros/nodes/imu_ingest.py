"""Node ``imu_ingest``: raw IMU (FRD from the MAVLink bridge, or any source) -> calibrated FLU.

Subscribes ``mavlink/imu/raw`` (``sensor_msgs/Imu``) and ``mavlink/imu/mag``
(``sensor_msgs/MagneticField``) and publishes ``imu/data`` and ``imu/mag`` in body FLU with
``frame_id`` from the parameter of that name and REP-145 covariances (orientation not provided:
``orientation_covariance[0] = -1``). The source frame is the ``source_frame`` parameter unless
a message's ``frame_id`` ends in ``_frd``. IMU samples are published once the start-up gyro
bias calibration has finished. All the work is done by
:class:`tethered_uav_ros.estimation.imu_preprocessing.ImuPreprocessor`; this node only adapts
messages and parameters. A message stamped implausibly far from its receive time
(``stamp_limits.*``) is dropped and counted before it reaches the preprocessor, so one bad
stamp never makes later samples look out of order. Health (rates, rejections by cause,
calibration, staleness, dropped stamps) goes to ``/diagnostics``; ``stale_timeout_s`` and the
stamp limits are tunable at run time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from rclpy.node import Node
from sensor_msgs.msg import Imu, MagneticField

from tethered_uav_ros.core.health import DiagnosticsSettings, LogThrottle, StampLimits
from tethered_uav_ros.core.specs import FRAME_NAME, check_fields, param
from tethered_uav_ros.estimation.imu_preprocessing import (ImuIngestConfig, ImuPreprocessor,
                                                           Rejected, source_frame_for)
from tethered_uav_ros.ros.diagnostics import (OK, WARN, DiagnosticsPublisher, RateMeter,
                                              Staleness, StartupReport)
from tethered_uav_ros.ros.messages import StampCheck, stamp_to_seconds
from tethered_uav_ros.ros.parameters import config_entries, declare_config
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import SENSOR

IMU_TOPIC = 'mavlink/imu/raw'
MAG_TOPIC = 'mavlink/imu/mag'


@dataclass(frozen=True)
class ImuIngestSettings:
    """What the node adds to :class:`ImuIngestConfig`: the output frame and staleness."""

    frame_id: str = param('base_link', description='frame_id of the published FLU messages',
                          unit='frame name', rules=(FRAME_NAME,))
    stale_timeout_s: float = param(0.5, description='input age after which diagnostics report '
                                   'STALE', unit='s', min=1.0e-3, max=60.0, tunable=True)

    def __post_init__(self) -> None:
        check_fields(self)


#: Everything ``--help`` lists.
IMU_INGEST_PARAMETERS = (config_entries(ImuIngestConfig) + config_entries(ImuIngestSettings)
                         + config_entries(StampLimits) + config_entries(DiagnosticsSettings))


class ImuIngestNode(Node):
    """Adapts ``sensor_msgs`` IMU / magnetometer messages to :class:`ImuPreprocessor`."""

    NODE_NAME = 'imu_ingest'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        # Read-only: they define the sensor; a change would invalidate the calibration.
        self.config = declare_config(self, ImuIngestConfig)
        self.settings = declare_config(self, ImuIngestSettings, apply=self._apply_settings)
        self.frame_id = self.settings.frame_id
        self._stamps = StampCheck(self, declare_config(self, StampLimits,
                                                       apply=self._apply_stamp_limits))
        diagnostics = declare_config(self, DiagnosticsSettings)

        self.preprocessor = ImuPreprocessor(self.config)
        self._imu_rate = RateMeter()
        self._mag_rate = RateMeter()
        # Rejections at the sample rate: one line per 5 s, decided before the logger is called.
        self._imu_log, self._mag_log = LogThrottle(), LogThrottle()
        self._imu_stale = Staleness(self.settings.stale_timeout_s)
        self._mag_stale = Staleness(self.settings.stale_timeout_s)
        self._reported_rejections = 0
        self._reported_mag_rejections = 0

        self._imu_pub = self.create_publisher(Imu, 'imu/data', SENSOR)
        self._mag_pub = self.create_publisher(MagneticField, 'imu/mag', SENSOR)
        self.create_subscription(Imu, IMU_TOPIC, self._on_imu, SENSOR)
        self.create_subscription(MagneticField, MAG_TOPIC, self._on_mag, SENSOR)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(), hardware_id='imu',
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('imu', self._imu_status)
        self._diagnostics.add('mag', self._mag_status)
        calibration = (f'gyro bias calibration over {self.config.calibration_duration_s:g} s '
                       'of rest' if self.config.calibration_duration_s > 0.0
                       else 'no gyro bias calibration')
        self.startup = StartupReport(
            self, f'{self.config.source_frame.upper()} -> FLU in {self.frame_id}, '
            f'{calibration}', [IMU_TOPIC, MAG_TOPIC], self._diagnostics)

    def _apply_settings(self, settings: ImuIngestSettings) -> None:
        self.settings = settings
        self._imu_stale.timeout_s = settings.stale_timeout_s
        self._mag_stale.timeout_s = settings.stale_timeout_s

    def _apply_stamp_limits(self, limits: StampLimits) -> None:
        self._stamps.limits = limits

    def _on_imu(self, msg: Imu) -> None:
        self._imu_rate.tick()
        self._imu_stale.mark()
        self.startup.arrived(IMU_TOPIC)
        if not self._stamps.plausible(msg.header.stamp, IMU_TOPIC):
            return
        a, w = msg.linear_acceleration, msg.angular_velocity
        result = self.preprocessor.process(
            (stamp_to_seconds(msg.header.stamp), (a.x, a.y, a.z), (w.x, w.y, w.z)),
            source_frame_for(msg.header.frame_id, self.config.source_frame))
        if isinstance(result, Rejected):
            if self._imu_log.due():
                self.get_logger().warn(f'IMU sample rejected ({result.cause.value}): '
                                       f'{result.detail}')
            return
        if not result.calibrated:
            return
        out = Imu()
        # The sensor stamp is copied, not rebuilt from float seconds, so it stays exact.
        out.header.stamp = msg.header.stamp
        out.header.frame_id = self.frame_id
        out.orientation_covariance = list(result.orientation_covariance)
        (out.linear_acceleration.x, out.linear_acceleration.y,
         out.linear_acceleration.z) = result.accel_flu_m_s2
        out.linear_acceleration_covariance = list(result.accel_covariance)
        (out.angular_velocity.x, out.angular_velocity.y,
         out.angular_velocity.z) = result.gyro_flu_rad_s
        out.angular_velocity_covariance = list(result.gyro_covariance)
        self._imu_pub.publish(out)

    def _on_mag(self, msg: MagneticField) -> None:
        self._mag_rate.tick()
        self._mag_stale.mark()
        self.startup.arrived(MAG_TOPIC)
        if not self._stamps.plausible(msg.header.stamp, MAG_TOPIC):
            return
        m = msg.magnetic_field
        result = self.preprocessor.process_mag(
            (stamp_to_seconds(msg.header.stamp), (m.x, m.y, m.z)),
            source_frame_for(msg.header.frame_id, self.config.source_frame))
        if isinstance(result, Rejected):
            if self._mag_log.due():
                self.get_logger().warn(f'magnetometer sample rejected ({result.cause.value}): '
                                       f'{result.detail}')
            return
        out = MagneticField()
        out.header.stamp = msg.header.stamp
        out.header.frame_id = self.frame_id
        out.magnetic_field.x, out.magnetic_field.y, out.magnetic_field.z = result.mag_flu_tesla
        out.magnetic_field_covariance = list(result.mag_covariance)
        self._mag_pub.publish(out)

    def _imu_status(self) -> tuple[int, str, Mapping[str, Any]]:
        pre = self.preprocessor
        rate_hz = self._imu_rate.rate_hz()
        rejected_total = sum(pre.rejected.values())
        new_rejections = rejected_total - self._reported_rejections
        self._reported_rejections = rejected_total
        level, problems = OK, []
        if not pre.calibrated:
            level, problems = WARN, problems + ['gyro bias calibration running']
        if new_rejections > 0:
            level, problems = WARN, problems + [f'{new_rejections} samples rejected']
        if rate_hz < self.config.min_rate_hz:
            level, problems = WARN, problems + [f'rate {rate_hz:.3g} Hz below min_rate_hz']
        stale_level = self._imu_stale.level()
        if stale_level > OK:
            level, problems = stale_level, ['no IMU samples within stale_timeout_s']
        values: dict[str, Any] = {
            'rate_hz': rate_hz, 'received': self._imu_rate.count, 'accepted': pre.accepted,
            'age_s': self._imu_stale.age_s(), 'calibration': pre.calibration_state.value,
            'calibration_restarts': pre.calibration_restarts, 'gaps': pre.gaps,
            'source_frame': self.config.source_frame}
        values.update({f'rejected_{cause}': n for cause, n in pre.rejected.items()})
        values.update(self._stamps.gate.counts())
        bias = pre.gyro_bias_flu_rad_s
        values.update({'gyro_bias_x_rad_s': bias[0], 'gyro_bias_y_rad_s': bias[1],
                       'gyro_bias_z_rad_s': bias[2]})
        return level, '; '.join(problems) or 'ok', values

    def _mag_status(self) -> tuple[int, str, Mapping[str, Any]]:
        pre = self.preprocessor
        rejected_total = sum(pre.mag_rejected.values())
        new_rejections = rejected_total - self._reported_mag_rejections
        self._reported_mag_rejections = rejected_total
        level, message = OK, 'ok'
        if new_rejections > 0:
            level, message = WARN, f'{new_rejections} samples rejected'
        if self._mag_stale.level() > OK:
            level, message = self._mag_stale.level(), 'no magnetometer samples'
        values: dict[str, Any] = {
            'rate_hz': self._mag_rate.rate_hz(), 'received': self._mag_rate.count,
            'accepted': pre.mag_accepted, 'gaps': pre.mag_gaps,
            'age_s': self._mag_stale.age_s()}
        values.update({f'rejected_{cause}': n for cause, n in pre.mag_rejected.items()})
        return level, message, values


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``imu_ingest``."""
    run_node(ImuIngestNode, args, parameters=IMU_INGEST_PARAMETERS)


if __name__ == '__main__':
    main()
