"""The moving platform's motion ``X_C`` as seen by the model, (4.13)-(4.14).

``x_C^0 = (p_C, R_C)`` and ``x_C^i = (v_C^(i-1), omega_C^(i-1))`` where ``v_C = R_C^T dp_C/dt``
is the platform velocity expressed in ``F_C`` and ``omega_C`` its angular velocity in ``F_C``.
Note that ``v_C'`` is the time derivative of that ``F_C`` vector, not the platform's
acceleration in ``F_C`` (which is ``v_C' + omega_C x v_C``).

The DFL controllers need derivatives up to the third (``X_C^4``); a source that knows fewer
leaves the rest at zero (Sect. 4.7.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tethered_uav_ros.core.frames import hat, is_rotation

#: Layout of :meth:`PlatformState.as_vector` (also the symbolic model's platform input).
PLATFORM_VECTOR_LAYOUT = (
    ('position_w', 3), ('rotation_wc', 9), ('velocity_c', 3), ('angular_velocity_c', 3),
    ('velocity_c_dot', 3), ('angular_velocity_c_dot', 3),
    ('velocity_c_ddot', 3), ('angular_velocity_c_ddot', 3),
    ('velocity_c_dddot', 3), ('angular_velocity_c_dddot', 3),
)
PLATFORM_VECTOR_SIZE = sum(size for _, size in PLATFORM_VECTOR_LAYOUT)


def _vec3(value) -> np.ndarray:
    return np.zeros(3) if value is None else np.asarray(value, dtype=float).reshape(3)


@dataclass(frozen=True, eq=False)
class PlatformState:
    """Platform pose and motion at one instant.

    Attributes:
        position_w: ``p_C`` in ``F_W`` (ENU) [m].
        rotation_wc: ``R_C`` (``F_C`` -> ``F_W``).
        velocity_c: ``v_C = R_C^T p_C'`` [m/s], in ``F_C``.
        angular_velocity_c: ``omega_C`` [rad/s], in ``F_C``.
        velocity_c_dot, velocity_c_ddot, velocity_c_dddot: time derivatives of ``v_C``.
        angular_velocity_c_dot, ..._ddot, ..._dddot: time derivatives of ``omega_C``.
    """

    position_w: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation_wc: np.ndarray = field(default_factory=lambda: np.eye(3))
    velocity_c: np.ndarray = None
    angular_velocity_c: np.ndarray = None
    velocity_c_dot: np.ndarray = None
    angular_velocity_c_dot: np.ndarray = None
    velocity_c_ddot: np.ndarray = None
    angular_velocity_c_ddot: np.ndarray = None
    velocity_c_dddot: np.ndarray = None
    angular_velocity_c_dddot: np.ndarray = None

    def __post_init__(self) -> None:
        values = {}
        for name, _ in PLATFORM_VECTOR_LAYOUT:
            value = getattr(self, name)
            values[name] = (np.asarray(value, dtype=float).reshape(3, 3)
                            if name == 'rotation_wc' else _vec3(value))
            object.__setattr__(self, name, values[name])
        # One finiteness check over everything (the state is built at every control step);
        # the field is only searched for when it fails.
        if not np.isfinite(sum(float(v.sum()) for v in values.values())):
            for name, value in values.items():
                if not np.all(np.isfinite(value)):
                    raise ValueError(f'PlatformState.{name}={value.tolist()}: must be finite')
        if not is_rotation(values['rotation_wc']):
            raise ValueError(f"PlatformState.rotation_wc={values['rotation_wc'].tolist()}: must "
                             'be a rotation matrix (R^T R = I, det R = 1)')

    @classmethod
    def static(cls, position_w=None, rotation_wc=None) -> 'PlatformState':
        """A platform at rest."""
        return cls(position_w=_vec3(position_w),
                   rotation_wc=np.eye(3) if rotation_wc is None else rotation_wc)

    @classmethod
    def from_vector(cls, vector: np.ndarray) -> 'PlatformState':
        """Inverse of :meth:`as_vector`."""
        vector = np.asarray(vector, dtype=float)
        values, offset = {}, 0
        for name, size in PLATFORM_VECTOR_LAYOUT:
            chunk = vector[offset:offset + size]
            values[name] = chunk.reshape(3, 3, order='F') if size == 9 else chunk
            offset += size
        return cls(**values)

    @classmethod
    def from_trusted_vector(cls, vector: np.ndarray) -> 'PlatformState':
        """:meth:`from_vector` for internal sources whose ``R_C`` is a rotation by construction.

        For the platform motions' compiled functions, evaluated at every simulator step:
        checks finiteness only (one sum over ``vector``) and skips the conversions and the
        rotation check of ``__post_init__`` (most of the construction's cost). The fields are
        views of ``vector``, as with :meth:`from_vector`. Code that builds a state from
        outside data uses the validating constructors.
        """
        vector = np.asarray(vector, dtype=float)
        if vector.shape != (PLATFORM_VECTOR_SIZE,) or not math.isfinite(float(vector.sum())):
            # The validating path names the offending field.
            return cls.from_vector(vector)
        state = object.__new__(cls)
        offset = 0
        for name, size in PLATFORM_VECTOR_LAYOUT:
            chunk = vector[offset:offset + size]
            object.__setattr__(state, name, chunk.reshape(3, 3, order='F') if size == 9
                               else chunk)
            offset += size
        return state

    def as_vector(self) -> np.ndarray:
        """Flat vector in :data:`PLATFORM_VECTOR_LAYOUT` order (``R_C`` column-major)."""
        parts = [getattr(self, name).reshape(-1, order='F') for name, _ in
                 PLATFORM_VECTOR_LAYOUT]
        return np.concatenate(parts)

    @property
    def velocity_w(self) -> np.ndarray:
        """``p_C'`` in ``F_W`` [m/s]."""
        return self.rotation_wc @ self.velocity_c

    @property
    def acceleration_w(self) -> np.ndarray:
        """``p_C''`` in ``F_W`` [m/s^2]: ``R_C (Omega_C v_C + v_C')``."""
        return self.rotation_wc @ (hat(self.angular_velocity_c) @ self.velocity_c
                                   + self.velocity_c_dot)
