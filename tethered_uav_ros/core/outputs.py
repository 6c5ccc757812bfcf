"""The controllers' output channels measured on a state, and their tracking errors.

Channels (named like the shared topics, Sect. 4.4): ``link_length`` [m], ``elevation``
[rad], ``azimuth`` [rad] (``q``), ``link_force`` [N] (``y^a``), ``thrust_angle`` [rad]
(``y^b`` (4.24)-(4.26), or the planar pitch ``theta`` of Sect. 4.6.4) and ``yaw`` [rad]
(ZYX yaw of ``R_R``). The controller (its reference and error topics), the supervisor and
the in-process runner all measure them here.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from tethered_uav_ros.core.frames import E3, link_direction, wrap_angle, yaw_from_rotation
from tethered_uav_ros.core.model import TetherState

#: Channels whose values are angles: errors are wrapped to ``(-pi, pi]``.
ANGULAR_OUTPUTS = ('elevation', 'azimuth', 'yaw', 'thrust_angle')
#: Below this norm [-] of the horizontal part of ``d_W`` the thrust angle is undefined.
_MIN_HORIZONTAL = 1e-9


def thrust_angle_rad(rotation_wr: np.ndarray, d_w: np.ndarray) -> float:
    """``theta_A = atan2(x_L . z_R, z_L . z_R)`` of (4.24)-(4.26) [rad].

    ``z_L = e3`` and ``x_L`` is the horizontal projection of the link direction ``d_W``
    (docs/conventions_and_model.md); ``nan`` for a vertical link, where ``x_L`` is undefined.
    """
    d_w = np.asarray(d_w, dtype=float)
    horizontal = d_w - (d_w @ E3) * E3
    norm = float(np.linalg.norm(horizontal))
    if norm < _MIN_HORIZONTAL:
        return math.nan
    axis = np.asarray(rotation_wr, dtype=float)[:, 2]
    return math.atan2(float(horizontal @ axis) / norm, float(axis[2]))


def pitch_rad(rotation_wr: np.ndarray) -> float:
    """``theta`` of ``R_R = R_y(theta)`` [rad]: the planar thrust angle (Sect. 4.6.4)."""
    return math.atan2(rotation_wr[0, 2], rotation_wr[2, 2])


def is_planar(names: Sequence[str]) -> bool:
    """Whether ``names`` is the planar output ``(phi, theta)`` (no azimuth channel)."""
    return 'azimuth' not in names


def measured_outputs(names: Sequence[str], state: TetherState, rotation_wc: np.ndarray,
                     link_force_n: float | None) -> dict[str, tuple[float, float]]:
    """``name -> (value, rate)`` of the channels ``names`` on ``state``.

    ``rotation_wc`` is the platform's ``R_C`` (the link direction ``d_W = R_C d``);
    ``link_force_n`` the link force [N] (``None``: unknown, NaN). Rates that the state does not
    give are NaN: ``link_force``, ``yaw`` and the 3D ``thrust_angle``; the planar
    ``thrust_angle`` is the pitch, its rate ``omega_y``.
    """
    values: dict[str, tuple[float, float]] = {}
    for i, name in enumerate(('link_length', 'elevation', 'azimuth')):
        if name in names:
            values[name] = (float(state.q[i]), float(state.q_dot[i]))
    if 'link_force' in names:
        values['link_force'] = (math.nan if link_force_n is None else float(link_force_n),
                                math.nan)
    if 'yaw' in names:
        values['yaw'] = (yaw_from_rotation(state.rotation_wr), math.nan)
    if 'thrust_angle' in names:
        if is_planar(names):
            values['thrust_angle'] = (pitch_rad(state.rotation_wr), float(state.omega_r[1]))
        else:
            d_w = np.asarray(rotation_wc) @ link_direction(state.q[1], state.q[2])
            values['thrust_angle'] = (thrust_angle_rad(state.rotation_wr, d_w), math.nan)
    unknown = [name for name in names if name not in values]
    if unknown:
        raise ValueError(f'measured_outputs: unknown channels {unknown}')
    return values


def measured_values(names: Sequence[str], measured: Mapping[str, tuple[float, float]]
                    ) -> np.ndarray:
    """The values of :func:`measured_outputs` in the order of ``names``."""
    return np.array([measured[name][0] for name in names])


def output_errors(names: Sequence[str], reference: np.ndarray,
                  measured: np.ndarray) -> np.ndarray:
    """``reference - measured`` per channel (last axis), angles wrapped to ``(-pi, pi]``.

    A difference already in ``(-pi, pi]`` is returned as it is (bit for bit).
    """
    error = np.asarray(reference, dtype=float) - np.asarray(measured, dtype=float)
    for i, name in enumerate(names):
        if name in ANGULAR_OUTPUTS:
            column = error[..., i]
            outside = (column <= -math.pi) | (column > math.pi)
            if np.any(outside):
                column[outside] = [wrap_angle(v) for v in column[outside]]
    return error


def tracking_error(names: Sequence[str], reference_jet: np.ndarray,
                   measured: Mapping[str, tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """``(reference - measured, reference' - measured')`` per channel, angles wrapped.

    ``reference_jet`` has at least two rows (value, rate) and one column per name.
    """
    jet = np.asarray(reference_jet, dtype=float)
    values = np.array([measured[name][0] for name in names])
    rates = np.array([measured[name][1] for name in names])
    return output_errors(names, jet[0], values), jet[1] - rates
