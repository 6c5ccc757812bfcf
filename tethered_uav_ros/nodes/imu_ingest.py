"""Node ``imu_ingest``: raw IMU (FRD from the MAVLink bridge, or any source) -> calibrated FLU.

Subscribes ``mavlink/imu/raw`` (``sensor_msgs/Imu``) and ``mavlink/imu/mag``
(``sensor_msgs/MagneticField``) and publishes ``imu/data`` and ``imu/mag`` in body FLU with
``frame_id`` from the parameter of that name and REP-145 covariances (orientation not provided:
``orientation_covariance[0] = -1``). The source frame is the ``source_frame`` parameter unless
a message's ``frame_id`` ends in ``_frd``. IMU samples are published once the start-up gyro
bias calibration has finished. All the work is done by
:class:`tethered_uav_ros.estimation.imu_preprocessing.ImuPreprocessor`; this node only adapts
messages and parameters. Health (rates, rejections by cause, calibration, staleness) goes to
``/diagnostics``.
"""

from __future__ import annotations

from typing import Any, Mapping

from rclpy.node import Node
from sensor_msgs.msg import Imu, MagneticField

from tethered_uav_ros.estimation.imu_preprocessing import (SOURCE_FRAMES, ImuIngestConfig,
                                                           ImuPreprocessor, Rejected,
                                                           source_frame_for)
from tethered_uav_ros.nodes.common import (OK, SENSOR, WARN, DiagnosticsPublisher, RateMeter,
                                           Staleness, declare_validated, run_node,
                                           stamp_to_seconds)

_DEFAULTS = ImuIngestConfig()

#: ``ImuIngestConfig`` field -> (description, unit, min, max). The bounds are physical
#: plausibility limits (datasheet full scales and rates of MEMS IMUs), not tuning limits.
_CONFIG_PARAMETERS: dict[str, tuple[str, str, float, float]] = {
    'accel_range_m_s2': ('accelerometer full scale per axis', 'm/s^2', 1.0, 2000.0),
    'gyro_range_rad_s': ('gyroscope full scale per axis', 'rad/s', 0.1, 100.0),
    'mag_range_tesla': ('magnetometer full scale per axis', 'T', 1.0e-6, 0.1),
    'min_rate_hz': ('lowest expected IMU rate; longer gaps are counted', 'Hz', 0.1, 1.0e5),
    'max_rate_hz': ('highest expected IMU rate; closer samples are rejected', 'Hz', 0.1, 1.0e5),
    'nominal_rate_hz': ('IMU rate used for the noise variances', 'Hz', 0.1, 1.0e5),
    'mag_min_rate_hz': ('lowest expected magnetometer rate; longer gaps are counted', 'Hz',
                        0.1, 1.0e5),
    'mag_max_rate_hz': ('highest expected magnetometer rate', 'Hz', 0.1, 1.0e5),
    'calibration_duration_s': ('stationary time averaged for the gyro bias (0 disables)', 's',
                               0.0, 600.0),
    'stationary_accel_tolerance_m_s2': ('stationary when | |a| - g | is below this', 'm/s^2',
                                        1.0e-3, 5.0),
    'stationary_gyro_threshold_rad_s': ('stationary when |omega| is below this', 'rad/s',
                                        1.0e-4, 1.0),
    'gravity_m_s2': ('local gravity magnitude', 'm/s^2', 9.7, 9.9),
    'accel_noise_density_m_s2_sqrt_hz': ('accelerometer white-noise density', 'm/s^2/sqrt(Hz)',
                                         0.0, 1.0),
    'gyro_noise_density_rad_s_sqrt_hz': ('gyroscope white-noise density', 'rad/s/sqrt(Hz)',
                                         0.0, 1.0),
    'mag_noise_tesla': ('magnetometer noise standard deviation', 'T', 0.0, 1.0e-3),
}


def _non_empty(value: str) -> bool:
    """Return whether ``value`` is a non-empty string."""
    return bool(value)


class ImuIngestNode(Node):
    """Adapts ``sensor_msgs`` IMU / magnetometer messages to :class:`ImuPreprocessor`."""

    NODE_NAME = 'imu_ingest'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        values: dict[str, Any] = {
            'source_frame': declare_validated(
                self, 'source_frame', _DEFAULTS.source_frame,
                "body frame of the raw samples unless a frame_id ends in '_frd'", 'frame name',
                choices=SOURCE_FRAMES, read_only=True)}
        for name, (description, unit, low, high) in _CONFIG_PARAMETERS.items():
            # Read-only: they define the sensor; a change would invalidate the calibration.
            values[name] = declare_validated(self, name, float(getattr(_DEFAULTS, name)),
                                             description, unit, min=low, max=high,
                                             read_only=True)
        self.config = ImuIngestConfig(**values)
        self.frame_id = declare_validated(
            self, 'frame_id', 'base_link', 'frame_id of the published FLU messages',
            'frame name', rule=_non_empty, rule_text='must be a non-empty string',
            read_only=True)
        stale_timeout_s = declare_validated(
            self, 'stale_timeout_s', 0.5, 'input age after which diagnostics report STALE', 's',
            min=1.0e-3, max=60.0, read_only=True)
        diagnostics_period_s = declare_validated(
            self, 'diagnostics_period_s', 1.0, 'period of the /diagnostics status', 's',
            min=0.01, max=60.0, read_only=True)

        self.preprocessor = ImuPreprocessor(self.config)
        self._imu_rate = RateMeter()
        self._mag_rate = RateMeter()
        self._imu_stale = Staleness(stale_timeout_s)
        self._mag_stale = Staleness(stale_timeout_s)
        self._reported_rejections = 0
        self._reported_mag_rejections = 0

        self._imu_pub = self.create_publisher(Imu, 'imu/data', SENSOR)
        self._mag_pub = self.create_publisher(MagneticField, 'imu/mag', SENSOR)
        self.create_subscription(Imu, 'mavlink/imu/raw', self._on_imu, SENSOR)
        self.create_subscription(MagneticField, 'mavlink/imu/mag', self._on_mag, SENSOR)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(), hardware_id='imu',
                                                 period_s=diagnostics_period_s)
        self._diagnostics.add('imu', self._imu_status)
        self._diagnostics.add('mag', self._mag_status)

    def _on_imu(self, msg: Imu) -> None:
        self._imu_rate.tick()
        self._imu_stale.mark()
        a, w = msg.linear_acceleration, msg.angular_velocity
        result = self.preprocessor.process(
            (stamp_to_seconds(msg.header.stamp), (a.x, a.y, a.z), (w.x, w.y, w.z)),
            source_frame_for(msg.header.frame_id, self.config.source_frame))
        if isinstance(result, Rejected):
            self.get_logger().warn(f'IMU sample rejected ({result.cause.value}): '
                                   f'{result.detail}', throttle_duration_sec=5.0)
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
        m = msg.magnetic_field
        result = self.preprocessor.process_mag(
            (stamp_to_seconds(msg.header.stamp), (m.x, m.y, m.z)),
            source_frame_for(msg.header.frame_id, self.config.source_frame))
        if isinstance(result, Rejected):
            self.get_logger().warn(f'magnetometer sample rejected ({result.cause.value}): '
                                   f'{result.detail}', throttle_duration_sec=5.0)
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
    run_node(ImuIngestNode, args)


if __name__ == '__main__':
    main()
