"""Take-off and landing on the platform's surface: the operation's phase machine (ROS-free).

The surface is the platform frame's ``x_C``-``y_C`` plane through the link attachment
``O_C`` (a slope: a tilted static platform; a ship deck: a rolling, pitching, heaving one).
:class:`OperationManager` runs the phases below and, every control period, returns an
:class:`OperationCommand`: either a flat-output reference for the tracking law (the DFL of
Table 4.4 with the named output, ``y^a`` or ``y^b``), or a direct command (thrust, body
rates, winch force) while the vehicle stands on its feet, where the tracking model (4.10)
does not hold (the surface carries part of the weight), plus a ``may_disarm`` flag. A host
(the in-process runner :mod:`tethered_uav_ros.tools.operation`, later the controller node's
supervisor) feeds it the estimate, the IMU's specific force and the applied inputs.

Phases and outputs (``docs/operation.md``):

=============  =========  =================================================================
phase          output     what happens, and why this output
=============  =========  =================================================================
GROUNDED       direct     idle thrust, the winch holding ``f_hold`` (a parked vehicle on a
                          slope steeper than the friction angle is held by the winch);
                          waits for :meth:`take_off` (on a deck: for the lift-off window).
TENSION_UP     direct     the winch ramps from its force at entry to the hold tension
                          ``f_hold`` (the along-slope weight ``m g sin a``: no friction
                          needed, the middle of the holding window), thrust idle.
THRUST_RAMP    direct     thrust ramps towards 1.15 x the surface-aligned hover thrust while
                          the normal force ``N^`` is estimated (:class:`ContactForceEstimator`:
                          IMU, thrust and link force, never ground truth); the winch holds the
                          balancing tension (:meth:`OperationManager.balance_tension`: the
                          surface-aligned hover's ``f_L``, which cancels the weight's
                          component along the surface, so the feet need no friction as the
                          normal force vanishes), plus a stiff hold of the winch encoder's
                          length (``winch_hold_stiffness``): an imbalance the model does not
                          know (a mass error changes the along-slope weight) is taken by the
                          cable, not by friction that vanishes with the normal force.
                          Lift-off when the encoders show the
                          centre of mass ``lift_off_rise_m`` above its resting height (on the
                          ground ``N^`` is model-based: the accelerometer reads the deck's
                          motion whatever the thrust, so a thrust or mass error biases it);
                          the thrust command at that instant over the model's hover thrust at
                          that instant (it follows the deck's acceleration) is
                          the **thrust gain** the host applies to the tracking law's thrust
                          from then on (it absorbs mass and thrust-model errors: the DFL has
                          no integral action, issue 15).
CLIMB          y^b / y^a  from the lift-off pose to the flight point (C4, duration = the
                          shortest candidate the flatness report accepts). Static slope: y^b,
                          the thrust axis first kept on the surface normal (``theta_A`` = the
                          surface's angle in ``P_L``) so the feet leave the surface along its
                          normal with no sideways force to slide or tip. Moving deck: y^a, the
                          tension blended from the lift-off's balancing tension to the
                          flight's (the deck moves away under the feet anyway, and a
                          regulated tension keeps the cable taut whatever the deck does and
                          whatever mass error remains).
FLIGHT         y^a        the tethered flight: ``(l, phi, delta, f_L, psi)``, the link force
                          regulated (the observers of Table 4.6 need tension).
APPROACH       y^b / y^a  to the pre-touchdown pose ``clearance`` above the touchdown point;
                          duration from the flatness report. Static slope: y^b, ``theta_A``
                          blended into the surface's angle (aligned before the descent).
                          Moving deck: y^a, the tension blended to ``f_min + 1 N`` (the
                          deck's angle swings through values that would need compression;
                          y^b, which does not regulate the tension, let a 5 % mass error
                          slacken the cable in the tests).
WAIT_WINDOW    y^b / y^a  hold that pose until the predicted touchdown instant falls where the
                          deck's tilt out of ``P_L`` (which ``theta_A`` cannot follow: the link
                          cannot push sideways) is smallest (:class:`DeckMotionPredictor`).
DESCENT        y^b / y^a  along the surface normal at the constant rate ``descent_rate``.
                          Static slope: y^b, ``theta_A`` blended from the held angle into the
                          surface's by the predicted touchdown instant. Moving deck: y^a, the
                          tension blended from the hold's into the one whose hover puts the
                          thrust on the deck normal at the predicted touchdown instant
                          (:meth:`OperationManager.touchdown_force`): the alignment by timing,
                          the cable regulated (y^b, which leaves the tension to the model,
                          let the cable go slack in the descent under the campaign's gusts,
                          seeds 3 and 4). The
                          predicted instant counts from the encoders' height at the descent's
                          start (:meth:`OperationManager.descent_lead_s`). Until
                          contact is detected from the estimator: ``N^`` above
                          ``contact_normal_n``, or the estimated normal rate stalled (above
                          ``stall_fraction`` of the commanded one) while the reference still
                          descends and the encoders put the centre of mass within
                          ``stall_height`` of its standing height, or the encoders' height
                          within ``contact_height_m`` of the standing height (a timed
                          descent is wrong by the hover error of a mass or thrust-model
                          error, issue facts).
RAMP_DOWN      direct     thrust ramps to idle while the winch holds the balancing tension;
                          body rates = the deck's rotation (the rate loop does not fight the
                          feet).
LANDED         direct     ``N^`` carries the weight's normal share and the encoders are still
                          for ``landed_time``: ``may_disarm``.
=============  =========  =================================================================

Integral action on the references: the DFL has none (issue 15), and a mass or thrust-model
error the lift-off's thrust gain does not absorb (the link force's share, the gain's
measurement error) leaves a steady position error of about ``a_2 / a_0`` (0.2 s^2 for the
default poles) per m/s^2 of unmodelled acceleration. In the tracking phases the manager adds
``k_i int (q_ref - q^) dt`` (``reference_integral_gain``, clamped to
``reference_integral_limit``) to the ``q`` it hands the tracking law, a slow outer loop that
removes the offset.

Flat ground (slope below ``min_aligned_slope``): with the link nearly in the surface a
thrust axis on the normal gives ``f_L ~ m g sin(theta_A) = 0``, so ``theta_A`` aligned and
``f_L >= f_min`` cannot hold together. This module resolves it by a **last phase at reduced
tension**: the tension is lowered to ``flat_tension`` (0.4 N, below ``link.force_min``: the
thrust tilt it needs is ``asin(f / (m g))`` = 1.6 deg) only near the surface, the winch still
holding the cable taut:

- take-off: the winch holds ``flat_tension`` (a force, no length hold: there is no along-surface
  weight to hold) while the thrust ramps; the climb (``y^a``) raises the tension from it to the
  flight's;
- landing: the approach (``y^a``) ends at the pose ``clearance`` above the touchdown point at
  ``f_min + 1 N``; WAIT_WINDOW lowers the tension to ``flat_tension`` in
  ``flat_tension_time`` and waits until the estimate is settled at that pose
  (``settled_error``, ``settled_speed``: the phase ends on the measured state, not on a
  timer); the descent (``y^a``) keeps ``flat_tension``; after touchdown the winch holds it as
  the thrust ramps down.

The plans near the surface are checked against ``flat_tension`` instead of
``link.force_min``. The alternative, a tilted touchdown at ``f_min`` (4 to 8 deg of tilt on
the anchor-side feet), was tried and rejected (``docs/operation.md``). The measured tilt and
tension are in ``docs/operation.md``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Callable, Sequence

import casadi as ca
import numpy as np

from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.flatness import (FeasibilityReport, FlatnessMap, FlatOutputs,
                                            check_feasibility, yb_from_ya)
from tethered_uav_ros.core.frames import E3, hat, link_direction
from tethered_uav_ros.core.model import TetherState, link_jacobian
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import Rule, check_fields, param, vector
from tethered_uav_ros.core.trajectories import smoothstep_c4


class Phase(str, Enum):
    """The operation's phases (module docstring)."""

    GROUNDED = 'grounded'
    TENSION_UP = 'tension_up'
    THRUST_RAMP = 'thrust_ramp'
    CLIMB = 'climb'
    FLIGHT = 'flight'
    APPROACH = 'approach'
    WAIT_WINDOW = 'wait_window'
    DESCENT = 'descent'
    RAMP_DOWN = 'ramp_down'
    LANDED = 'landed'
    ABORT_HOLD = 'abort_hold'


#: Phases in which the vehicle stands on the surface (direct commands).
GROUND_PHASES = (Phase.GROUNDED, Phase.TENSION_UP, Phase.THRUST_RAMP, Phase.RAMP_DOWN,
                 Phase.LANDED)


#: Candidate durations: at least one, each finite and > 0, increasing.
_INCREASING_POSITIVE = Rule('must be increasing finite values > 0', lambda values: (
    len(values) > 0 and all(math.isfinite(v) and v > 0.0 for v in values)
    and list(values) == sorted(values)))


@dataclass(frozen=True)
class OperationConfig:
    """Thresholds and timings of the operation (``docs/operation.md``), validated.

    Attributes:
        touchdown_xy_c_m: the touchdown (and take-off) point of the centre of mass in the
            surface's plane, ``(x, y)`` in ``F_C`` [m].
        standing_height_m: height of the centre of mass above the surface when the feet
            touch, body aligned [m] (the landing gear's).
        yaw_rad: the vehicle's ZYX yaw during take-off and landing [rad].
        flight_q: ``(l [m], phi [rad], delta [rad])`` of the flight point.
        flight_link_force_n: ``f_L`` at the flight point [N] (``y^a``).
        hold_tension_n: winch tension while on the surface [N]; ``0``: ``m g sin(slope)``
            (no friction needed on a static slope) but at least ``f_min + margin``.
        tension_margin_n: margin above ``link.force_min`` kept by the plans [N].
        tension_up_time_s, thrust_ramp_time_s: ground ramps [s].
        lift_off_thrust_factor: the thrust ramp's end, in units of the hover thrust.
        lift_off_rise_m: lift-off when the encoders' height above the surface exceeds the
            resting height by this [m].
        contact_normal_n: contact when the normal-force estimate exceeds this [N].
        detection_time_s: how long a threshold must hold to count [s].
        stall_fraction: contact when the estimated rate towards the surface falls below
            this fraction of the descent rate for ``stall_time_s``.
        stall_time_s: see ``stall_fraction`` [s].
        stall_height_m: the stall counts only within this of the standing height [m]: a
            vehicle that stops descending higher up is not on its feet (in SITL under load a
            late estimate looked stalled 0.3 m above the deck and the ramp-down dropped the
            vehicle at 1.46 m/s).
        contact_height_m: contact when the encoders put the centre of mass this close to
            its standing height [m].
        clearance_m: height of the pre-touchdown pose above the touchdown pose [m].
        descent_rate_m_s: constant normal descent rate [m/s].
        descent_ramp_time_s: C4 ramp from rest to the descent rate [s].
        descent_timeout_s: extra time beyond the nominal descent before aborting [s].
        ramp_down_time_s: thrust ramp to idle after touchdown [s].
        landed_time_s: the landed condition must hold this long before ``may_disarm`` [s].
        landed_rate_rad_s, landed_length_rate_m_s: encoder rate bounds of "still".
        reference_integral_gain: ``k_i`` of the integral on the ``q`` references [1/s].
        reference_integral_limit: bound of each component of that correction [m, rad].
        winch_hold_stiffness_n_m, winch_hold_damping_n_s_m: the winch's length hold on
            the surface (THRUST_RAMP; RAMP_DOWN on a static surface) [N/m], [N s/m].
        durations_s: candidate phase durations, the shortest feasible is used [s].
        feasibility_dt_s: sampling of the feasibility reports [s].
        max_window_wait_s: longest wait for the touchdown window [s].
        min_history_s: platform history the deck-motion predictor needs before it times a
            take-off or a touchdown on a moving deck [s].
        min_aligned_slope_rad: below this slope the tilted touchdown is used.
    """

    touchdown_xy_c_m: tuple = param((1.0, 0.0), description='touchdown and take-off point of '
                                    'the centre of mass in the surface plane (x, y in F_C)',
                                    unit='m', rules=(vector(2),), name='touchdown_xy')
    standing_height_m: float = param(0.08, description='centre of mass above the surface, '
                                     'feet touching, body aligned', unit='m', above=0.0,
                                     max=2.0, name='standing_height')
    yaw_rad: float = param(0.0, description='ZYX yaw during take-off and landing', unit='rad',
                           min=-math.pi, max=math.pi, name='yaw_rad')
    flight_q: tuple = param((2.0, 0.9, 0.0), description='flight point (l, phi, delta)',
                            unit='m, rad, rad', rules=(vector(3),))
    flight_link_force_n: float = param(4.0, description='link force f_L at the flight point '
                                       '(y^a)', unit='N', above=0.0, max=1e3,
                                       name='flight_link_force')
    hold_tension_n: float = param(0.0, description='winch tension while on the surface',
                                  unit='N', min=0.0, max=1e3,
                                  note='0: m g sin(slope), at least f_min + margin',
                                  name='hold_tension')
    tension_margin_n: float = param(1.0, description='margin above link.force_min kept by the '
                                    'plans', unit='N', above=0.0, max=100.0,
                                    name='tension_margin')
    tension_up_time_s: float = param(1.0, description='winch ramp to the balancing tension',
                                     unit='s', above=0.0, max=60.0, name='tension_up_time')
    thrust_ramp_time_s: float = param(3.0, description='thrust ramp on the feet', unit='s',
                                      above=0.0, max=60.0, name='thrust_ramp_time')
    lift_off_thrust_factor: float = param(1.15, description='end of the thrust ramp in units '
                                          'of the hover thrust', unit='1', min=1.0, max=3.0)
    lift_off_rise_m: float = param(0.003, description='lift-off when the encoders put the '
                                   'centre of mass this far above its resting height', unit='m',
                                   above=0.0, max=0.5, name='lift_off_rise')
    contact_normal_n: float = param(2.5, description='contact when the normal-force estimate '
                                    'exceeds this', unit='N', above=0.0, max=1e3,
                                    name='contact_normal')
    detection_time_s: float = param(0.05, description='how long a detection threshold must '
                                    'hold', unit='s', above=0.0, max=10.0,
                                    name='detection_time')
    stall_fraction: float = param(0.4, description='contact when the estimated rate towards '
                                  'the surface falls below this fraction of the descent rate',
                                  unit='1', above=0.0, max=1.0)
    stall_time_s: float = param(0.15, description='how long the stall must last', unit='s',
                                above=0.0, max=10.0, name='stall_time')
    stall_height_m: float = param(0.05, description='the stall counts only with the encoders '
                                  "putting the centre of mass this close to its standing "
                                  'height (a late estimate also looks stalled)', unit='m',
                                  above=0.0, max=1.0, name='stall_height')
    contact_height_m: float = param(0.01, description='contact when the encoders put the '
                                    'centre of mass this close to its standing height',
                                    unit='m', above=0.0, max=0.5, name='contact_height')
    clearance_m: float = param(0.15, description='height of the pre-touchdown pose above the '
                               'touchdown pose', unit='m', above=0.0, max=5.0, name='clearance')
    descent_rate_m_s: float = param(0.12, description='constant descent rate along the '
                                    'surface normal', unit='m/s', above=0.0, max=1.0,
                                    name='descent_rate')
    descent_ramp_time_s: float = param(0.8, description='C4 ramp from rest to the descent '
                                       'rate', unit='s', above=0.0, max=10.0,
                                       name='descent_ramp_time')
    descent_timeout_s: float = param(3.0, description='time beyond the nominal descent '
                                     'before aborting', unit='s', above=0.0, max=60.0,
                                     name='descent_timeout')
    ramp_down_time_s: float = param(1.5, description='thrust ramp to idle after touchdown',
                                    unit='s', above=0.0, max=60.0, name='ramp_down_time')
    landed_time_s: float = param(1.0, description='the landed condition must hold this long '
                                 'before the disarm is allowed', unit='s', above=0.0, max=60.0,
                                 name='landed_time')
    landed_rate_rad_s: float = param(0.02, description='encoder angle rate bound of still',
                                     unit='rad/s', above=0.0, max=10.0, name='landed_rate')
    landed_length_rate_m_s: float = param(0.01, description='encoder length rate bound of '
                                          'still', unit='m/s', above=0.0, max=10.0,
                                          name='landed_length_rate')
    reference_integral_gain: float = param(0.6, description='k_i of the integral on the q '
                                           'references', unit='1/s', above=0.0, max=100.0)
    reference_integral_limit: float = param(0.15, description='bound of each component of the '
                                            'integral correction', unit='m, rad', above=0.0,
                                            max=10.0)
    winch_hold_stiffness_n_m: float = param(300.0, description="winch's length hold on the "
                                            'surface: stiffness', unit='N/m', above=0.0,
                                            max=1e5, name='winch_hold_stiffness')
    winch_hold_damping_n_s_m: float = param(30.0, description="winch's length hold on the "
                                            'surface: damping', unit='N s/m', above=0.0,
                                            max=1e4, name='winch_hold_damping')
    durations_s: tuple = param((3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0),
                               description='candidate phase durations, the shortest feasible '
                               'is used', unit='s', rules=(_INCREASING_POSITIVE,),
                               name='durations')
    feasibility_dt_s: float = param(0.05, description='sampling of the feasibility reports',
                                    unit='s', above=0.0, max=1.0, name='feasibility_dt')
    max_window_wait_s: float = param(14.0, description='longest wait for the touchdown '
                                     'window', unit='s', above=0.0, max=600.0,
                                     name='max_window_wait')
    min_history_s: float = param(8.0, description='platform history the deck-motion '
                                 'predictor needs before it times a take-off or touchdown',
                                 unit='s', above=0.0, max=600.0, name='min_history')
    min_aligned_slope_rad: float = param(math.radians(8.0), description='below this slope '
                                         'the flat-ground landing is used', unit='rad',
                                         above=0.0, max=1.0, name='min_aligned_slope')
    flat_tension_n: float = param(0.4, description='flat ground: the reduced link force at '
                                  'touchdown, on the feet and at lift-off', unit='N',
                                  above=0.0, max=100.0,
                                  note='the thrust tilt it needs is asin(f / (m g))',
                                  name='flat_tension')
    flat_tension_time_s: float = param(2.0, description='flat ground: the hold above the '
                                       'touchdown point lowers the tension to flat_tension in '
                                       'this time, then waits until settled', unit='s',
                                       above=0.0, max=60.0, name='flat_tension_time')
    settled_error_m: float = param(0.015, description='flat ground: the descent starts when '
                                   'the estimated centre of mass is this close to the held '
                                   'pose', unit='m', above=0.0, max=1.0, name='settled_error')
    settled_speed_m_s: float = param(0.03, description='flat ground: ... and moves slower '
                                     'than this', unit='m/s', above=0.0, max=1.0,
                                     name='settled_speed')

    def __post_init__(self) -> None:
        for name in ('touchdown_xy_c_m', 'flight_q', 'durations_s'):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        check_fields(self, 'operation.')
        for name in ('touchdown_xy_c_m', 'flight_q', 'durations_s'):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))


# --- estimates ---------------------------------------------------------------------------------


class ContactForceEstimator:
    """The surface's force on the vehicle from the IMU, the thrust and the link force.

    (4.5) with a contact force ``F_c`` and the accelerometer (4.78),
    ``m w5 = f_R e3 - f_L R_R^T d_W + R_R^T F_c``, gives
    ``F_c = R_R (m w5 - f_R e3) + f_L d_W`` and the normal force ``N^ = z_C . F_c``
    (with the estimated attitude, the applied thrust and the winch-side link force; the
    model's ``f_L`` (4.12) does not know the contact). Low-passed with ``time_constant_s``.
    """

    def __init__(self, mass_kg: float, time_constant_s: float = 0.03) -> None:
        self.mass_kg = float(mass_kg)
        self.time_constant_s = float(time_constant_s)
        self._value: float | None = None
        self._t: float | None = None

    @staticmethod
    def raw(mass_kg: float, rotation_wr: np.ndarray, specific_force_flu: np.ndarray,
            thrust_n: float, link_force_n: float, d_w: np.ndarray,
            normal_w: np.ndarray) -> float:
        """``N^`` of one sample [N] (class docstring)."""
        force_w = (rotation_wr @ (mass_kg * np.asarray(specific_force_flu) - thrust_n * E3)
                   + link_force_n * d_w)
        return float(normal_w @ force_w)

    def update(self, t_s: float, rotation_wr, specific_force_flu, thrust_n, link_force_n,
               d_w, normal_w) -> float:
        """Filter one sample in; return the filtered ``N^`` [N]."""
        value = self.raw(self.mass_kg, rotation_wr, specific_force_flu, thrust_n,
                         link_force_n, d_w, normal_w)
        if self._value is None or self._t is None:
            self._value = value
        else:
            dt = max(0.0, t_s - self._t)
            self._value += -math.expm1(-dt / self.time_constant_s) * (value - self._value)
        self._t = t_s
        return self._value

    @property
    def value(self) -> float:
        """The filtered ``N^`` [N] (0 before the first sample)."""
        return 0.0 if self._value is None else self._value


def surface_normal_derivatives(platform: PlatformState) -> tuple:
    """``(n, n', n'')`` of ``n = R_C e3`` in ``F_W`` from the platform state (4.13)."""
    rotation, omega, omega_dot = (platform.rotation_wc, platform.angular_velocity_c,
                                  platform.angular_velocity_c_dot)
    big = hat(omega)
    n = rotation @ E3
    n_dot = rotation @ (big @ E3)
    n_ddot = rotation @ ((big @ big + hat(omega_dot)) @ E3)
    return n, n_dot, n_ddot


class DeckMotionPredictor:
    """Predicts the surface normal from the platform states seen so far.

    Each horizontal component of ``n = z_C`` (in ``F_W``) is modelled as a harmonic
    oscillation ``c'' = -w^2 (c - c0)`` whose ``w^2`` and ``c0`` are fitted by least squares
    to the recent ``(c, c'')`` pairs (from :func:`surface_normal_derivatives`); the future is
    then ``c(t + s) = c0 + (c - c0) cos(w s) + c' sin(w s) / w``. A static surface is predicted
    constant. ``history_s`` of samples are kept.
    """

    def __init__(self, history_s: float = 20.0) -> None:
        self.history_s = float(history_s)
        self._samples: list = []

    @property
    def history_span_s(self) -> float:
        """Time covered by the recorded samples [s]."""
        return self._samples[-1][0] - self._samples[0][0] if self._samples else 0.0

    def add(self, t_s: float, platform: PlatformState) -> None:
        """Record the platform state at ``t_s`` [s]."""
        n, n_dot, n_ddot = surface_normal_derivatives(platform)
        self._samples.append((float(t_s), n[:2].copy(), n_dot[:2].copy(), n_ddot[:2].copy()))
        while self._samples and self._samples[0][0] < t_s - self.history_s:
            self._samples.pop(0)

    def _fit(self, axis: int) -> tuple[float, float]:
        values = np.array([s[1][axis] for s in self._samples])
        accels = np.array([s[3][axis] for s in self._samples])
        if values.size < 10 or np.ptp(values) < 1e-6:
            return 0.0, float(values[-1]) if values.size else 0.0
        # c'' = -w2 c + w2 c0: linear in (w2, w2 c0)
        design = np.column_stack((-values, np.ones_like(values)))
        (w2, offset), *_ = np.linalg.lstsq(design, accels, rcond=None)
        if not w2 > 1e-6:
            return 0.0, float(values.mean())
        return float(w2), float(offset / w2)

    def predict_tilt(self, horizon_s: Sequence[float]) -> np.ndarray:
        """Horizontal components of ``n`` at ``t_last + horizon`` [s], shape ``(k, 2)``."""
        if not self._samples:
            return np.zeros((len(horizon_s), 2))
        _, c, c_dot, _ = self._samples[-1]
        horizon = np.asarray(horizon_s, dtype=float)
        out = np.empty((horizon.size, 2))
        for axis in range(2):
            w2, c0 = self._fit(axis)
            if w2 <= 0.0:
                out[:, axis] = c[axis] + c_dot[axis] * 0.0 * horizon
                continue
            w = math.sqrt(w2)
            out[:, axis] = (c0 + (c[axis] - c0) * np.cos(w * horizon)
                            + c_dot[axis] * np.sin(w * horizon) / w)
        return out


# --- flat-output helpers -------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _q_jet_function() -> ca.Function:
    """``q^(0..4)`` of ``q = IK(r(t))`` from the jet ``r^(0..4)`` of a point in ``F_C``."""
    t = ca.SX.sym('t')
    jet = ca.SX.sym('r', 5, 3)
    r = sum(jet[k, :].T * t ** k / math.factorial(k) for k in range(5))
    length = ca.norm_2(r)
    q = ca.vertcat(length, ca.atan2(r[2], r[0]), -ca.asin(r[1] / length))
    rows = [q]
    for _ in range(4):
        rows.append(ca.jacobian(rows[-1], t))
    out = ca.substitute(ca.horzcat(*rows).T, t, 0)
    return ca.Function('q_jet_from_point_jet', [jet], [out])


def q_jet_from_point_jet(point_jet_c: np.ndarray) -> np.ndarray:
    """``(5, 3)`` jet of ``q = (l, phi, delta)`` from the ``(5, 3)`` jet of ``r`` in ``F_C``.

    The inverse of (4.1) differentiated exactly (CasADi, built once).
    """
    return np.array(_q_jet_function()(np.asarray(point_jet_c, dtype=float)))


def point_c_from_q(q: Sequence[float]) -> np.ndarray:
    """``r = l d(phi, delta)`` in ``F_C`` [m] (4.1)."""
    return float(q[0]) * link_direction(float(q[1]), float(q[2]))


def thrust_angle_of_axis(axis_w: np.ndarray, d_w: np.ndarray) -> float:
    """``theta_A`` (4.26) of a world thrust axis for the link direction ``d_W`` [rad]."""
    horizontal = math.hypot(d_w[0], d_w[1])
    if horizontal < 1e-9:
        raise SingularityError('link_vertical', horizontal, 'theta_A undefined')
    x_l = np.array([d_w[0], d_w[1], 0.0]) / horizontal
    return math.atan2(float(x_l @ axis_w), float(axis_w[2]))


def _rotation_ahead(platform: PlatformState, s: float) -> np.ndarray:
    big = hat(platform.angular_velocity_c)
    step = np.eye(3) + s * big + 0.5 * s * s * (big @ big + hat(platform.angular_velocity_c_dot))
    return platform.rotation_wc @ step


def surface_angle_jet(platform: PlatformState, q_jet: np.ndarray,
                      step_s: float = 0.02) -> np.ndarray:
    """``(theta, theta', theta'')`` of the surface normal's angle in ``P_L`` [rad, /s, /s^2].

    ``theta(t) = theta_A(z_C(t), R_C(t) d(q(t)))`` (4.26), the thrust angle that puts the
    thrust axis on the surface normal; its derivatives by central differences over
    ``+-step_s`` of the platform state's second-order prediction of ``R_C`` and of the
    ``q`` jet.
    """
    values = []
    for s in (-step_s, 0.0, step_s):
        rotation = _rotation_ahead(platform, s)
        q = q_jet[0] + q_jet[1] * s + 0.5 * q_jet[2] * s * s
        values.append(thrust_angle_of_axis(rotation @ E3, rotation @ link_direction(q[1], q[2])))
    minus, mid, plus = values
    return np.array([mid, (plus - minus) / (2.0 * step_s),
                     (plus - 2.0 * mid + minus) / step_s ** 2])


def _blend(start_jet: np.ndarray, target_jet: np.ndarray, tau: float,
           duration: float) -> np.ndarray:
    """``start + s (target - start)`` with the C4 smoothstep ``s(tau)``, jets to the 2nd."""
    s = smoothstep_c4(np.array([tau]), 2)[:, 0] / np.array([1.0, duration, duration ** 2])
    diff = target_jet - start_jet
    return np.array([start_jet[0] + s[0] * diff[0],
                     start_jet[1] + s[1] * diff[0] + s[0] * diff[1],
                     start_jet[2] + s[2] * diff[0] + 2.0 * s[1] * diff[1] + s[0] * diff[2]])


def _ya_transition(t0: float, start_q: np.ndarray, goal_q: np.ndarray, start_force: np.ndarray,
                   end_force: np.ndarray, yaw: np.ndarray) -> Callable[[float], Callable]:
    """A y^a rest-to-rest transition from ``t0``: a factory of references by duration.

    ``q`` goes from ``start_q`` to ``goal_q`` and the link force from ``start_force`` to
    ``end_force`` (jets) over the duration the phase planner chooses; the yaw jet is held.
    """
    def make(duration: float) -> Callable[[float], FlatOutputs]:
        def reference(t: float) -> FlatOutputs:
            tau = min(max((t - t0) / duration, 0.0), 1.0)
            return FlatOutputs(q=_rest_to_rest_jet(start_q, goal_q, tau, duration),
                               force=_blend(start_force, end_force, tau, duration), yaw=yaw)
        return reference
    return make


def _rest_to_rest_jet(start: np.ndarray, goal: np.ndarray, tau: float,
                      duration: float) -> np.ndarray:
    profile = smoothstep_c4(np.array([tau]), 4)[:, 0]
    scale = duration ** -np.arange(5.0)
    jet = (profile * scale)[:, None] * (goal - start)[None, :]
    jet[0] += start
    return jet


def _integral_smoothstep(tau: float) -> float:
    """``int_0^tau s(u) du`` of the C4 smoothstep (1/2 at ``tau = 1``, then ``tau - 1/2``)."""
    if tau <= 0.0:
        return 0.0
    if tau >= 1.0:
        return tau - 0.5
    return tau ** 6 * (21.0 - 60.0 * tau + 67.5 * tau ** 2 - 35.0 * tau ** 3 + 7.0 * tau ** 4)


# --- commands --------------------------------------------------------------------------------


@dataclass(frozen=True)
class DirectCommand:
    """What the host applies while the vehicle stands on the surface.

    Attributes:
        thrust_n: collective thrust [N].
        body_rates_flu: body-rate command [rad/s] (FLU).
        winch_force_n: ``taubar_W`` [N] (negative reels in: tension ``-taubar_W`` at rest).
    """

    thrust_n: float
    body_rates_flu: np.ndarray
    winch_force_n: float


@dataclass(frozen=True, eq=False)
class OperationCommand:
    """One period's decision of :class:`OperationManager`.

    Attributes:
        phase: the current :class:`Phase`.
        output: ``'a'`` or ``'b'`` when the tracking law is to follow ``reference``, else
            ``None`` (apply ``direct``).
        reference: the flat-output sample for the tracking law, or ``None``.
        direct: the direct command, or ``None``.
        engage: the tracking law must be (re)engaged now (new output, or first period).
        thrust_gain: the host multiplies the tracking law's thrust by this before it goes
            to the rotors (the lift-off's measured thrust over the model's hover thrust);
            the estimators keep the law's own value (the plant then looks nominal to them).
        may_disarm: landed: the host may disarm.
        normal_force_n: the normal-force estimate ``N^`` [N].
        failure: why the phase machine stopped in ``ABORT_HOLD`` ('' otherwise).
    """

    phase: Phase
    output: str | None
    reference: FlatOutputs | None
    direct: DirectCommand | None
    engage: bool
    may_disarm: bool
    normal_force_n: float
    failure: str = ''
    thrust_gain: float = 1.0


@dataclass(frozen=True, eq=False)
class OperationInputs:
    """What the host knows at the start of a control period.

    Attributes:
        t_s: time [s].
        estimate: the state estimate (``q``, ``q'`` in ``F_C``, attitude, rates).
        platform: ``X_C`` now.
        specific_force_flu: the latest accelerometer sample [m/s^2] (FLU).
        thrust_n: the thrust applied over the last period [N] (as the host knows it).
        winch_force_n: the winch force applied over the last period ``taubar_W`` [N].
        link_length_rate_m_s: the winch encoder's rate [m/s] (for the winch-side link
            force ``f_L = Jbar_W l'' - taubar_W`` and the "still" test).
        encoder_rates: ``(l', phi', delta')`` from the encoders [m/s, rad/s, rad/s].
        encoder_q: ``(l, phi, delta)`` as the encoders read them (``None``: use the
            estimate's): their height above the surface ``l cos(delta) sin(phi)`` is
            geometric, free of the model's errors.
    """

    t_s: float
    estimate: TetherState
    platform: PlatformState
    specific_force_flu: np.ndarray
    thrust_n: float
    winch_force_n: float
    encoder_rates: np.ndarray = field(default_factory=lambda: np.zeros(3))
    encoder_q: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class PlannedPhase:
    """A planned phase: its reference, timing and the flatness report that chose it."""

    output: str
    t_start_s: float
    duration_s: float
    reference: Callable[[float], FlatOutputs]
    report: FeasibilityReport | None


class OperationManager:
    """The phase machine of the module docstring.

    Args:
        params: the controller's model of the system (mass and thrust as the user believes).
        config: :class:`OperationConfig`.
        slope_rad: the surface's tilt from level [rad] (for the hold tension and the
            flat-ground rule; a deck: its mean tilt, usually 0).
        platform_motion: ``t -> PlatformState`` used by the feasibility reports (the known
            or predicted platform motion); ``None``: the current state held.
        moving_deck: the surface rolls and pitches: the thrust is aligned with it at the
            touchdown and lift-off instants that the deck-motion predictor chooses, whatever
            the mean slope.
    """

    def __init__(self, params: SystemParams, config: OperationConfig, slope_rad: float,
                 platform_motion: Callable[[float], PlatformState] | None = None,
                 moving_deck: bool = False) -> None:
        self.params, self.config = params, config
        self.slope_rad = float(slope_rad)
        self.platform_motion = platform_motion
        self.map_a = FlatnessMap(params, 'a')
        self.map_b = FlatnessMap(params, 'b')
        m, g = params.vehicle.mass_kg, params.gravity_m_s2
        self.f_min_n = params.link.force_min_n + config.tension_margin_n
        self.hold_tension_n = (config.hold_tension_n if config.hold_tension_n > 0.0
                               else max(m * g * math.sin(abs(self.slope_rad)), self.f_min_n))
        self.aligned = moving_deck or abs(self.slope_rad) >= config.min_aligned_slope_rad
        self.moving_deck = bool(moving_deck)
        # Flat ground: the plans near the surface run at the reduced tension flat_tension, so
        # their feasibility reports bound f_L by it instead of link.force_min (the trade-off
        # of the module docstring); elsewhere the blends keep f_L above f_min.
        self._plan_maps = {'a': self.map_a, 'b': self.map_b}
        if not self.aligned and config.flat_tension_n < params.link.force_min_n:
            relaxed = replace(params, link=replace(params.link,
                                                   force_min_n=config.flat_tension_n))
            self._plan_maps = {'a': FlatnessMap(relaxed, 'a'), 'b': FlatnessMap(relaxed, 'b')}
        self.normal = ContactForceEstimator(m)
        self.predictor = DeckMotionPredictor()
        self.phase = Phase.GROUNDED
        self.failure = ''
        self._phase_start = 0.0
        self._plan: PlannedPhase | None = None
        self._engaged_output: str | None = None
        self._flight_reference: Callable[[float], FlatOutputs] | None = None
        self._landing_requested = False
        self._take_off_requested = False
        self._since: float | None = None
        self._ramp_start = (0.0, 0.0)
        self._hover_thrust_n = m * g
        self._descent_start_s: float | None = 0.0
        self._descent_h0 = 0.0
        self.touchdown_s: float | None = None
        self.lift_off_s: float | None = None
        self.phase_log: list = []
        self.reports: dict = {}
        self._hold: Callable | None = None
        self._hold_output = 'b'
        self._hold_theta = np.zeros(3)
        self._abort_reference: FlatOutputs | None = None
        self._take_off_at: float | None = None
        self._touchdown_predicted_s = 0.0
        self._touchdown_force_n = 0.0
        self._stall_since: float | None = None
        self.thrust_gain = 1.0
        self._rest_height: float | None = None
        self._ramp_thrust = 0.0
        self._last_t: float | None = None
        self._period_s = 0.0
        self._hold_length: float | None = None
        self._integral = np.zeros(3)

    # --- requests ------------------------------------------------------------------------

    def take_off(self) -> None:
        """Start the take-off from GROUNDED."""
        self._take_off_requested = True

    def set_flight_reference(self, reference: Callable[[float], FlatOutputs]) -> None:
        """The ``y^a`` reference flown in FLIGHT (starts at rest at the flight point)."""
        self._flight_reference = reference

    def land(self) -> None:
        """Leave FLIGHT for the landing at the next period."""
        self._landing_requested = True

    # --- geometry --------------------------------------------------------------------------

    def touchdown_point_c(self, height_m: float) -> np.ndarray:
        """The centre of mass over the touchdown point at ``height_m`` above the surface."""
        x, y = self.config.touchdown_xy_c_m
        return np.array([x, y, height_m])

    def _flight_flat_a(self) -> FlatOutputs:
        q = np.zeros((5, 3))
        q[0] = self.config.flight_q
        return FlatOutputs(q=q, force=np.array([self.config.flight_link_force_n, 0.0, 0.0]),
                           yaw=np.array([self.config.yaw_rad, 0.0, 0.0]))

    def _platform_at(self, t_s: float, now: PlatformState) -> PlatformState:
        return now if self.platform_motion is None else self.platform_motion(t_s)

    def _static(self, platform: PlatformState) -> bool:
        return not (np.any(platform.angular_velocity_c) or np.any(platform.velocity_c))

    def _min_tension_theta(self, q_jet: np.ndarray, platform: PlatformState,
                           force_n: float | None = None) -> np.ndarray:
        """The thrust-angle jet of a hover at the tension ``force_n`` (``y^a -> y^b`` map)."""
        force = self.f_min_n if force_n is None else force_n
        flat = FlatOutputs(q=q_jet, force=np.array([force, 0.0, 0.0]),
                           yaw=np.array([self.config.yaw_rad, 0.0, 0.0]))
        return yb_from_ya(self.map_a, flat, platform).thrust_angle

    def _surface_theta(self, q_jet: np.ndarray, platform: PlatformState) -> np.ndarray:
        """The thrust-angle jet at touchdown: on the surface normal, or flat ground's.

        Flat ground: the angle of a hover at the reduced tension ``flat_tension``.
        """
        if self.aligned:
            return surface_angle_jet(platform, q_jet)
        return self._min_tension_theta(q_jet, platform, self.config.flat_tension_n)

    def _hold_theta_for(self, q_jet: np.ndarray, platform: PlatformState) -> np.ndarray:
        """The held thrust angle above the surface (constant).

        A static surface: its own angle when that keeps ``f_L >= f_min`` (the approach aligns
        the thrust before the descent); a moving deck, whose angle swings through values that
        would need compression: the angle of a hover at ``f_min + 1 N``, aligned during the
        descent (:meth:`descent_reference`) in the window :meth:`_window_start` chooses.
        """
        if self._static(platform):
            surface = self._surface_theta(q_jet, platform)
            if surface[0] >= self._min_tension_theta(q_jet, platform)[0]:
                return np.array([surface[0], 0.0, 0.0])
        return np.array([self._min_tension_theta(q_jet, platform, self.f_min_n + 1.0)[0],
                         0.0, 0.0])

    # --- planning ---------------------------------------------------------------------------

    def _choose(self, name: str, make: Callable[[float], Callable[[float], FlatOutputs]],
                t0: float, now: PlatformState, output: str = 'b') -> PlannedPhase:
        """The shortest candidate duration whose reference passes the flatness report."""
        last = None
        flatness = self._plan_maps[output]
        for duration in self.config.durations_s:
            reference = make(duration)
            report = check_feasibility(flatness, reference,
                                       lambda t: self._platform_at(t, now), t0,
                                       t0 + duration, self.config.feasibility_dt_s)
            last = report
            low = report.min_margins.get('thrust_parallel_to_link', 1.0)
            if report.feasible and low > 1e-3 and (
                    output == 'a' or self._tension_ok(reference, t0, duration, now)):
                self.reports[name] = (duration, report)
                return PlannedPhase(output, t0, duration, reference, report)
        self.reports[name] = (None, last)
        raise ValueError(f'{name}: no candidate duration in {self.config.durations_s} s is '
                         f'feasible; last report: {last.violations if last else None}')

    def _tension_ok(self, reference, t0: float, duration: float, now: PlatformState) -> bool:
        ts = np.arange(t0, t0 + duration + 1e-9, self.config.feasibility_dt_s)
        for t in ts:
            point = self.map_b.evaluate(reference(float(t)), self._platform_at(float(t), now))
            if point.link_force < self.f_min_n - 1e-6:
                return False
        return True

    def _plan_climb(self, t0: float, start_q: np.ndarray, platform: PlatformState) -> PlannedPhase:
        goal = np.array(self.config.flight_q)
        yaw = np.array([self.config.yaw_rad, 0.0, 0.0])
        if not self._static(platform) or not self.aligned:
            start_force = np.array([self.balance_tension_at(start_q, platform), 0.0, 0.0])
            flight_force = np.array([self.config.flight_link_force_n, 0.0, 0.0])
            return self._choose('climb', _ya_transition(t0, start_q, goal, start_force,
                                                        flight_force, yaw),
                                t0, platform, output='a')
        flight_b = yb_from_ya(self.map_a, self._flight_flat_a(),
                              self._platform_at(t0, platform)).thrust_angle

        def make(duration: float):
            def reference(t: float) -> FlatOutputs:
                tau = min(max((t - t0) / duration, 0.0), 1.0)
                q_jet = _rest_to_rest_jet(start_q, goal, tau, duration)
                surface = self._surface_theta(q_jet, self._platform_at(t, platform))
                theta = _blend(surface, np.array([flight_b[0], 0.0, 0.0]),
                               tau, duration)
                return FlatOutputs(q=q_jet, thrust_angle=theta, yaw=yaw)
            return reference
        return self._choose('climb', make, t0, platform)

    def _plan_approach(self, t0: float, start_q: np.ndarray,
                       platform: PlatformState) -> PlannedPhase:
        goal = q_jet_from_point_jet(np.vstack((
            self.touchdown_point_c(self.config.standing_height_m + self.config.clearance_m),
            np.zeros((4, 3)))))[0]
        start_flat = FlatOutputs(q=np.vstack((start_q, np.zeros((4, 3)))),
                                 force=np.array([self.config.flight_link_force_n, 0.0, 0.0]),
                                 yaw=np.array([self.config.yaw_rad, 0.0, 0.0]))
        start_theta = yb_from_ya(self.map_a, start_flat, platform).thrust_angle
        yaw = np.array([self.config.yaw_rad, 0.0, 0.0])
        self._hold_theta = self._hold_theta_for(np.vstack((goal, np.zeros((4, 3)))), platform)
        if not self._static(platform) or not self.aligned:
            start_force = np.array([self.config.flight_link_force_n, 0.0, 0.0])
            hold_force = np.array([self.f_min_n + 1.0, 0.0, 0.0])
            return self._choose('approach', _ya_transition(t0, start_q, goal, start_force,
                                                           hold_force, yaw),
                                t0, platform, output='a')

        def make(duration: float):
            def reference(t: float) -> FlatOutputs:
                tau = min(max((t - t0) / duration, 0.0), 1.0)
                q_jet = _rest_to_rest_jet(start_q, goal, tau, duration)
                theta = _blend(np.array([start_theta[0], 0.0, 0.0]), self._hold_theta, tau,
                               duration)
                return FlatOutputs(q=q_jet, thrust_angle=theta, yaw=yaw)
            return reference
        return self._choose('approach', make, t0, platform)

    def _hold_reference(self, output: str) -> Callable[[float], FlatOutputs]:
        """The pre-touchdown pose held (``q`` fixed in ``F_C``).

        With the held thrust angle (``y^b``) or the tension ``f_min + 1 N`` (``y^a``).
        """
        h0 = self.config.standing_height_m + self.config.clearance_m
        q_jet = q_jet_from_point_jet(np.vstack((self.touchdown_point_c(h0), np.zeros((4, 3)))))
        yaw = np.array([self.config.yaw_rad, 0.0, 0.0])
        if not self.aligned:
            # Flat ground (y^a): the tension lowered to flat_tension above the touchdown
            # point, so the descent starts settled at the touchdown's tension and thrust tilt.
            t0, duration = self._phase_start, self.config.flat_tension_time_s
            start = np.array([self.f_min_n + 1.0, 0.0, 0.0])
            end = np.array([self.config.flat_tension_n, 0.0, 0.0])

            def lowering(t: float) -> FlatOutputs:
                tau = min(max((t - t0) / duration, 0.0), 1.0)
                return FlatOutputs(q=q_jet, force=_blend(start, end, tau, duration), yaw=yaw)
            return lowering
        if output == 'a':
            flat = FlatOutputs(q=q_jet, force=np.array([self.f_min_n + 1.0, 0.0, 0.0]), yaw=yaw)
        else:
            flat = FlatOutputs(q=q_jet, thrust_angle=self._hold_theta, yaw=yaw)
        return lambda t: flat

    def _nominal_descent_s(self) -> float:
        cfg = self.config
        return cfg.clearance_m / cfg.descent_rate_m_s + 0.5 * cfg.descent_ramp_time_s

    def descent_lead_s(self, inputs: OperationInputs) -> float:
        """The predicted time from the descent's start to the touchdown [s].

        Static surfaces: the nominal one. A moving deck: from the encoders' height of the
        centre of mass now, not the held pose's: the vehicle follows the descent's ramp with
        the offset it holds (the DFL's steady error under the gusts and the residual model
        error, 5-15 cm in the campaign), so it touches down ``offset / descent_rate`` later
        than the nominal instant, and the deck's roll has moved on by then.
        """
        nominal = self._nominal_descent_s()
        if not self.moving_deck:
            return nominal
        cfg = self.config
        q = inputs.estimate.q if inputs.encoder_q is None else inputs.encoder_q
        offset = float(point_c_from_q(q)[2]) - (cfg.standing_height_m + cfg.clearance_m)
        return max(0.5 * cfg.descent_ramp_time_s, nominal + offset / cfg.descent_rate_m_s)

    def descent_reference(self, t_s: float, platform: PlatformState) -> FlatOutputs:
        """The constant-normal-rate descent at ``t_s`` (C4 start from the held pose).

        ``theta_A`` blends from the held angle into the touchdown angle (the surface's, from
        the current platform state) by the predicted touchdown instant.
        """
        cfg = self.config
        tau = (t_s - self._descent_start_s) / cfg.descent_ramp_time_s
        ramp = cfg.descent_ramp_time_s
        profile = smoothstep_c4(np.array([min(max(tau, 0.0), 1.0)]), 3)[:, 0]
        jet = np.zeros((5, 3))
        jet[0] = self.touchdown_point_c(self._descent_h0
                                        - cfg.descent_rate_m_s * ramp * _integral_smoothstep(tau))
        if tau > 0.0:
            jet[1:5, 2] = -cfg.descent_rate_m_s * profile / ramp ** np.arange(4.0)
        q_jet = q_jet_from_point_jet(jet)
        if not self.aligned:
            # Flat ground (y^a): at the hold's reduced tension flat_tension; the thrust tilt
            # follows, asin(f / (m g)).
            return FlatOutputs(q=q_jet, force=np.array([cfg.flat_tension_n, 0.0, 0.0]),
                               yaw=np.array([cfg.yaw_rad, 0.0, 0.0]))
        duration = self._touchdown_predicted_s - self._descent_start_s
        blend_tau = min(max((t_s - self._descent_start_s) / duration, 0.0), 1.0)
        if self.moving_deck:
            # y^a: the tension blended from the hold's into the surface-aligned hover's at the
            # predicted touchdown instant; the thrust angle follows from it (DESCENT in the
            # module docstring).
            force = _blend(np.array([self.f_min_n + 1.0, 0.0, 0.0]),
                           np.array([self._touchdown_force_n, 0.0, 0.0]), blend_tau, duration)
            return FlatOutputs(q=q_jet, force=force, yaw=np.array([cfg.yaw_rad, 0.0, 0.0]))
        theta = _blend(self._hold_theta, self._surface_theta(q_jet, platform), blend_tau,
                       duration)
        return FlatOutputs(q=q_jet, thrust_angle=theta, yaw=np.array([cfg.yaw_rad, 0.0, 0.0]))

    @property
    def descent_output(self) -> str:
        """The output of DESCENT: ``y^b`` on a static slope, ``y^a`` on a deck or flat ground."""
        return 'b' if self.aligned and not self.moving_deck else 'a'

    def touchdown_force(self, platform: PlatformState, lead_s: float) -> float:
        """The tension that puts the thrust on the deck's normal at the predicted touchdown.

        The surface angle in ``P_L`` predicted (:class:`DeckMotionPredictor`) ``lead_s``
        ahead (the predicted touchdown instant); the ``y^b`` hover at the touchdown point
        with that thrust angle (the current platform state for the rest of the deck's
        motion); its ``f_L``,
        clamped to ``[f_min + margin, 0.9 max winch force]``.
        """
        cfg = self.config
        point = self.touchdown_point_c(cfg.standing_height_m)
        theta, _ = self._predicted_angles(np.array([lead_s]), platform, point)
        q = q_jet_from_point_jet(np.vstack((point, np.zeros((4, 3)))))
        try:
            hover = self.map_b.evaluate(FlatOutputs(
                q=q, thrust_angle=np.array([float(theta[0]), 0.0, 0.0]),
                yaw=np.array([cfg.yaw_rad, 0.0, 0.0])), platform)
        except SingularityError:
            return self.f_min_n
        return float(min(max(hover.link_force, self.f_min_n),
                         0.9 * self.params.actuator.max_force_n))

    def _settled(self, inputs: OperationInputs) -> bool:
        """Flat ground: the hold's tension lowered and the vehicle still at the held pose."""
        cfg = self.config
        if inputs.t_s - self._phase_start < cfg.flat_tension_time_s:
            self._since = None
            return False
        q = inputs.estimate.q
        held = self.touchdown_point_c(cfg.standing_height_m + cfg.clearance_m)
        speed = float(np.linalg.norm(link_jacobian(q) @ inputs.estimate.q_dot))
        return self._held(float(np.linalg.norm(point_c_from_q(q) - held)) < cfg.settled_error_m
                          and speed < cfg.settled_speed_m_s, inputs.t_s)

    def _predicted_angles(self, horizon_s: np.ndarray, platform: PlatformState,
                          point_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted ``(theta_surface, out-of-plane tilt)`` [rad] of the normal ``z_C``."""
        d_w = platform.rotation_wc @ (point_c / np.linalg.norm(point_c))
        x_l = np.array([d_w[0], d_w[1], 0.0]) / math.hypot(d_w[0], d_w[1])
        y_l = np.cross(E3, x_l)
        tilt = self.predictor.predict_tilt(horizon_s)
        n_z = np.sqrt(np.clip(1.0 - np.sum(tilt ** 2, axis=1), 0.0, 1.0))
        return np.arctan2(tilt @ x_l[:2], n_z), np.arcsin(np.clip(tilt @ y_l[:2], -1.0, 1.0))

    def _theta_min_now(self, platform: PlatformState) -> float:
        q = q_jet_from_point_jet(np.vstack((self.touchdown_point_c(
            self.config.standing_height_m), np.zeros((4, 3)))))
        return float(self._min_tension_theta(q, platform)[0])

    def _window_start(self, t_s: float, platform: PlatformState, lead_s: float) -> float:
        """When to start the descent (module docstring, WAIT_WINDOW).

        On a static surface: now. On a moving deck: the wait (up to ``max_window_wait``)
        whose predicted touchdown instant (``lead_s`` after the descent's start) has the
        surface's angle in ``P_L`` at least ``theta_min + 2 deg`` (the cable keeps ``f_min``
        with the thrust on the normal) and the smallest predicted tilt out of ``P_L``.
        """
        if self._static(platform) or not self.aligned:
            return t_s
        cfg = self.config
        waits = np.arange(0.0, cfg.max_window_wait_s, 0.05)
        theta, out = self._predicted_angles(waits + lead_s, platform,
                                            self.touchdown_point_c(cfg.standing_height_m))
        usable = theta >= self._theta_min_now(platform) + math.radians(2.0)
        if not np.any(usable):
            return t_s + float(waits[int(np.argmax(theta))])
        score = np.where(usable, np.abs(out), np.inf)
        return t_s + float(waits[int(np.argmin(score))])

    def _take_off_start(self, t_s: float, platform: PlatformState) -> float:
        """When to start tensioning: lift-off predicted where the deck leans away most."""
        if self._static(platform) or not self.aligned:
            return t_s
        cfg = self.config
        lift_off = cfg.tension_up_time_s + cfg.thrust_ramp_time_s / cfg.lift_off_thrust_factor
        waits = np.arange(0.0, cfg.max_window_wait_s, 0.05)
        theta, out = self._predicted_angles(waits + lift_off, platform,
                                            self.touchdown_point_c(cfg.standing_height_m))
        # As for the touchdown: the cable above its minimum with the thrust on the normal,
        # and the least tilt out of P_L (the cable cannot hold a sideways slide).
        usable = theta >= self._theta_min_now(platform) + math.radians(2.0)
        if not np.any(usable):
            return t_s + float(waits[int(np.argmax(theta))])
        return t_s + float(waits[int(np.argmin(np.where(usable, np.abs(out), np.inf)))])

    # --- the machine --------------------------------------------------------------------------

    def _enter(self, phase: Phase, t_s: float) -> None:
        self.phase = phase
        self._hold_length = None
        self._phase_start = t_s
        self._since = None
        self.phase_log.append((float(t_s), phase.value))

    def _held(self, condition: bool, t_s: float) -> bool:
        if not condition:
            self._since = None
            return False
        if self._since is None:
            self._since = t_s
        return t_s - self._since >= self.config.detection_time_s

    def _direct(self, inputs: OperationInputs, thrust: float, winch: float) -> DirectCommand:
        # The deck's rotation in the body frame: the rate loop then holds still on the feet.
        rates = inputs.estimate.rotation_wr.T @ (inputs.platform.rotation_wc
                                                 @ inputs.platform.angular_velocity_c)
        return DirectCommand(float(thrust), rates, float(winch))

    def _command(self, inputs: OperationInputs, output=None, reference=None, direct=None,
                 may_disarm=False) -> OperationCommand:
        engage = output is not None and output != self._engaged_output
        if reference is not None:
            cfg = self.config
            error = reference.q[0] - inputs.estimate.q
            self._integral = np.clip(self._integral + cfg.reference_integral_gain * error
                                     * self._period_s, -cfg.reference_integral_limit,
                                     cfg.reference_integral_limit)
            q = reference.q.copy()
            q[0] += self._integral
            reference = FlatOutputs(q=q, force=reference.force,
                                    thrust_angle=reference.thrust_angle, yaw=reference.yaw)
        else:
            self._integral = np.zeros(3)
        self._engaged_output = output
        return OperationCommand(self.phase, output, reference, direct, engage, may_disarm,
                                self.normal.value, self.failure, self.thrust_gain)

    def _link_force(self, inputs: OperationInputs) -> float:
        # Winch side: Jbar_W l'' - taubar_W with l'' ~ 0 while the cable is taut at rest or
        # paying out slowly (the encoder rate changes slowly); (4.6).
        return -inputs.winch_force_n

    def update(self, inputs: OperationInputs) -> OperationCommand:
        """Advance the phase machine; the command for the period starting at ``t_s``."""
        t, cfg = inputs.t_s, self.config
        m, g = self.params.vehicle.mass_kg, self.params.gravity_m_s2
        platform = inputs.platform
        if self._last_t is None or t > self._last_t:
            self._period_s = 0.0 if self._last_t is None else t - self._last_t
            self._last_t = t
            self.predictor.add(t, platform)
        else:
            self._period_s = 0.0
        normal_w = platform.rotation_wc @ E3
        d_w = platform.rotation_wc @ link_direction(inputs.estimate.q[1], inputs.estimate.q[2])
        self.normal.update(t, inputs.estimate.rotation_wr, inputs.specific_force_flu,
                           inputs.thrust_n, self._link_force(inputs), d_w, normal_w)
        n_hat = self.normal.value
        idle = self.params.vehicle.thrust_min_n
        elapsed = t - self._phase_start
        phase = self.phase
        if phase == Phase.GROUNDED:
            if self._take_off_requested and self._take_off_at is None:
                # a moving deck: the predictor needs a history of the motion first
                if (self._static(platform)
                        or self.predictor.history_span_s >= cfg.min_history_s):
                    self._take_off_at = self._take_off_start(t, platform)
            if self._take_off_at is not None and t >= self._take_off_at:
                self._ramp_start = (idle, inputs.winch_force_n)
                self._enter(Phase.TENSION_UP, t)
            return self._command(inputs, direct=self._direct(inputs, idle,
                                                             -self.hold_tension_n))
        if phase == Phase.TENSION_UP:
            share = min(1.0, elapsed / cfg.tension_up_time_s)
            winch0 = self._ramp_start[1]
            if share >= 1.0:
                self._enter(Phase.THRUST_RAMP, t)
                self._hover_thrust_n = self._ground_hover_thrust(inputs)
            target = -self.balance_tension(inputs)
            return self._command(inputs, direct=self._direct(
                inputs, idle, winch0 + share * (target - winch0)))
        if phase == Phase.THRUST_RAMP:
            encoder_q = inputs.estimate.q if inputs.encoder_q is None else inputs.encoder_q
            height = float(point_c_from_q(encoder_q)[2])
            if self._rest_height is None:
                self._rest_height = height
                self._ramp_thrust = idle
            target = cfg.lift_off_thrust_factor * self._hover_thrust_n
            rate = (target - idle) / cfg.thrust_ramp_time_s
            self._ramp_thrust = min(target, self._ramp_thrust + rate * self._period_s)
            thrust = self._ramp_thrust
            if self._held(height > self._rest_height + cfg.lift_off_rise_m, t):
                self.lift_off_s = t
                # The thrust that just balanced the weight: the command minus what the
                # measured acceleration off the deck says was in excess (m a_n), over the
                # model's hover thrust at this instant: on a moving deck the hover thrust
                # follows the deck's acceleration (heave 0.3 m at 0.8 rad/s: +-2 % of g), so
                # the value of the ramp's start was up to 4 % off at the lift-off.
                excess = m * self._normal_acceleration(inputs, normal_w)
                self.thrust_gain = (thrust - excess) / self._ground_hover_thrust(inputs)
                try:
                    self._plan = self._plan_climb(t, inputs.estimate.q, platform)
                except ValueError as error:
                    return self._abort(inputs, str(error))
                self._enter(Phase.CLIMB, t)
                return self.update(inputs)
            if thrust >= target and elapsed > 3.0 * cfg.thrust_ramp_time_s:
                return self._abort(inputs, f'no lift-off: N^ = {n_hat:.2f} N at '
                                   f'{thrust:.2f} N of thrust')
            # Flat ground: no along-surface weight to hold, the tension alone (a length hold
            # would slacken the cable as the vehicle creeps towards the anchor).
            winch = (self._held_winch(inputs, self.balance_tension(inputs)) if self.aligned
                     else -self.balance_tension(inputs))
            return self._command(inputs, direct=self._direct(inputs, thrust, winch))
        if phase == Phase.CLIMB:
            plan = self._plan
            if t >= plan.t_start_s + plan.duration_s:
                self._enter(Phase.FLIGHT, t)
                return self.update(inputs)
            return self._command(inputs, plan.output, plan.reference(t))
        if phase == Phase.FLIGHT:
            if self._landing_requested:
                try:
                    self._plan = self._plan_approach(t, np.array(cfg.flight_q), platform)
                except ValueError as error:
                    return self._abort(inputs, str(error))
                self._enter(Phase.APPROACH, t)
                return self.update(inputs)
            reference = (self._flight_reference(t) if self._flight_reference is not None
                         else self._flight_flat_a())
            return self._command(inputs, 'a', reference)
        if phase == Phase.APPROACH:
            plan = self._plan
            if t >= plan.t_start_s + plan.duration_s:
                self._hold_output = plan.output
                self._enter(Phase.WAIT_WINDOW, t)
                self._hold = self._hold_reference(plan.output)
                self._descent_start_s = None
                return self.update(inputs)
            return self._command(inputs, plan.output, plan.reference(t))
        if phase == Phase.WAIT_WINDOW:
            if not self.aligned:
                if self._settled(inputs) or elapsed > cfg.max_window_wait_s:
                    self._descent_start_s = t
            elif self._descent_start_s is None and (
                    self._static(platform)
                    or self.predictor.history_span_s >= cfg.min_history_s):
                self._descent_start_s = self._window_start(t, platform,
                                                           self.descent_lead_s(inputs))
            if self._descent_start_s is not None and t >= self._descent_start_s:
                self._descent_h0 = cfg.standing_height_m + cfg.clearance_m
                self._descent_start_s = t
                lead = self.descent_lead_s(inputs)
                self._touchdown_predicted_s = t + lead
                self._touchdown_force_n = self.touchdown_force(platform, lead)
                self._enter(Phase.DESCENT, t)
                return self.update(inputs)
            return self._command(inputs, self._hold_output, self._hold(t))
        if phase == Phase.DESCENT:
            encoder_q = inputs.estimate.q if inputs.encoder_q is None else inputs.encoder_q
            height = point_c_from_q(encoder_q)[2]
            low = height < cfg.standing_height_m + cfg.contact_height_m
            pressed = n_hat > cfg.contact_normal_n or low
            near = height < cfg.standing_height_m + cfg.stall_height_m
            if elapsed > cfg.descent_ramp_time_s and near:
                rate = float(link_jacobian(inputs.estimate.q)[2] @ inputs.estimate.q_dot)
                stalled = -rate < cfg.stall_fraction * cfg.descent_rate_m_s
                if stalled:
                    self._stall_since = t if self._stall_since is None else self._stall_since
                else:
                    self._stall_since = None
                pressed = pressed or (self._stall_since is not None
                                      and t - self._stall_since >= cfg.stall_time_s
                                      - cfg.detection_time_s)
            else:
                self._stall_since = None
            if self._held(pressed, t):
                self.touchdown_s = t
                # the ramp starts from what the rotors were given (the law's thrust x gain)
                self._ramp_start = (inputs.thrust_n * self.thrust_gain, inputs.winch_force_n)
                self._enter(Phase.RAMP_DOWN, t)
                return self.update(inputs)
            nominal = cfg.clearance_m / cfg.descent_rate_m_s + cfg.descent_ramp_time_s
            if elapsed > nominal + cfg.descent_timeout_s:
                return self._abort(inputs, f'no contact detected after {elapsed:.1f} s of '
                                   f'descent (N^ = {n_hat:.2f} N)')
            return self._command(inputs, self.descent_output,
                                 self.descent_reference(t, platform))
        if phase == Phase.RAMP_DOWN:
            share = min(1.0, elapsed / cfg.ramp_down_time_s)
            thrust0, winch0 = self._ramp_start
            thrust = thrust0 + share * (idle - thrust0)
            held = (self._held_winch(inputs, self.balance_tension(inputs))
                    if self._static(platform) and self.aligned
                    else -self.balance_tension(inputs))
            winch = winch0 + min(1.0, 4.0 * share) * (held - winch0)
            if share >= 1.0:
                self._enter(Phase.LANDED, t)
            return self._command(inputs, direct=self._direct(inputs, thrust, winch))
        if phase == Phase.LANDED:
            expected = m * g * max(normal_w[2], 0.0)
            still = (abs(inputs.encoder_rates[0]) < cfg.landed_length_rate_m_s
                     and np.all(np.abs(inputs.encoder_rates[1:]) < cfg.landed_rate_rad_s))
            held = still and n_hat > 0.7 * expected
            if not held:
                self._since = None
            elif self._since is None:
                self._since = t
            ready = self._since is not None and t - self._since >= cfg.landed_time_s
            return self._command(inputs, direct=self._direct(inputs, idle,
                                                             -self.hold_tension_n),
                                 may_disarm=ready)
        # ABORT_HOLD: in the air, hold the pose of the abort; on the surface, idle and hold
        # the tension (the motors are never cut in the air).
        if self._abort_reference is not None:
            return self._command(inputs, 'b', self._abort_reference)
        return self._command(inputs, direct=self._direct(inputs, idle, -self.hold_tension_n))

    @property
    def hover_thrust_n(self) -> float:
        """The surface-aligned hover thrust of the thrust ramp [N] (``m g`` before it)."""
        return self._hover_thrust_n

    def abort(self, inputs: OperationInputs, why: str) -> OperationCommand:
        """Stop the phases in ``ABORT_HOLD`` now (a host's own check failed): the command."""
        return self._abort(inputs, why)

    def balance_tension(self, inputs: OperationInputs) -> float:
        """The link force of the surface-aligned hover at the current pose [N].

        The tension that balances the weight's component along the surface when the thrust is
        on the surface normal (``y^b`` flatness map at the estimated ``q`` with ``theta_A`` the
        surface's); clamped to ``[f_min + margin, 0.9 max winch force]``. On a static slope
        about ``m g sin a``; on a deck it follows the roll in ``P_L``. Flat ground:
        ``flat_tension``.
        """
        return self.balance_tension_at(inputs.estimate.q, inputs.platform)

    def balance_tension_at(self, q_now: np.ndarray, platform: PlatformState) -> float:
        """:meth:`balance_tension` at the link coordinates ``q_now``."""
        if not self.aligned:
            return self.config.flat_tension_n
        q = np.vstack((q_now, np.zeros((4, 3))))
        try:
            point = self.map_b.evaluate(FlatOutputs(
                q=q, thrust_angle=surface_angle_jet(platform, q),
                yaw=np.array([self.config.yaw_rad, 0.0, 0.0])), platform)
        except SingularityError:
            return self.f_min_n
        return float(min(max(point.link_force, self.f_min_n),
                         0.9 * self.params.actuator.max_force_n))

    def _held_winch(self, inputs: OperationInputs, tension_n: float) -> float:
        """``taubar_W`` holding ``tension_n`` plus the length hold around the phase's start."""
        cfg = self.config
        length = float((inputs.estimate.q if inputs.encoder_q is None
                        else inputs.encoder_q)[0])
        if self._hold_length is None:
            self._hold_length = length
        return (-tension_n - cfg.winch_hold_stiffness_n_m * (length - self._hold_length)
                - cfg.winch_hold_damping_n_s_m * float(inputs.encoder_rates[0]))

    def _normal_acceleration(self, inputs: OperationInputs, normal_w: np.ndarray) -> float:
        """The vehicle's acceleration along ``z_C`` relative to the deck point [m/s^2].

        The accelerometer's specific force in ``F_W`` minus the deck point's (4.7) at the
        encoders' ``q``, along the normal.
        """
        platform = inputs.platform
        q = inputs.estimate.q if inputs.encoder_q is None else inputs.encoder_q
        point = point_c_from_q(q)
        omega = hat(platform.angular_velocity_c)
        deck_w = platform.acceleration_w + platform.rotation_wc @ (
            hat(platform.angular_velocity_c_dot) @ point + omega @ (omega @ point))
        specific_w = inputs.estimate.rotation_wr @ np.asarray(inputs.specific_force_flu)
        return float(normal_w @ (specific_w - deck_w - self.params.gravity_m_s2 * E3))

    def _ground_hover_thrust(self, inputs: OperationInputs) -> float:
        """The surface-aligned hover thrust at the rest pose (flatness map ``y^b``)."""
        q = np.vstack((inputs.estimate.q, np.zeros((4, 3))))
        theta = self._surface_theta(q, inputs.platform)
        point = self.map_b.evaluate(FlatOutputs(q=q, thrust_angle=theta,
                                                yaw=np.array([self.config.yaw_rad, 0, 0])),
                                    inputs.platform)
        return point.inputs.thrust_n

    def _abort(self, inputs: OperationInputs, why: str) -> OperationCommand:
        self.failure = why
        airborne = self.phase not in GROUND_PHASES
        if airborne:
            q = np.vstack((inputs.estimate.q, np.zeros((4, 3))))
            self._abort_reference = FlatOutputs(
                q=q, thrust_angle=self._min_tension_theta(q, inputs.platform,
                                                          self.f_min_n + 1.0),
                yaw=np.array([self.config.yaw_rad, 0.0, 0.0]))
        self._enter(Phase.ABORT_HOLD, inputs.t_s)
        return self.update(inputs)


def point_c_angles(point_c: np.ndarray) -> tuple[float, float]:
    """``(phi, delta)`` of a point in ``F_C`` (inverse of (4.1))."""
    length = float(np.linalg.norm(point_c))
    return (math.atan2(float(point_c[2]), float(point_c[0])),
            -math.asin(float(point_c[1]) / length))
