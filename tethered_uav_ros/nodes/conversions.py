"""Message <-> core conversions shared by the nodes (the only place that knows both sides).

Frames and conventions (REP-103 / REP-105, docs/conventions_and_model.md, section 1):

- ``platform/odom`` (``nav_msgs/Odometry``): ``pose`` = ``p_C`` [m] and ``R_C`` (``F_C`` ->
  world ENU) in ``header.frame_id`` (the world frame); ``twist`` in ``child_frame_id``
  (``F_C``, the platform frame): ``twist.linear`` = ``v_C = R_C^T p_C'`` [m/s],
  ``twist.angular`` = ``omega_C`` [rad/s], both in ``F_C`` as
  :class:`~tethered_uav_ros.core.platform.PlatformState` holds them.
- ``platform/accel`` (``geometry_msgs/AccelStamped``): ``accel.linear`` = ``v_C'`` [m/s^2],
  ``accel.angular`` = ``omega_C'`` [rad/s^2]: the time derivatives of those ``F_C`` vectors
  (note ``v_C'`` is not the platform's acceleration expressed in ``F_C``, which is
  ``v_C' + omega_C x v_C``). Higher derivatives are taken as zero (Sect. 4.7.2).
- ``tether/state`` (``sensor_msgs/JointState``), the one estimate message: names
  ``link_length``, ``elevation``, ``azimuth`` (``q`` in ``F_C``); position = ``q`` [m, rad,
  rad], velocity = ``q'``; effort of ``link_length`` = ``f_L`` [N] (positive = tension),
  effort of the angles NaN (not estimated). Then the vehicle's attitude and body rates, so
  that one message carries the whole state ``x`` of (4.15): ``attitude_x``, ``attitude_y``,
  ``attitude_z``, ``attitude_w`` (position = the quaternion of ``R_R``, FLU body -> ENU
  world, ROS order) and ``body_rate_x``, ``body_rate_y``, ``body_rate_z`` (velocity =
  ``omega_R`` [rad/s], FLU); the other fields of those entries are NaN. Readers that look
  the tether joints up by name are unaffected by the extra entries.
- ``vehicle/odom`` (``nav_msgs/Odometry``): ``pose`` = ``p_R = p_C + l R_C d`` [m] and
  ``R_R`` (FLU body -> ENU world) in the world frame ``header.frame_id``; ``twist`` in
  ``child_frame_id`` (``base_link``, FLU): ``twist.linear`` = ``R_R^T p_R'`` [m/s],
  ``twist.angular`` = ``omega_R`` [rad/s].
- ``controller/compensator`` (``JointState``): names ``thrust``, ``winch_force``; position =
  value [N], velocity = its time derivative [N/s].
- ``estimator/health`` (``diagnostic_msgs/DiagnosticArray``, latched, published when it
  changes): the quality of the estimates from ``header.stamp`` on (:func:`estimate_health`).
- ``cmd/body_rate_thrust`` (``geometry_msgs/TwistStamped``): ``twist.angular`` = FLU body
  rates [rad/s], ``twist.linear.z`` = collective thrust [N] (x, y zero).
- ``cmd/wrench`` (``geometry_msgs/WrenchStamped``): ``force.z`` = thrust [N], ``torque`` = body
  torque [N m] in FLU.

Quaternions appear only here: ROS order ``[x, y, z, w]``. Every parser raises
:class:`~tethered_uav_ros.ros.messages.MalformedMessage` naming the problem (missing names,
non-finite values, a quaternion that is not of unit norm) rather than returning NaN.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped, TwistStamped, WrenchStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Imu, JointState
from trajectory_msgs.msg import JointTrajectory

from tethered_uav_ros.core.frames import (quaternion_xyzw_from_rotation,
                                          rotation_from_quaternion_xyzw)
from tethered_uav_ros.core.measurements import (AppliedInputs, GimbalMeasurement,
                                                ImuMeasurement, LinkLengthMeasurement)
from tethered_uav_ros.core.model import TetherState, vehicle_position_w, vehicle_velocity_w
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.ros.messages import (MalformedMessage, joint_state, seconds_to_stamp,
                                           stamp_to_seconds)

TETHER_NAMES = ('link_length', 'elevation', 'azimuth')
#: The attitude quaternion (positions) and body rates (velocities) in ``tether/state``.
ATTITUDE_NAMES = ('attitude_x', 'attitude_y', 'attitude_z', 'attitude_w')
BODY_RATE_NAMES = ('body_rate_x', 'body_rate_y', 'body_rate_z')
ESTIMATE_NAMES = TETHER_NAMES + ATTITUDE_NAMES + BODY_RATE_NAMES
_NAN3, _NAN4 = (math.nan,) * 3, (math.nan,) * 4
GIMBAL_NAMES = ('elevation', 'azimuth')
COMPENSATOR_NAMES = ('thrust', 'winch_force')
#: Name of the one status of ``estimator/health``, and its level per quality.
HEALTH_NAME = 'estimator: estimate quality'
HEALTH_LEVELS = {'nominal': 0, 'degraded': 1, 'withheld': 2}
LINK_LENGTH = 'link_length'
#: A received quaternion whose norm is further than this from 1 is rejected (a sender that
#: fills a message by hand with an unnormalised or zero quaternion is a bug, not noise).
QUATERNION_NORM_TOLERANCE = 1e-3


def _stamp(stamp: Time | float) -> Time:
    return stamp if isinstance(stamp, Time) else seconds_to_stamp(float(stamp))


def _finite_vector(what: str, values: Sequence[float]) -> np.ndarray:
    array = np.array([float(v) for v in values])
    if not np.all(np.isfinite(array)):
        raise MalformedMessage(f'{what} = {array.tolist()} is not finite')
    return array


def _vec3(what: str, v) -> np.ndarray:
    return _finite_vector(what, (v.x, v.y, v.z))


def _rotation(what: str, q) -> np.ndarray:
    return _rotation_xyzw(what, (q.x, q.y, q.z, q.w))


def _rotation_xyzw(what: str, values: Sequence[float]) -> np.ndarray:
    xyzw = _finite_vector(what, values)
    norm = float(np.linalg.norm(xyzw))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise MalformedMessage(f'{what} = {xyzw.tolist()} has norm {norm:.6g}, not 1')
    return rotation_from_quaternion_xyzw(xyzw)


def _set_vec3(target, values: np.ndarray) -> None:
    target.x, target.y, target.z = (float(v) for v in values)


def _set_quaternion(target, rotation: np.ndarray) -> None:
    target.x, target.y, target.z, target.w = (float(v)
                                              for v in quaternion_xyzw_from_rotation(rotation))


def _stamp_seconds(what: str, stamp: Time) -> float:
    t_s = stamp_to_seconds(stamp)
    if t_s <= 0.0:
        raise MalformedMessage(f'{what} header.stamp is zero (unstamped message)')
    return t_s


# --------------------------------------------------------------------------------------------
# Measurements (the types of core.measurements)
# --------------------------------------------------------------------------------------------

def imu_from_msg(msg: Imu, mag_flu_tesla: np.ndarray) -> ImuMeasurement:
    """:class:`ImuMeasurement` of an ``imu/data`` message (FLU) and the latest magnetometer [T]."""
    t_s = _stamp_seconds('imu/data', msg.header.stamp)
    return ImuMeasurement(t_s=t_s,
                          specific_force_flu=_vec3('imu/data linear_acceleration',
                                                   msg.linear_acceleration),
                          gyro_flu=_vec3('imu/data angular_velocity', msg.angular_velocity),
                          mag_flu_tesla=np.asarray(mag_flu_tesla, dtype=float))


def _positions(msg: JointState, names: Sequence[str], what: str,
               velocities: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Positions (and velocities) of ``names`` in ``msg``; efforts are not inspected."""
    index = {name: i for i, name in enumerate(msg.name)}
    missing = [name for name in names if name not in index]
    if missing:
        raise MalformedMessage(f'{what} lacks names {missing} (has {list(msg.name)})')
    n = len(msg.name)
    fields = ('position', 'velocity') if velocities else ('position',)
    out = []
    for field in fields:
        values = getattr(msg, field)
        if len(values) != n:
            raise MalformedMessage(f'{what} {field} has {len(values)} values for {n} names')
        out.append(_finite_vector(f'{what} {field}', [values[index[name]] for name in names]))
    return out[0], (out[1] if velocities else None)


def link_length_from_msg(msg: JointState) -> LinkLengthMeasurement:
    """``winch/joint_state`` -> :class:`LinkLengthMeasurement` (position of ``link_length``)."""
    t_s = _stamp_seconds('winch/joint_state', msg.header.stamp)
    position, _ = _positions(msg, (LINK_LENGTH,), 'winch/joint_state')
    return LinkLengthMeasurement(t_s=t_s, length_m=float(position[0]))


def gimbal_from_msg(msg: JointState) -> GimbalMeasurement:
    """``gimbal/joint_state`` -> :class:`GimbalMeasurement` (positions of elevation, azimuth)."""
    t_s = _stamp_seconds('gimbal/joint_state', msg.header.stamp)
    position, _ = _positions(msg, GIMBAL_NAMES, 'gimbal/joint_state')
    return GimbalMeasurement(t_s=t_s, elevation_rad=float(position[0]),
                             azimuth_rad=float(position[1]))


# --------------------------------------------------------------------------------------------
# Platform
# --------------------------------------------------------------------------------------------

def platform_state_from_msgs(odom: Odometry, accel: AccelStamped | None) -> PlatformState:
    """``PlatformState`` from ``platform/odom`` and (optionally) ``platform/accel``.

    Odometry twist in the child frame ``F_C``: linear = ``v_C``, angular = ``omega_C``;
    acceleration: linear = ``v_C'``, angular = ``omega_C'`` (module docstring); without an
    acceleration message both are zero, and every higher derivative is zero.
    """
    pose, twist = odom.pose.pose, odom.twist.twist
    values = dict(position_w=_vec3('platform/odom position', pose.position),
                  rotation_wc=_rotation('platform/odom orientation', pose.orientation),
                  velocity_c=_vec3('platform/odom twist.linear', twist.linear),
                  angular_velocity_c=_vec3('platform/odom twist.angular', twist.angular))
    if accel is not None:
        values['velocity_c_dot'] = _vec3('platform/accel linear', accel.accel.linear)
        values['angular_velocity_c_dot'] = _vec3('platform/accel angular', accel.accel.angular)
    return PlatformState(**values)


def platform_odometry(stamp: Time | float, platform: PlatformState, frame_id: str,
                      child_frame_id: str) -> Odometry:
    """``platform/odom`` of a :class:`PlatformState` (inverse of the parser above)."""
    msg = Odometry()
    msg.header.stamp = _stamp(stamp)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    _set_vec3(msg.pose.pose.position, platform.position_w)
    _set_quaternion(msg.pose.pose.orientation, platform.rotation_wc)
    _set_vec3(msg.twist.twist.linear, platform.velocity_c)
    _set_vec3(msg.twist.twist.angular, platform.angular_velocity_c)
    return msg


def platform_accel(stamp: Time | float, platform: PlatformState, frame_id: str) -> AccelStamped:
    """``platform/accel`` of a :class:`PlatformState`: ``(v_C', omega_C')`` in ``F_C``."""
    msg = AccelStamped()
    msg.header.stamp = _stamp(stamp)
    msg.header.frame_id = frame_id
    _set_vec3(msg.accel.linear, platform.velocity_c_dot)
    _set_vec3(msg.accel.angular, platform.angular_velocity_c_dot)
    return msg


# --------------------------------------------------------------------------------------------
# Tether state and vehicle odometry (estimator -> controller)
# --------------------------------------------------------------------------------------------

def tether_joint_state(stamp: Time | float, state: TetherState, link_force_n: float) -> JointState:
    """``tether/state``: ``q``, ``q'``, ``f_L``, the attitude and the body rates (module doc)."""
    quaternion = [float(v) for v in quaternion_xyzw_from_rotation(state.rotation_wr)]
    return joint_state(_stamp(stamp), ESTIMATE_NAMES,
                       position=[*state.q, *quaternion, *_NAN3],
                       velocity=[*state.q_dot, *_NAN4, *state.omega_r],
                       effort=(float(link_force_n),) + (math.nan,) * 9)


def vehicle_odometry(stamp: Time | float, state: TetherState, platform: PlatformState,
                     frame_id: str, child_frame_id: str) -> Odometry:
    """``vehicle/odom``: world pose of ``F_R`` and its twist in the body frame (FLU)."""
    msg = Odometry()
    msg.header.stamp = _stamp(stamp)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    _set_vec3(msg.pose.pose.position, vehicle_position_w(state.q, platform))
    _set_quaternion(msg.pose.pose.orientation, state.rotation_wr)
    velocity_w = vehicle_velocity_w(state.q, state.q_dot, platform)
    _set_vec3(msg.twist.twist.linear, state.rotation_wr.T @ velocity_w)
    _set_vec3(msg.twist.twist.angular, state.omega_r)
    return msg


def tether_state_from_msg(tether: JointState) -> tuple[TetherState, float | None]:
    """``(TetherState, f_L [N] or None)`` from one ``tether/state`` (module docstring).

    ``f_L`` is the effort of ``link_length`` (``None`` when the effort array is empty).
    """
    index = {name: i for i, name in enumerate(tether.name)}
    missing = [name for name in ESTIMATE_NAMES if name not in index]
    if missing:
        raise MalformedMessage(f'tether/state lacks names {missing} (has {list(tether.name)})')
    n = len(tether.name)
    if len(tether.position) != n or len(tether.velocity) != n:
        raise MalformedMessage(f'tether/state has {len(tether.position)} positions and '
                               f'{len(tether.velocity)} velocities for {n} names')
    position, velocity = tether.position, tether.velocity
    q = _finite_vector('tether/state position', [position[index[k]] for k in TETHER_NAMES])
    q_dot = _finite_vector('tether/state velocity', [velocity[index[k]] for k in TETHER_NAMES])
    omega = _finite_vector('tether/state body rates',
                           [velocity[index[k]] for k in BODY_RATE_NAMES])
    rotation = _rotation_xyzw('tether/state attitude',
                              [position[index[k]] for k in ATTITUDE_NAMES])
    link_force = None
    if len(tether.effort) == n:
        value = float(tether.effort[index[LINK_LENGTH]])
        if not math.isfinite(value):
            raise MalformedMessage(f'tether/state effort of link_length is {value!r}')
        link_force = value
    elif len(tether.effort) != 0:
        raise MalformedMessage(f'tether/state effort has {len(tether.effort)} values for '
                               f'{n} names')
    return TetherState(q=q, q_dot=q_dot, rotation_wr=rotation, omega_r=omega), link_force


# --------------------------------------------------------------------------------------------
# Estimate quality (estimator -> controller, mission)
# --------------------------------------------------------------------------------------------

def estimate_health(stamp: Time | float, quality: str, degraded_by: Sequence[str],
                    reason: str) -> DiagnosticArray:
    """``estimator/health``: the quality of ``tether/state`` from the estimate at ``stamp`` on.

    One status named :data:`HEALTH_NAME`: level OK (``nominal``), WARN (``degraded``: the
    observer's prediction bridges the inputs ``degraded_by``) or ERROR (``withheld``: nothing is
    published); key-values ``quality`` and ``degraded_by`` (comma-separated input names).
    """
    if quality not in HEALTH_LEVELS:
        raise ValueError(f'quality={quality!r}: must be one of {tuple(HEALTH_LEVELS)}')
    msg = DiagnosticArray()
    msg.header.stamp = _stamp(stamp)
    msg.status = [DiagnosticStatus(
        level=bytes([HEALTH_LEVELS[quality]]), name=HEALTH_NAME, message=reason,
        hardware_id='estimator',
        values=[KeyValue(key='quality', value=quality),
                KeyValue(key='degraded_by', value=','.join(degraded_by))])]
    return msg


def health_from_msg(msg: DiagnosticArray) -> tuple[float, str, tuple[str, ...]]:
    """``(stamp [s], quality, degraded_by inputs)`` of an ``estimator/health`` message."""
    statuses = [status for status in msg.status if status.name == HEALTH_NAME]
    if len(statuses) != 1:
        raise MalformedMessage(f'estimator/health has {len(statuses)} statuses named '
                               f'{HEALTH_NAME!r} (needs one)')
    values = {item.key: item.value for item in statuses[0].values}
    quality = values.get('quality', '')
    if quality not in HEALTH_LEVELS:
        raise MalformedMessage(f'estimator/health quality {quality!r}: must be one of '
                               f'{tuple(HEALTH_LEVELS)}')
    degraded_by = tuple(name for name in values.get('degraded_by', '').split(',') if name)
    return _stamp_seconds('estimator/health', msg.header.stamp), quality, degraded_by


# --------------------------------------------------------------------------------------------
# Controller outputs and the compensator
# --------------------------------------------------------------------------------------------

def compensator_joint_state(stamp: Time | float, thrust_n: float, thrust_rate_n_s: float,
                            winch_force_n: float, winch_force_rate_n_s: float) -> JointState:
    """``controller/compensator``: ``f_R``, ``taubar_W`` [N] and their rates [N/s]."""
    return joint_state(_stamp(stamp), COMPENSATOR_NAMES, position=(thrust_n, winch_force_n),
                       velocity=(thrust_rate_n_s, winch_force_rate_n_s))


def compensator_from_msg(msg: JointState) -> AppliedInputs:
    """Parse ``controller/compensator`` (positions and velocities of both names)."""
    t_s = _stamp_seconds('controller/compensator', msg.header.stamp)
    position, velocity = _positions(msg, COMPENSATOR_NAMES, 'controller/compensator',
                                    velocities=True)
    return AppliedInputs(t_s=t_s, thrust_n=float(position[0]),
                         thrust_rate_n_s=float(velocity[0]), winch_force_n=float(position[1]),
                         winch_force_rate_n_s=float(velocity[1]))


def body_rate_thrust(stamp: Time | float, body_rates_flu: np.ndarray, thrust_n: float,
                     frame_id: str) -> TwistStamped:
    """``cmd/body_rate_thrust``: angular = FLU body rates [rad/s], linear.z = thrust [N]."""
    msg = TwistStamped()
    msg.header.stamp = _stamp(stamp)
    msg.header.frame_id = frame_id
    _set_vec3(msg.twist.angular, body_rates_flu)
    msg.twist.linear.z = float(thrust_n)
    return msg


def wrench(stamp: Time | float, thrust_n: float, torque_flu_nm: np.ndarray,
           frame_id: str) -> WrenchStamped:
    """``cmd/wrench``: force.z = thrust [N], torque = FLU body torque [N m]."""
    msg = WrenchStamped()
    msg.header.stamp = _stamp(stamp)
    msg.header.frame_id = frame_id
    msg.wrench.force.z = float(thrust_n)
    _set_vec3(msg.wrench.torque, torque_flu_nm)
    return msg


def winch_command(stamp: Time | float, winch_force_n: float) -> JointState:
    """``winch/command``: name ``link_length``, effort = ``taubar_W`` [N]."""
    return joint_state(_stamp(stamp), (LINK_LENGTH,), effort=(float(winch_force_n),))


# --------------------------------------------------------------------------------------------
# References (user -> controller)
# --------------------------------------------------------------------------------------------

def setpoint_from_msg(msg: JointState, names: Sequence[str]) -> np.ndarray:
    """One value per channel of ``names`` from ``reference/setpoint``; NaN = keep current.

    Names of the message that are not channels are rejected (a typo must not be ignored);
    a name without a position, or with a NaN position, keeps its channel. Infinite values
    are rejected.
    """
    unknown = [name for name in msg.name if name not in names]
    if unknown:
        raise MalformedMessage(f'reference/setpoint names {unknown} are not outputs of this '
                               f'controller {list(names)}')
    if len(msg.position) != len(msg.name):
        raise MalformedMessage(f'reference/setpoint position has {len(msg.position)} values '
                               f'for {len(msg.name)} names')
    values = np.full(len(names), math.nan)
    for name, value in zip(msg.name, msg.position):
        if math.isinf(value):
            raise MalformedMessage(f'reference/setpoint {name}={value!r} is infinite')
        values[list(names).index(name)] = value
    if np.all(np.isnan(values)):
        raise MalformedMessage('reference/setpoint sets no channel (every value missing/NaN)')
    return values


def waypoints_from_msg(msg: JointTrajectory,
                       names: Sequence[str]) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """``(joint names, times_from_start [s] (m,), values (m, n))`` of ``reference/trajectory``.

    Joint names must be channels of ``names``; every point needs one finite position per
    joint and strictly increasing ``time_from_start`` >= 0.
    """
    joints = tuple(msg.joint_names)
    if not joints:
        raise MalformedMessage('reference/trajectory has no joint_names')
    unknown = [name for name in joints if name not in names]
    if unknown or len(set(joints)) != len(joints):
        raise MalformedMessage(f'reference/trajectory joint_names {list(joints)}: must be '
                               f'distinct outputs of this controller {list(names)}')
    if len(msg.points) < 1:
        raise MalformedMessage('reference/trajectory has no points')
    times, values = [], []
    for k, point in enumerate(msg.points):
        if len(point.positions) != len(joints):
            raise MalformedMessage(f'reference/trajectory point {k} has {len(point.positions)} '
                                   f'positions for {len(joints)} joints')
        values.append(_finite_vector(f'reference/trajectory point {k} positions',
                                     point.positions))
        times.append(point.time_from_start.sec + point.time_from_start.nanosec * 1e-9)
    times_array = np.array(times)
    if times_array[0] < 0.0 or np.any(np.diff(times_array) <= 0.0):
        raise MalformedMessage(f'reference/trajectory time_from_start {times}: must be >= 0 '
                               'and strictly increasing')
    return joints, times_array, np.array(values)
