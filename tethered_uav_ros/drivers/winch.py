"""The winch driver without ROS: its configuration, the stale-command supervisor, the cycle grid.

The node ``tethered_uav_ros.nodes.winch_driver`` adapts this to ``winch/command`` and
``winch/joint_state`` over :mod:`tethered_uav_ros.protocols.odrive_ascii` (see
``docs/nodes_drivers.md``):

- :class:`WinchDriverConfig`: the device link, the geometry and the cycle (read-only);
- :class:`CommandLimits`: torque limit, stale timeouts and the ramp (tunable at run time);
- :class:`CommandSupervisor`: force commands -> clamped motor torque, with the hold and the
  ramp to the stale link force when commands stop, and the ramp back when they return;
- :func:`next_deadline_s`: the cycle's absolute deadline grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tethered_uav_ros.core.params import ActuatorParams, LinkParams
from tethered_uav_ros.core.specs import FINITE, check_fields, param, require, shared
from tethered_uav_ros.protocols.odrive_ascii import WinchGeometry

MODES = ('auto', 'active', 'read_only')
"""``mode`` values; ``auto`` follows the shared ``actuator.mode``."""

#: Feeds of the watchdog required per watchdog period: one late cycle must not trip it.
MIN_FEEDS_PER_WATCHDOG_PERIOD = 2.0


@dataclass(frozen=True)
class WinchDriverConfig:
    """The winch driver's device link, geometry and cycle (read-only: they define the link).

    ``actuator_mode`` and ``actuator_radius_m`` are the shared ``actuator.mode`` and
    ``actuator.radius`` (their specs are those of
    :class:`~tethered_uav_ros.core.params.ActuatorParams`).
    """

    axis: int = param(0, description='ODrive axis driving the winch', unit='axis number',
                      choices=(0, 1))
    timeout_s: float = param(0.05, description='reply timeout of one request (a request '
                             'blocks at most about twice this)', unit='s', min=0.001, max=2.0)
    use_checksum: bool = param(True, description='append checksums so the device drops '
                               'corrupted commands and corrupted replies are detected',
                               unit='bool')
    error_property: str = param('error', description="axis error property: 'error' "
                                "(firmware 0.5) or 'active_errors' (0.6)", unit='name',
                                choices=('error', 'active_errors'))
    mode: str = param('auto', description="'active' commands torque; 'read_only' only reads "
                      "feedback (passive and fixed setups); 'auto' follows actuator.mode",
                      unit='choice', choices=MODES)
    actuator_mode: str = shared(ActuatorParams, 'mode', 'actuator.')
    actuator_radius_m: float = shared(ActuatorParams, 'radius_m', 'actuator.')
    #: The shared ``link.force_min`` / ``link.force_max``: the stale link force is the bound
    #: nearest to zero (:func:`~tethered_uav_ros.core.params.failsafe_link_force_n`).
    link_force_min_n: float = shared(LinkParams, 'force_min_n', 'link.')
    link_force_max_n: float = shared(LinkParams, 'force_max_n', 'link.')
    direction: int = param(1, description='+1 if positive motor turns unwind the drum (l '
                           'grows), else -1', unit='sign', choices=(1, -1))
    zero_turns: float = param(0.0, description='motor position at which the link length is '
                              'length_at_zero_m', unit='turns', rules=(FINITE,))
    length_at_zero_m: float = param(0.0, description='link length l at zero_turns', unit='m',
                                    min=0.0, max=1000.0)
    gear_ratio: float = param(1.0, description='motor turns per drum turn', unit='1',
                              min=1.0e-3, max=1000.0)
    feedback_rate_hz: float = param(50.0, description='rate of the device cycle (feedback '
                                    'request, torque re-send, watchdog feed)', unit='Hz',
                                    min=1.0, max=1000.0)
    watchdog_timeout_s: float = param(0.5, description='ODrive watchdog: the axis disarms '
                                      'when not fed for this long', unit='s', min=0.01,
                                      max=10.0)
    status_period_s: float = param(0.2, description='period of the axis error and state '
                                   'reads', unit='s', min=0.01, max=10.0)
    auto_clear_watchdog: bool = param(True, description='clear a watchdog-only error (the '
                                      'driver or link stalled) and re-arm; other errors need '
                                      'the operator', unit='bool')

    def __post_init__(self) -> None:
        check_fields(self)
        feeds = self.feedback_rate_hz * self.watchdog_timeout_s
        require(feeds >= MIN_FEEDS_PER_WATCHDOG_PERIOD, 'watchdog_timeout_s',
                self.watchdog_timeout_s,
                f'must be >= {MIN_FEEDS_PER_WATCHDOG_PERIOD:g} / feedback_rate_hz '
                f'({self.feedback_rate_hz!r} Hz): each cycle feeds the watchdog')
        require(self.link_force_max_n > self.link_force_min_n, 'link.force_max',
                self.link_force_max_n, 'must be > link.force_min')
        require(not (self.mode == 'active' and self.actuator_mode != 'active'), 'mode',
                self.mode, f"must not be 'active' when actuator.mode is {self.actuator_mode!r}"
                " (use 'auto' or 'read_only')")

    @property
    def active(self) -> bool:
        """Whether the driver commands torque (else it only reads feedback)."""
        return self.mode == 'active' or (self.mode == 'auto' and self.actuator_mode == 'active')

    def geometry(self) -> WinchGeometry:
        """Motor turns <-> link length, and force <-> motor torque, of this winch."""
        return WinchGeometry(radius_m=self.actuator_radius_m, direction=self.direction,
                             zero_turns=self.zero_turns, length_at_zero_m=self.length_at_zero_m,
                             gear_ratio=self.gear_ratio)


@dataclass(frozen=True)
class CommandLimits:
    """Limits of :class:`CommandSupervisor`, tunable at run time (``ros2 param set``).

    Attributes:
        torque_limit_nm: bound of ``|motor torque|``; larger commands are clamped [N m].
        command_timeout_s: a command older than this is stale [s].
        hold_time_s: a stale command is held this long before the ramp [s].
        safe_torque_nm: motor torque reached before the first command [N m],
            ``|safe| <= torque_limit_nm`` (after a stale one the winch goes to the stale link
            force instead: :class:`CommandSupervisor`).
        ramp_rate_nm_s: rate of the ramps to the stale torque and back [N m/s].
    """

    torque_limit_nm: float = param(0.5, description='bound of |motor torque|; larger '
                                   'commands are clamped and counted', unit='N m', min=1.0e-6,
                                   max=100.0, tunable=True)
    command_timeout_s: float = param(0.2, description='a command older than this is stale',
                                     unit='s', min=0.001, max=10.0, tunable=True)
    hold_time_s: float = param(0.5, description='a stale command is held this long before '
                               'the ramp', unit='s', min=0.0, max=60.0, tunable=True)
    safe_torque_nm: float = param(0.0, description='motor torque reached before the first '
                                  'command (after a stale one: the torque of the stale link '
                                  'force, link.force_min for a cable)', unit='N m',
                                  min=-100.0, max=100.0, tunable=True)
    ramp_rate_nm_s: float = param(0.5, description='rate of the ramps to the stale torque and '
                                  'back to the commands when they return', unit='N m/s',
                                  min=1.0e-6, max=1000.0, tunable=True)

    def __post_init__(self) -> None:
        check_fields(self)
        require(abs(self.safe_torque_nm) <= self.torque_limit_nm, 'safe_torque_nm',
                self.safe_torque_nm,
                f'|safe_torque_nm| must be <= torque_limit_nm ({self.torque_limit_nm!r})')


def _approach(start: float, target: float, max_step: float) -> float:
    """``start`` moved towards ``target`` by at most ``max_step`` (>= 0)."""
    if abs(target - start) <= max_step:
        return target
    return start + math.copysign(max_step, target - start)


class CommandSupervisor:
    """Winch force commands -> motor torque [N m], with clamping and stale-command protection.

    A command ``taubar_W`` [N] becomes ``geometry.motor_torque_nm(taubar_W)`` (4.6), clamped to
    ``+-torque_limit_nm`` (each clamped command is counted). :meth:`output` gives the torque to
    apply at a time ``now_s`` (monotonic seconds), by the age of the last command:

    - ``ok``: age <= ``command_timeout_s``: the commanded torque;
    - ``stale_hold``: up to ``hold_time_s`` longer: still the torque applied when the command
      turned stale, so a late command does not make the winch jerk;
    - ``stale_ramp``: then a ramp at ``ramp_rate_nm_s`` to the stale torque, the torque of
      the winch force ``stale_force_n`` (clamped to the limit), kept after. The node gives
      the failsafe link force, ``-failsafe_link_force_n(link.force_min, link.force_max)``
      (a cable: ``force_min`` of tension), not an idle drum: with zero torque a stalled
      controller left the drum free, the cable went slack while the vehicle flew on, and
      the first command after the stall snapped it taut (SITL, ``stop1.5_controller``);
    - ``resume_ramp``: the first command after a stale one is approached from the torque
      applied at that moment at ``ramp_rate_nm_s`` (a command during the ramp restarts it
      from the torque applied then), then ``ok``: the controller's first command after a
      stall need not match what the winch does, and a step in drum torque is a step in
      the link force;
    - ``waiting_command``: before the first command, a ramp from 0 (the torque the axis is
      armed with) to ``safe_torque_nm``, counted from ``start_s``; the first command is
      applied at once.

    The ramps are functions of time, not of the number of calls, so the cycle rate does not
    change them. :meth:`reconfigure` takes new :class:`CommandLimits` at run time; the last
    command is re-clamped to the new torque limit.
    """

    def __init__(self, geometry: WinchGeometry, limits: CommandLimits, start_s: float,
                 stale_force_n: float = 0.0) -> None:
        if not isinstance(limits, CommandLimits):
            raise ValueError(f'limits={limits!r}: must be CommandLimits')
        if not math.isfinite(stale_force_n):
            raise ValueError(f'stale_force_n={stale_force_n!r}: must be finite')
        self.geometry = geometry
        self.limits = limits
        #: The winch force ``taubar_W`` [N] a stale command ramps to.
        self.stale_force_n = float(stale_force_n)
        self._start_s = float(start_s)
        self._command_s: float | None = None
        #: ``(start [s], torque [N m])`` of the ramp back to the commands, or None.
        self._resume: tuple[float, float] | None = None
        self.commanded_force_n = math.nan
        self.commanded_torque_nm = 0.0
        self.clamps = 0

    def _clamp(self, torque_nm: float) -> float:
        limit = self.limits.torque_limit_nm
        return max(-limit, min(limit, torque_nm))

    @property
    def stale_torque_nm(self) -> float:
        """Motor torque [N m] of ``stale_force_n``, clamped to ``torque_limit_nm``."""
        return self._clamp(self.geometry.motor_torque_nm(self.stale_force_n))

    def reconfigure(self, limits: CommandLimits) -> None:
        """Use ``limits`` from now on (the command in force is clamped to the new limit)."""
        self.limits = limits
        if self._command_s is not None:
            self.commanded_torque_nm = self._clamp(self.commanded_torque_nm)
        if self._resume is not None:
            self._resume = (self._resume[0], self._clamp(self._resume[1]))

    def command(self, winch_force_n: float, now_s: float) -> float:
        """Accept a command ``taubar_W`` [N] received at ``now_s``; return the motor torque."""
        if not math.isfinite(winch_force_n):
            raise ValueError(f'winch_force_n={winch_force_n!r}: must be finite')
        torque_nm = self.geometry.motor_torque_nm(winch_force_n)
        limit = self.limits.torque_limit_nm
        if not abs(torque_nm) <= limit:
            # A finite force can still overflow to an infinite torque: clamp it too.
            torque_nm = math.copysign(limit, torque_nm)
            self.clamps += 1
        resume_from = None
        if self._command_s is not None:
            applied, phase = self.output(now_s)
            if phase != 'ok':
                # Back from a stale command, or still on the way back: from what is applied.
                resume_from = applied
        self.commanded_force_n = float(winch_force_n)
        self.commanded_torque_nm = torque_nm
        self._command_s = float(now_s)
        self._resume = None if resume_from is None else (float(now_s), resume_from)
        return torque_nm

    def command_age_s(self, now_s: float) -> float:
        """Seconds since the last command (``inf`` before the first)."""
        return math.inf if self._command_s is None else now_s - self._command_s

    def _commanded_at(self, now_s: float) -> float:
        """The torque the last command gives at ``now_s`` (the ramp back, then the command)."""
        if self._resume is None:
            return self.commanded_torque_nm
        start_s, from_nm = self._resume
        return _approach(from_nm, self.commanded_torque_nm,
                         self.limits.ramp_rate_nm_s * max(0.0, now_s - start_s))

    def output(self, now_s: float) -> tuple[float, str]:
        """Motor torque to apply at ``now_s`` [N m] and the phase name (see the class)."""
        limits = self.limits
        if self._command_s is None:
            ramp_s = max(0.0, now_s - self._start_s)
            return (_approach(0.0, limits.safe_torque_nm, limits.ramp_rate_nm_s * ramp_s),
                    'waiting_command')
        age_s = now_s - self._command_s
        if age_s <= limits.command_timeout_s:
            torque_nm = self._commanded_at(now_s)
            return torque_nm, 'ok' if torque_nm == self.commanded_torque_nm else 'resume_ramp'
        held_nm = self._commanded_at(self._command_s + limits.command_timeout_s)
        ramp_s = age_s - limits.command_timeout_s - limits.hold_time_s
        if ramp_s <= 0.0:
            return held_nm, 'stale_hold'
        return (_approach(held_nm, self.stale_torque_nm, limits.ramp_rate_nm_s * ramp_s),
                'stale_ramp')


def next_deadline_s(deadline_s: float, period_s: float, now_s: float) -> float:
    """The first deadline of the grid ``deadline_s + k * period_s`` (k >= 1) after ``now_s`` [s].

    A cycle that ran late skips the deadlines it missed instead of running them back to back,
    so lateness never turns into a burst of requests, and the grid keeps its phase.
    """
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f'period_s={period_s!r}: must be finite and > 0')
    if not (math.isfinite(deadline_s) and math.isfinite(now_s)):
        raise ValueError(f'deadline_s={deadline_s!r}, now_s={now_s!r}: must be finite')
    missed = max(0, math.floor((now_s - deadline_s) / period_s))
    return deadline_s + (missed + 1) * period_s
