"""The operation's phases in the control supervisor: take-off, flight, landing (ROS-free).

:class:`OperationHost` runs one :class:`~tethered_uav_ros.control.operation.OperationManager`
(the phase machine of ``docs/operation.md``; not rewritten here) inside the
:class:`~tethered_uav_ros.control.supervisor.ControlSupervisor`'s tracking modes, as the
in-process runner (:mod:`tethered_uav_ros.tools.operation`) does, so the ``controller`` node
flies the whole operation: the vehicle armed at rest on the platform, the take-off on
:meth:`OperationHost.take_off`, the tethered flight, the landing on :meth:`OperationHost.land`,
landed detected from the estimate, the IMU and the applied inputs (never ground truth), and
:attr:`OperationHost.may_disarm` only then.

Per control step the host builds the :class:`~tethered_uav_ros.control.operation.
OperationInputs` from the supervisor's estimate (``q`` and ``q'``: the estimator follows the
encoders closely, so they stand in for the encoders' own readings), the platform, the latest
accelerometer sample (:meth:`OperationHost.on_imu`) and the thrust and winch force it
commanded last, and turns the manager's decision into a
:class:`~tethered_uav_ros.control.base.Command`:

- a flat-output reference (``y^a`` or ``y^b``): the DFL law of that output set (one per
  output, built by the caller with the node's gains and rotation model), engaged when the
  manager says so from the last applied thrust and winch force; its thrust multiplied by the
  manager's thrust gain (the lift-off's measured thrust over the model's hover thrust);
- a direct command on the feet (thrust, body rates, winch force): a hold command.

The safe ending on the feet (:meth:`OperationHost.ground_hold`): the supervisor's safe hold
(a stale estimate) commands the quasi-static hover thrust of the last estimate, which on the
feet would lift the vehicle off blind; the host replaces it there by idle thrust with the
winch holding the manager's hold tension. The pre-arm hold on the feet is the same command
(a vehicle armed on the surface starts at idle, not at ``m g``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Mapping

import numpy as np

from tethered_uav_ros.control.base import Command
from tethered_uav_ros.control.operation import (GROUND_PHASES, OperationCommand,
                                                OperationConfig, OperationInputs,
                                                OperationManager, Phase)
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import check_fields, param


#: The hold on the feet during the thrust ramp: at most this share of the hover thrust (the
#: vehicle settles onto its feet instead of dropping or climbing blind).
GROUND_HOLD_HOVER_SHARE = 0.9


@dataclass(frozen=True)
class OperationSettings:
    """The surface the operation takes off from and lands on (``operation.*``).

    Attributes:
        enabled: host the operation's phases (else the supervisor tracks references only).
        slope_rad: the surface's tilt from level [rad] (a static slope; a deck: its mean).
        moving_deck: the surface rolls and pitches (a ship deck): the touchdown and lift-off
            instants are timed by the deck-motion predictor.
        max_tracking_error: the divergence bound of the tracking phases [m, rad].
        divergence_time_s: how long it must be exceeded to abort [s].
    """

    enabled: bool = param(False, description='host the operation phases: start at rest on '
                          'the platform, take off on operation/take_off, land on '
                          'operation/land, disarm allowed only when landed', unit='bool',
                          name='enabled')
    slope_rad: float = param(0.0, description="the surface's tilt from level (static slope; "
                             'a deck: its mean)', unit='rad', min=0.0, max=1.4, name='slope')
    moving_deck: bool = param(False, description='the surface rolls and pitches (ship deck): '
                              'touchdown and lift-off timed by the deck-motion predictor',
                              unit='bool', name='moving_deck')
    max_tracking_error: float = param(1.0, description='in a tracking phase, an estimate this '
                                      'far from the reference in any of l, phi, delta for '
                                      'divergence_time aborts the phases (a diverged take-off '
                                      'or landing is never flown on as if nominal)',
                                      unit='m, rad', above=0.0, max=10.0,
                                      name='max_tracking_error')
    divergence_time_s: float = param(0.3, description='how long max_tracking_error must be '
                                     'exceeded', unit='s', above=0.0, max=10.0,
                                     name='divergence_time')

    def __post_init__(self) -> None:
        check_fields(self, 'operation.')


class OperationHost:
    """One operation's phases hosted in the control supervisor (module docstring).

    Args:
        params: the controller's model of the system.
        config: the manager's thresholds and timings.
        settings: the surface.
        controllers: the tracking law per output set, ``{'a': ..., 'b': ...}`` (``engage``,
            ``update`` as :class:`~tethered_uav_ros.control.dfl.DflController`).
    """

    def __init__(self, params: SystemParams, config: OperationConfig,
                 settings: OperationSettings, controllers: Mapping[str, object]) -> None:
        missing = {'a', 'b'} - set(controllers)
        if missing:
            raise ValueError(f'OperationHost: the laws of the output sets {sorted(missing)} '
                             'are missing (the operation switches between y^a and y^b)')
        self.params, self.config, self.settings = params, config, settings
        self.controllers = dict(controllers)
        self.manager = OperationManager(params, config, settings.slope_rad,
                                        moving_deck=settings.moving_deck)
        self._specific_force_flu = np.array([0.0, 0.0, params.gravity_m_s2])
        self._thrust_n = params.vehicle.thrust_min_n
        self._winch_n = -self.manager.hold_tension_n
        self._force_engage = False
        self._diverged_since: float | None = None
        #: In FLIGHT the supervisor's reference manager gives the reference: ``True`` once
        #: set, ``None`` if it could not take over (the flight point is then held).
        self.flight_from_references: bool | None = False
        self.last: OperationCommand | None = None
        self._reported_phase: Phase | None = None

    # --- inputs and requests -----------------------------------------------------------------

    def on_imu(self, specific_force_flu) -> None:
        """The latest accelerometer sample [m/s^2] (FLU)."""
        value = np.asarray(specific_force_flu, dtype=float)
        if value.shape != (3,) or not np.all(np.isfinite(value)):
            raise ValueError(f'specific force {specific_force_flu!r}: must be 3 finite values')
        self._specific_force_flu = value

    def take_off(self) -> tuple[bool, str]:
        """Request the take-off (GROUNDED only): ``(accepted, message)``."""
        phase = self.manager.phase
        if phase != Phase.GROUNDED:
            return False, f'take-off refused: the operation is in {phase.value}, not grounded'
        self.manager.take_off()
        return True, 'take-off requested: tension up, thrust ramp, lift-off, climb'

    def land(self) -> tuple[bool, str]:
        """Request the landing (FLIGHT only): ``(accepted, message)``."""
        phase = self.manager.phase
        if phase != Phase.FLIGHT:
            return False, f'landing refused: the operation is in {phase.value}, not flight'
        self.manager.land()
        return True, 'landing requested: approach, touchdown window, descent, ramp-down'

    def set_flight_reference(self, reference: Callable) -> None:
        """The ``y^a`` reference flown in FLIGHT (``t -> FlatOutputs``)."""
        self.manager.set_flight_reference(reference)

    @property
    def phase(self) -> Phase:
        """The current phase."""
        return self.manager.phase

    @property
    def on_ground(self) -> bool:
        """The vehicle stands on its feet (a direct-command phase)."""
        return self.manager.phase in GROUND_PHASES

    @property
    def may_disarm(self) -> bool:
        """Landed (the manager's landed condition held for ``landed_time``)."""
        return self.last is not None and self.last.may_disarm

    @property
    def failure(self) -> str:
        """Why the manager stopped in ``ABORT_HOLD`` ('' otherwise)."""
        return self.manager.failure

    def phase_changed(self) -> Phase | None:
        """The phase if it changed since the last call (else ``None``)."""
        phase = self.manager.phase
        if phase is self._reported_phase:
            return None
        self._reported_phase = phase
        return phase

    def reengage(self, thrust_n: float | None = None, winch_force_n: float | None = None
                 ) -> None:
        """The law is re-engaged at the next tracking step (after a safe hold).

        ``thrust_n``, ``winch_force_n``: what the hold applied last (the compensator starts
        there and the manager sees them as applied); ``None`` keeps the last commanded.
        """
        self._force_engage = True
        if thrust_n is not None:
            self._thrust_n = float(thrust_n)
        if winch_force_n is not None:
            self._winch_n = float(winch_force_n)

    # --- commands ------------------------------------------------------------------------------

    def ground_hold(self) -> Command:
        """The hold on the feet (module docstring).

        Idle thrust, zero rates, the winch holding the hold tension; during the thrust ramp
        (the vehicle may be just lifting off, undetected while the estimate is late) the
        thrust is held at most at ``GROUND_HOLD_HOVER_SHARE`` of the surface-aligned hover
        thrust with the winch force of the ramp, so a short gap neither drops a vehicle that
        has just lifted off nor lets it climb.
        """
        if self.manager.phase == Phase.THRUST_RAMP:
            thrust = min(self._thrust_n, GROUND_HOLD_HOVER_SHARE * self.manager.hover_thrust_n)
            return self._hold(max(thrust, self.params.vehicle.thrust_min_n), np.zeros(3),
                              self._winch_n)
        return self._hold(self.params.vehicle.thrust_min_n, np.zeros(3),
                          -self.manager.hold_tension_n)

    def command(self, t_s: float, state: TetherState, platform: PlatformState,
                dt_s: float) -> Command:
        """The step's command: the manager's decision applied (module docstring)."""
        inputs = OperationInputs(t_s=t_s, estimate=state, platform=platform,
                                 specific_force_flu=self._specific_force_flu.copy(),
                                 thrust_n=self._thrust_n, winch_force_n=self._winch_n,
                                 encoder_rates=np.asarray(state.q_dot, dtype=float).copy(),
                                 encoder_q=None)
        decision = self.manager.update(inputs)
        if decision.output is not None and decision.phase != Phase.ABORT_HOLD:
            why = self._diverged(t_s, state, decision)
            if why:
                decision = self.manager.abort(inputs, why)
        self.last = decision
        if decision.output is None:
            direct = decision.direct
            self._thrust_n, self._winch_n = direct.thrust_n, direct.winch_force_n
            return self._hold(direct.thrust_n, direct.body_rates_flu, direct.winch_force_n)
        law = self.controllers[decision.output]
        if decision.engage or self._force_engage:
            law.engage(t_s, state, platform, link_force_estimate=-self._winch_n,
                       thrust_n=self._thrust_n)
            self._force_engage = False
        command = law.update(t_s, state, platform, decision.reference, dt_s)
        # The law's own thrust is what the manager and the law's compensator continue from;
        # the rotors get it times the thrust gain.
        self._thrust_n = command.thrust_n
        self._winch_n = self._winch_n if command.winch_force_n is None else command.winch_force_n
        gain = decision.thrust_gain
        if gain == 1.0:
            return command
        return replace(command, thrust_n=command.thrust_n * gain,
                       thrust_rate_n_s=command.thrust_rate_n_s * gain,
                       thrust_accel_n_s2=command.thrust_accel_n_s2 * gain)

    def _diverged(self, t_s: float, state: TetherState, decision: OperationCommand) -> str:
        """Why the estimate has left the reference for ``divergence_time`` ('' if it has not)."""
        error = np.asarray(decision.reference.q[0], dtype=float) - state.q
        error[1:] = (error[1:] + math.pi) % (2.0 * math.pi) - math.pi
        worst = float(np.max(np.abs(error)))
        if worst <= self.settings.max_tracking_error:
            self._diverged_since = None
            return ''
        if self._diverged_since is None:
            self._diverged_since = t_s
        if t_s - self._diverged_since < self.settings.divergence_time_s:
            return ''
        return (f'{decision.phase.value}: the estimate left the reference by {worst:.2f} (l m, '
                f'phi rad, delta rad: {np.round(error, 2).tolist()}) for '
                f'{self.settings.divergence_time_s:g} s')

    def _hold(self, thrust_n: float, rates_flu: np.ndarray, winch_n: float) -> Command:
        vehicle, actuator = self.params.vehicle, self.params.actuator
        active = actuator.mode == 'active'
        limit = actuator.max_force_n if active else math.inf
        return Command(thrust_n=thrust_n, thrust_rate_n_s=0.0,
                       body_rates_flu=np.asarray(rates_flu, dtype=float),
                       torque_flu_nm=np.zeros(3),
                       winch_force_n=min(max(winch_n, -limit), limit) if active else None,
                       winch_force_rate_n_s=0.0 if active else None, status='hold',
                       singularity_margin=math.inf,
                       thrust_bounds_n=(vehicle.thrust_min_n, vehicle.thrust_max_n),
                       winch_force_bounds_n=(-limit, limit))
