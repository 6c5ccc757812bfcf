"""Every frame and attitude conversion of the project (REP-103 conventions).

Frames (docs/conventions_and_model.md, section 1):

- ``F_W`` world ENU (``z`` up); PX4's world frame is NED.
- ``F_R`` vehicle body FLU (thrust along ``+z_R``); PX4's body frame is FRD.
- ``F_C`` platform frame at the link's ground attachment; ``R_C`` maps ``F_C`` to ``F_W``.

Rotation matrices map the child frame into the parent: ``v_parent = R @ v_child``.
Quaternions appear only at message boundaries: ROS messages and scipy use ``[x, y, z, w]``,
MAVLink uses ``[w, x, y, z]``; the helpers below say which in their names.

Nothing outside this module (and the MAVLink layer calling it) converts between ENU/NED or
FLU/FRD.
"""

from __future__ import annotations

import numpy as np

#: ENU -> NED for vectors: (e, n, u) -> (n, e, -u). Symmetric and its own inverse.
R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: FLU -> FRD for vectors: (x, y, z) -> (x, -y, -z). Symmetric and its own inverse.
R_FRD_FLU = np.diag([1.0, -1.0, -1.0])

E1 = np.array([1.0, 0.0, 0.0])
E2 = np.array([0.0, 1.0, 0.0])
E3 = np.array([0.0, 0.0, 1.0])


def hat(v: np.ndarray) -> np.ndarray:
    """Return the skew-symmetric matrix ``[v]x``, so that ``[a]x b = a x b``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (reads the skew part of ``m``)."""
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


def is_rotation(matrix: np.ndarray, tolerance: float = 1.1e-5) -> bool:
    """Whether ``matrix`` is a 3x3 rotation: ``|R^T R - I|_max <= tolerance``, ``det R > 0``.

    The default tolerance equals ``numpy.allclose``'s ``atol=1e-6`` plus ``rtol=1e-5`` on the
    identity. Written on plain floats: an order of magnitude cheaper than ``allclose`` and
    ``det``, which matters in the 1 kHz paths that validate every state they build.
    """
    m = np.asarray(matrix, dtype=float)
    if m.shape != (3, 3):
        return False
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    gram = (a * a + d * d + g * g - 1.0, b * b + e * e + h * h - 1.0,
            c * c + f * f + i * i - 1.0, a * b + d * e + g * h, a * c + d * f + g * i,
            b * c + e * f + h * i)
    determinant = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    # all(...) rather than max(): a NaN must fail every comparison, not be skipped by max.
    return all(abs(x) <= tolerance for x in gram) and determinant > 0.0


def rot_x(angle_rad: float) -> np.ndarray:
    """Elementary rotation about ``x``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Elementary rotation about ``y`` (the planar model's ``R_R = R_y(theta)``, (4.87))."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Elementary rotation about ``z``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_euler_zyx(yaw_rad: float, pitch_rad: float, roll_rad: float) -> np.ndarray:
    """``R = R_z(yaw) R_y(pitch) R_x(roll)`` (ZYX / yaw-pitch-roll)."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def euler_zyx_from_rotation(rotation: np.ndarray) -> tuple[float, float, float]:
    """``(yaw, pitch, roll)`` of ``R = R_z R_y R_x``; pitch in ``[-pi/2, pi/2]``.

    The yaw ``psi`` is the chapter's ``eta_i``; it is undefined at pitch ``+-pi/2``.
    """
    pitch = float(np.arcsin(np.clip(-rotation[2, 0], -1.0, 1.0)))
    yaw = float(np.arctan2(rotation[1, 0], rotation[0, 0]))
    roll = float(np.arctan2(rotation[2, 1], rotation[2, 2]))
    return yaw, pitch, roll


def yaw_from_rotation(rotation: np.ndarray) -> float:
    """ZYX yaw ``psi`` of ``rotation`` [rad]."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def rotation_from_thrust_axis_and_yaw(z_axis: np.ndarray, yaw_rad: float) -> np.ndarray:
    """The rotation with third column ``z_axis`` (unit) whose ZYX yaw is ``yaw_rad``.

    Used by the flatness map and (4.38). The ZYX yaw (docs/conventions_and_model.md,
    section 1) is the heading of the body ``x`` axis, so ``x_R`` lies in the vertical plane through
    ``x_c = [cos psi, sin psi, 0]``: ``x_R = y_c x z / |y_c x z|`` with
    ``y_c = [-sin psi, cos psi, 0]``, ``y_R = z x x_R``. (Mellinger-Kumar's ``y = z x x_c``
    fixes the ZXY yaw instead, which differs from the ZYX yaw once the vehicle rolls and
    pitches.) It returns the branch with ``cos(roll) > 0`` (the other is the same thrust
    axis flown upside down). Singular when ``z_axis`` is parallel to ``y_c`` (roll ``+-pi/2``).
    """
    y_c = np.array([-np.sin(yaw_rad), np.cos(yaw_rad), 0.0])
    x_axis = np.cross(y_c, z_axis)
    norm = np.linalg.norm(x_axis)
    if norm < 1e-9:
        raise ValueError(
            'rotation_from_thrust_axis_and_yaw: thrust axis along the lateral heading axis '
            '(roll = +-pi/2), the attitude is not unique for this yaw')
    x_axis = x_axis / norm
    y_axis = np.cross(z_axis, x_axis)
    return np.column_stack((x_axis, y_axis, z_axis))


def orthonormalize(rotation: np.ndarray) -> np.ndarray:
    """Closest rotation matrix (polar decomposition by SVD), to remove integration drift."""
    u, _, vt = np.linalg.svd(rotation)
    r = u @ vt
    if np.linalg.det(r) < 0.0:
        u[:, -1] = -u[:, -1]
        r = u @ vt
    return r


def quaternion_xyzw_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[x, y, z, w]`` (ROS / scipy order) with ``w >= 0``."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                      (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s,
                      (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s,
                      (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s,
                      (m[1, 0] - m[0, 1]) / s])
    q = q / np.linalg.norm(q)
    return -q if q[3] < 0.0 else q


def rotation_from_quaternion_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion ``[x, y, z, w]`` (normalised here; must be non-zero)."""
    q = np.asarray(q_xyzw, dtype=float)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f'rotation_from_quaternion_xyzw: quaternion {q} is zero or not finite')
    x, y, z, w = q / norm
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ])


def quaternion_wxyz_from_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder ``[x, y, z, w]`` (ROS) to ``[w, x, y, z]`` (MAVLink)."""
    return np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]], dtype=float)


def quaternion_xyzw_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder ``[w, x, y, z]`` (MAVLink) to ``[x, y, z, w]`` (ROS)."""
    return np.array([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]], dtype=float)


def vector_enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """World vector ENU ``(e, n, u)`` -> NED ``(n, e, -u)``."""
    return R_NED_ENU @ np.asarray(v_enu, dtype=float)


def vector_ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """World vector NED ``(n, e, d)`` -> ENU ``(e, n, -d)``."""
    return R_NED_ENU @ np.asarray(v_ned, dtype=float)


def vector_flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """Body vector FLU ``(x, y, z)`` -> FRD ``(x, -y, -z)`` (also body rates, mavros rule)."""
    return R_FRD_FLU @ np.asarray(v_flu, dtype=float)


def vector_frd_to_flu(v_frd: np.ndarray) -> np.ndarray:
    """Body vector FRD ``(x, y, z)`` -> FLU ``(x, -y, -z)``."""
    return R_FRD_FLU @ np.asarray(v_frd, dtype=float)


def rotation_enu_flu_to_ned_frd(r_enu_flu: np.ndarray) -> np.ndarray:
    """Attitude ``R`` (FLU body -> ENU world) to the PX4 attitude (FRD body -> NED world).

    ``R_ned_frd = R_NED_ENU R_enu_flu R_FLU_FRD``, the matrix form of mavros'
    ``q_ned_frd = Q_NED_ENU * q_enu_flu * Q_FLU_FRD``.
    """
    return R_NED_ENU @ r_enu_flu @ R_FRD_FLU


def rotation_ned_frd_to_enu_flu(r_ned_frd: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_enu_flu_to_ned_frd`."""
    return R_NED_ENU @ r_ned_frd @ R_FRD_FLU


def link_direction(elevation_rad: float, azimuth_rad: float) -> np.ndarray:
    """Link direction ``d`` in ``F_C`` (4.1): ``[c_delta c_phi, -s_delta, c_delta s_phi]``."""
    cphi, sphi = np.cos(elevation_rad), np.sin(elevation_rad)
    cdel, sdel = np.cos(azimuth_rad), np.sin(azimuth_rad)
    return np.array([cdel * cphi, -sdel, cdel * sphi])


def link_angles(direction_c: np.ndarray) -> tuple[float, float]:
    """``(phi, delta)`` of a link direction in ``F_C``; inverse of :func:`link_direction`.

    ``delta = -asin(d_y)`` in ``[-pi/2, pi/2]``, ``phi = atan2(d_z, d_x)`` in ``(-pi, pi]``.
    """
    d = np.asarray(direction_c, dtype=float)
    d = d / np.linalg.norm(d)
    return float(np.arctan2(d[2], d[0])), float(-np.arcsin(np.clip(d[1], -1.0, 1.0)))


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to ``(-pi, pi]``."""
    wrapped = float(np.mod(angle_rad + np.pi, 2.0 * np.pi) - np.pi)
    return np.pi if wrapped == -np.pi else wrapped
