"""Disturbance and thrust-scale estimation: the extended high-gain observer of the robust DFL.

The model (4.84) extended by one state per channel (the extended HGO of Freidovich and
Khalil, 2008): with ``z_i = (y_i, y_i', rho_i)`` for ``y = (l, phi, delta)``::

    z_i' = A z_i + B sigma_i(z, u, R_R, X_C) + e_3 0,   w_i = C z_i        (4.84) + rho_i' = 0
    zhat_i' = A zhat_i + B sigma_i(zhat, u, R_R, X_C)
              + H (w_i - C zhat_i),   H = [alpha_1/eps, alpha_2/eps^2, alpha_3/eps^3]^T  (4.85)

where ``A`` is the 3x3 shift (``y'' = sigma + rho``), ``sigma`` the NOMINAL model's ``q''``
(4.11) at the estimate with the applied thrust and winch force, and ``rho`` the lumped
residual: whatever makes the measured channels accelerate differently from the model
(external forces, a thrust or mass error, a winch-inertia error, unmodelled drag). The
chains are :class:`~tethered_uav_ros.estimation.hgo.ChainHighGainObserver` of order 3
(exact discretisation, saturation against peaking), so the error eigenvalues are the roots
of ``s^3 + alpha_1 s^2 + alpha_2 s + alpha_3`` divided by ``eps``.

From the residual to a force. ``q''`` depends on a force ``F`` on the vehicle through
``a`` of (4.9) (``core/symbolic.py``): ``l'' = d.a / (m + Jbar_W)``, ``phi'' = u_phi.a /
(m l cos delta)``, ``delta'' = u_delta.a / (m l)`` with ``(d, u_phi, u_delta)`` orthonormal,
so the force that explains ``rho`` is, in closed form::

    F_rho = R_C [ (m + Jbar_W) rho_l d + m l cos(delta) rho_phi u_phi + m l rho_delta u_delta ]

(fixed length: no ``d`` term, ``rho_l = 0``). The model's link force with that force is
``f_L = f_L0 + Jbar_W rho_l`` (``f_L = d.a - m l''``).

Force and thrust scale. A thrust-scale error ``k_T`` (produced / modelled thrust) acts as
the force ``(k_T - 1) f_R z_R``, so ``F_rho = F_ext + (k_T - 1) f_R R_R e3``: linear in
``theta = (F_ext, k_T - 1)`` with the regressor ``[I_3, f_R R_R e3]``. A Kalman filter with
random-walk parameters (``force_walk``, ``thrust_scale_walk``) separates them; the prior on
``k_T - 1`` (``thrust_scale_prior``) decides the split while the regressor does not vary.

What cannot be separated (IMU and encoders see one acceleration per axis):

- a force along the thrust axis from a thrust-scale error, while ``f_R R_R e3`` is constant
  (hover): the split then follows the prior; thrust and attitude changes separate them;
- a mass error from forces: ``dm`` acts as ``-dm (p_R'' + g e3) = -(dm/m) (f_R z_R - f_L d)``,
  a thrust-scale error ``-dm/m`` plus a force ``(dm/m) f_L d`` along the link; at hover it
  is a vertical force ``-dm g``;
- a force along the link from a winch-force error (a winch-inertia error ``dJbar l''``,
  friction): both change ``l''`` and the accelerometer's link force alike, so the link-force
  estimate carries the winch-side error; with a fixed length the force along the link is not
  observable at all (it is the link's reaction).

The controller's integral action removes what the feed-forward leaves.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

import casadi as ca

from tethered_uav_ros.core.codegen import CodegenSettings, Kernel, VectorLayout
from tethered_uav_ros.core.model import MIN_COS_AZIMUTH, MIN_LINK_LENGTH_M
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PLATFORM_VECTOR_SIZE, PlatformState
from tethered_uav_ros.core.specs import check_fields, param, require, vector
from tethered_uav_ros.core.symbolic import (MODEL_CONSTANT_SIZE, model_constant_vector,
                                            pack_platform_vector, unpack_platform)
from tethered_uav_ros.estimation.hgo import (FORGET_AFTER_EPS, OBSERVER_MODEL_INPUTS,
                                             OBSERVER_MODEL_OUTPUTS, ChainHighGainObserver,
                                             check_hurwitz, observer_model_function)

#: Largest sample period relative to ``eps`` (as for the general observer's HGO).
MAX_PERIOD_OVER_EPS = 1.0
_STATE_INPUTS = OBSERVER_MODEL_INPUTS.slices()['winch'].stop
#: Time stamps closer than this [s] are the same instant (as the chains').
_TIME_TOLERANCE_S = 1e-9

#: Inputs of the generated step (:func:`disturbance_step_function`): the chains' states,
#: forcings and last measurements (channel-major), the new measurements, the period and its
#: discretisation (``ChainHighGainObserver.discretisation``), the chains' bounds, the inputs,
#: attitude and platform held over the interval and those given now, the model constants,
#: ``(m, Jbar_W, fixed length)``, the split's state and ``(dt, force walk^2, k_T walk^2,
#: noise^2, force bound, k_T bound)``.
DISTURBANCE_STEP_INPUTS = VectorLayout((
    ('z', 9), ('forcing', 9), ('previous', 3), ('measurement', 3), ('dt', 1),
    ('coefficients', 24), ('lower', 9), ('upper', 9), ('held_rotation', 9),
    ('held_thrust', 1), ('held_winch', 1), ('held_platform', PLATFORM_VECTOR_SIZE),
    ('rotation', 9), ('thrust', 1), ('winch', 1), ('platform', PLATFORM_VECTOR_SIZE),
    ('model', MODEL_CONSTANT_SIZE), ('physical', 3), ('theta', 4), ('covariance', 16),
    ('split', 6)))
DISTURBANCE_STEP_OUTPUTS = VectorLayout((
    ('z', 9), ('forcing', 9), ('theta', 4), ('covariance', 16), ('residual_force', 3),
    ('finite', 1)))


def _hurwitz(value) -> bool:
    try:
        check_hurwitz('alphas', value)
    except ValueError:
        return False
    return len(tuple(value)) == 3


@dataclass(frozen=True)
class DisturbanceObserverConfig:
    """Settings of :class:`DisturbanceObserver` (module docstring)."""

    eps_s: float = param(0.02, description='eps of the extended HGO: the residual estimate '
                         'settles in about 10 eps', unit='s', above=0.0, max=1.0,
                         tunable=True)
    alphas: tuple = param((3.0, 3.0, 1.0), description='(alpha_1, alpha_2, alpha_3) of '
                          's^3 + alpha_1 s^2 + alpha_2 s + alpha_3 (Hurwitz; (3, 3, 1): a '
                          'triple root at -1/eps)', unit='1',
                          rules=(vector(3, above=0.0),))
    max_sample_period_s: float = param(0.02, description='largest measurement period the '
                                       'gains are used with (<= eps)', unit='s', above=0.0)
    max_force_n: float = param(20.0, description='saturation of the estimated force on the '
                               'vehicle, per world axis (against peaking)', unit='N',
                               above=0.0, max=1000.0)
    max_link_rate_m_s: float = param(5.0, description="saturation of the l' estimate",
                                     unit='m/s', above=0.0)
    max_angle_rate_rad_s: float = param(5.0, description="saturation of the phi', delta' "
                                        'estimates', unit='rad/s', above=0.0)
    estimate_thrust_scale: bool = param(True, description='separate a thrust-scale error '
                                        'from the force (Kalman filter); false: the whole '
                                        'residual is an external force', unit='switch')
    thrust_scale_prior: float = param(0.05, description='prior standard deviation of the '
                                      'thrust-scale error k_T - 1', unit='1', above=0.0,
                                      max=1.0)
    thrust_scale_walk: float = param(0.02, description='random walk of k_T', unit='1/sqrt(s)',
                                     min=0.0, max=10.0, tunable=True)
    force_walk: float = param(2.0, description='random walk of the external force',
                              unit='N/sqrt(s)', above=0.0, max=1000.0, tunable=True)
    force_noise_n: float = param(3.0, description='standard deviation of the residual force '
                                 'per sample, as the Kalman filter sees it', unit='N',
                                 above=0.0, max=100.0, tunable=True)
    max_thrust_scale_error: float = param(0.3, description='bound of |k_T - 1|', unit='1',
                                          above=0.0, below=0.5)

    def __post_init__(self) -> None:
        check_fields(self)
        require(_hurwitz(self.alphas), 'alphas', self.alphas,
                'must be 3 values > 0 with s^3 + a1 s^2 + a2 s + a3 Hurwitz (a1 a2 > a3)')
        object.__setattr__(self, 'alphas', tuple(float(a) for a in self.alphas))
        require(self.max_sample_period_s <= MAX_PERIOD_OVER_EPS * self.eps_s,
                'max_sample_period_s', self.max_sample_period_s,
                f'must be <= {MAX_PERIOD_OVER_EPS} * eps_s = {self.eps_s}')


@dataclass(frozen=True)
class DisturbanceEstimate:
    """What :class:`DisturbanceObserver` estimates at ``t_s``.

    Attributes:
        t_s: time [s].
        external_force_w_n: the external force on the vehicle [N] in ``F_W``.
        thrust_scale: produced / modelled thrust (1 without the separation).
        residual_force_w_n: the force explaining the whole residual, ``F_rho`` [N].
        residual: ``rho`` [m/s^2, rad/s^2, rad/s^2] of ``(l, phi, delta)``.
        link_force_correction_n: ``Jbar_W rho_l`` [N], to add to the model's ``f_L``.
        converged: every measured channel has run for ``10 eps``.
    """

    t_s: float
    external_force_w_n: np.ndarray
    thrust_scale: float
    residual_force_w_n: np.ndarray
    residual: np.ndarray
    link_force_correction_n: float
    converged: bool


def residual_force_w(q: Sequence[float], residual: Sequence[float], params: SystemParams,
                     rotation_wc: np.ndarray) -> np.ndarray:
    """``F_rho`` [N] in ``F_W`` (module docstring) at ``q = (l, phi, delta)``."""
    length, phi, delta = (float(v) for v in q)
    mass = params.vehicle.mass_kg
    cos_phi, sin_phi = math.cos(phi), math.sin(phi)
    cos_delta, sin_delta = math.cos(delta), math.sin(delta)
    d = np.array([cos_delta * cos_phi, -sin_delta, cos_delta * sin_phi])
    u_phi = np.array([-sin_phi, 0.0, cos_phi])
    u_delta = np.array([-sin_delta * cos_phi, -cos_delta, -sin_delta * sin_phi])
    force_c = (mass * length * cos_delta * residual[1] * u_phi
               + mass * length * residual[2] * u_delta)
    if params.actuator.mode != 'fixed':
        force_c = force_c + (mass + params.actuator.jbar_kg) * residual[0] * d
    return np.asarray(rotation_wc, dtype=float) @ force_c


def _wrap(angle):
    """The chains' angle wrap to ``(-pi, pi]`` in CasADi (floor modulo)."""
    remainder = ca.fmod(angle + math.pi, 2.0 * math.pi)
    wrapped = ca.if_else(remainder < 0.0, remainder + 2.0 * math.pi, remainder) - math.pi
    return ca.if_else(wrapped == -math.pi, math.pi, wrapped)


def _finite(vector):
    return ca.mmin(ca.fabs(vector) <= np.finfo(float).max)


def _clip(value, low, high):
    return ca.fmin(ca.fmax(value, low), high)


@functools.lru_cache(maxsize=None)
def disturbance_step_function(mode: str, split: bool) -> ca.Function:
    """One :meth:`DisturbanceObserver.update` of channels at a common time, generated.

    The same operations as the step-by-step path (the chains' corrected step (4.85) of
    order 3 with the trapezoidal ``sigma``, the saturation, the residual force and the
    Kalman split), for a link-actuator ``mode``; ``split``: the force / thrust-scale
    separation (else the whole residual is the force). Layouts
    :data:`DISTURBANCE_STEP_INPUTS` / :data:`DISTURBANCE_STEP_OUTPUTS`; ``finite`` is 0 when a
    chain's result is not finite (the caller then takes the step-by-step path, which
    restarts that channel).
    """
    x = ca.SX.sym('x', DISTURBANCE_STEP_INPUTS.size)
    part = DISTURBANCE_STEP_INPUTS.split(x)
    fixed = mode == 'fixed'
    channels = (1, 2) if fixed else (0, 1, 2)
    model = observer_model_function(mode)
    dt = part['dt']
    mass, jbar, fixed_length = (part['physical'][i] for i in range(3))
    z = [[part['z'][3 * ch + i] for i in range(3)] for ch in range(3)]
    last = [[part['forcing'][3 * ch + i] for i in range(3)] for ch in range(3)]
    lower = [[part['lower'][3 * ch + i] for i in range(3)] for ch in range(3)]
    upper = [[part['upper'][3 * ch + i] for i in range(3)] for ch in range(3)]

    def saturate(ch, values):
        values = [_clip(v, lower[ch][i], upper[ch][i]) for i, v in enumerate(values)]
        if ch == 1:
            values[0] = _wrap(values[0])
        return values

    powers = [1.0, dt, dt * dt / 2.0, dt * dt * dt / 6.0]

    def predicted(ch):
        return saturate(ch, [sum(powers[k] * z[ch][i + k] + powers[k + 1] * last[ch][i + k]
                                 for k in range(3 - i)) for i in range(3)])

    def sigma(states, rotation, thrust, winch, platform):
        if fixed:
            states = [[fixed_length, 0.0, 0.0]] + states[1:]
        q = ca.vertcat(*(s[0] for s in states))
        q_dot = ca.vertcat(*(s[1] for s in states))
        inputs = ca.vertcat(q, q_dot, rotation, ca.DM.zeros(4), thrust, winch, platform,
                            part['model'])
        q_ddot = model(inputs)[:3]
        regular = ca.logic_and(ca.fabs(q[0]) >= MIN_LINK_LENGTH_M,
                               ca.fabs(ca.cos(q[2])) >= MIN_COS_AZIMUTH)
        return ca.if_else(ca.logic_and(regular, _finite(q_ddot)), q_ddot, ca.DM.zeros(3))

    start = sigma(z, part['held_rotation'], part['held_thrust'], part['held_winch'],
                  part['held_platform'])
    end = sigma([predicted(ch) for ch in range(3)], part['rotation'], part['thrust'],
                part['winch'], part['platform'])
    forcing_sigma = 0.5 * (start + end)
    c = part['coefficients']
    new_z, new_forcing, checks = [list(row) for row in z], [list(row) for row in last], []
    for ch in channels:
        forcing = [0.0, forcing_sigma[ch], 0.0]
        measurement = part['measurement'][ch]
        previous = part['previous'][ch]
        innovation = measurement - predicted(ch)[0]
        y1, y0 = measurement, previous
        if ch == 1:
            innovation = _wrap(innovation)
            y1 = z[ch][0] + _wrap(measurement - z[ch][0])
            y0 = y1 - _wrap(measurement - previous)
        slope = y1 - y0
        values = [sum(c[i * 3 + j] * z[ch][j] + c[9 + i * 3 + j] * forcing[j] for j in range(3))
                  + c[18 + i] * y0 + c[21 + i] * slope for i in range(3)]
        new_z[ch] = saturate(ch, values)
        new_forcing[ch] = forcing
        checks += [*new_z[ch], innovation]
    # The residual force in F_W (residual_force_w) at the corrected estimate.
    rotation_wc = unpack_platform(part['platform'])['rotation_wc']
    length = fixed_length if fixed else new_z[0][0]
    phi, delta = new_z[1][0], new_z[2][0]
    cos_phi, sin_phi, cos_delta, sin_delta = ca.cos(phi), ca.sin(phi), ca.cos(delta), \
        ca.sin(delta)
    u_phi = ca.vertcat(-sin_phi, 0.0, cos_phi)
    u_delta = ca.vertcat(-sin_delta * cos_phi, -cos_delta, -sin_delta * sin_phi)
    force_c = (mass * length * cos_delta * new_z[1][2] * u_phi
               + mass * length * new_z[2][2] * u_delta)
    if not fixed:
        d = ca.vertcat(cos_delta * cos_phi, -sin_delta, cos_delta * sin_phi)
        force_c = force_c + (mass + jbar) * new_z[0][2] * d
    dt_split, force_walk, scale_walk, noise, bound, scale_bound = (part['split'][i]
                                                                   for i in range(6))
    force = _clip(rotation_wc @ force_c, -bound, bound)
    theta_old = part['theta']
    covariance_old = ca.reshape(part['covariance'], 4, 4)
    if split:
        covariance = covariance_old + ca.diag(ca.vertcat(force_walk, force_walk, force_walk,
                                                         scale_walk) * dt_split)
        rotation_wr = ca.reshape(part['rotation'], 3, 3).T
        regressor = ca.horzcat(ca.DM.eye(3), part['thrust'] * rotation_wr[:, 2])
        innovation = force - regressor @ theta_old
        gain = covariance @ regressor.T @ ca.inv(
            regressor @ covariance @ regressor.T + noise * ca.DM.eye(3))
        theta = theta_old + gain @ innovation
        theta = ca.vertcat(_clip(theta[:3], -bound, bound),
                           _clip(theta[3], -scale_bound, scale_bound))
        updated = (ca.DM.eye(4) - gain @ regressor) @ covariance
        updated = 0.5 * (updated + updated.T)
        good = _finite(theta)
        theta = ca.if_else(good, theta, theta_old)
        covariance = ca.if_else(good, ca.reshape(updated, 16, 1), part['covariance'])
    else:
        theta = ca.vertcat(force, 0.0)
        covariance = part['covariance']
    y = ca.vertcat(*(v for row in new_z for v in row), *(v for row in new_forcing for v in row),
                   theta, covariance, force, _finite(ca.vertcat(*checks)))
    return ca.Function(f'disturbance_step_{mode}{"_split" if split else ""}', [x],
                       [ca.densify(ca.cse(y))], ['x'], ['y'])


def prebuild_kernels(settings: CodegenSettings | None = None) -> list:
    """The generated steps of every link-actuator mode (with and without the split)."""
    return [Kernel(disturbance_step_function(mode, split), settings)
            for mode, split in (('active', True), ('active', False), ('passive', True),
                                ('passive', False), ('fixed', False))]


class DisturbanceObserver:
    """The extended HGO and the force / thrust-scale separation of the module docstring.

    Two ways to feed it:

    - :meth:`update` with all measured channels at once (a controller running it on the
      state it is given, at its own rate): the model ``sigma`` over the interval is
      evaluated at the estimate at its start with the inputs, attitude and platform given
      by the previous call (held over the interval, as the chains assume);
    - :meth:`step_channel` per encoder sample with a ``sigma`` the caller computed (the
      general observer, whose estimate and model it shares), then :meth:`separate`.

    Fixed-length links have no ``l`` channel (index 0 is ignored).
    """

    def __init__(self, params: SystemParams, config: DisturbanceObserverConfig, *,
                 codegen: CodegenSettings | None = None, generated: bool = True) -> None:
        self.params, self.config = params, config
        cfg = config
        self._fixed = params.actuator.mode == 'fixed'
        mass, length_min = params.vehicle.mass_kg, params.link.length_min_m
        inf = math.inf
        # The residual's bound from the force bound: the largest acceleration it can cause.
        accel_bound = cfg.max_force_n / mass
        angle_bound = cfg.max_force_n / (mass * max(length_min, MIN_LINK_LENGTH_M)
                                         * MIN_COS_AZIMUTH)
        lower = np.array([[length_min, -cfg.max_link_rate_m_s, -accel_bound],
                          [-inf, -cfg.max_angle_rate_rad_s, -angle_bound],
                          [-0.5 * math.pi + 0.05, -cfg.max_angle_rate_rad_s, -angle_bound]])
        upper = np.array([[params.link.length_max_m, cfg.max_link_rate_m_s, accel_bound],
                          [inf, cfg.max_angle_rate_rad_s, angle_bound],
                          [0.5 * math.pi - 0.05, cfg.max_angle_rate_rad_s, angle_bound]])
        self.chains = ChainHighGainObserver(3, 3, cfg.alphas, cfg.eps_s, (False, True, False),
                                            lower, upper)
        self._channels = (1, 2) if self._fixed else (0, 1, 2)
        self._kernel = Kernel(observer_model_function(params.actuator.mode), codegen)
        self._x = OBSERVER_MODEL_INPUTS.split(self._kernel.input)
        self._x['model'][:] = model_constant_vector(params)
        self._out = OBSERVER_MODEL_OUTPUTS.slices()
        self._held: Optional[tuple] = None
        self._t_start = [math.nan] * 3
        self._theta = np.zeros(4)
        self._covariance = np.diag([100.0, 100.0, 100.0, cfg.thrust_scale_prior ** 2])
        self._t_separation: Optional[float] = None
        self._residual_force = np.zeros(3)
        self._rotation_wc = np.eye(3)
        self._step_kernel = None
        if generated:
            split = cfg.estimate_thrust_scale and not self._fixed
            self._step_kernel = Kernel(disturbance_step_function(params.actuator.mode, split),
                                       codegen)
            self._step_x = DISTURBANCE_STEP_INPUTS.split(self._step_kernel.input)
            self._step_out = DISTURBANCE_STEP_OUTPUTS.slices()
            self._step_x['model'][:] = self._x['model']
            self._step_x['lower'][:] = lower.reshape(-1)
            self._step_x['upper'][:] = upper.reshape(-1)
            self._step_x['physical'][:] = (mass, params.actuator.jbar_kg,
                                           params.actuator.fixed_length_m
                                           if self._fixed else 0.0)

    @property
    def backend(self) -> str:
        """Backend of the generated step (else of the model kernel)."""
        return (self._kernel if self._step_kernel is None else self._step_kernel).backend

    def retune(self, config: DisturbanceObserverConfig) -> None:
        """Apply ``config`` from the next step: ``eps_s`` and the Kalman split's numbers.

        The chains' states are kept (the switched-gain change of Sect. 4.9.2); every other
        field shapes the chains' bounds and raises ``ValueError`` when changed.
        """
        live = ('eps_s', 'thrust_scale_walk', 'force_walk', 'force_noise_n')
        for name in self.config.__dataclass_fields__:
            if name not in live and getattr(config, name) != getattr(self.config, name):
                raise ValueError(f'disturbance.{name}={getattr(config, name)!r}: read-only, '
                                 'restart to change it')
        self.chains.set_eps(config.eps_s)
        self.config = config

    def initialize(self, t_s: float, q: Sequence[float], q_dot: Sequence[float]) -> None:
        """Start the chains at ``(q, q')`` with zero residual and the separation's prior."""
        for ch in self._channels:
            self.chains.initialize(ch, t_s, (float(q[ch]), float(q_dot[ch]), 0.0), float(q[ch]))
            self._t_start[ch] = float(t_s)
        self._theta = np.zeros(4)
        self._covariance = np.diag([100.0, 100.0, 100.0, self.config.thrust_scale_prior ** 2])
        self._t_separation = None
        self._held = None

    def step_channel(self, channel: int, t_s: float, measurement: float, sigma: float) -> bool:
        """One corrected step of ``channel`` to ``t_s`` with ``q''_model = sigma`` held.

        A channel without a state starts at the measurement (zero rate and residual).
        Returns whether the channel's state changed.
        """
        chains = self.chains
        if not chains.initialized(channel):
            chains.initialize(channel, t_s, (float(measurement), 0.0, 0.0), float(measurement))
            self._t_start[channel] = float(t_s)
            return True
        innovation = chains.step(channel, t_s, (0.0, float(sigma), 0.0), measurement)
        if innovation is not None and not math.isfinite(innovation):
            chains.initialize(channel, t_s, (float(measurement), 0.0, 0.0), float(measurement))
            self._t_start[channel] = float(t_s)
        return innovation is not None

    def predicted(self, t_s: float) -> list:
        """Each channel's ``[y, y', rho]`` at ``t_s`` (zeros for a channel without state)."""
        chains = self.chains
        return [chains.predict_channel(ch, t_s) if chains.initialized(ch) else [0.0, 0.0, 0.0]
                for ch in range(3)]

    def _sigma(self, t_s: float) -> list:
        """The nominal model's ``q''`` at the estimate at ``t_s`` with the held inputs."""
        rotation_row_major, thrust_n, winch_n = self._held
        z = self.predicted(t_s)
        if self._fixed:
            z[0] = [self.params.actuator.fixed_length_m, 0.0, 0.0]
        if abs(z[0][0]) < MIN_LINK_LENGTH_M or abs(math.cos(z[2][0])) < MIN_COS_AZIMUTH:
            return [0.0, 0.0, 0.0]
        self._kernel.input[:_STATE_INPUTS] = (
            z[0][0], z[1][0], z[2][0], z[0][1], z[1][1], z[2][1], *rotation_row_major,
            0.0, 0.0, 0.0, 0.0, thrust_n, winch_n)
        values = self._kernel().tolist()
        q_ddot = values[self._out['q_ddot']]
        return q_ddot if all(map(math.isfinite, q_ddot)) else [0.0, 0.0, 0.0]

    def update(self, t_s: float, q: Sequence[float], rotation_wr: np.ndarray, thrust_n: float,
               winch_force_n: float, platform: PlatformState) -> None:
        """All channels at ``t_s``; the inputs and attitude given act from now on.

        ``thrust_n`` is the modelled thrust (the controller's compensator), not a measured
        one: a thrust error is what the separation estimates.
        """
        t_s = float(t_s)
        rotation_wr = np.asarray(rotation_wr, dtype=float)
        held = (tuple(rotation_wr.reshape(-1).tolist()), float(thrust_n), float(winch_force_n))
        if self._step_kernel is not None and self._generated_update(t_s, q, held, platform):
            return
        if self._held is not None:
            starts = {self.chains.time(ch) for ch in self._channels
                      if self.chains.initialized(ch)}
            sigma = [0.0, 0.0, 0.0]
            if starts:
                # The model's q'' over the interval by the trapezoidal rule: at its start with
                # the inputs held then, at its end (the prediction) with the inputs given now;
                # the start value alone leaves a residual of q''' dt / 2.
                sigma_start = self._sigma(min(starts))
                pack_platform_vector(platform, self._x['platform'])
                self._held = held
                sigma_end = self._sigma(t_s)
                sigma = [0.5 * (a + b) for a, b in zip(sigma_start, sigma_end)]
            for ch in self._channels:
                self.step_channel(ch, t_s, float(q[ch]), sigma[ch])
        else:
            for ch in self._channels:
                if not self.chains.initialized(ch):
                    self.step_channel(ch, t_s, float(q[ch]), 0.0)
        pack_platform_vector(platform, self._x['platform'])
        self._held = held
        self.separate(t_s, rotation_wr, thrust_n, platform)

    def _generated_update(self, t_s: float, q: Sequence[float], held: tuple,
                          platform: PlatformState) -> bool:
        """:meth:`update` in the generated step, when every channel is at one earlier time.

        Returns False (nothing changed) where the step-by-step path is needed: before the
        first inputs, a channel without a state or at another time, a period outside
        ``(0, FORGET_AFTER_EPS eps]``, or a result that is not finite.
        """
        chains, channels = self.chains, self._channels
        if self._held is None or not all(chains.initialized(ch) for ch in channels):
            return False
        t_prev = chains.time(channels[0])
        dt = t_s - t_prev
        if not (_TIME_TOLERANCE_S < dt <= FORGET_AFTER_EPS * self.config.eps_s) or any(
                chains.time(ch) != t_prev or chains.channel_state(ch)[2] is None
                for ch in channels):
            return False
        x, cfg = self._step_x, self.config
        states = [chains.channel_state(ch) for ch in range(3)]
        x['z'][:] = states[0][0] + states[1][0] + states[2][0]
        x['forcing'][:] = states[0][1] + states[1][1] + states[2][1]
        x['previous'][:] = [0.0 if y is None else y for _, _, y in states]
        x['measurement'][:] = q
        x['dt'][0] = dt
        x['coefficients'][:] = chains.discretisation(dt)
        rotation, thrust, winch = self._held
        x['held_rotation'][:] = rotation
        x['held_thrust'][0], x['held_winch'][0] = thrust, winch
        x['held_platform'][:] = self._x['platform']
        x['rotation'][:] = held[0]
        x['thrust'][0], x['winch'][0] = held[1], held[2]
        pack_platform_vector(platform, x['platform'])
        x['theta'][:] = self._theta
        x['covariance'][:] = self._covariance.reshape(-1)
        t_split = 0.0 if self._t_separation is None else max(0.0, t_s - self._t_separation)
        x['split'][:] = (t_split, cfg.force_walk ** 2, cfg.thrust_scale_walk ** 2,
                         cfg.force_noise_n ** 2, cfg.max_force_n, cfg.max_thrust_scale_error)
        values = self._step_kernel()
        out = self._step_out
        if not values[out['finite']][0]:
            return False
        z, forcing = values[out['z']].tolist(), values[out['forcing']].tolist()
        for ch in channels:
            chains.set_channel_state(ch, t_s, z[3 * ch:3 * ch + 3],
                                     forcing[3 * ch:3 * ch + 3], float(q[ch]))
        self._x['platform'][:] = x['platform']
        self._held = held
        self._rotation_wc = platform.rotation_wc
        self._residual_force = values[out['residual_force']].copy()
        self._theta = values[out['theta']].copy()
        self._covariance = values[out['covariance']].reshape(4, 4).copy()
        if cfg.estimate_thrust_scale and not self._fixed:
            self._t_separation = t_s
        return True

    def separate(self, t_s: float, rotation_wr: np.ndarray, thrust_n: float,
                 platform: PlatformState) -> None:
        """One Kalman step of the force / thrust-scale split at ``t_s`` (module docstring)."""
        cfg = self.config
        z = self.predicted(t_s)
        q = [self.params.actuator.fixed_length_m if self._fixed else z[0][0], z[1][0],
             z[2][0]]
        residual = [0.0 if self._fixed else z[0][2], z[1][2], z[2][2]]
        self._rotation_wc = platform.rotation_wc
        force = residual_force_w(q, residual, self.params, platform.rotation_wc)
        bound = cfg.max_force_n
        self._residual_force = np.clip(force, -bound, bound)
        if not cfg.estimate_thrust_scale or self._fixed:
            self._theta = np.concatenate((self._residual_force, [0.0]))
            return
        dt = 0.0 if self._t_separation is None else max(0.0, t_s - self._t_separation)
        self._t_separation = t_s
        walk = np.array([cfg.force_walk] * 3 + [cfg.thrust_scale_walk]) ** 2
        covariance = self._covariance + np.diag(walk * dt)
        regressor = np.hstack((np.eye(3), (float(thrust_n) * np.asarray(rotation_wr)[:, 2])
                               .reshape(3, 1)))
        innovation = self._residual_force - regressor @ self._theta
        gain = covariance @ regressor.T @ np.linalg.inv(
            regressor @ covariance @ regressor.T + cfg.force_noise_n ** 2 * np.eye(3))
        theta = self._theta + gain @ innovation
        theta[3] = min(max(theta[3], -cfg.max_thrust_scale_error), cfg.max_thrust_scale_error)
        theta[:3] = np.clip(theta[:3], -bound, bound)
        if np.all(np.isfinite(theta)):
            self._theta = theta
            covariance = (np.eye(4) - gain @ regressor) @ covariance
            self._covariance = 0.5 * (covariance + covariance.T)

    def feedforward(self) -> tuple[np.ndarray, float]:
        """``(external_force_w_n, thrust_scale)`` of the last separation (as :meth:`estimate`)."""
        return self._theta[:3], 1.0 + float(self._theta[3])

    def residual(self, t_s: float) -> list:
        """``rho`` of ``(l, phi, delta)`` predicted to ``t_s`` (zeros without a state)."""
        z = self.predicted(t_s)
        return [0.0 if self._fixed else z[0][2], z[1][2], z[2][2]]

    def estimate(self, t_s: float) -> DisturbanceEstimate:
        """The estimate at ``t_s`` (the separation's last step, the chains predicted)."""
        residual = self.residual(t_s)
        settled = all(self.chains.initialized(ch)
                      and t_s - self._t_start[ch] >= 10.0 * self.config.eps_s
                      for ch in self._channels)
        return DisturbanceEstimate(
            t_s=float(t_s), external_force_w_n=self._theta[:3].copy(),
            thrust_scale=1.0 + float(self._theta[3]),
            residual_force_w_n=self._residual_force.copy(), residual=np.array(residual),
            link_force_correction_n=0.0 if self._fixed else
            self.params.actuator.jbar_kg * residual[0],
            converged=settled)


class AngularResidualObserver:
    """Extended HGO on the rotational dynamics (4.3): the residual of ``omega_R'`` per axis.

    (4.84)-(4.85) estimate the translational chains from the encoders; the same construction
    on the gyro, per FLU axis ``i`` with ``x_i = (omega_i, rho_w,i)``::

        omega_i' = a_i + rho_w,i,   rho_w,i' = 0,   w_i = omega_i                (4.3) extended
        a = J^-1 (tau_R - omega_R x J omega_R)   (torque model)
        a = K_w (omega_cmd - omega_R)            (rate model)

    with ``a`` the NOMINAL model's angular acceleration for the rotational input applied over
    the period (held, as the controller holds it) and ``rho_w`` the lumped residual: an
    inertia error (``J`` off by ``dJ`` makes ``rho_w = (J_true^-1 J - I) a`` plus a gyroscopic
    part: a gain error on the angular acceleration), a torque disturbance (``J_true^-1
    tau_d``: a centre of mass off the thrust axis, rotor mismatch), a rate loop that is not
    the first-order model. Discrete predictor-corrector per control step ``T``::

        omega^- = omega^ + (a + rho^) T,   e = omega_meas - omega^-
        omega^ = omega^- + k_1 e,   rho^ = rho^ + k_2 e,
        k_1 = 1 - p^2,   k_2 = (1 - p)^2 / T,   p = exp(-T / eps)

    which places both eigenvalues of the error dynamics at ``p``, the image of the double
    continuous pole ``-1/eps`` of ``s^2 + (2/eps) s + 1/eps^2`` (the HGO gains ``alpha =
    (2, 1)`` of (4.85)) for any period, so a varying ``T`` needs no new discretisation.

    What it cannot separate: the causes above from one another (one residual per axis); only
    their sum is cancelled, which is what the control needs. It lags a residual that varies:
    for ``rho_w`` growing at the rate ``r`` the estimate trails by about ``2 eps r``. Gyro noise
    ``sigma`` per sample reaches ``rho^`` as about ``k_2 sigma``; the bound ``max_residual``
    limits what it can command while the chains settle.
    """

    def __init__(self, eps_s: float, max_residual_rad_s2: float) -> None:
        if not (math.isfinite(eps_s) and eps_s > 0.0):
            raise ValueError(f'AngularResidualObserver.eps_s={eps_s!r}: must be finite and > 0')
        if not (math.isfinite(max_residual_rad_s2) and max_residual_rad_s2 > 0.0):
            raise ValueError(f'AngularResidualObserver.max_residual_rad_s2='
                             f'{max_residual_rad_s2!r}: must be finite and > 0')
        self.eps_s = float(eps_s)
        self.max_residual_rad_s2 = float(max_residual_rad_s2)
        self._omega = np.zeros(3)
        self._residual = np.zeros(3)
        self._accel = np.zeros(3)
        self._t: Optional[float] = None

    @property
    def residual(self) -> np.ndarray:
        """``rho_w^`` [rad/s^2] (FLU), zeros before the first step."""
        return self._residual.copy()

    def initialize(self, t_s: float, omega_flu: Sequence[float]) -> None:
        """Start at the measured rates with zero residual and no input yet."""
        self._t = float(t_s)
        self._omega = np.array(omega_flu, dtype=float)
        self._residual = np.zeros(3)
        self._accel = np.zeros(3)

    def set_input(self, model_accel_rad_s2: Sequence[float]) -> None:
        """The nominal ``a`` [rad/s^2] of the input applied from the last sample on."""
        accel = np.asarray(model_accel_rad_s2, dtype=float)
        self._accel = accel if math.isfinite(float(accel.sum())) else np.zeros(3)

    def update(self, t_s: float, omega_flu: Sequence[float],
               model_accel_end_rad_s2: Optional[Sequence[float]] = None) -> np.ndarray:
        """One corrected step to ``t_s`` with the gyro ``omega_flu``; returns ``rho_w^``.

        ``model_accel_end_rad_s2``: ``a`` at ``t_s`` with the held input and the new rates;
        given, the interval's model term is the trapezoidal mean of the two ends (the start
        value alone leaves ``a' T / 2``, e.g. of the gyroscopic term, in the residual).
        A first sample, a period that is not positive or longer than ``FORGET_AFTER_EPS eps``,
        or a rate that is not finite restarts the observer at the measurement.
        """
        t_s = float(t_s)
        omega = np.asarray(omega_flu, dtype=float)
        accel = self._accel
        if model_accel_end_rad_s2 is not None:
            end = np.asarray(model_accel_end_rad_s2, dtype=float)
            if math.isfinite(float(end.sum())):
                accel = 0.5 * (accel + end)
        finite = math.isfinite(float(omega.sum()))
        if self._t is None or not finite:
            if finite:
                self.initialize(t_s, omega)
            return self.residual
        dt = t_s - self._t
        if not (_TIME_TOLERANCE_S < dt <= FORGET_AFTER_EPS * self.eps_s):
            if dt > _TIME_TOLERANCE_S:
                self.initialize(t_s, omega)
            return self.residual
        p = math.exp(-dt / self.eps_s)
        predicted = self._omega + (accel + self._residual) * dt
        innovation = omega - predicted
        self._omega = predicted + (1.0 - p * p) * innovation
        bound = self.max_residual_rad_s2
        self._residual = np.minimum(np.maximum(
            self._residual + ((1.0 - p) ** 2 / dt) * innovation, -bound), bound)
        self._t = t_s
        return self.residual


class InertiaEstimator:
    """The vehicle's mass and the winch's ``Jbar_W`` of (4.6) from the estimated force.

    A winch-inertia error ``dJ`` (true ``Jbar_W + dJ``) is the winch-side force
    ``delta_W = -dJ l''`` in (4.6), ``Jbar_W l'' = taubar_W + f_L + delta_W``. Solving (4.10)
    with it moves only ``l''``, by ``delta_W / (m + Jbar_W)``, so the residual force of the
    observer (:func:`residual_force_w`) carries it as the force ``delta_W d_W`` along the link:
    from the encoders it is a force on the vehicle along the link. Fed forward as such, the law
    models the link force wrong by ``delta_W`` (4.6), the error of the winch-inertia rows. A
    mass error ``dm`` acts on the vehicle as ``-dm (p_R'' + g e3)``: along the link it looks
    like the winch's inertia, across it and in the weight it does not. With ``y = F_ext^`` (the
    split's force, ``F_W``), the vehicle's acceleration ``p_R''`` and the link acceleration
    ``l''`` (of the reference: noise-free, the outputs' own while they track)::

        y = c - dm p_R'' - dJ l'' d_W + noise,   theta = (c, dm, dJ),   c in R^3

    by recursive least squares with exponential forgetting (memory ``memory_s``; unit
    measurement noise, N^2; priors ``mass_prior_kg``, ``winch_prior_kg``): ``c`` takes a force
    that follows neither (wind, and the weight of a mass error, ``-dm g e3``). The law then
    gets the mass ``m + dm^``, ``Jbar_W + dJ^`` and the force ``c^ + dm^ g e3``.

    What it cannot separate: anything else proportional to ``p_R''`` or to ``l'' d_W`` (a
    force varying with the vehicle's or the link's acceleration, drag on the reel at the same
    phase). Mass and winch inertia are told apart only by the accelerations across the link
    (a link that swings): with a purely radial motion both are the radial inertia
    ``(m + Jbar_W) l''``, and the split follows the priors. It needs a varying acceleration;
    at rest the estimates stay where they are (the forgetting only spreads their covariance,
    bounded by the priors). A mass error also reaches the force / thrust-scale split first
    (:class:`DisturbanceObserver`): what the split takes as ``k_T`` this estimator does not see.
    """

    def __init__(self, mass_prior_kg: float, winch_prior_kg: float, memory_s: float,
                 max_mass_error_kg: float, max_winch_error_kg: float) -> None:
        for name, value in (('mass_prior_kg', mass_prior_kg),
                            ('winch_prior_kg', winch_prior_kg), ('memory_s', memory_s),
                            ('max_mass_error_kg', max_mass_error_kg),
                            ('max_winch_error_kg', max_winch_error_kg)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'InertiaEstimator.{name}={value!r}: must be finite and > 0')
        self.memory_s = float(memory_s)
        self._prior = np.array([100.0, 100.0, 100.0, mass_prior_kg ** 2, winch_prior_kg ** 2])
        self._bound = np.array([max_mass_error_kg, max_winch_error_kg])
        self.reset()

    @property
    def mass_error_kg(self) -> float:
        """``dm^`` [kg] (0 before the first update)."""
        return float(self._theta[3])

    @property
    def winch_inertia_error_kg(self) -> float:
        """``dJ^`` [kg] (0 before the first update)."""
        return float(self._theta[4])

    @property
    def force_w_n(self) -> np.ndarray:
        """``c^`` [N] in ``F_W``: the force that follows neither acceleration."""
        return self._theta[:3].copy()

    def reset(self) -> None:
        """Back to zero errors with the prior covariance."""
        self._theta = np.zeros(5)
        self._covariance = np.diag(self._prior)
        self._t: Optional[float] = None

    def update(self, t_s: float, force_w_n: Sequence[float], vehicle_accel_w_m_s2,
               link_direction_w: Sequence[float], link_accel_m_s2: float) -> None:
        """One step with the split's force, ``p_R''``, ``d_W`` and ``l''``."""
        y = np.asarray(force_w_n, dtype=float)
        regressor = np.hstack((np.eye(3), -np.asarray(vehicle_accel_w_m_s2,
                                                      dtype=float).reshape(3, 1),
                               -float(link_accel_m_s2)
                               * np.asarray(link_direction_w, dtype=float).reshape(3, 1)))
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(regressor))):
            return
        t_s = float(t_s)
        dt = 0.0 if self._t is None else max(0.0, t_s - self._t)
        self._t = t_s
        covariance = self._covariance * math.exp(dt / self.memory_s)
        # The forgetting never takes a variance beyond its prior (no excitation): the row and
        # column scaled alike, so the covariance stays positive semi-definite.
        scale = np.sqrt(np.minimum(1.0, self._prior / np.diag(covariance)))
        covariance = covariance * np.outer(scale, scale)
        gain = covariance @ regressor.T @ np.linalg.inv(
            np.eye(3) + regressor @ covariance @ regressor.T)
        theta = self._theta + gain @ (y - regressor @ self._theta)
        theta[3:] = np.clip(theta[3:], -self._bound, self._bound)
        covariance = covariance - gain @ regressor @ covariance
        if np.all(np.isfinite(theta)) and np.all(np.isfinite(covariance)):
            self._theta = theta
            self._covariance = 0.5 * (covariance + covariance.T)
