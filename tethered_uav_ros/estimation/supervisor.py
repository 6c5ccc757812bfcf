"""The estimator around an observer: start-up, input acceptance, publish schedule, gap ladder.

ROS-free; the ``estimator`` node adapts messages to it and the in-process runner
(:mod:`tethered_uav_ros.tools.closed_loop`) uses it too. Time is passed in: ``now_s`` is the
receive clock (monotonic in the node, the simulated time in-process), ``t_s`` the sensors'
clock of the stamps.

- **Acceptance.** A sample older than the last accepted one of its input is dropped and
  counted (``out_of_order``); malformed messages are counted by the adapter
  (:meth:`EstimatorSupervisor.count_malformed`). IMU samples need a magnetometer sample
  first in general mode (the TRIAD (4.81)); the newest one goes with each IMU sample.
- **Start-up** (``start='triad'``, general mode): once an IMU sample and every needed encoder
  sample (winch unless the link is fixed, gimbal) have arrived, the observer is initialised
  quasi-statically (Sect. 4.8.3): ``q`` from the encoders with zero rates, ``R_R`` from the
  TRIAD of the accelerometer (taken as gravity) and the magnetometer, marked trusted so the
  observer's outlier gate acts at once. From then on every sample is fed. ``start='given'``:
  the caller initialised the observer (the in-process runner's prior); the planar observer
  needs no start-up.
- **Schedule.** An IMU sample at least ``(1 - 0.25) / publish_rate_hz`` after the last
  published stamp is due: the estimate is predicted to that IMU sample's time and published
  with its stamp, so every command computed from it carries the stamp of the IMU sample it
  answers (docs/mavlink.md, "IMU-to-setpoint latency"); an encoder sample newer than it is
  already in the observer and predicted back to the IMU time. The watchdog
  (:meth:`EstimatorSupervisor.on_watchdog`, called by a timer) publishes while no IMU sample
  was accepted for ``max(0.1 s, 1 / publish_rate_hz)``. A stamp is never published twice.
- **Gap ladder** (issue of the degraded modes; thresholds in docs/nodes.md). The needed inputs
  are the IMU, the needed encoders and, in general mode with ``platform_required``, the
  platform. Each is *fresh* up to its stale timeout. A needed input older than its timeout
  but not older than ``gap_horizon_s`` is *bridged*: the estimate is still published, the
  observer's prediction (4.106) carrying it, with the quality DEGRADED and the bridged inputs
  named; while the IMU is bridged the watchdog predicts the estimate to the receive time
  mapped onto the sensors' clock (the newest sample's stamp plus the time since it arrived),
  the only case in which an estimate is stamped later than the newest sample. A needed input
  older than ``max(timeout, gap_horizon_s)`` (or never received) makes the quality WITHHELD:
  nothing is published until it is fresh again. After that the estimate stays DEGRADED
  (``recovering``) for ``recovery_s`` once every needed input is fresh again: the observer
  re-converges from a prediction longer than the horizon (the rate errors of the high-gain
  observer fall to 1 % in 6.6 ``eps``, docs/observers.md), and a controller resuming from a
  hold should not lock onto that transient (a bridged gap needs no recovery: the controller
  tracked through it). The quality is DEGRADED with ``degraded_by`` naming the bridged
  inputs, or ``('recovering',)``.
- **No estimate.** When the observer has no finite estimate
  (:class:`~tethered_uav_ros.estimation.base.EstimatorFailure`: a poisoned state it restarts
  from its next samples) nothing is published for that step: the quality is WITHHELD with the
  cause as the reason, counted in ``failures``, and the recovery of a withheld gap follows
  (the controller's estimate goes stale and it holds safely, as for any gap).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.frames import E3
from tethered_uav_ros.core.measurements import (AppliedInputs, GimbalMeasurement,
                                                ImuMeasurement, LinkLengthMeasurement)
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import check_fields, param, shared
from tethered_uav_ros.estimation.attitude import triad
from tethered_uav_ros.estimation.base import Estimate, EstimatorFailure
from tethered_uav_ros.estimation.hgo import GeneralObserverConfig

#: Observer modes: the general observer (IMU + encoders) or the planar IMU-only one.
MODES = ('general', 'planar')
#: Start-up: the quasi-static TRIAD initialisation, or an observer initialised by the caller.
STARTS = ('triad', 'given')
#: The inputs, in the order of the diagnostics.
INPUTS = ('imu', 'mag', 'winch', 'gimbal', 'platform', 'platform_accel', 'inputs')
#: Default stale timeouts [s] (the node's ``stale_timeout.<input>_s``).
DEFAULT_STALE_TIMEOUTS_S = {'imu': 0.1, 'mag': 1.0, 'winch': 0.1, 'gimbal': 0.1,
                            'platform': 0.5, 'platform_accel': 0.5, 'inputs': 0.2}
#: Smallest sine of the angle between gravity and the magnetic field (body and world) for the
#: start-up TRIAD; below it the start attitude is the identity (corrected later by (4.81)).
START_MIN_SIN = 0.1
#: Slack of the publish period for IMU stamp jitter [fraction of the period].
JITTER_FRACTION = 0.25
#: Shortest IMU silence [s] after which the watchdog publishes (longer than a late batch).
WATCHDOG_MIN_SILENCE_S = 0.1
#: ``degraded_by`` of an estimate that re-converges after a gap.
RECOVERING = 'recovering'


class Quality(str, enum.Enum):
    """The estimate's place on the gap ladder (module docstring)."""

    NOMINAL = 'nominal'
    DEGRADED = 'degraded'
    WITHHELD = 'withheld'


def _timeout(name: str) -> float:
    return param(DEFAULT_STALE_TIMEOUTS_S[name], description=f'age after which {name} is '
                 'stale', unit='s', min=1e-3, max=60.0, name=f'stale_timeout.{name}_s',
                 tunable=True)


@dataclass(frozen=True)
class StaleTimeouts:
    """The stale timeout [s] of each input of :data:`INPUTS` (``stale_timeout.<input>_s``)."""

    imu: float = _timeout('imu')
    mag: float = _timeout('mag')
    winch: float = _timeout('winch')
    gimbal: float = _timeout('gimbal')
    platform: float = _timeout('platform')
    platform_accel: float = _timeout('platform_accel')
    inputs: float = _timeout('inputs')

    def __post_init__(self) -> None:
        check_fields(self)

    def as_dict(self) -> dict[str, float]:
        """``{input: timeout}`` in :data:`INPUTS` order."""
        return {name: float(getattr(self, name)) for name in INPUTS}


@dataclass(frozen=True)
class EstimatorSupervisorConfig:
    """Settings of :class:`EstimatorSupervisor` (the estimator node's parameters).

    The fields carry their parameters' specs (``core.specs.param``; the timeouts those of
    :class:`StaleTimeouts`), checked on creation; the estimator node declares its parameters
    from them, so each bound is written here only.

    Attributes:
        mode: ``general`` or ``planar`` (:data:`MODES`).
        publish_rate_hz: rate of the estimate on the IMU stamps [Hz].
        platform_required: general mode: publish only with a fresh (or bridged) platform.
        stale_timeouts_s: age [s] after which each input of :data:`INPUTS` is stale.
        gap_horizon_s: longest gap [s] of a needed input bridged by prediction (DEGRADED).
        recovery_s: after a withheld gap, how long the estimate stays DEGRADED
            (``recovering``) once every needed input is fresh again [s]; 0.35 s is 7 ``eps``
            of the default observer.
        start: ``triad`` or ``given`` (:data:`STARTS`).
        magnetic_field_enu_t: the world field ``h_W`` [T] of the start-up TRIAD.
        every_imu_sample: every accepted IMU sample is due (estimation on every IMU
            sample); ``publish_rate_hz`` then only sets the watchdog's period.
    """

    mode: str = param('general', description="observer: 'general' (IMU + encoders, Sect. 4.7) "
                      "or 'planar' (IMU only, Sect. 4.8)", unit='choice', choices=MODES)
    publish_rate_hz: float = param(100.0, description='rate of tether/state and vehicle/odom '
                                   '(on imu/data stamps)', unit='Hz', min=1.0, max=1000.0)
    platform_required: bool = param(True, description='general mode: publish only with fresh '
                                    'platform/odom (false: a platform at rest at the origin '
                                    'until the first one)', unit='bool')
    stale_timeouts_s: Mapping[str, float] = field(
        default_factory=lambda: dict(DEFAULT_STALE_TIMEOUTS_S))
    gap_horizon_s: float = param(0.5, description="longest gap of a needed input (imu, "
                                 "encoders, platform) that the observer's prediction bridges, "
                                 'published as degraded; after it nothing is published',
                                 unit='s', min=0.0, max=10.0, tunable=True)
    recovery_s: float = param(0.35, description='after a withheld gap, how long the estimate '
                              'stays degraded (recovering) once every needed input is fresh '
                              'again: the observer re-converges (6.6 eps for 1 % of the rate '
                              'errors)', unit='s', min=0.0, max=10.0, tunable=True,
                              name='gap_recovery_s')
    start: str = param('triad', description='start-up: the quasi-static TRIAD '
                       'initialisation, or an observer initialised by the caller',
                       unit='choice', choices=STARTS)
    magnetic_field_enu_t: tuple = shared(GeneralObserverConfig, 'magnetic_field_enu_t')
    every_imu_sample: bool = param(False, description='publish an estimate on every accepted '
                                   'IMU sample (control on every IMU sample); publish_rate_hz '
                                   'then sets only the watchdog', unit='bool',
                                   name='publish_every_imu_sample')

    def __post_init__(self) -> None:
        owner = 'EstimatorSupervisorConfig'
        check_fields(self)
        timeouts = dict(DEFAULT_STALE_TIMEOUTS_S)
        for name, value in dict(self.stale_timeouts_s).items():
            if name not in timeouts:
                raise ValueError(f'{owner}.stale_timeouts_s[{name!r}]: unknown input; known: '
                                 f'{INPUTS}')
            timeouts[name] = value
        try:
            checked = StaleTimeouts(**timeouts)
        except InvalidParameterError as exc:
            raise InvalidParameterError(f'{owner}.stale_timeouts_s ({exc.name})', exc.value,
                                        exc.rule) from exc
        object.__setattr__(self, 'stale_timeouts_s', checked.as_dict())


@dataclass(frozen=True, eq=False)
class EstimateOutput:
    """One estimate to publish.

    Attributes:
        estimate: the observer's :class:`~tethered_uav_ros.estimation.base.Estimate` at its
            ``t_s`` (the stamp).
        quality: NOMINAL or DEGRADED.
        degraded_by: why it is DEGRADED: the needed inputs older than their stale timeout
            that the prediction bridges, or ``('recovering',)`` (empty when NOMINAL).
        by_watchdog: published by the watchdog (no IMU sample triggered it).
    """

    estimate: Estimate
    quality: Quality
    degraded_by: tuple[str, ...]
    by_watchdog: bool


@dataclass(frozen=True)
class Health:
    """The quality of the published estimate since ``stamp_s`` [s] and why."""

    quality: Quality
    degraded_by: tuple[str, ...]
    stamp_s: float
    reason: str


class EstimatorSupervisor:
    """An observer of Table 4.6 with its start-up, schedule and gap ladder (module doc).

    Args:
        params: the system parameters (the actuator mode decides the needed encoders).
        observer: a :class:`~tethered_uav_ros.estimation.base.StateEstimator` (general
            observers also have ``initialize(t_s, state, attitude_trusted=...)``).
        config: :class:`EstimatorSupervisorConfig`.
    """

    def __init__(self, params: SystemParams, observer,
                 config: EstimatorSupervisorConfig | None = None) -> None:
        self.params = params
        self.observer = observer
        self.config = config if config is not None else EstimatorSupervisorConfig()
        cfg = self.config
        self._timeouts = dict(cfg.stale_timeouts_s)
        self._field_w = np.asarray(cfg.magnetic_field_enu_t, dtype=float)
        self._period_s = 1.0 / cfg.publish_rate_hz
        #: The IMU silence [s] after which the watchdog publishes.
        self.watchdog_silence_s = max(WATCHDOG_MIN_SILENCE_S, self._period_s)
        self.out_of_order = dict.fromkeys(INPUTS, 0)
        self.malformed = dict.fromkeys(INPUTS, 0)
        #: Estimates the observer could not give (:class:`EstimatorFailure`), and the last one.
        self.failures = 0
        self.last_failure = ''
        self._last_stamp = dict.fromkeys(INPUTS, -math.inf)
        self._arrival = dict.fromkeys(INPUTS, -math.inf)
        self.mag_flu_tesla: np.ndarray | None = None
        self._latest: dict = {'imu': None, 'winch': None, 'gimbal': None}
        self.platform = PlatformState.static()
        self.initialized = cfg.mode == 'planar' or cfg.start == 'given'
        self._t_estimate = -math.inf
        self._t_estimate_at_s = -math.inf
        self._last_due_s = -math.inf
        self._published_stamp_s = -math.inf
        self.published = 0
        self.published_by_watchdog = 0
        self.withheld_reason = 'no samples yet'
        self.last_estimate: Estimate | None = None
        self.health = Health(Quality.WITHHELD, (), -math.inf, 'no samples yet')
        #: The last publish step that withheld the estimate (-inf: none since the start).
        self._unfresh_s = -math.inf
        self.events: list[str] = []

    def configure(self, config: EstimatorSupervisorConfig) -> None:
        """New stale timeouts and gap thresholds from the next sample on (live tuning).

        The mode, the publish rate, the start and the field may not change (the schedule and
        the start-up are set up from them).
        """
        fixed = ('mode', 'publish_rate_hz', 'start', 'platform_required', 'every_imu_sample')
        changed = [name for name in fixed if getattr(config, name) != getattr(self.config, name)]
        if changed or tuple(config.magnetic_field_enu_t) != tuple(
                self.config.magnetic_field_enu_t):
            raise ValueError(f'EstimatorSupervisor.configure: {changed or "the field"} cannot '
                             'change at run time')
        self.config = config
        self._timeouts = dict(config.stale_timeouts_s)

    # --- inputs ----------------------------------------------------------------------------

    def count_malformed(self, name: str) -> None:
        """Count a message of input ``name`` that could not be parsed (the adapter's)."""
        self.malformed[name] += 1

    def _accept(self, name: str, now_s: float, t_s: float) -> bool:
        """Mark an input's arrival; False (counted) for a stamp older than the last one."""
        if t_s < self._last_stamp[name]:
            self.out_of_order[name] += 1
            return False
        self._last_stamp[name] = t_s
        self._arrival[name] = now_s
        return True

    def _newest(self, now_s: float, t_s: float) -> None:
        if t_s > self._t_estimate:
            self._t_estimate, self._t_estimate_at_s = t_s, now_s

    def on_mag(self, now_s: float, t_s: float, mag_flu_tesla: np.ndarray) -> bool:
        """A magnetometer sample [T] (FLU); False if out of order."""
        if not self._accept('mag', now_s, t_s):
            return False
        self.mag_flu_tesla = np.asarray(mag_flu_tesla, dtype=float)
        return True

    def mag_for_imu(self) -> np.ndarray | None:
        """The magnetometer value to combine with a new IMU sample; None while waiting."""
        if self.mag_flu_tesla is None:
            if self.config.mode == 'general':
                self.withheld_reason = 'waiting for the first imu/mag sample'
                return None
            return np.zeros(3)
        return self.mag_flu_tesla

    def on_imu(self, now_s: float, meas: ImuMeasurement) -> EstimateOutput | None:
        """An IMU sample; returns the estimate when this sample makes one due."""
        if not self._accept('imu', now_s, meas.t_s):
            return None
        self._latest['imu'] = meas
        if not self._ready_to_feed():
            return None
        self.observer.update_imu(meas)
        self._newest(now_s, meas.t_s)
        if (not self.config.every_imu_sample
                and meas.t_s < self._last_due_s + (1.0 - JITTER_FRACTION) * self._period_s):
            return None
        self._last_due_s = meas.t_s
        return self._publish(now_s, by_watchdog=False, t_s=meas.t_s)

    def on_link_length(self, now_s: float, meas: LinkLengthMeasurement) -> bool:
        """A winch encoder sample; False if out of order."""
        if not self._accept('winch', now_s, meas.t_s):
            return False
        self._latest['winch'] = meas
        if self._ready_to_feed():
            self.observer.update_link_length(meas)
            self._newest(now_s, meas.t_s)
        return True

    def on_gimbal(self, now_s: float, meas: GimbalMeasurement) -> bool:
        """A gimbal encoder sample; False if out of order."""
        if not self._accept('gimbal', now_s, meas.t_s):
            return False
        self._latest['gimbal'] = meas
        if self._ready_to_feed():
            self.observer.update_gimbal(meas)
            self._newest(now_s, meas.t_s)
        return True

    def on_measurement(self, now_s: float, meas) -> EstimateOutput | None:
        """Dispatch a measurement of :mod:`tethered_uav_ros.core.measurements` by type."""
        if isinstance(meas, ImuMeasurement):
            return self.on_imu(now_s, meas)
        if isinstance(meas, GimbalMeasurement):
            self.on_gimbal(now_s, meas)
        elif isinstance(meas, LinkLengthMeasurement):
            self.on_link_length(now_s, meas)
        else:
            raise TypeError(f'on_measurement: {type(meas).__name__} is not a measurement')
        return None

    def on_platform(self, now_s: float, t_s: float, platform: PlatformState) -> bool:
        """The platform motion at ``t_s``; False if out of order."""
        if not self._accept('platform', now_s, t_s):
            return False
        self.platform = platform
        self.observer.set_platform(platform, t_s)
        return True

    def on_platform_accel(self, now_s: float, t_s: float) -> bool:
        """The arrival of a platform acceleration (combined with the odometry by the adapter)."""
        return self._accept('platform_accel', now_s, t_s)

    def on_inputs(self, now_s: float, inputs: AppliedInputs) -> bool:
        """The applied inputs (``controller/compensator``); False if out of order."""
        if not self._accept('inputs', now_s, inputs.t_s):
            return False
        self.observer.set_inputs(inputs.t_s, inputs.thrust_n, inputs.thrust_rate_n_s,
                                 inputs.winch_force_n)
        return True

    # --- start-up --------------------------------------------------------------------------

    def start_given(self, now_s: float) -> None:
        """Count the caller's initialisation at ``now_s`` as one sample of every needed input.

        ``start='given'``: the observer's prior is as good as a sample, so the first estimate
        is not withheld.
        """
        if self.config.start != 'given':
            raise RuntimeError("start_given: the configuration's start is not 'given'")
        for name in self.needed_inputs():
            self._arrival[name] = max(self._arrival[name], now_s)
        self._unfresh_s = -math.inf

    def needed_encoders(self) -> tuple[str, ...]:
        """The encoders the observer needs: none (planar), gimbal (fixed link), both."""
        if self.config.mode == 'planar':
            return ()
        return ('gimbal',) if self.params.actuator.mode == 'fixed' else ('winch', 'gimbal')

    def _ready_to_feed(self) -> bool:
        if not self.initialized:
            self._try_initialize()
        return self.initialized

    def _try_initialize(self) -> None:
        latest = self._latest
        missing = [name for name in self.needed_encoders() if latest[name] is None]
        imu, gimbal, length = latest['imu'], latest['gimbal'], latest['winch']
        if imu is None or missing:
            self.withheld_reason = 'waiting for the first samples of ' + ', '.join(
                (['imu'] if imu is None else []) + missing)
            return
        rotation = triad(imu.specific_force_flu, E3, imu.mag_flu_tesla, self._field_w,
                         START_MIN_SIN)
        l_m = self.params.actuator.fixed_length_m if length is None else length.length_m
        t_s = max(s.t_s for s in (imu, gimbal, length) if s is not None)
        state = TetherState(q=(l_m, gimbal.elevation_rad, gimbal.azimuth_rad),
                            q_dot=np.zeros(3),
                            rotation_wr=np.eye(3) if rotation is None else rotation,
                            omega_r=imu.gyro_flu)
        # At rest the accelerometer reads gravity: a TRIAD attitude good to a few degrees (on
        # a moving deck, its accelerations), so the observer's outlier gate acts at once.
        if rotation is not None:
            self.observer.initialize(t_s, state, attitude_trusted=True)
        else:
            self.observer.initialize(t_s, state)
        arrival = max(self._arrival[name] for name in ('imu', *self.needed_encoders()))
        self._t_estimate, self._t_estimate_at_s = t_s, arrival
        self.initialized = True
        self.events.append(f'observer initialised at t={t_s:.3f} s: q={state.q.tolist()}')

    # --- the ladder and publishing ---------------------------------------------------------

    def age_s(self, name: str, now_s: float) -> float:
        """Seconds since input ``name`` last arrived (``inf`` if never)."""
        return now_s - self._arrival[name]

    def is_stale(self, name: str, now_s: float) -> bool:
        """Whether input ``name`` is older than its stale timeout (or never arrived)."""
        return self.age_s(name, now_s) > self._timeouts[name]

    def needed_inputs(self) -> list[str]:
        """The inputs without which nothing is published (module docstring)."""
        needed = ['imu', *self.needed_encoders()]
        if self.config.mode == 'general' and self.config.platform_required:
            needed.append('platform')
        return needed

    def stale_inputs(self, now_s: float) -> list[str]:
        """Needed inputs older than their stale timeout (degraded_by or withheld)."""
        return [name for name in self.needed_inputs() if self.is_stale(name, now_s)]

    def quality(self, now_s: float) -> tuple[Quality, tuple[str, ...], str]:
        """``(quality, degraded_by, reason)`` of an estimate published now (module doc)."""
        horizon = self.config.gap_horizon_s
        over, bridged = [], []
        for name in self.needed_inputs():
            age, timeout = self.age_s(name, now_s), self._timeouts[name]
            if age > max(timeout, horizon):
                over.append(name)
            elif age > timeout:
                bridged.append(name)
        if over:
            return Quality.WITHHELD, (), 'stale: ' + ', '.join(over)
        if bridged:
            ages = ', '.join(f'{name} {self.age_s(name, now_s):.2f} s' for name in bridged)
            return Quality.DEGRADED, tuple(bridged), f'bridging a gap of {ages} by prediction'
        if now_s < self._unfresh_s + self.config.recovery_s:
            return Quality.DEGRADED, (RECOVERING,), (
                f'recovering from a gap for {self.config.recovery_s:g} s (the observer '
                're-converges)')
        return Quality.NOMINAL, (), 'nominal'

    def _note_gap(self, now_s: float) -> None:
        """Remember the last publish step that withheld the estimate (the recovery's start)."""
        horizon = self.config.gap_horizon_s
        if any(self.age_s(name, now_s) > max(self._timeouts[name], horizon)
               for name in self.needed_inputs()):
            self._unfresh_s = now_s

    def on_watchdog(self, now_s: float) -> EstimateOutput | None:
        """The publish step without IMU samples (module docstring); call it periodically."""
        if self.age_s('imu', now_s) < self.watchdog_silence_s:
            return None
        output = self._publish(now_s, by_watchdog=True)
        if output is not None:
            self.published_by_watchdog += 1
        return output

    def estimate_at(self, now_s: float, t_s: float) -> EstimateOutput | None:
        """The estimate at ``t_s`` unless withheld (the in-process runner's every step)."""
        self._note_gap(now_s)
        quality, degraded_by, reason = self.quality(now_s)
        if quality is Quality.WITHHELD or not self.initialized:
            self._set_health(quality, degraded_by, t_s, reason if self.initialized
                             else self.withheld_reason)
            return None
        estimate = self._estimate(now_s, t_s)
        if estimate is None:
            return None
        self.last_estimate = estimate
        self._set_health(quality, degraded_by, t_s, reason)
        return EstimateOutput(estimate, quality, degraded_by, by_watchdog=False)

    def _estimate(self, now_s: float, t_s: float) -> Estimate | None:
        """The observer's estimate at ``t_s``, or None (withheld) when it has none."""
        try:
            return self.observer.estimate(t_s)
        except EstimatorFailure as exc:
            self.failures += 1
            self.last_failure = str(exc)
            self.withheld_reason = str(exc)
            self._unfresh_s = now_s
            if self.health.quality is not Quality.WITHHELD:
                self.events.append(f'{exc}: nothing published until the observer has a '
                                   'finite estimate again')
            self._set_health(Quality.WITHHELD, (), self._published_stamp_s, str(exc))
            return None

    def _publish(self, now_s: float, by_watchdog: bool,
                 t_s: float | None = None) -> EstimateOutput | None:
        """The estimate at ``t_s`` (the triggering IMU sample's time), else at the newest."""
        self._note_gap(now_s)
        quality, degraded_by, reason = self.quality(now_s)
        if quality is Quality.WITHHELD:
            self.withheld_reason = reason
            self._set_health(quality, (), self._published_stamp_s, reason)
            return None
        if not self.initialized:
            return None
        if t_s is None:
            t_s = self._t_estimate
        if 'imu' in degraded_by and by_watchdog:
            # Bridging an IMU gap: predict to the receive time on the sensors' clock.
            t_s = max(t_s, self._t_estimate + (now_s - self._t_estimate_at_s))
        if not t_s > self._published_stamp_s:
            return None
        estimate = self._estimate(now_s, t_s)
        if estimate is None:
            return None
        self.last_estimate = estimate
        self.published += 1
        self._published_stamp_s = t_s
        # The schedule counts from any published stamp: after a watchdog's estimate the next
        # IMU sample is due a period later, not at once (a burst at the IMU rate).
        self._last_due_s = max(self._last_due_s, t_s)
        self.withheld_reason = ''
        self._set_health(quality, degraded_by, t_s, reason)
        return EstimateOutput(estimate, quality, degraded_by, by_watchdog)

    def _set_health(self, quality: Quality, degraded_by: tuple[str, ...], stamp_s: float,
                    reason: str) -> None:
        if (quality, degraded_by) != (self.health.quality, self.health.degraded_by):
            self.health = Health(quality, degraded_by, stamp_s, reason)
