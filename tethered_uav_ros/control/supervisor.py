"""The control supervisor: modes, engagement and the step from an estimate to a command.

ROS-free and without a clock of its own: every call passes ``now_s``, the receive clock
(monotonic in the ``controller`` node, the simulated time in the in-process runner); the
estimates carry ``stamp_s`` on the sensors' clock, and the reference runs in ``t = stamp_s -
stamp at engage``. The node (:mod:`tethered_uav_ros.nodes.controller`) and the in-process
runner (:mod:`tethered_uav_ros.tools.closed_loop`) both drive one :class:`ControlSupervisor`,
so the two paths compute the same commands from the same inputs.

Modes (:class:`Mode`) and what each commands:

========================  ========================================================================
``DISENGAGED``            nothing (before engage, after disengage or a stop)
``PREARM_HOLD``           hover thrust ``m g``, zero body rates and torque, the winch at the
                          failsafe link force (a cable taut at ``force_min``)
``TRACKING``              the control law on the reference (estimate nominal)
``DEGRADED``              the control law on the reference; the estimate is degraded (the
                          estimator bridges a sensor gap, or re-converges after one)
``SAFE_HOLD``             no fresh estimate: the thrust that balances vertically the weight and
                          the last link-force feed-forward at the last valid estimate (blended
                          in from the last command), zero body rates and torque, the winch
                          holding that force
``FAILSAFE_HOLD``         the autopilot does not take the commands (it is armed but not in
                          OFFBOARD, or its stream through the bridge is stale): the winch goes
                          to the failsafe link force :func:`failsafe_link_force_n` (blended
                          in from the last command) so it no longer pulls against the
                          autopilot's own hold; thrust and rates as ``SAFE_HOLD`` with that
                          force, which is what the autopilot gets when it re-enters OFFBOARD
========================  ========================================================================

An engaged supervisor's mode follows from the situation of its inputs at every step
(:data:`MODE_OF`, the whole machine; the reason is kept apart in :attr:`ControlSupervisor.
reason`):

==================  ======================================================  =================
situation           inputs                                                  mode
==================  ======================================================  =================
``DISARMED``        ``hold_until_armed`` and the autopilot reports disarmed  ``PREARM_HOLD``
``DISARMED_STALE``  disarmed and no fresh estimate for ``stale_hold_s``       ``DISENGAGED``
``AUTOPILOT_LOST``  armed, and the autopilot's mode is known and not           ``FAILSAFE_HOLD``
                    OFFBOARD, or its stream is stale (``stream_timeout_s``)
``NOMINAL``         armed, fresh estimate (and platform), not degraded       ``TRACKING``
``DEGRADED``        armed, fresh estimate flagged degraded by the estimator  ``DEGRADED``
``STALE``           armed, no fresh estimate or (required) platform          ``SAFE_HOLD``
==================  ======================================================  =================

Transitions with an entry action (:data:`ENTRY_ACTIONS`; all others only change the mode):

- ``PREARM_HOLD -> TRACKING / DEGRADED`` (armed): the reference ramps in from the outputs as
  estimated (:meth:`~tethered_uav_ros.control.reference_manager.ReferenceManager.ramp_in`),
  the compensator starts at the hover thrust (no thrust jump). If that is not possible the
  supervisor stops (``DISENGAGED``), as before any flight.
- ``TRACKING / DEGRADED / PREARM_HOLD -> SAFE_HOLD``: the hold is computed from the last valid
  estimate and the last link-force feed-forward, and blended in from the last command over
  ``safe_hold_blend_s``. It streams for as long as the estimate stays away: the vehicle keeps
  flying and the link taut, and PX4 stays in OFFBOARD.
- ``SAFE_HOLD -> TRACKING`` (a fresh, nominal estimate): tracking resumes without a new
  engage: the reference is replanned from the outputs and their derivatives as estimated
  now (the DFL's own: values, rates and, with the compensator the resume starts, the 2nd
  and 3rd derivatives of the link length and angles; so the law's error starts at zero), an
  offset fading out C4 into the plan, which went on during the hold
  (:meth:`~tethered_uav_ros.control.reference_manager.ReferenceManager.rebase`, stretched in
  time when the state is far), and the compensator restarts at the held thrust. While a hold
  waits, :meth:`ControlSupervisor.resume_replan` says whether such a replan from the newest
  estimate is feasible (what the mission's OFFBOARD re-entry asks of a state far from the
  plan). If no feasible rebase exists the hold goes on
  (retried every :data:`RESUME_RETRY_S`). A fresh but degraded estimate (``SAFE_HOLD ->
  DEGRADED``) keeps the hold: after a withheld gap the estimator reports its estimate as
  ``recovering`` while the observer re-converges, and a rebase on that transient would make
  the vehicle track it.
- ``PREARM_HOLD -> DISENGAGED`` (disarmed, no estimate for ``stale_hold_s``): the pre-arm
  stream stops, so the autopilot cannot be armed into a dead estimator.
- ``TRACKING / DEGRADED / SAFE_HOLD / PREARM_HOLD -> FAILSAFE_HOLD``: the autopilot's own
  failsafe flies the vehicle (PX4's Hold: position and altitude where it began) and the
  controller's commands do not reach it or are ignored. A winch still pulling the tension
  of the reference would drag the vehicle down the link against that hold (measured in
  SITL before this mode: 2.97 m below the anchor after a 1.5 s bridge stall); so the hold is
  computed as ``SAFE_HOLD``'s but with the failsafe link force, the winch blends to it over
  ``safe_hold_blend_s``, and the commands keep streaming (the autopilot needs a fresh
  stream before it may re-enter OFFBOARD). ``FAILSAFE_HOLD -> TRACKING`` (OFFBOARD again,
  the stream and a nominal estimate fresh) is the resume of ``SAFE_HOLD -> TRACKING``;
  ``FAILSAFE_HOLD -> SAFE_HOLD`` (the autopilot back, the estimate not) keeps the failsafe
  hold's values.

The operation's phases (a take-off from the platform, the tethered flight, a landing back on
it; :mod:`tethered_uav_ros.control.operation_host`) live inside the law modes: given an
:class:`~tethered_uav_ros.control.operation_host.OperationHost`, ``TRACKING`` and
``DEGRADED`` command what the host decides (a flat-output reference for its ``y^a`` or
``y^b`` law, or a direct command on the feet) instead of the reference manager's plan; the
arming starts the host's phase machine (no ramp-in: the vehicle stands on the surface); the
pre-arm hold and a safe hold while the vehicle stands on its feet command idle thrust with
the winch holding the hold tension (the hover thrust of the ordinary holds would lift it
off blind); a resume re-engages the host's law. The mode machine is unchanged.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from tethered_uav_ros.control.base import Command
from tethered_uav_ros.control.extended_model import OUTPUT_SETS
from tethered_uav_ros.control.reference_manager import (Decision, ReferenceConfig,
                                                        ReferenceManager, ReferenceOffsets)
from tethered_uav_ros.core.flatness import FlatnessMap
from tethered_uav_ros.core.model import TetherState, hold_thrust_n, quasi_static_force_w
from tethered_uav_ros.core.outputs import measured_outputs, measured_values, tracking_error
from tethered_uav_ros.core.params import SystemParams, failsafe_link_force_n
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import check_fields, param, require

#: An estimate stamped less than this many control periods after the last stepped one is
#: skipped (the step rate stays at most rate_hz; a quarter period of stamp jitter is taken).
MIN_STEP_PERIODS = 0.75
#: Weight of a new estimate interval in the running mean that is the controller's dt.
DT_WEIGHT = 0.1
#: Estimate intervals longer than this many times ``max(control period, dt)`` are gaps, not
#: the estimate rate (and never longer than the estimate timeout).
MAX_INTERVAL_PERIODS = 3.0
#: With a stale estimate the watchdog steps when no step ran for this many control periods.
WATCHDOG_PERIODS = 1.5
#: A resume that found no feasible rebase is tried again after this long [s].
RESUME_RETRY_S = 1.0
#: :meth:`ControlSupervisor.resume_replan` plans again at most this often [s] (a plan is a
#: few milliseconds of feasibility checks; the diagnostics that report it run at ~1 Hz).
REPLAN_CHECK_S = 0.5
#: The planar output set (Sect. 4.6.4).
PLANAR_NAMES = ('elevation', 'thrust_angle')


class Mode(str, enum.Enum):
    """What the supervisor commands (module docstring)."""

    DISENGAGED = 'disengaged'
    PREARM_HOLD = 'prearm_hold'
    TRACKING = 'tracking'
    DEGRADED = 'degraded'
    SAFE_HOLD = 'safe_hold'
    FAILSAFE_HOLD = 'failsafe_hold'


class Situation(str, enum.Enum):
    """What the inputs say at a step of an engaged supervisor (module docstring)."""

    DISARMED = 'disarmed'
    DISARMED_STALE = 'disarmed_stale'
    NOMINAL = 'nominal'
    DEGRADED = 'degraded'
    STALE = 'stale'
    AUTOPILOT_LOST = 'autopilot_lost'


#: The mode machine: the mode of an engaged supervisor in each situation.
MODE_OF = {Situation.DISARMED: Mode.PREARM_HOLD, Situation.DISARMED_STALE: Mode.DISENGAGED,
           Situation.NOMINAL: Mode.TRACKING, Situation.DEGRADED: Mode.DEGRADED,
           Situation.STALE: Mode.SAFE_HOLD, Situation.AUTOPILOT_LOST: Mode.FAILSAFE_HOLD}
#: Modes in which the control law tracks the reference.
LAW_MODES = frozenset({Mode.TRACKING, Mode.DEGRADED})
#: Entry actions ``(from, to) -> method name``; each returns the mode actually entered.
ENTRY_ACTIONS = {
    (Mode.PREARM_HOLD, Mode.TRACKING): '_start_tracking',
    (Mode.PREARM_HOLD, Mode.DEGRADED): '_start_tracking',
    (Mode.SAFE_HOLD, Mode.TRACKING): '_resume',
    (Mode.SAFE_HOLD, Mode.DEGRADED): '_hold_until_nominal',
    (Mode.TRACKING, Mode.SAFE_HOLD): '_enter_safe_hold',
    (Mode.DEGRADED, Mode.SAFE_HOLD): '_enter_safe_hold',
    (Mode.PREARM_HOLD, Mode.SAFE_HOLD): '_enter_safe_hold',
    (Mode.PREARM_HOLD, Mode.DISENGAGED): '_stop_stale_before_arming',
    (Mode.TRACKING, Mode.DISENGAGED): '_stop_stale_before_arming',
    (Mode.DEGRADED, Mode.DISENGAGED): '_stop_stale_before_arming',
    (Mode.SAFE_HOLD, Mode.DISENGAGED): '_stop_stale_before_arming',
    (Mode.TRACKING, Mode.FAILSAFE_HOLD): '_enter_failsafe_hold',
    (Mode.DEGRADED, Mode.FAILSAFE_HOLD): '_enter_failsafe_hold',
    (Mode.SAFE_HOLD, Mode.FAILSAFE_HOLD): '_enter_failsafe_hold',
    (Mode.PREARM_HOLD, Mode.FAILSAFE_HOLD): '_enter_failsafe_hold',
    (Mode.FAILSAFE_HOLD, Mode.TRACKING): '_resume',
    (Mode.FAILSAFE_HOLD, Mode.DEGRADED): '_hold_until_nominal',
    (Mode.FAILSAFE_HOLD, Mode.DISENGAGED): '_stop_stale_before_arming',
}
#: The command of each engaged mode: ``mode -> method name``.
COMMANDS = {Mode.PREARM_HOLD: '_prearm_command', Mode.TRACKING: '_law_command',
            Mode.DEGRADED: '_law_command', Mode.SAFE_HOLD: '_safe_hold_command',
            Mode.FAILSAFE_HOLD: '_safe_hold_command'}
#: ``engage(link_force_estimate=...)`` default: the link force of the current estimate.
FROM_ESTIMATE = object()
#: The autopilot's mode name in which it takes the controller's commands.
OFFBOARD = 'OFFBOARD'
#: After a stale autopilot stream, a mode older than the stream's return is confirmed only
#: this long after it [s]: the mode is latched and changes with PX4's 1 Hz HEARTBEAT, so
#: the OFFBOARD of before the stall may be outdated for up to a heartbeat period.
MODE_CONFIRM_S = 1.5


def output_of(names: Sequence[str]) -> str:
    """The output set (``a``, ``b``, ``c``, ``fixed``, ``planar``) whose channels are ``names``."""
    names = tuple(names)
    if names == PLANAR_NAMES:
        return 'planar'
    for output, channels in OUTPUT_SETS.items():
        if tuple(channels) == names:
            return output
    raise ValueError(f'output channels {names}: not an output set of Table 4.4')


@dataclass(frozen=True)
class SupervisorConfig:
    """Settings of :class:`ControlSupervisor` (the controller node's parameters).

    Each field carries its parameter's spec (``core.specs.param``: name, unit, bound, whether
    it is tunable), checked on creation; the controller node declares its parameters from
    these fields, so each bound is written here only.

    Attributes:
        rate_hz: largest step rate [Hz] and the start value of ``dt = 1 / rate_hz``
            (``rate_hz``).
        estimate_timeout_s: age [s] after which the estimate is stale
            (``stale_timeout.estimate_s``).
        platform_timeout_s: age [s] after which the platform is stale
            (``stale_timeout.platform_s``).
        platform_required: command only with a fresh platform (``platform_required``; false:
            a platform at rest at the origin until the first one).
        hold_until_armed: the pre-arm hold while disarmed (``hold_until_armed``).
        stale_hold_s: while disarmed, how long the pre-arm hold streams without a fresh
            estimate before the supervisor stops [s] (``stale_hold_s``).
        safe_hold_blend_s: the safe hold's blend from the last command to the hold [s]
            (``safe_hold.blend_s``; 0 = at once).
        every_estimate: step on every new estimate (``step_every_estimate``): no rate bound
            (control on every IMU sample with an estimator publishing each one); ``rate_hz``
            then only starts ``dt``.
        stream_timeout_s: age [s] of the autopilot's stream (the bridge's ``mavlink/imu/raw``)
            after which the autopilot is taken as flying its own failsafe
            (``failsafe.stream_timeout_s``); the ``FAILSAFE_HOLD``. Set it to PX4's
            ``COM_OF_LOSS_T`` (1 s by default): until then PX4 keeps flying the last setpoint
            it got, which balances the link force of before; a winch going slack earlier
            pushes the vehicle away (measured in a 2 s link cut with 0.5 s: the elevation
            rose from 0.80 to 1.21 rad before PX4's hold began).
        reference: :class:`~tethered_uav_ros.control.reference_manager.ReferenceConfig`.
    """

    rate_hz: float = param(100.0, description='largest control rate (steps follow the '
                           'estimates; dt about 1/rate_hz)', unit='Hz', min=1.0, max=1000.0)
    estimate_timeout_s: float = param(0.1, description='age after which the estimate is stale '
                                      '(safe hold)', unit='s', min=1e-3, max=60.0,
                                      name='stale_timeout.estimate_s', tunable=True)
    platform_timeout_s: float = param(0.5, description='age after which platform/odom is '
                                      'stale', unit='s', min=1e-3, max=60.0,
                                      name='stale_timeout.platform_s', tunable=True)
    platform_required: bool = param(True, description='command only with fresh platform/odom '
                                    '(false: a platform at rest at the origin until the first '
                                    'one)', unit='bool')
    hold_until_armed: bool = param(True, description='while mavlink/armed is false, stream the '
                                   'hold command (hover thrust, zero rates, the winch at the '
                                   'failsafe link force) '
                                   'instead of tracking; tracking starts on arming',
                                   unit='bool')
    stale_hold_s: float = param(0.5, description='while disarmed: how long the pre-arm hold '
                                'streams without a fresh estimate before the node stops '
                                'commanding (in the air the safe hold never stops)', unit='s',
                                min=0.0, max=10.0, tunable=True)
    safe_hold_blend_s: float = param(0.5, description='blend of the safe hold from the last '
                                     'command to the hold thrust and winch force', unit='s',
                                     min=0.0, max=10.0, name='safe_hold.blend_s', tunable=True)
    every_estimate: bool = param(False, description='step on every new estimate, without the '
                                 'rate_hz bound (control on every IMU sample with the '
                                 "estimator's publish_every_imu_sample); rate_hz then only "
                                 'starts dt', unit='bool', name='step_every_estimate')
    stream_timeout_s: float = param(1.0, description='age of the autopilot stream '
                                    '(mavlink/imu/raw) after which the autopilot is taken as '
                                    "flying its own failsafe (set it to PX4's COM_OF_LOSS_T): "
                                    'the failsafe hold, the winch at the failsafe link force',
                                    unit='s', min=1e-3, max=60.0,
                                    name='failsafe.stream_timeout_s', tunable=True)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)

    def __post_init__(self) -> None:
        check_fields(self)
        require(isinstance(self.reference, ReferenceConfig), 'reference', self.reference,
                'must be a ReferenceConfig')


@dataclass(frozen=True, eq=False)
class StateEstimate:
    """The state estimate the controller steps on.

    Attributes:
        stamp_s: its time on the sensors' clock [s].
        state: ``(q, q', R_R, omega_R)``.
        link_force_n: ``f_L`` [N] (positive = tension) or ``None`` when not estimated.
        degraded_by: why the estimate is degraded (``estimator/health``): the estimator's
            inputs whose gap its prediction bridges, or ``recovering``; empty: nominal.
    """

    stamp_s: float
    state: TetherState
    link_force_n: float | None = None
    degraded_by: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        stamp = float(self.stamp_s)
        if not math.isfinite(stamp):
            raise ValueError(f'StateEstimate.stamp_s={stamp!r}: must be finite')
        object.__setattr__(self, 'stamp_s', stamp)
        if self.link_force_n is not None:
            force = float(self.link_force_n)
            if not math.isfinite(force):
                raise ValueError(f'StateEstimate.link_force_n={force!r}: must be finite or '
                                 'None')
            object.__setattr__(self, 'link_force_n', force)
        object.__setattr__(self, 'degraded_by', tuple(self.degraded_by))

    @property
    def degraded(self) -> bool:
        """Whether the estimator flagged this estimate as degraded."""
        return bool(self.degraded_by)


@dataclass(frozen=True)
class Event:
    """Something the adapter should log: ``level`` ``info``, ``warn`` or ``error``."""

    level: str
    text: str


class SupervisorOutput:
    """One step's command and what to report with it.

    Attributes:
        stamp_s: the stamp of the estimate it was computed from [s].
        t_s: the reference time of the step [s].
        mode: the mode that produced it.
        command: the :class:`~tethered_uav_ros.control.base.Command` (status ``hold`` in the
            hold modes).
        reference: rows value and rate of the reference at ``t_s``, one column per channel.
        error, error_rate: ``reference - measured`` and its rate on the estimate (angles
            wrapped; NaN where a rate is not measured).

    ``reference``, ``error`` and ``error_rate`` are computed on first access, from the jet
    the law used (a hold evaluates the reference only then): an adapter that publishes them
    decimated pays nothing for the other steps (issue 10).
    """

    def __init__(self, stamp_s: float, t_s: float, mode: Mode, command: Command,
                 reference: Callable[[], np.ndarray], measured: Callable[[], dict],
                 names: tuple[str, ...]) -> None:
        self.stamp_s, self.t_s, self.mode, self.command = stamp_s, t_s, mode, command
        self._reference_of, self._measured_of, self._names = reference, measured, names

    @functools.cached_property
    def reference(self) -> np.ndarray:
        """Rows value and rate of the reference at ``t_s``."""
        return self._reference_of()

    @functools.cached_property
    def _errors(self) -> tuple[np.ndarray, np.ndarray]:
        return tracking_error(self._names, self.reference, self._measured_of())

    @property
    def error(self) -> np.ndarray:
        """``reference - measured`` (angles wrapped)."""
        return self._errors[0]

    @property
    def error_rate(self) -> np.ndarray:
        """The rate of :attr:`error` (NaN where a rate is not measured)."""
        return self._errors[1]


@dataclass(frozen=True)
class _SafeHold:
    """A safe hold: from the last command to the hold values over the blend time."""

    start_s: float
    thrust_from_n: float
    thrust_n: float
    winch_from_n: float | None
    winch_n: float | None


class ControlSupervisor:
    """Modes, engagement, dt, references and holds around one controller (module docstring).

    Args:
        params: the system parameters.
        controller: a controller of Table 4.4 (``engage``, ``update``, ``output_names``).
        config: :class:`SupervisorConfig`.
        flatness_map: the flatness map of the controller's output set (built when needed
            if not given; the hierarchical controller's own map is used when it has one).
        operation: an :class:`~tethered_uav_ros.control.operation_host.OperationHost` whose
            phases the law modes command (module docstring), or ``None``.
    """

    def __init__(self, params: SystemParams, controller, config: SupervisorConfig | None = None,
                 flatness_map: FlatnessMap | None = None, operation=None) -> None:
        self.params = params
        #: The operation's phases (:class:`~tethered_uav_ros.control.operation_host.
        #: OperationHost`), or ``None``: references only.
        self.operation = operation
        self.controller = controller
        self.config = config if config is not None else SupervisorConfig()
        self.names = tuple(controller.output_names)
        self.output = output_of(self.names)
        if flatness_map is None:
            flatness_map = getattr(controller, 'flatness_map', None)
        self.reference = ReferenceManager(params, self.names, self.output, flatness_map,
                                          self.config.reference)
        vehicle = params.vehicle
        #: The pre-arm hold's thrust: the weight, which holds the level vehicle with a slack
        #: link (the state it is released into), clipped to what the rotors can give.
        self.hover_thrust_n = min(max(vehicle.mass_kg * params.gravity_m_s2,
                                      vehicle.thrust_min_n), vehicle.thrust_max_n)
        self._active = params.actuator.mode == 'active'
        self.mode = Mode.DISENGAGED
        self.reason = 'not engaged'
        #: The autopilot's armed state as the adapter knows it (the node's mavlink/armed).
        self.armed = True
        #: The autopilot's mode name (the node's mavlink/mode); None: not known, not judged.
        self.autopilot_mode: str | None = None
        self._mode_at_s = -math.inf
        self._stream_at_s: float | None = None
        self._stream_back_at_s = -math.inf
        self.platform = PlatformState.static()
        self._platform_at_s = -math.inf
        self.estimate: StateEstimate | None = None
        self._estimate_at_s = -math.inf
        self._epoch_s = 0.0
        self._period_s = 1.0 / self.config.rate_hz
        self.dt_s = self._period_s
        self._stepped_stamp_s = -math.inf
        self._stepped_at_s = -math.inf
        self._stepped: StateEstimate | None = None
        self.watchdog_steps = 0
        self.last_command: Command | None = None
        self.last_law_command: Command | None = None
        self._basis: tuple[StateEstimate, PlatformState, np.ndarray] | None = None
        self._hold: _SafeHold | None = None
        self._resume_after_s = -math.inf
        self._resume_failure = ''
        self._replan_check = (-math.inf, '')
        self._events: list[Event] = []

    # --- run-time changes -------------------------------------------------------------------

    def configure(self, config: SupervisorConfig) -> None:
        """New settings from the next step on (the node's live tuning).

        Timeouts, holds and the transition duration may change; ``rate_hz`` may not (``dt``
        and the step rate bound are set up from it). A safe hold in progress keeps its blend
        start and values, so the command does not jump.
        """
        for name in ('rate_hz', 'every_estimate'):
            if getattr(config, name) != getattr(self.config, name):
                raise ValueError(f'SupervisorConfig.{name}={getattr(config, name)!r}: cannot '
                                 f'change at run time (is {getattr(self.config, name)!r})')
        self.config = config
        self.reference.config = config.reference

    def set_link_force_bounds(self, params: SystemParams) -> None:
        """New ``link.force_min`` / ``link.force_max`` for the reference checks and the hold.

        ``params`` must equal the current parameters but for those two bounds (the model of
        the law and of the flatness map does not contain them, so nothing is rebuilt). New
        references and the next safe hold use them; the reference in force is kept.
        """
        current = self.params
        same = replace(params, link=replace(params.link, force_min_n=current.link.force_min_n,
                                            force_max_n=current.link.force_max_n))
        # repr: the parameters hold numpy arrays, whose == is elementwise.
        if repr(same) != repr(current):
            raise ValueError('set_link_force_bounds: only link.force_min and link.force_max '
                             'may differ from the parameters in force')
        self.params = params
        self.reference.set_params(params)

    # --- inputs ----------------------------------------------------------------------------

    @property
    def engaged(self) -> bool:
        """Whether the supervisor commands (any mode but DISENGAGED)."""
        return self.mode is not Mode.DISENGAGED

    def on_platform(self, now_s: float, platform: PlatformState) -> None:
        """A new platform state, received at ``now_s``."""
        self.platform = platform
        self._platform_at_s = now_s

    def on_autopilot_mode(self, mode: str, now_s: float = -math.inf) -> None:
        """The autopilot's mode name (``OFFBOARD``, ``AUTO.LOITER``, ...) received at ``now_s``."""
        self.autopilot_mode = str(mode)
        self._mode_at_s = now_s

    def on_autopilot_stream(self, now_s: float) -> None:
        """A message of the autopilot's stream arrived at ``now_s`` (its link is alive).

        Before the first call the stream is not judged (a set-up without an autopilot).
        """
        if (self._stream_at_s is not None
                and now_s - self._stream_at_s > self.config.stream_timeout_s):
            self._stream_back_at_s = now_s
        self._stream_at_s = now_s

    def autopilot_lost(self, now_s: float) -> str:
        """Empty when the autopilot takes the commands as far as known, else the reason."""
        if self.autopilot_mode is not None and self.autopilot_mode != OFFBOARD:
            return f'autopilot in {self.autopilot_mode}, not {OFFBOARD}'
        if (self._stream_at_s is not None
                and now_s - self._stream_at_s > self.config.stream_timeout_s):
            return (f'autopilot stream stale ({now_s - self._stream_at_s:.2f} s > '
                    f'stream_timeout_s {self.config.stream_timeout_s:g} s: bridge or link '
                    'stalled)')
        if (self.autopilot_mode is not None and self._mode_at_s < self._stream_back_at_s
                and now_s - self._stream_back_at_s < MODE_CONFIRM_S):
            return (f'autopilot stream back after a stall, mode {self.autopilot_mode} not '
                    f'confirmed yet (for {MODE_CONFIRM_S:g} s or a new mode)')
        return ''

    def waiting_for_offboard(self, now_s: float) -> bool:
        """In ``FAILSAFE_HOLD`` only because the autopilot is not in OFFBOARD.

        The stream and a nominal estimate are fresh: OFFBOARD again resumes tracking at the
        next estimate (what the mission's re-entry waits for).
        """
        return (self.mode is Mode.FAILSAFE_HOLD and self.autopilot_mode not in (None, OFFBOARD)
                and not self.stale_reason(now_s) and not self.estimate.degraded
                and (self._stream_at_s is None
                     or now_s - self._stream_at_s <= self.config.stream_timeout_s))

    def resume_replan(self, now_s: float) -> str:
        """Empty if resuming from the newest estimate now has a feasible replan, else why not.

        Asked while a hold waits for the autopilot (:meth:`waiting_for_offboard`; the
        mission's OFFBOARD re-entry reads it from the node's diagnostics): the replan
        :meth:`~tethered_uav_ros.control.reference_manager.ReferenceManager.plan_rebase` of
        the resume, from the estimate's outputs and rates, planned and checked but not taken
        (the resume plans again from the estimate it steps on). Computed at most every
        :data:`REPLAN_CHECK_S` and kept until then.
        """
        if self.mode not in (Mode.SAFE_HOLD, Mode.FAILSAFE_HOLD) or self.estimate is None:
            return f'not holding (mode {self.mode.value})'
        if self.operation is not None:
            return ''
        cached_at, reason = self._replan_check
        if now_s - cached_at < REPLAN_CHECK_S:
            return reason
        measured = self._measured(self.estimate)
        derivatives = self._derivatives(self.estimate, measured, self._blend(now_s)[0])
        replan = self.reference.plan_rebase(measured_values(self.names, measured), self.t_now(),
                                            self.platform, derivatives)
        reason = replan.reason and f'no feasible replan from the estimate: {replan.reason}'
        self._replan_check = (now_s, reason)
        return reason

    def on_estimate(self, now_s: float, estimate: StateEstimate) -> SupervisorOutput | None:
        """A new estimate, received at ``now_s``: the step, unless too soon or disengaged.

        Estimates not newer than the last one are ignored. ``dt`` is the running mean
        (weight :data:`DT_WEIGHT`) of the intervals between stepped stamps: the time each
        command was actually held, over which the law integrates its compensator. An
        interval shorter than :data:`MIN_STEP_PERIODS` control periods is skipped (unless
        ``every_estimate``); one longer than :data:`MAX_INTERVAL_PERIODS` times the larger
        of the control period and the current ``dt`` (and than ``estimate_timeout_s``) is a
        gap, a stall, and left out of the mean. The threshold follows ``dt``: with estimates
        slower than ``rate_hz`` and jittering (250 Hz asked, ~95 Hz delivered on a loaded
        machine, intervals of 4-30 ms) a threshold of 3 control periods kept only the short
        intervals, ``dt`` was half the held time and the compensator integrated at half
        speed (a 30 cm oscillation in length after the release in a SITL flight).
        """
        if self.estimate is not None and estimate.stamp_s <= self.estimate.stamp_s:
            return None
        self.estimate, self._estimate_at_s = estimate, now_s
        if not self.engaged:
            return None
        interval_s = estimate.stamp_s - self._stepped_stamp_s
        if not self.config.every_estimate and interval_s < MIN_STEP_PERIODS * self._period_s:
            return None
        gap_s = min(MAX_INTERVAL_PERIODS * max(self._period_s, self.dt_s),
                    self.config.estimate_timeout_s)
        if interval_s <= gap_s:
            self.dt_s += DT_WEIGHT * (interval_s - self.dt_s)
        self._stepped_stamp_s = estimate.stamp_s
        self._stepped = estimate
        return self._step(now_s, estimate)

    def on_watchdog(self, now_s: float) -> SupervisorOutput | None:
        """Step without a new estimate, only once the estimate is stale (issue 10).

        While estimates arrive within ``estimate_timeout_s`` every step follows one (a late
        estimate is waited for, never stepped early on an old one: under load extra steps
        would feed the overload). Once it is stale, the watchdog steps when none ran for
        :data:`WATCHDOG_PERIODS` periods, on the estimate of the last step: the stale logic
        runs (the safe hold, or the pre-arm hold's stop) and the hold keeps streaming.
        """
        if not self.engaged or now_s - self._estimate_at_s <= self.config.estimate_timeout_s:
            return None
        if now_s - self._stepped_at_s < WATCHDOG_PERIODS * self._period_s:
            return None
        return self.step_again(now_s)

    def step_again(self, now_s: float) -> SupervisorOutput | None:
        """Step now on the estimate of the last step (counted in ``watchdog_steps``)."""
        if not self.engaged:
            return None
        self.watchdog_steps += 1
        return self._step(now_s, self.estimate if self._stepped is None else self._stepped)

    def drain_events(self) -> list[Event]:
        """The events since the last call, oldest first."""
        events, self._events = self._events, []
        return events

    def stale_reason(self, now_s: float) -> str:
        """Empty when the estimate (and the required platform) is fresh, else the reason."""
        if self.estimate is None or now_s - self._estimate_at_s > self.config.estimate_timeout_s:
            return 'no fresh estimate (tether/state)'
        if (self.config.platform_required
                and now_s - self._platform_at_s > self.config.platform_timeout_s):
            return 'no fresh platform/odom'
        return ''

    def estimate_age_s(self, now_s: float) -> float:
        """Seconds since the last estimate arrived (``inf`` before the first)."""
        return now_s - self._estimate_at_s

    def platform_age_s(self, now_s: float) -> float:
        """Seconds since the last platform state arrived (``inf`` before the first)."""
        return now_s - self._platform_at_s

    # --- engage ----------------------------------------------------------------------------

    def engage(self, now_s: float, *, plan=None, thrust_n: float | None = None,
               link_force_estimate=FROM_ESTIMATE) -> tuple[bool, str]:
        """Start commanding: ``(success, message)``.

        Needs a fresh estimate (and platform, if required); a degraded one is taken (the
        pre-arm hold does not use it, and tracking on it is the ``DEGRADED`` mode). The reference
        becomes the current outputs held (the link force clipped into its bounds, checked for
        feasibility) or, given, ``plan`` (a trajectory of the output channels, taken as
        checked); its time starts at the estimate's stamp. Disarmed (``hold_until_armed``):
        the pre-arm hold until the arming. Else the controller's compensator is initialised
        from the estimate (``thrust_n``: the thrust commanded until now, if known;
        ``link_force_estimate``: ``f_L`` [N] for it, by default the estimate's).
        """
        if self.engaged:
            return True, 'already engaged'
        stale = self.stale_reason(now_s)
        if stale:
            return False, f'cannot engage: {stale}'
        estimate = self.estimate
        measured = self._measured(estimate)
        values = measured_values(self.names, measured)
        if self.operation is not None:
            return self._engage_operation(estimate)
        if plan is None:
            reason = self.reference.hold(values, 0.0, self.platform)
            if reason:
                return False, f'cannot engage: {reason}'
        else:
            self.reference.set_plan(plan)
        self._epoch_s = estimate.stamp_s
        self.dt_s = self._period_s
        self._stepped_stamp_s, self._stepped = -math.inf, None
        self._hold, self._basis = None, None
        self.last_command = self.last_law_command = None
        held = self.reference.values(0.0)
        outputs = dict(zip(self.names, np.round(held, 4).tolist()))
        if self._prearm():
            self.mode = Mode.PREARM_HOLD
            self.reason = 'waiting for mavlink/armed'
            message = (f'engaged: pre-arm hold (thrust {self.hover_thrust_n:.3g} N, zero '
                       f'rates) until mavlink/armed; then tracking from {outputs}')
        else:
            force = (estimate.link_force_n if link_force_estimate is FROM_ESTIMATE
                     else link_force_estimate)
            self.controller.engage(0.0, estimate.state, self.platform,
                                   link_force_estimate=force, thrust_n=thrust_n)
            self.mode = Mode.DEGRADED if estimate.degraded else Mode.TRACKING
            self.reason = 'estimate nominal' if not estimate.degraded else (
                'estimate degraded: ' + ', '.join(estimate.degraded_by))
            message = f'engaged: holding {outputs}' if plan is None else (
                f'engaged: tracking the plan from {outputs}')
        self._events.append(Event('info', message))
        return True, message

    def _engage_operation(self, estimate: StateEstimate) -> tuple[bool, str]:
        """Engage with the operation's phases: no reference is held (module docstring)."""
        self._epoch_s = estimate.stamp_s
        self.dt_s = self._period_s
        self._stepped_stamp_s, self._stepped = -math.inf, None
        self._hold, self._basis = None, None
        self.last_command = self.last_law_command = None
        phase = self.operation.phase.value
        if self._prearm():
            self.mode = Mode.PREARM_HOLD
            self.reason = 'waiting for mavlink/armed'
            message = (f'engaged: operation in {phase}; pre-arm hold on the surface (idle '
                       'thrust, the winch at the hold tension) until mavlink/armed')
        else:
            self.operation.reengage()
            self.mode = Mode.DEGRADED if estimate.degraded else Mode.TRACKING
            self.reason = 'estimate nominal' if not estimate.degraded else (
                'estimate degraded: ' + ', '.join(estimate.degraded_by))
            message = f'engaged: the operation commands (phase {phase})'
        self._events.append(Event('info', message))
        return True, message

    def disengage(self, why: str = 'disengaged by request') -> bool:
        """Stop commanding; returns whether it was engaged."""
        was = self.engaged
        if was:
            self._events.append(Event('warn', f'{why}: the controller stops commanding'))
        self.mode, self.reason = Mode.DISENGAGED, why
        self._hold = None
        return was

    # --- references ------------------------------------------------------------------------

    def t_now(self) -> float:
        """The reference time of the newest estimate [s]."""
        return self.estimate.stamp_s - self._epoch_s

    def setpoint(self, values: np.ndarray) -> Decision:
        """``reference/setpoint``: one value per channel, NaN keeps it (reference manager)."""
        if not self.engaged:
            return self.reference.reject('reference/setpoint',
                                         'not engaged (call controller/engage first)')
        return self.reference.setpoint(values, self.t_now(), self.platform)

    def trajectory(self, joints: Sequence[str], times_s: np.ndarray, values: np.ndarray,
                   stamp_s: float) -> Decision:
        """``reference/trajectory``: times relative to ``stamp_s`` (0: the newest estimate)."""
        if not self.engaged:
            return self.reference.reject('reference/trajectory',
                                         'not engaged (call controller/engage first)')
        t = self.t_now()
        t0 = stamp_s - self._epoch_s if stamp_s > 0.0 else t
        return self.reference.trajectory(joints, times_s, values, t0, t, self.platform)

    def set_reference_offsets(self, offsets: ReferenceOffsets, dry_run: bool = False) -> Decision:
        """``reference_offset.*``: new offsets of the reference from the newest estimate's time.

        Engaged, they move C4 and the offset reference is checked (reference manager);
        ``dry_run`` only answers. :raises InvalidParameterError: a non-zero offset of a
        channel the output set lacks.
        """
        values = offsets.values(self.names)
        t = self.t_now() if self.engaged and self.estimate is not None else None
        return self.reference.set_offsets(values, t, self.platform, dry_run)

    # --- the step --------------------------------------------------------------------------

    def _prearm(self) -> bool:
        return self.config.hold_until_armed and not self.armed

    def _stale_since_s(self, now_s: float) -> float:
        """When the estimate (or the required platform) turned stale [s] (receive clock)."""
        since = []
        if now_s - self._estimate_at_s > self.config.estimate_timeout_s:
            since.append(self._estimate_at_s + self.config.estimate_timeout_s)
        if (self.config.platform_required
                and now_s - self._platform_at_s > self.config.platform_timeout_s):
            since.append(self._platform_at_s + self.config.platform_timeout_s)
        return min(since)

    def _situation(self, now_s: float) -> Situation:
        stale = self.stale_reason(now_s)
        if self._prearm():
            if stale and now_s - self._stale_since_s(now_s) > self.config.stale_hold_s:
                self.reason = f'{stale} for more than stale_hold_s while disarmed'
                return Situation.DISARMED_STALE
            self.reason = 'waiting for mavlink/armed' + (f'; {stale}' if stale else '')
            return Situation.DISARMED
        lost = self.autopilot_lost(now_s)
        if lost:
            self.reason = lost + (f'; {stale}' if stale else '')
            return Situation.AUTOPILOT_LOST
        if stale:
            self.reason = stale
            return Situation.STALE
        if self.estimate.degraded:
            self.reason = 'estimate degraded: ' + ', '.join(self.estimate.degraded_by)
            return Situation.DEGRADED
        self.reason = 'estimate nominal'
        return Situation.NOMINAL

    def _step(self, now_s: float, estimate: StateEstimate) -> SupervisorOutput | None:
        self._stepped_at_s = now_s
        if not self.engaged:
            return None
        wanted = MODE_OF[self._situation(now_s)]
        if wanted is not self.mode:
            action = ENTRY_ACTIONS.get((self.mode, wanted))
            entered = wanted if action is None else getattr(self, action)(now_s, estimate,
                                                                          wanted)
            if entered is not self.mode:
                self._note_transition(self.mode, entered)
                self.mode = entered
        if not self.engaged:
            return None
        output = getattr(self, COMMANDS[self.mode])(now_s, estimate)
        self.last_command = output.command
        return output

    def _note_transition(self, old: Mode, new: Mode) -> None:
        if old in LAW_MODES and new is Mode.PREARM_HOLD:
            self._events.append(Event('warn', 'disarmed while tracking: back to the pre-arm '
                                      'hold'))
        elif {old, new} == set(LAW_MODES):
            level = 'warn' if new is Mode.DEGRADED else 'info'
            self._events.append(Event(level, f'{old.value} -> {new.value}: {self.reason}'))
        elif old is Mode.SAFE_HOLD and new is Mode.PREARM_HOLD:
            self._events.append(Event('warn', 'disarmed in the safe hold: back to the pre-arm '
                                      'hold'))

    def _measured(self, estimate: StateEstimate) -> dict:
        return measured_outputs(self.names, estimate.state, self.platform.rotation_wc,
                                estimate.link_force_n)

    def _derivatives(self, estimate: StateEstimate, measured: dict,
                     thrust_n: float) -> np.ndarray:
        """Rows of the outputs' derivatives at ``estimate`` for a law engaged at ``thrust_n``.

        The law's own (``output_derivatives``: the DFL's ``xi``, 1st..3rd derivatives on the
        state and the compensator its engage starts), so a replan that starts with them
        resumes bumplessly; for a law without them, or where they are not finite, the rates
        of :func:`measured_outputs` (NaN: not given).
        """
        rates = np.array([[measured[name][1] for name in self.names]])
        of_law = getattr(self.controller, 'output_derivatives', None)
        if of_law is None:
            return rates
        try:
            rows = of_law(estimate.state, self.platform, estimate.link_force_n, thrust_n)
        except (ValueError, ArithmeticError):
            return rates
        return rows if not np.any(np.isinf(rows)) else rates

    def _output(self, estimate: StateEstimate, command: Command,
                jet: np.ndarray | None = None) -> SupervisorOutput:
        t = estimate.stamp_s - self._epoch_s
        platform, reference = self.platform, self.reference
        if jet is None:
            def reference_rows() -> np.ndarray:
                return reference.jet(t, 1)
        else:
            def reference_rows() -> np.ndarray:
                return jet[:2]

        def measured() -> dict:
            return measured_outputs(self.names, estimate.state, platform.rotation_wc,
                                    estimate.link_force_n)

        return SupervisorOutput(estimate.stamp_s, t, self.mode, command, reference_rows,
                                measured, self.names)

    # --- commands of the modes -------------------------------------------------------------

    def _hold_command(self, thrust_n: float, thrust_rate_n_s: float, winch_n: float | None,
                      winch_rate_n_s: float | None) -> Command:
        vehicle = self.params.vehicle
        winch_max = self.params.actuator.max_force_n if self._active else math.inf
        return Command(thrust_n=thrust_n, thrust_rate_n_s=thrust_rate_n_s,
                       body_rates_flu=np.zeros(3), torque_flu_nm=np.zeros(3),
                       winch_force_n=winch_n if self._active else None,
                       winch_force_rate_n_s=winch_rate_n_s if self._active else None,
                       status='hold', singularity_margin=math.inf,
                       thrust_bounds_n=(vehicle.thrust_min_n, vehicle.thrust_max_n),
                       winch_force_bounds_n=(-winch_max, winch_max))

    def _prearm_command(self, now_s: float, estimate: StateEstimate) -> SupervisorOutput:
        if self.operation is not None and self.operation.on_ground:
            return self._output(estimate, self.operation.ground_hold())
        # The winch keeps the link at its failsafe force (a cable taut at force_min), not
        # idle: with an idle drum the cable went slack while the vehicle was held or drifted
        # after the arming, and the ramp-in's growing pull then reeled the slack in and
        # snapped it taut (SITL: 30-40 N peaks at the release, the energy of the pull over
        # the slack, sqrt(2 F s k) for a stiff cable, whatever the drum's inertia).
        link = self.params.link
        winch = -failsafe_link_force_n(link.force_min_n, link.force_max_n)
        return self._output(estimate, self._hold_command(self.hover_thrust_n, 0.0, winch, 0.0))

    def _law_command(self, now_s: float, estimate: StateEstimate) -> SupervisorOutput:
        t = estimate.stamp_s - self._epoch_s
        if self.operation is not None:
            return self._operation_command(t, estimate)
        self._check_ahead(t)
        jet = self.reference.jet(t, 4)
        command = self.controller.update(t, estimate.state, self.platform,
                                         self.reference.flat_outputs(jet), self.dt_s)
        self.last_law_command = command
        output = self._output(estimate, command, jet)
        self._basis = (estimate, self.platform, jet[0])
        return output

    def _check_ahead(self, t: float) -> None:
        """The reference's next stretch checked before it is tracked (bounded work a step).

        A violation brings the reference to rest (reference manager's ``check_ahead``).
        """
        refused = self.reference.check_ahead(t, self.platform)
        if refused:
            self._events.append(Event('error', f'reference: {refused}'))

    def _operation_command(self, t: float, estimate: StateEstimate) -> SupervisorOutput:
        """The operation host's command; in FLIGHT the reference manager's plan (y^a)."""
        host = self.operation
        jet = None
        if host.phase.value == 'flight' and self.output == 'a':
            if host.flight_from_references is False:
                self._fly_references_in_flight(t)
            if host.flight_from_references:
                self._check_ahead(t)
                jet = self.reference.jet(t, 4)
        command = host.command(t, estimate.state, self.platform, self.dt_s)
        self.last_law_command = command
        self._basis = (estimate, self.platform, None if jet is None else jet[0])
        return self._output(estimate, command, np.full((2, len(self.names)), np.nan)
                            if jet is None else jet)

    def _fly_references_in_flight(self, t: float) -> None:
        """FLIGHT: hold the flight point in the reference manager and fly its plan.

        From then on ``reference/setpoint`` and ``reference/trajectory`` (checked and
        transitioned by the reference manager as without the operation) are the flight's
        ``y^a`` reference; a landing request plans the approach from the flight point, so the
        mission brings the reference back there first.
        """
        host, cfg = self.operation, self.operation.config
        point = dict(zip(('link_length', 'elevation', 'azimuth'), cfg.flight_q),
                     link_force=cfg.flight_link_force_n, yaw=cfg.yaw_rad)
        values = np.array([point[name] for name in self.names])
        host.flight_from_references = True
        reason = self.reference.hold(values, t, self.platform)
        if reason:
            host.flight_from_references = None
            self._events.append(Event('warn', f'flight: the references cannot take over '
                                      f'({reason}); the flight point is held'))
            return
        reference = self.reference

        def flight(s: float):
            return reference.flat_outputs(reference.jet(s, 4))
        host.set_flight_reference(flight)
        self._events.append(Event('info', f'flight at t={t:.3f} s: reference/setpoint and '
                                  f'reference/trajectory are flown from {self._named(values)}'))

    def _safe_hold_command(self, now_s: float, estimate: StateEstimate) -> SupervisorOutput:
        # The rates are the blend's secants over the next dt, so a runner integrating the
        # command's profile follows the blend.
        thrust, winch = self._blend(now_s)
        thrust_next, winch_next = self._blend(now_s + self.dt_s)
        winch_rate = None if winch is None else (winch_next - winch) / self.dt_s
        command = self._hold_command(thrust, (thrust_next - thrust) / self.dt_s, winch,
                                     winch_rate)
        return self._output(estimate, command)

    def _blend(self, now_s: float) -> tuple[float, float | None]:
        """The safe hold's thrust and winch force at ``now_s`` (linear blend, then held)."""
        hold = self._hold
        blend = self.config.safe_hold_blend_s
        alpha = 1.0 if blend <= 0.0 else min(max((now_s - hold.start_s) / blend, 0.0), 1.0)
        thrust = hold.thrust_from_n + alpha * (hold.thrust_n - hold.thrust_from_n)
        winch = None
        if hold.winch_n is not None:
            winch = hold.winch_from_n + alpha * (hold.winch_n - hold.winch_from_n)
        return thrust, winch

    # --- entry actions ---------------------------------------------------------------------

    def _start_tracking(self, now_s: float, estimate: StateEstimate, wanted: Mode) -> Mode:
        """Armed: the reference ramps in from the estimate, the compensator at hover thrust.

        With the operation's phases: the host's phase machine commands from now on.
        """
        t = estimate.stamp_s - self._epoch_s
        if self.operation is not None:
            self._events.append(Event('info', f'armed at t={t:.3f} s: the operation commands '
                                      f'(phase {self.operation.phase.value})'))
            return wanted
        measured = self._measured(estimate)
        values = measured_values(self.names, measured)
        # From the values alone, with no derivative offset. The vehicle is released here from
        # the pre-arm hold: its measured rates are those of a slack link being reeled in
        # (l' about -0.2 m/s, f_L' of the snap), not of a motion to continue. Ramped in with
        # them, the reference's link force went to -1.4 N and its length to 1.55 m within
        # 0.8 s, the winch paid out and the vehicle fell (SITL, 5 of the 9 stalls of 1.5 s
        # in the fault table, every one within 2 s of the arming); with the law's 2nd and 3rd
        # derivatives too the link force peaked at 18-37 N. The resume's replan keeps the
        # law's derivatives: there the vehicle is flying under the law.
        reason, what = self.reference.ramp_in(values, t, self.platform)
        if reason:
            self.disengage(f'armed, but tracking cannot start: {reason}')
            return Mode.DISENGAGED
        self.controller.engage(t, estimate.state, self.platform,
                               link_force_estimate=estimate.link_force_n,
                               thrust_n=self.hover_thrust_n)
        self._events.append(Event('info', f'armed: tracking starts from the estimate at '
                                  f't={t:.3f} s ({self._named(values)}), {what}'))
        return wanted

    def _enter_safe_hold(self, now_s: float, estimate: StateEstimate, wanted: Mode) -> Mode:
        """No fresh estimate: the hold from the last valid estimate (module docstring)."""
        if self.operation is not None and self.operation.on_ground:
            hold = self.operation.ground_hold()
            last = self.last_command
            self._hold = _SafeHold(now_s, hold.thrust_n if last is None else last.thrust_n,
                                   hold.thrust_n,
                                   hold.winch_force_n if last is None or last.winch_force_n
                                   is None else last.winch_force_n, hold.winch_force_n)
            self._events.append(Event('error', f'{self.reason}: safe hold on the surface: '
                                      'idle thrust, the winch holding the hold tension; the '
                                      'operation resumes when the estimate returns'))
            self._resume_after_s = -math.inf
            return wanted
        return self._start_hold(now_s, wanted, None)

    def _enter_failsafe_hold(self, now_s: float, estimate: StateEstimate,
                             wanted: Mode) -> Mode:
        """The autopilot flies its failsafe: the hold with the failsafe link force."""
        link = self.params.link
        return self._start_hold(now_s, wanted,
                                failsafe_link_force_n(link.force_min_n, link.force_max_n))

    def _start_hold(self, now_s: float, wanted: Mode, force: float | None) -> Mode:
        """A hold from the last valid estimate with link force ``force`` (None: the last one).

        The thrust's vertical component balances the weight, the platform's acceleration and
        the link force's pull at the last valid estimate (:func:`~tethered_uav_ros.core.model.
        hold_thrust_n`: ``F_z / cos`` of the tilt of ``z_R``, up to ``vehicle.max_tilt``,
        within the thrust bounds); thrust and winch force blend in from the last command.
        The projection ``z_R . F`` used before fell with the tilt of ``z_R`` off ``F`` and
        let a hold from a tilted attitude sink (zero rates keep that attitude).
        """
        params, link = self.params, self.params.link
        if self._basis is not None:
            basis, platform, reference = self._basis
        else:
            basis, platform, reference = self.estimate, self.platform, None
        if force is None and reference is not None and 'link_force' in self.names:
            force = float(reference[self.names.index('link_force')])
        elif force is None:
            force = 0.0 if basis.link_force_n is None else basis.link_force_n
        force = min(max(force, link.force_min_n), link.force_max_n)
        vehicle = params.vehicle
        thrust = hold_thrust_n(basis.state.rotation_wr,
                               quasi_static_force_w(basis.state, platform, force, params),
                               vehicle)
        winch = None
        if self._active:
            limit = params.actuator.max_force_n
            winch = min(max(-force, -limit), limit)
        last = self.last_command
        thrust_from = thrust if last is None else last.thrust_n
        winch_from = winch
        if winch is not None and last is not None and last.winch_force_n is not None:
            winch_from = last.winch_force_n
        self._hold = _SafeHold(now_s, thrust_from, thrust, winch_from, winch)
        what = 'safe hold' if wanted is Mode.SAFE_HOLD else 'failsafe hold'
        text = (f'{self.reason}: {what}: thrust {thrust_from:.3g} -> {thrust:.3g} N over '
                f'{self.config.safe_hold_blend_s:g} s (the weight and the link force '
                f'{force:.3g} N balanced vertically), zero body rates')
        if winch is not None:
            text += f', winch force {winch_from:.3g} -> {winch:.3g} N'
        until = ('the estimate returns' if wanted is Mode.SAFE_HOLD else
                 'the autopilot is in OFFBOARD again with a fresh stream and estimate')
        self._events.append(Event('error', f'{text}; tracking resumes when {until}'))
        self._resume_after_s = -math.inf
        return wanted

    def _resume(self, now_s: float, estimate: StateEstimate, wanted: Mode) -> Mode:
        """A fresh estimate after a safe hold: rebase the reference, restart the compensator."""
        if now_s < self._resume_after_s:
            self.reason = self._resume_failure
            return Mode.SAFE_HOLD
        t = estimate.stamp_s - self._epoch_s
        if self.operation is not None:
            # As below: the law's compensator restarts at the held thrust and winch force.
            thrust, winch = self._blend(now_s)
            self.operation.reengage(thrust, winch)
            self._hold = None
            self._events.append(Event('info', f'estimate fresh again: the operation resumes '
                                      f'at t={t:.3f} s (phase {self.operation.phase.value})'))
            return wanted
        measured = self._measured(estimate)
        values = measured_values(self.names, measured)
        thrust, _ = self._blend(now_s)
        derivatives = self._derivatives(estimate, measured, thrust)
        reason, what = self.reference.rebase(values, t, self.platform, derivatives)
        if reason:
            self._resume_after_s = now_s + RESUME_RETRY_S
            self._resume_failure = self.reason = f'cannot resume: {reason}'
            self._events.append(Event('error', f'estimate fresh again, but {self.reason}; the '
                                      f'safe hold goes on (next try in {RESUME_RETRY_S:g} s)'))
            return Mode.SAFE_HOLD
        self.controller.engage(t, estimate.state, self.platform,
                               link_force_estimate=estimate.link_force_n, thrust_n=thrust)
        self._hold = None
        self._events.append(Event('info', f'estimate fresh again: tracking resumed without a '
                                  f'new engage at t={t:.3f} s from {self._named(values)} '
                                  f'(thrust {thrust:.3g} N), reference: {what}'))
        return wanted

    def _hold_until_nominal(self, now_s: float, estimate: StateEstimate, wanted: Mode) -> Mode:
        """A fresh but degraded estimate after a hold (e.g. the observer re-converging)."""
        self.reason = (f'estimate fresh again but degraded ({", ".join(estimate.degraded_by)}): '
                       'the safe hold goes on until it is nominal')
        return Mode.SAFE_HOLD

    def _stop_stale_before_arming(self, now_s: float, estimate: StateEstimate,
                                  wanted: Mode) -> Mode:
        self.disengage(self.reason)
        return Mode.DISENGAGED

    def _named(self, values: np.ndarray) -> dict:
        return dict(zip(self.names, np.round(np.asarray(values, dtype=float), 3).tolist()))
