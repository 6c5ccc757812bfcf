"""The controller's reference: setpoints, trajectories, their checks and rebasing (ROS-free).

The reference is a trajectory of the controller's output channels (``names``, e.g. ``y^a =
(l, phi, delta, f_L, psi)``) in the supervisor's time ``t`` [s] (seconds since engage) with
derivatives to the 4th order (:mod:`tethered_uav_ros.core.trajectories`). It changes only
through this class, and never jumps:

- :meth:`ReferenceManager.hold`: the current outputs held (link force clipped into its
  bounds), checked at ``t`` (engage);
- :meth:`ReferenceManager.ramp_in`: from the outputs and their derivatives as estimated at
  the arming, a C4 transition of ``transition_duration_s`` to the target (a setpoint received
  before, else the current outputs with the link force clipped); only the target is checked,
  the ramp into the feasible set is exempt from the link-force bound by construction;
- :meth:`ReferenceManager.rebase` (the replan; :meth:`ReferenceManager.plan_rebase` plans it
  without taking it): after a hold, from the outputs and their derivatives as estimated now
  back to the plan (a setpoint schedule or a trajectory, which went on during the hold): an
  offset in value and derivatives that starts at the state fades out C4 over
  ``transition_duration_s``, or over a multiple of it (:data:`REPLAN_STRETCHES`) when that is
  infeasible (:class:`~tethered_uav_ros.core.trajectories.Rebased`), so the plan goes on where
  it is by now. If the plan is infeasible after every stretch, the current outputs (link force
  clipped) are held instead, with the longest fade. The reference is the plan plus the fade:
  setpoints and trajectories that arrive during the fade change the plan by the rules below
  (relative to the plan) and keep the fade;
- :meth:`ReferenceManager.setpoint` (``reference/setpoint``): a C4 transition from the current
  reference (:class:`~tethered_uav_ros.core.trajectories.SetpointSchedule`); NaN keeps a
  channel; the yaw goes the short way;
- :meth:`ReferenceManager.trajectory` (``reference/trajectory``): a degree-9
  :class:`~tethered_uav_ros.core.trajectories.WaypointSpline` through the points, starting
  from the current reference when its first point is later than its start time; a first point
  at the start time must equal the current reference within ``start_tolerance`` (else a jump);
  channels not named are held; the yaw is unwrapped from the current reference;
- :meth:`ReferenceManager.set_offsets` (the node's ``reference_offset.*``): offsets added to
  the plan, one per channel (:class:`ReferenceOffsets`); a change moves them C4 over
  ``transition_duration_s`` from their current value, so the reference never jumps. The plan
  (setpoints, trajectories) stays without them; the holds, the ramp-in and the rebase start
  the plan at the outputs less the offsets, so the reference starts at the outputs.

Every new reference is checked by :func:`~tethered_uav_ros.core.flatness.check_feasibility`
over ``[start, min(end, start + feasibility_horizon_s)]`` every ``feasibility_dt_s`` with the
platform held at its current state (the start is after a ramp-in or rebase in progress: before
its end the reference starts outside the feasible set on purpose), in bounded pieces so that
no call blocks the control loop (a 120 s horizon is 6000 samples, ~3 s of work on a loaded
2-core machine; measured in the 10-minute SITL soak, where the controller stopped commanding
for 3.2 s):

- on arrival, ``[start, start + feasibility_ahead_s]`` of a trajectory (at most
  ``feasibility_ahead_s / feasibility_dt_s + 1`` samples), the whole transition of a setpoint
  and the whole move of the offsets (stopping the plan would not stop them): an infeasible,
  malformed or ill-timed reference (a trajectory while a transition runs, a setpoint while a
  trajectory runs) is rejected with its reason and the previous one is kept;
- the rest by :meth:`ReferenceManager.check_ahead`, which the supervisor calls at every step
  of the law: the next ``feasibility_step_samples`` samples, more only to keep the checked
  stretch ``feasibility_ahead_s`` ahead of the current time, so every instant is checked
  before it is tracked. A violation found ahead refuses the rest of the reference before it
  is used: it is counted and named like a rejection, and the reference is brought to rest
  C4 over ``transition_duration_s`` where it is now
  (:class:`~tethered_uav_ros.core.trajectories.Stopped`; the infeasible part is never
  tracked).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from tethered_uav_ros.core.flatness import (FlatnessMap, FlatOutputs, check_feasibility,
                                            flat_outputs_from_jet)
from tethered_uav_ros.core.frames import link_direction, wrap_angle
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import check_fields, param, require
from tethered_uav_ros.core.trajectories import (Constant, Rebased, SetpointSchedule, Stacked,
                                                Stopped, Summed, Trajectory, WaypointSpline,
                                                select)

#: ``source`` values: no reference yet, a setpoint schedule, a trajectory (or a given plan
#: that is not a schedule).
SOURCES = ('none', 'setpoint', 'trajectory')
#: Instants per ``transition_duration_s`` at which the fade of a rebase is checked (its
#: polynomials are of degree 9).
FADE_CHECK_SAMPLES = 10
#: A rebase that is infeasible over ``transition_duration_s`` is tried over these multiples
#: of it, in order (the first feasible is taken): the faster fades first, so a short gap
#: rejoins the plan soon, and a state far from the plan (after the autopilot's failsafe on a
#: moving deck: 1-3 m and 1.7 rad away, moving at 1 m/s) gets the time it needs.
REPLAN_STRETCHES = (1, 2, 4)
#: The shortest replan takes at least the distance from the vehicle's position to the plan's
#: (relative to the anchor) divided by this mean speed [m/s] (the peak of a C4 fade is 315/128
#: of its mean). In SITL a replan over 3 s from 3.5 m away (mean 1.2 m/s), feasible, was
#: overshot by 0.6 rad in elevation, towards the deck, by the loop with its latency.
REPLAN_MEAN_SPEED_M_S = 0.5


@dataclass(frozen=True)
class ReferenceConfig:
    """Settings of :class:`ReferenceManager` (the controller node's parameters).

    Each field carries its parameter's spec (``core.specs.param``), checked on creation; the
    controller node declares its parameters from these fields (the bound is written here only).

    Attributes:
        transition_duration_s: duration of a setpoint transition, of the ramp-in after the
            arming, of the rebase after a hold and of a change of the offsets [s]
            (``transition_duration_s``).
        feasibility_horizon_s: longest stretch of a new reference that is checked [s]
            (``feasibility.horizon_s``; 0 checks its start only).
        feasibility_dt_s: sampling period of the check [s] (``feasibility.dt_s``).
        feasibility_ahead_s: stretch checked when a reference arrives, and the lead the check
            keeps on the current time afterwards [s] (``feasibility.ahead_s``).
        feasibility_step_samples: samples checked ahead at each step of the law
            (``feasibility.step_samples``; their stretch must exceed a control period, so
            the check gains on the time).
        start_tolerance: a trajectory whose first point is at its start time must begin this
            close to the current reference (SI units of each channel; not a node parameter).
    """

    transition_duration_s: float = param(3.0, description='duration of the smooth transition '
                                         'to a setpoint (and of the ramp-in, the rebase and a '
                                         'change of reference_offset.*)', unit='s', min=0.05,
                                         max=600.0, tunable=True)
    feasibility_horizon_s: float = param(120.0, description='longest stretch of a new '
                                         'reference that is checked', unit='s', min=0.0,
                                         max=3600.0, name='feasibility.horizon_s')
    feasibility_dt_s: float = param(0.02, description='sampling period of the feasibility '
                                    'check', unit='s', min=1e-3, max=1.0,
                                    name='feasibility.dt_s')
    feasibility_ahead_s: float = param(1.0, description='stretch of a new reference checked '
                                       'when it arrives, and the lead of the check on the '
                                       'current time afterwards', unit='s', min=0.0, max=10.0,
                                       name='feasibility.ahead_s')
    feasibility_step_samples: int = param(10, description='samples of the reference checked '
                                          'ahead at each step of the control law',
                                          unit='samples', min=1, max=1000,
                                          name='feasibility.step_samples')
    start_tolerance: float = param(1e-3, description='a trajectory whose first point is at its '
                                   'start time must begin this close to the current reference',
                                   unit='SI unit of each channel', above=0.0, max=1.0)

    def __post_init__(self) -> None:
        check_fields(self)


#: The output channels that may carry an offset, in the order of :class:`ReferenceOffsets`.
OFFSET_CHANNELS = ('link_length', 'elevation', 'azimuth', 'link_force', 'thrust_angle', 'yaw')


def _offset(channel: str, unit: str, bound: float) -> float:
    return param(0.0, description=f'offset added to the reference of {channel} (a trim of the '
                 "mission's reference, moved C4 over transition_duration_s; 0 on a channel the "
                 'output set lacks)', unit=unit, min=-bound, max=bound,
                 name=f'reference_offset.{channel}', tunable=True,
                 note='a trim: larger moves are setpoints')


@dataclass(frozen=True)
class ReferenceOffsets:
    """Offsets added to the reference of each output channel (``reference_offset.<channel>``).

    The reference tracked is the plan (setpoints, trajectories, the holds) plus these offsets;
    :meth:`ReferenceManager.set_offsets` moves them C4 over ``transition_duration_s`` (no jump
    of the reference or of its derivatives up to the 4th) after a feasibility check of the
    offset reference. Units: m (``link_length``), N (``link_force``), rad (the angles).
    """

    link_length: float = _offset('link_length', 'm', 2.0)
    elevation: float = _offset('elevation', 'rad', 0.5)
    azimuth: float = _offset('azimuth', 'rad', 0.5)
    link_force: float = _offset('link_force', 'N', 20.0)
    thrust_angle: float = _offset('thrust_angle', 'rad', 0.5)
    yaw: float = _offset('yaw', 'rad', math.pi)

    def __post_init__(self) -> None:
        check_fields(self)

    def values(self, names: Sequence[str]) -> np.ndarray:
        """The offsets of the channels ``names``, in that order.

        :raises InvalidParameterError: a non-zero offset of a channel not in ``names``.
        """
        for name in OFFSET_CHANNELS:
            value = getattr(self, name)
            require(name in names or value == 0.0, f'reference_offset.{name}', value,
                    f'must be 0: the output channels {list(names)} have no {name}')
        return np.array([getattr(self, name) for name in names], dtype=float)


@dataclass(frozen=True)
class Decision:
    """The answer to a new reference: ``accepted``, else ``reason`` names why not."""

    accepted: bool
    reason: str = ''


@dataclass(frozen=True)
class Replan:
    """A rebase planned by :meth:`ReferenceManager.plan_rebase` (not taken yet).

    Attributes:
        reason: empty when feasible, else why not.
        what: what the reference does (for the log).
        fade: the faded reference (without the offsets), ``None`` when infeasible.
        hold: the held outputs that become the plan (the fallback), ``None`` for the plan.
    """

    reason: str
    what: str = ''
    fade: Rebased | None = None
    hold: SetpointSchedule | None = None


class ReferenceManager:
    """The reference of one controller's output channels (module docstring).

    Args:
        params: the system parameters (link-force bounds, fixed length).
        names: the output channels, in the controller's order.
        output: the output set of ``names`` (``a``, ``b``, ``c``, ``fixed``, ``planar``).
        flatness_map: the flatness map of that output set (the feasibility check); built at
            the first check when not given.
        config: :class:`ReferenceConfig`.
    """

    def __init__(self, params: SystemParams, names: Sequence[str], output: str,
                 flatness_map: FlatnessMap | None = None,
                 config: ReferenceConfig | None = None) -> None:
        self.params = params
        self.names = tuple(names)
        self.output = output
        self._flatness = flatness_map
        self.config = config if config is not None else ReferenceConfig()
        self.fixed_length_m = (params.actuator.fixed_length_m
                               if 'link_length' not in self.names else None)
        #: What is tracked: the plan, plus the fade of a rebase while it lasts.
        self.reference: Trajectory | None = None
        #: The plan: a setpoint schedule, a trajectory or a given plan.
        self.plan: Trajectory | None = None
        self.source = 'none'
        self.busy_until_s = -math.inf
        self.rejected = 0
        self.last_rejection = ''
        self.accepted = 0
        self._schedule: SetpointSchedule | None = None
        self._ramp_in_until_s = -math.inf
        #: The fade of the last rebase (a Rebased of the plan), None when there is none.
        self._fade: Rebased | None = None
        self._from_hold = False
        #: The offsets over time (a SetpointSchedule of the channels), None while all are 0.
        self._offsets: SetpointSchedule | None = None
        #: ``(checked_until_s, end_s)`` of the reference still to be checked ahead, or None.
        self._ahead: tuple[float, float] | None = None
        #: What the last :meth:`check` left to check ahead (taken with its reference).
        self._unchecked: tuple[float, float] | None = None
        #: Samples evaluated by the feasibility checks (the work they took).
        self.checked_samples = 0
        #: References refused by :meth:`check_ahead` (also counted in ``rejected``).
        self.refused_ahead = 0

    @property
    def flatness(self) -> FlatnessMap:
        """The flatness map of the feasibility check (built on first use)."""
        if self._flatness is None:
            self._flatness = FlatnessMap(self.params, self.output)
        return self._flatness

    # --- evaluation ------------------------------------------------------------------------

    def values(self, t: float) -> np.ndarray:
        """The reference's values at ``t`` [s], one per channel."""
        return np.asarray(self.reference.evaluate(t, 0))[0]

    def jet(self, t: float, order: int) -> np.ndarray:
        """Rows value .. ``order``-th derivative at ``t`` [s], one column per channel."""
        return np.asarray(self.reference.evaluate(t, order))

    def flat_outputs(self, jet: np.ndarray) -> FlatOutputs:
        """:class:`~tethered_uav_ros.core.flatness.FlatOutputs` of a jet of the reference.

        ``jet`` is :meth:`jet` of order 4 (the caller evaluates the reference once a step).
        """
        return flat_outputs_from_jet(jet, self.names, self.fixed_length_m)

    def set_params(self, params: SystemParams) -> None:
        """New system parameters for the checks (only the link-force bounds may differ)."""
        self.params = params
        if self._flatness is not None:
            # The bounds are read from the map's parameters by check_feasibility; the map's
            # function does not depend on them.
            self._flatness.params = params

    def clipped_link_force(self, values: np.ndarray) -> np.ndarray:
        """``values`` of the channels with the link force clipped into its bounds."""
        link = self.params.link
        target = np.array(values, dtype=float)
        if 'link_force' in self.names:
            i = self.names.index('link_force')
            target[i] = min(max(target[i], link.force_min_n), link.force_max_n)
        return target

    def check(self, reference, t_start: float, t_end: float, platform: PlatformState,
              whole_until_s: float = -math.inf) -> str:
        """Empty if ``reference`` is feasible on its first stretch (module docstring).

        Of ``[t_start, end]``, ``end = min(t_end, t_start + feasibility_horizon_s)``, the
        stretch up to ``t_start + feasibility_ahead_s`` or ``whole_until_s``, whichever is
        later, is checked now (a move of the offsets or a setpoint transition is checked
        whole: stopping the plan would not stop it); the rest is left in :attr:`_unchecked`
        for :meth:`check_ahead` once ``reference`` is taken.
        """
        horizon = self.config.feasibility_horizon_s
        end = max(min(t_end, t_start + horizon) if math.isfinite(t_end) else t_start, t_start)
        first = min(end, max(t_start + self.config.feasibility_ahead_s, whole_until_s))
        reason = self._checked(reference, t_start, first, platform)
        self._unchecked = (first, end) if first < end and not reason else None
        return reason

    def _checked(self, reference, t_start: float, t_end: float, platform: PlatformState,
                 since_s: float | None = None, dt: float | None = None) -> str:
        """Empty if ``reference`` is feasible on ``[t_start, t_end]``, else the violations.

        Sampled every ``dt`` (default ``feasibility_dt_s``); times are named from ``since_s``
        (default ``t_start``).
        """
        dt = self.config.feasibility_dt_s if dt is None else dt
        report = check_feasibility(self.flatness, reference, lambda _t: platform, t_start,
                                   t_end, dt)
        self.checked_samples += int(math.floor((t_end - t_start) / dt + 1e-9)) + 1
        if report.feasible:
            return ''
        since = t_start if since_s is None else since_s
        parts = [f'{v.bound} at t+{v.t_s - since:.3g} s: value {v.value:.4g}, limit '
                 f'{v.limit:.4g}' for v in report.violations]
        return 'infeasible: ' + '; '.join(parts)

    def check_ahead(self, t: float, platform: PlatformState) -> str:
        """Check the next stretch of the reference at ``t`` [s]; '' or what was refused.

        At most ``max(feasibility_step_samples, feasibility_ahead_s / feasibility_dt_s + 1)``
        samples: the next ``feasibility_step_samples`` after the checked stretch, or up to
        ``t + feasibility_ahead_s`` if it is behind that (after a hold, when the law did not
        step). On a violation the plan is brought to rest where it is at ``t``
        (:class:`~tethered_uav_ros.core.trajectories.Stopped` over
        ``transition_duration_s``; the stop is reported, not refused, if it is infeasible at
        one of its :data:`FADE_CHECK_SAMPLES` + 1 instants), and the refusal is counted and
        named.
        """
        if self._ahead is None or self.reference is None:
            return ''
        checked, end = self._ahead
        dt = self.config.feasibility_dt_s
        start = max(checked + dt, t)
        if start > end:
            self._ahead = None
            return ''
        stop = min(end, max(start + (self.config.feasibility_step_samples - 1) * dt,
                            t + self.config.feasibility_ahead_s))
        reason = self._checked(self.reference, start, stop, platform, since_s=t)
        self._ahead = (stop, end) if stop < end else None
        if not reason:
            return ''
        what = f'the {self.source} is {reason}'
        # The plan stops, the fade of a rebase and the offsets go on as they were: the
        # reference stays C4. The stop is a trajectory until its end (no setpoint may replace
        # it while it moves); later references start from where it rests.
        stopped = Stopped(self.plan, t, self.config.transition_duration_s)
        self._unchecked = None
        self._set(stopped, 'trajectory', stopped.t_end)
        rest = self._named(np.asarray(self.reference.evaluate(stopped.t_end, 0))[0])
        stop_reason = self._checked(self.reference, t, stopped.t_end, platform,
                                    dt=stopped.duration / FADE_CHECK_SAMPLES)
        what += (f'; refused before it is used: the reference comes to rest at {rest} in '
                 f'{stopped.duration:g} s')
        if stop_reason:
            what += f' (the stop is {stop_reason})'
        self.reject('reference', what)
        self.refused_ahead += 1
        return what

    # --- references set by the supervisor ----------------------------------------------------

    def hold(self, values: np.ndarray, t: float, platform: PlatformState) -> str:
        """Hold the outputs ``values`` (link force clipped) from ``t``; '' or the reason not."""
        initial = self.clipped_link_force(values)
        if not np.all(np.isfinite(initial)):
            return f'outputs {self._named(initial)} are not all defined'
        self._offsets_at_rest()
        schedule = SetpointSchedule(self.names, initial - self.offset_values(t))
        reason = self.check(self._with_offsets(schedule), t, t, platform)
        if reason:
            return f'current outputs {reason}'
        self._fade = None
        self._set(schedule, 'setpoint', -math.inf)
        self._ramp_in_until_s = -math.inf
        self._from_hold = True
        return ''

    def set_plan(self, plan: Trajectory) -> None:
        """Take ``plan`` (channels ``names``, already checked by the caller) as the reference.

        A :class:`~tethered_uav_ros.core.trajectories.SetpointSchedule` counts as setpoints
        (later setpoints append to it), anything else as a trajectory until its end.
        """
        plan = select(plan, self.names) if tuple(plan.names) != self.names else plan
        source = 'setpoint' if isinstance(plan, SetpointSchedule) else 'trajectory'
        self._offsets_at_rest()
        self._fade = None
        self._unchecked = None
        self._set(plan, source, plan.t_end)
        self._ramp_in_until_s = -math.inf
        self._from_hold = False

    def ramp_in(self, values: np.ndarray, t: float, platform: PlatformState,
                derivatives: np.ndarray | None = None) -> tuple[str, str]:
        """From the state at ``t`` to the target (module docstring).

        ``values``: the outputs; ``derivatives``: rows of their 1st, 2nd, ... derivatives (at
        most the 4th; NaN or ``None``: not known, taken as 0), with which the ramp starts (a
        :class:`~tethered_uav_ros.core.trajectories.Rebased` derivative offset fading out C4
        with the ramp, issue 10: the reference starts at the state the vehicle is in).
        Returns ``(reason, what)``: ``reason`` is empty when the ramp was taken, ``what``
        describes it.
        """
        if not np.all(np.isfinite(values)):
            return f'outputs {self._named(values)} are not all defined', ''
        n = len(self.names)
        rows = (np.zeros((0, n)) if derivatives is None
                else np.nan_to_num(np.array(derivatives, dtype=float, ndmin=2), nan=0.0))
        if rows.ndim != 2 or rows.shape[1] != n or len(rows) > 4 \
                or not np.all(np.isfinite(rows)):
            return f'output derivatives {rows.tolist()}: must be at most 4 rows of {n} ' \
                'finite or NaN values', ''
        # The plan is without the offsets: it starts at the outputs less the offsets.
        offsets = self.offset_values(t)
        if self._from_hold or self.source != 'setpoint':
            target = self.clipped_link_force(values) - offsets
        else:
            target = self._final_values(t)
        initial = self._unwrapped(values - offsets, target)
        duration = self.config.transition_duration_s
        schedule = SetpointSchedule(self.names, initial, [(t, target, duration)])
        end = t + duration
        reason = self.check(self._with_offsets(schedule), end, end, platform)
        if reason:
            return reason, ''
        self._fade = (Rebased(schedule, np.zeros(n), t, duration, rows) if np.any(rows)
                      else None)
        self._set(schedule, 'setpoint', schedule.t_end)
        self._ramp_in_until_s = end
        return '', f'reaching {self._named(target)} in {duration:g} s'

    def rebase(self, values: np.ndarray, t: float, platform: PlatformState,
               derivatives: np.ndarray | None = None) -> tuple[str, str]:
        """Back to the plan from the outputs ``values`` (and ``derivatives``) at ``t``.

        Takes :meth:`plan_rebase`'s reference, the replan; returns ``(reason, what)``
        (``reason`` empty when it was taken; else nothing changes).
        """
        replan = self.plan_rebase(values, t, platform, derivatives)
        if replan.reason:
            return replan.reason, ''
        if replan.hold is not None:
            self._set(replan.hold, 'setpoint', -math.inf)
        self._fade = replan.fade
        self.reference = self._with_offsets(replan.fade)
        self._ramp_in_until_s = t + replan.fade.duration
        return '', replan.what

    def plan_rebase(self, values: np.ndarray, t: float, platform: PlatformState,
                    derivatives: np.ndarray | None = None) -> Replan:
        """The reference from the state at ``t`` back to the plan, checked; nothing changes.

        The plan (a setpoint schedule or a trajectory) goes on as it was; an offset that
        starts at the state fades out C4 over ``transition_duration_s``, or longer when the
        vehicle is far from the plan's position (at :data:`REPLAN_MEAN_SPEED_M_S` on the
        straight line between the two) (:class:`~tethered_uav_ros.core.trajectories.
        Rebased`): in value ``y - y_plan(t)``,
        and in the derivatives ``derivatives`` gives (rows: the outputs' 1st, 2nd, ...
        derivatives at ``t``, at most the 4th; NaN or ``None``: not known, the plan's is
        taken), their offsets fading within ``transition_duration_s`` also when the value's
        fade is longer (their excursion grows with the fade's duration to the power of their
        order: over 15-30 s, the jerk of a vehicle in the autopilot's hold carried the
        length below its minimum). With the rates the reference starts moving as the state
        does; with the derivatives below each output's relative degree (the DFL^a's ``xi``,
        from the state and the compensator) the law's error (4.10) starts at zero in every
        component, so the resume is bumpless whatever the swing. If that is infeasible, the
        fade is tried over :data:`REPLAN_STRETCHES` times the duration (a state far from the
        plan, e.g. after the autopilot's failsafe on a moving deck, needs longer). Checked:
        the fade at :data:`FADE_CHECK_SAMPLES` instants per ``transition_duration_s``
        without the link-force bounds (a slack cable starts outside them, by construction)
        and its end with every bound; the plan after it was checked when it was taken (this
        keeps the resume quick: a full check of a 10 s trajectory costs ~0.4 s on a loaded
        2-core machine, long enough for the next estimate to go stale). If no stretch is
        feasible, the current outputs held (link force clipped) with the longest fade; if
        that fails too, ``reason`` says why.
        """
        values = np.asarray(values, dtype=float)
        if not np.all(np.isfinite(values)):
            return Replan(f'outputs {self._named(values)} are not all defined')
        n = len(self.names)
        known = (np.zeros((0, n)) if derivatives is None
                 else np.array(derivatives, dtype=float, ndmin=2))
        if known.ndim != 2 or known.shape[1] != n or len(known) > 4 \
                or np.any(np.isinf(known)):
            return Replan(f'output derivatives {known.tolist()}: must be at most 4 rows of '
                          f'{n} finite or NaN values')
        measured = ~np.isnan(known)
        offsets = self.offset_values(t)
        jet = np.asarray(self._with_offsets(self.plan).evaluate(t, len(known)))
        current = jet[0]
        rows = np.where(measured, known - jet[1:], 0.0)
        reasons = []
        shortest = max(self.config.transition_duration_s,
                       self._distance_m(values, current) / REPLAN_MEAN_SPEED_M_S)
        for stretch in REPLAN_STRETCHES:
            duration = stretch * shortest
            fade = Rebased(self.plan, self._unwrapped(values, current) - current, t, duration,
                           rows, min(duration, self.config.transition_duration_s))
            reason = self._check_fade(fade, t, platform)
            if not reason:
                return Replan('', f'the {self.source} with a fading offset '
                              f'{self._named(fade.offset)} (from the estimate\'s '
                              f'{len(known)} derivatives) over {duration:g} s', fade)
            reasons.append(f'over {duration:g} s {reason}')
        duration = REPLAN_STRETCHES[-1] * shortest
        held = self.clipped_link_force(values)
        hold = SetpointSchedule(self.names, held - offsets)
        fallback = Rebased(hold, self._unwrapped(values, held) - held, t, duration,
                           np.where(measured, known, 0.0),
                           min(duration, self.config.transition_duration_s))
        fallback_reason = self._check_fade(fallback, t, platform)
        if fallback_reason:
            return Replan(f'the plan is {"; ".join(reasons)}; holding the current outputs is '
                          f'{fallback_reason}')
        return Replan('', f'holding the current outputs {self._named(held)} (the plan is '
                      f'{reasons[-1]})', fallback, hold)

    def _check_fade(self, fade: Rebased, t: float, platform: PlatformState) -> str:
        """Empty if ``fade`` is feasible on ``[t, t + duration]`` (:meth:`plan_rebase`)."""
        end = t + fade.duration
        reference = self._with_offsets(fade)
        samples = FADE_CHECK_SAMPLES * max(1, round(fade.duration
                                                    / self.config.transition_duration_s))
        report = check_feasibility(self.flatness, reference, lambda _t: platform, t, end,
                                   fade.duration / samples)
        during = [v for v in report.violations if not v.bound.startswith('link_force')]
        if during:
            return 'infeasible during the fade: ' + '; '.join(
                f'{v.bound} at t+{v.t_s - t:.3g} s: value {v.value:.4g}, limit {v.limit:.4g}'
                for v in during)
        return self.check(reference, end, end, platform)

    # --- references from users ---------------------------------------------------------------

    def reject(self, what: str, reason: str) -> Decision:
        """Count and remember a rejection of ``what`` (a topic name) for ``reason``."""
        self.rejected += 1
        self.last_rejection = f'{what}: {reason}'
        return Decision(False, reason)

    def setpoint(self, values: np.ndarray, t: float, platform: PlatformState) -> Decision:
        """A transition to ``values`` (NaN keeps a channel) from ``t`` [s] (module doc)."""
        what = 'reference/setpoint'
        if self.source == 'trajectory' and t < self.busy_until_s:
            return self.reject(what, f'a trajectory runs until t+{self.busy_until_s - t:.3g} s')
        current = self._plan_values(t)
        schedule = self._schedule
        if schedule is None:
            schedule = SetpointSchedule(self.names, current)
        values = np.array(values, dtype=float)
        for i, name in enumerate(self.names):
            if name == 'yaw' and not math.isnan(values[i]):
                # The shortest way round: psi is defined modulo 2 pi.
                values[i] = current[i] + wrap_angle(values[i] - current[i])
        plan = schedule.append(t, values, self.config.transition_duration_s)
        candidate = self._shaped(plan)
        reason = self.check(candidate, max(t, self._ramp_in_until_s), candidate.t_end, platform,
                            whole_until_s=candidate.t_end)
        if reason:
            return self.reject(what, reason)
        self._set(plan, 'setpoint', plan.t_end)
        self._from_hold = False
        self.accepted += 1
        return Decision(True)

    def trajectory(self, joints: Sequence[str], times_s: np.ndarray, values: np.ndarray,
                   t0: float, t: float, platform: PlatformState) -> Decision:
        """A spline through ``values`` (m, joints) at ``t0 + times_s`` (module docstring).

        ``t0`` is the trajectory's start time and ``t`` the current time [s].
        """
        what = 'reference/trajectory'
        if t < self.busy_until_s:
            return self.reject(what, f'the current {self.source} runs until t+'
                               f'{self.busy_until_s - t:.3g} s')
        joints = tuple(joints)
        current = self._plan_values(t)
        columns = [self.names.index(name) for name in joints]
        values = np.array(values, dtype=float)
        for j, name in enumerate(joints):
            if name == 'yaw':
                values[:, j] = current[columns[j]] + np.unwrap(
                    np.concatenate(([0.0], values[:, j] - current[columns[j]])))[1:]
        times = t0 + np.asarray(times_s, dtype=float)
        if times[0] > t0:
            times = np.concatenate(([t0], times))
            values = np.vstack((current[columns], values))
        elif np.max(np.abs(values[0] - current[columns])) > self.config.start_tolerance:
            return self.reject(what, 'its first point differs from the current reference '
                               f'{current[columns].tolist()} (a jump); start it later than '
                               'time_from_start 0 or at the current reference')
        if times[-1] <= t:
            return self.reject(what, 'it ends before the current time')
        try:
            spline = WaypointSpline(joints, times, values)
        except ValueError as exc:
            return self.reject(what, str(exc))
        others = [name for name in self.names if name not in joints]
        parts = [spline]
        if others:
            parts.append(Constant(tuple(others),
                                  current[[self.names.index(name) for name in others]]))
        plan = select(Stacked(*parts), self.names)
        candidate = self._shaped(plan)
        reason = self.check(candidate, max(t, times[0], self._ramp_in_until_s), times[-1],
                            platform)
        if reason:
            return self.reject(what, reason)
        self._set(plan, 'trajectory', float(times[-1]))
        self._from_hold = False
        self.accepted += 1
        return Decision(True)

    # --- offsets ----------------------------------------------------------------------------

    def _offsets_at_rest(self) -> None:
        """The offsets where their last move ends, for all time (an engage restarts ``t``)."""
        schedule = self._offsets
        if schedule is not None and schedule.transitions:
            self._offsets = SetpointSchedule(self.names, np.asarray(
                schedule.evaluate(schedule.t_end, 0))[0])

    def offset_values(self, t: float) -> np.ndarray:
        """The offsets at ``t`` [s], one per channel (zeros while none was set)."""
        if self._offsets is None:
            return np.zeros(len(self.names))
        return np.asarray(self._offsets.evaluate(t, 0))[0]

    def set_offsets(self, values: np.ndarray, t: float | None, platform: PlatformState,
                    dry_run: bool = False) -> Decision:
        """New offsets ``values`` (one per channel) from ``t`` [s]: a C4 move, bumpless.

        ``t`` None (nothing is commanded: before engage, or disengaged): they are taken as
        they are, and the next engage starts with them. Else the offsets move from their
        value at ``t`` (a move in progress is joined C4) to ``values`` over
        ``transition_duration_s``, and the offset reference is checked from ``t`` (after a
        ramp-in or rebase in progress) to the end of the move or of the plan, as a new
        reference is. ``dry_run``: only the answer, nothing changes (the node's parameter
        check before it applies the change).
        """
        what = 'reference_offset'
        target = np.array(values, dtype=float)
        if target.shape != (len(self.names),) or not np.all(np.isfinite(target)):
            return self.reject(what, f'{target.tolist()}: must be {len(self.names)} finite '
                               'values')
        if t is None or self.reference is None:
            if not dry_run:
                self._offsets = (SetpointSchedule(self.names, target) if np.any(target)
                                 else None)
            return Decision(True)
        duration = self.config.transition_duration_s
        schedule = self._offsets
        if schedule is None or t >= schedule.t_end:
            # At rest: a new schedule from the offsets in force (short and quick to evaluate).
            schedule = SetpointSchedule(self.names, self.offset_values(t))
        offsets = schedule.append(t, target, duration)
        candidate = Summed(self._faded(self.plan), offsets)
        plan_end = self.plan.t_end
        end = max(t + duration, plan_end if math.isfinite(plan_end) else -math.inf)
        reason = self.check(candidate, max(t, self._ramp_in_until_s), end, platform,
                            whole_until_s=t + duration)
        if reason:
            return self.reject(what, f'{self._named(target)}: {reason}')
        if not dry_run:
            self._offsets = offsets
            self.reference = candidate
            self._ahead, self._unchecked = self._unchecked, None
        return Decision(True)

    # --- helpers -----------------------------------------------------------------------------

    def _set(self, plan: Trajectory, source: str, busy_until_s: float) -> None:
        """A new plan; the reference is it plus the fade of a rebase, if one is set.

        What the last :meth:`check` (of this plan) left unchecked is checked ahead from now.
        """
        self.plan = plan
        self.reference = self._shaped(plan)
        self._ahead, self._unchecked = self._unchecked, None
        self._schedule = plan if isinstance(plan, SetpointSchedule) else None
        self.source = source
        self.busy_until_s = busy_until_s

    def _faded(self, plan: Trajectory) -> Trajectory:
        """``plan`` with the fade of the last rebase (the same offset polynomial)."""
        fade = self._fade
        if fade is None:
            return plan
        return Rebased(plan, fade.offset, fade.t0, fade.duration, fade.derivatives,
                       fade.derivative_duration)

    def _shaped(self, plan: Trajectory) -> Trajectory:
        """What is tracked for ``plan``: it with the fade of the last rebase, plus the offsets."""
        return self._with_offsets(self._faded(plan))

    def _with_offsets(self, reference: Trajectory) -> Trajectory:
        """``reference`` plus the offsets (itself while they have always been 0)."""
        return reference if self._offsets is None else Summed(reference, self._offsets)

    def _plan_values(self, t: float) -> np.ndarray:
        return np.asarray(self.plan.evaluate(t, 0))[0]

    def _final_values(self, t: float) -> np.ndarray:
        """Where the plan comes to rest (its value at ``t`` if it never ends)."""
        end = self.plan.t_end
        return self._plan_values(end if math.isfinite(end) else t)

    def _distance_m(self, values: np.ndarray, other: np.ndarray) -> float:
        """Distance [m] between the vehicle positions (relative to the anchor) of two outputs.

        From ``link_length`` (else the fixed length), ``elevation`` and ``azimuth`` (0 when
        the output set lacks it); 0 for an output set without the elevation.
        """
        if 'elevation' not in self.names:
            return 0.0

        def position(row: np.ndarray) -> np.ndarray:
            channel = dict(zip(self.names, row))
            length = channel.get('link_length', self.fixed_length_m or 0.0)
            return length * link_direction(channel['elevation'], channel.get('azimuth', 0.0))
        return float(np.linalg.norm(position(values) - position(other)))

    def _unwrapped(self, values: np.ndarray, near: np.ndarray) -> np.ndarray:
        """``values`` with the yaw moved by whole turns to within pi of ``near``'s yaw."""
        out = np.array(values, dtype=float)
        if 'yaw' in self.names:
            i = self.names.index('yaw')
            out[i] = near[i] + wrap_angle(out[i] - near[i])
        return out

    def _named(self, values: np.ndarray) -> dict:
        return dict(zip(self.names, np.round(np.asarray(values, dtype=float), 4).tolist()))
