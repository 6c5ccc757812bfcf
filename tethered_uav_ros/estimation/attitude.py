"""Attitude from the accelerometer, the magnetometer and the measured link direction.

Measured attitude (Sect. 4.7), in FLU (docs/conventions_and_model.md, section 5):
substituting (4.5) into the accelerometer model (4.78) gives (4.80) as
``f_L R_R^T d_W = f_R e3 - m w5``, hence
``|f_L| = |f_R e3 - m w5|`` and ``s1_R = (f_R e3 - m w5)/|.| = sign(f_L) R_R^T d_W``: the
chapter's ``w8 = f_L`` only holds in tension. With the body vector ``sign(f_L) s1_R`` of the
known world link direction ``d_W = R_C d(phi, delta)`` and the magnetometer ``w7 = R_R^T h_W``
the TRIAD construction (4.81)-(4.83) gives ``R_R = S^W S^R^T``.

That measurement is noisy (accelerometer noise divided by ``|f_L|/m``), so it is fused with
the gyroscope in Mahony's passive complementary filter on SO(3) with gyro-bias estimate
(Mahony, Hamel, Pflimlin, IEEE TAC 2008, the chapter's ref. [26])::

    omega_mes = vee(P_a(Rhat^T R_y)),   P_a(M) = (M - M^T)/2
    Rhat'     = Rhat [omega_y - bhat + k_P omega_mes]x
    bhat'     = -k_I omega_mes

discretised on the group (``Rhat <- Rhat exp(dt [.]x)``, so ``Rhat`` stays a rotation). The
correction is skipped while ``|f_L|`` is below a threshold (4.106) or the link is nearly
parallel to the magnetic field: the filter then integrates the gyro only.

A stamp gap up to ``max_gap_s`` is integrated in sub-steps of at most ``max_period_s``; a
longer one is not integrated at all (the gyro says nothing about a gap of minutes, and the
sub-steps would take unbounded time): the estimate restarts from the measured attitude the
caller passes (:class:`~tethered_uav_ros.estimation.hgo.GeneralObserver` passes the one of
the accelerometer and the magnetometer), so every step takes at most
``ceil(max_gap_s / max_period_s)`` sub-steps.

The per-sample arithmetic is written on plain floats (row-major 3x3 tuples): an order of
magnitude cheaper than numpy on 3-vectors, at the IMU rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from tethered_uav_ros.core.frames import orthonormalize
from tethered_uav_ros.core.specs import check_fields, param

#: Largest ``max_gap_s / max_period_s``: the bound on the sub-steps of one update.
MAX_SUBSTEPS = 1000
_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def exp9(x: float, y: float, z: float) -> tuple:
    """``exp([v]x)`` (row-major 9-tuple) by Rodrigues' formula; second order below 1e-8 rad.

    ``I + s [v]x + c [v]x^2`` with ``s = sin|v|/|v|``, ``c = (1 - cos|v|)/|v|^2`` and
    ``[v]x^2 = v v^T - |v|^2 I``.
    """
    squared = x * x + y * y + z * z
    angle = math.sqrt(squared)
    if not angle < math.inf:
        # An overflowing rotation vector has no rotation; NaN tells the caller.
        return (math.nan,) * 9
    if angle < 1e-8:
        s, c = 1.0, 0.5
    else:
        s, c = math.sin(angle) / angle, (1.0 - math.cos(angle)) / squared
    xy, xz, yz = c * x * y, c * x * z, c * y * z
    return (1.0 - c * (y * y + z * z), xy - s * z, xz + s * y,
            xy + s * z, 1.0 - c * (x * x + z * z), yz - s * x,
            xz - s * y, yz + s * x, 1.0 - c * (x * x + y * y))


def matmul9(a: tuple, b: tuple) -> tuple:
    """Product of two row-major 3x3 tuples."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8)


def transpose_matmul9(a: tuple, b: tuple) -> tuple:
    """``a^T b`` of two row-major 3x3 tuples."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (a0 * b0 + a3 * b3 + a6 * b6, a0 * b1 + a3 * b4 + a6 * b7, a0 * b2 + a3 * b5 + a6 * b8,
            a1 * b0 + a4 * b3 + a7 * b6, a1 * b1 + a4 * b4 + a7 * b7, a1 * b2 + a4 * b5 + a7 * b8,
            a2 * b0 + a5 * b3 + a8 * b6, a2 * b1 + a5 * b4 + a8 * b7, a2 * b2 + a5 * b5 + a8 * b8)


def matvec9(a: tuple, v) -> tuple:
    """``a v`` for a row-major 3x3 tuple and a 3-sequence."""
    x, y, z = v
    return (a[0] * x + a[1] * y + a[2] * z, a[3] * x + a[4] * y + a[5] * z,
            a[6] * x + a[7] * y + a[8] * z)


def _cross(a, b) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def angle_between9(a: tuple, b: tuple) -> float:
    """Angle [rad] of the rotation ``a^T b`` (row-major tuples), in ``[0, pi]``."""
    trace = sum(x * y for x, y in zip(a, b))
    return math.acos(max(-1.0, min(1.0, 0.5 * (trace - 1.0))))


def so3_exp(rotation_vector: np.ndarray) -> np.ndarray:
    """``exp([v]x)`` by Rodrigues' formula (second-order series near ``|v| = 0``)."""
    x, y, z = np.asarray(rotation_vector, dtype=float).reshape(3).tolist()
    return np.array(exp9(x, y, z)).reshape(3, 3)


def rotation_angle(rotation: np.ndarray) -> float:
    """Angle [rad] of a rotation matrix, in ``[0, pi]``."""
    return float(math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(rotation) - 1.0)))))


def triad9(primary_body, primary_world, secondary_body, secondary_world,
           min_sin_angle: float) -> Optional[tuple]:
    """:func:`triad` on 3-sequences of floats; the rotation as a row-major 9-tuple."""
    frames = []
    for first, second in ((primary_body, secondary_body), (primary_world, secondary_world)):
        norm1 = math.sqrt(first[0] * first[0] + first[1] * first[1] + first[2] * first[2])
        norm2 = math.sqrt(second[0] * second[0] + second[1] * second[1]
                          + second[2] * second[2])
        if not (norm1 > 0.0 and norm2 > 0.0):
            return None
        s1 = (first[0] / norm1, first[1] / norm1, first[2] / norm1)
        cross = _cross(s1, (second[0] / norm2, second[1] / norm2, second[2] / norm2))
        norm = math.sqrt(cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2])
        if not norm >= min_sin_angle:
            return None
        s2 = (cross[0] / norm, cross[1] / norm, cross[2] / norm)
        s3 = _cross(s1, s2)
        # Columns s1, s2, s3 of S, row-major.
        frames.append((s1[0], s2[0], s3[0], s1[1], s2[1], s3[1], s1[2], s2[2], s3[2]))
    world, body = frames[1], frames[0]
    # R = S^W S^R^T: entry (i, j) = row i of S^W . row j of S^R.
    return tuple(world[3 * i] * body[3 * j] + world[3 * i + 1] * body[3 * j + 1]
                 + world[3 * i + 2] * body[3 * j + 2] for i in range(3) for j in range(3))


def triad(primary_body: np.ndarray, primary_world: np.ndarray, secondary_body: np.ndarray,
          secondary_world: np.ndarray, min_sin_angle: float) -> Optional[np.ndarray]:
    """``R`` with ``R b1 = w1`` exactly and ``R b2`` as close to ``w2`` as possible.

    (4.81)-(4.83): ``s1 = b1``, ``s2 = b1 x b2/|.|``, ``s3 = s1 x s2`` in both frames and
    ``R = S^W S^R^T``. Returns ``None`` when either pair is nearly parallel
    (``|s1 x b2| < min_sin_angle`` for unit vectors), where the construction is undefined.
    """
    vectors = [np.asarray(v, dtype=float).reshape(3).tolist()
               for v in (primary_body, primary_world, secondary_body, secondary_world)]
    rotation = triad9(vectors[0], vectors[1], vectors[2], vectors[3], min_sin_angle)
    return None if rotation is None else np.array(rotation).reshape(3, 3)


def _finite(values) -> bool:
    return all(map(math.isfinite, values))


@dataclass(frozen=True)
class AttitudeFilterConfig:
    """Gains and limits of the passive complementary filter.

    Attributes:
        kp_1_s: ``k_P`` [1/s], > 0: bandwidth of the correction (without bias estimate
            attitude errors decay as ``exp(-k_P t)``); the TRIAD noise is low-passed at it.
        ki_1_s2: ``k_I`` [1/s^2], >= 0: bias integration gain (0 disables the bias estimate).
            The linearised error obeys ``e'' + k_P e' + k_I e = 0``: ``k_I = k_P^2 / 4``
            (the default) is critically damped with both poles at ``-k_P/2``; a much smaller
            ``k_I`` leaves a slow pole near ``-k_I/k_P`` (a long bias-unwinding tail).
        max_period_s: largest IMU sample period [s] the discretisation is used with;
            ``k_P max_period_s <= 0.5`` is required (the discrete correction
            ``exp(-k_P dt)`` ~ ``1 - k_P dt`` stays monotone well inside the unit circle).
        max_gyro_bias_rad_s: bound of each bias component [rad/s] (anti wind-up while the
            attitude error is still large).
        initial_gyro_bias_flu_rad_s: the bias estimate at start [rad/s] (e.g. from the
            ingest's stationary calibration).
        max_gap_s: longest stamp gap [s] integrated with the gyro (module docstring);
            ``>= max_period_s`` and at most :data:`MAX_SUBSTEPS` periods. The default, 3 s,
            covers the stalls the estimator's gap ladder rides out and resumes from (a
            withheld gap of a few seconds): the gyro held over such a gap keeps the attitude
            closer than a restart whose accelerometer is taken as gravity, which in tethered
            flight is off by the link force's tilt (measured in the ladder's closed loop
            after a 2 s gap: elevation error 0.021 vs 0.038 rad one second later).
    """

    kp_1_s: float = param(4.0, description='complementary filter k_P', unit='1/s', min=1e-3,
                          max=100.0)
    ki_1_s2: float = param(4.0, description='complementary filter k_I (0: no gyro bias '
                           'estimate)', unit='1/s^2', min=0.0, max=1e3)
    max_period_s: float = 0.02
    max_gyro_bias_rad_s: float = 0.1
    initial_gyro_bias_flu_rad_s: tuple = (0.0, 0.0, 0.0)
    max_gap_s: float = 3.0

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ('max_period_s', 'max_gyro_bias_rad_s', 'max_gap_s'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f'AttitudeFilterConfig.{name}={value!r}: must be finite')
        if self.max_period_s <= 0.0:
            raise ValueError(f'AttitudeFilterConfig.max_period_s={self.max_period_s!r}: '
                             'must be > 0 s')
        if self.kp_1_s * self.max_period_s > 0.5:
            raise ValueError(f'AttitudeFilterConfig.kp_1_s={self.kp_1_s!r}: k_P * max_period_s '
                             f'= {self.kp_1_s * self.max_period_s:.3g} must be <= 0.5')
        if self.max_gyro_bias_rad_s <= 0.0:
            raise ValueError(f'AttitudeFilterConfig.max_gyro_bias_rad_s='
                             f'{self.max_gyro_bias_rad_s!r}: must be > 0 rad/s')
        if not (self.max_period_s <= self.max_gap_s
                <= MAX_SUBSTEPS * self.max_period_s):
            raise ValueError(f'AttitudeFilterConfig.max_gap_s={self.max_gap_s!r}: must be in '
                             f'[max_period_s, {MAX_SUBSTEPS} * max_period_s] = '
                             f'[{self.max_period_s:g}, {MAX_SUBSTEPS * self.max_period_s:g}] s')
        bias = np.asarray(self.initial_gyro_bias_flu_rad_s, dtype=float)
        if bias.shape != (3,) or not np.all(np.isfinite(bias)):
            raise ValueError(f'AttitudeFilterConfig.initial_gyro_bias_flu_rad_s={bias!r}: '
                             'must be 3 finite values [rad/s]')
        object.__setattr__(self, 'initial_gyro_bias_flu_rad_s', tuple(bias.tolist()))


class ComplementaryAttitudeFilter:
    """Mahony's passive complementary filter with gyro-bias estimate (module docstring)."""

    def __init__(self, config: AttitudeFilterConfig,
                 rotation_wr: Optional[np.ndarray] = None) -> None:
        self.config = config
        self._rotation = _IDENTITY
        if rotation_wr is not None:
            self.reset(rotation_wr)
        self._bias = tuple(config.initial_gyro_bias_flu_rad_s)
        self._t_s: Optional[float] = None
        self._gyro = (0.0, 0.0, 0.0)
        self.last_correction_rad = math.nan
        #: Gaps longer than ``max_gap_s`` (restarts from the measurement, module docstring).
        self.gaps = 0

    @property
    def rotation_wr(self) -> np.ndarray:
        """``Rhat_R`` (FLU body -> ENU world) at :attr:`t_s`."""
        return np.array(self._rotation).reshape(3, 3)

    @property
    def rotation_row_major(self) -> tuple:
        """``Rhat_R`` at :attr:`t_s` as a row-major 9-tuple."""
        return self._rotation

    @property
    def gyro_bias_flu_rad_s(self) -> np.ndarray:
        """``bhat`` [rad/s] (FLU)."""
        return np.array(self._bias)

    @property
    def omega_flu_rad_s(self) -> np.ndarray:
        """Bias-corrected body rate of the last sample [rad/s] (FLU)."""
        return np.array(self.omega_tuple)

    @property
    def omega_tuple(self) -> tuple:
        """:attr:`omega_flu_rad_s` as floats."""
        (g0, g1, g2), (b0, b1, b2) = self._gyro, self._bias
        return (g0 - b0, g1 - b1, g2 - b2)

    @property
    def t_s(self) -> Optional[float]:
        """Time of the last sample [s] (``None`` before the first)."""
        return self._t_s

    def finite(self) -> bool:
        """Whether the attitude, the bias and the last gyro sample are finite numbers."""
        return _finite(self._rotation) and _finite(self._bias) and _finite(self._gyro)

    def reset(self, rotation_wr) -> None:
        """Set the attitude estimate (the bias estimate is kept); ``ValueError`` if not finite."""
        matrix = np.asarray(rotation_wr, dtype=float).reshape(3, 3)
        if not np.all(np.isfinite(matrix)):
            raise ValueError(f'rotation_wr={matrix.tolist()}: must be finite')
        self._rotation = tuple(orthonormalize(matrix).reshape(-1).tolist())

    def update(self, t_s: float, gyro_flu,
               measured_rotation_wr=None) -> bool:
        """Advance to ``t_s`` with the gyro sample and, if given, correct towards ``R_y``.

        The rate over the interval since the previous sample is the mean of the two samples
        (trapezoidal rule: second order in ``dt``, where holding either sample is first).
        ``measured_rotation_wr``: a 3x3 array or a row-major 9-sequence. Returns ``False``
        (and changes nothing) for a sample not later than the previous one, or one whose
        result would not be finite (an absurd rate).
        """
        gyro = tuple(np.asarray(gyro_flu, dtype=float).reshape(3).tolist())
        t_s = float(t_s)
        measured = None
        if measured_rotation_wr is not None:
            measured = tuple(np.asarray(measured_rotation_wr, dtype=float).reshape(-1).tolist())
        if not (_finite(gyro) and math.isfinite(t_s)):
            return False
        if self._t_s is None:
            self._t_s, self._gyro = t_s, gyro
            return True
        dt = t_s - self._t_s
        if not dt > 0.0:
            return False
        config = self.config
        if dt > config.max_gap_s:
            if measured is not None:
                self.reset(np.array(measured).reshape(3, 3))
            self.gaps += 1
            self.last_correction_rad = math.nan
            self._t_s, self._gyro = t_s, gyro
            return True
        (g0, g1, g2), (p0, p1, p2) = gyro, self._gyro
        r0, r1, r2 = 0.5 * (g0 + p0), 0.5 * (g1 + p1), 0.5 * (g2 + p2)
        c0 = c1 = c2 = 0.0
        rotation, (b0, b1, b2) = self._rotation, self._bias
        last_correction = self.last_correction_rad
        if measured is not None:
            # The measurement belongs to t_s: compare it with the attitude propagated to t_s,
            # not with the previous sample's (that one-sample lag cost ~1e-3 rad while
            # rotating).
            predicted = matmul9(rotation, exp9(dt * (r0 - b0), dt * (r1 - b1), dt * (r2 - b2)))
            error = transpose_matmul9(predicted, measured)
            c0, c1, c2 = (0.5 * (error[7] - error[5]), 0.5 * (error[2] - error[6]),
                          0.5 * (error[3] - error[1]))
            last_correction = math.acos(max(-1.0, min(1.0, 0.5 * (
                error[0] + error[4] + error[8] - 1.0))))
        # A gap longer than the configured period is integrated in sub-steps so the
        # correction's discretisation stays in its validated range.
        steps = max(1, math.ceil(dt / config.max_period_s))
        h = dt / steps
        kp, ki, bound = config.kp_1_s, config.ki_1_s2, config.max_gyro_bias_rad_s
        for _ in range(steps):
            rotation = matmul9(rotation, exp9(h * (r0 - b0 + kp * c0), h * (r1 - b1 + kp * c1),
                                              h * (r2 - b2 + kp * c2)))
            b0 = min(bound, max(-bound, b0 - h * ki * c0))
            b1 = min(bound, max(-bound, b1 - h * ki * c1))
            b2 = min(bound, max(-bound, b2 - h * ki * c2))
        bias = (b0, b1, b2)
        # One Newton step of the polar decomposition removes the rounding drift cheaply.
        m0, m1, m2, m3, m4, m5, m6, m7, m8 = transpose_matmul9(rotation, rotation)
        rotation = matmul9(rotation, (1.5 - 0.5 * m0, -0.5 * m1, -0.5 * m2,
                                      -0.5 * m3, 1.5 - 0.5 * m4, -0.5 * m5,
                                      -0.5 * m6, -0.5 * m7, 1.5 - 0.5 * m8))
        if not (_finite(rotation) and _finite(bias)):
            return False
        self._rotation, self._bias = rotation, bias
        self.last_correction_rad = last_correction
        self._t_s, self._gyro = t_s, gyro
        return True

    def predict_row_major(self, t_s: float) -> tuple:
        """:meth:`predict` as a row-major 9-tuple."""
        if self._t_s is None or not t_s > self._t_s:
            return self._rotation
        dt = t_s - self._t_s
        return matmul9(self._rotation, exp9(*(dt * w for w in self.omega_tuple)))

    def predict(self, t_s: float) -> np.ndarray:
        """``Rhat_R`` propagated with the last bias-corrected rate to ``t_s`` (no update)."""
        return np.array(self.predict_row_major(t_s)).reshape(3, 3)
