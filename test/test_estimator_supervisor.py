"""The estimator supervisor without ROS: start-up, acceptance, schedule and the gap ladder.

The observer is the general observer of ``config/cable.yaml`` on the samples of a static
hover (link ``q = (2.0, 0.8, 0.1)``, tension 5 N, yaw 0.3 rad) above a displaced, yawed
platform: exact, noise-free measurements, so the estimate equals the hover to rounding and
the tests can be about which estimates come out, when and with which quality. Samples carry
stamps on a sensors' clock (``STAMP0_S + k * 10 ms``); the receive time ``now`` is another
clock, passed in.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tethered_uav_ros.core.frames import (E3, link_direction, rot_z,
                                          rotation_from_thrust_axis_and_yaw)
from tethered_uav_ros.core.measurements import (AppliedInputs, GimbalMeasurement, ImuMeasurement,
                                                LinkLengthMeasurement)
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.estimation.hgo import (DEFAULT_MAGNETIC_FIELD_ENU_T, GeneralObserver,
                                             GeneralObserverConfig)
from tethered_uav_ros.estimation.supervisor import (EstimatorSupervisor,
                                                    EstimatorSupervisorConfig, Quality)

PARAMS = load_system_params(config_path('cable'))
G, MASS = PARAMS.gravity_m_s2, PARAMS.vehicle.mass_kg
Q = np.array([2.0, 0.8, 0.1])
LINK_FORCE_N = 5.0
PLATFORM = PlatformState.static(position_w=[0.3, -0.2, 0.1], rotation_wc=rot_z(0.2))
THRUST_VECTOR = MASS * G * E3 + LINK_FORCE_N * PLATFORM.rotation_wc @ link_direction(Q[1], Q[2])
THRUST_N = float(np.linalg.norm(THRUST_VECTOR))
R_R = rotation_from_thrust_axis_and_yaw(THRUST_VECTOR / THRUST_N, 0.3)
SPECIFIC_FORCE_FLU = R_R.T @ (G * E3)
MAG_FLU = R_R.T @ np.array(DEFAULT_MAGNETIC_FIELD_ENU_T)
STAMP0_S = 500.0
PERIOD_S = 0.01
#: Timeouts of the node's defaults: IMU and encoders 0.1 s, platform 0.5 s.
HORIZON_S = 0.5


def make(**overrides) -> EstimatorSupervisor:
    settings = dict(publish_rate_hz=50.0, gap_horizon_s=HORIZON_S)
    settings.update(overrides)
    observer = GeneralObserver(PARAMS, GeneralObserverConfig())
    return EstimatorSupervisor(PARAMS, observer, EstimatorSupervisorConfig(**settings))


def now(k: float) -> float:
    return 20.0 + k * PERIOD_S


def stamp(k: float) -> float:
    return STAMP0_S + k * PERIOD_S


def imu(k: float) -> ImuMeasurement:
    return ImuMeasurement(stamp(k), SPECIFIC_FORCE_FLU, np.zeros(3), MAG_FLU)


class Feeder:
    """One round of samples per ``k``; the sensors listed in ``silent`` send nothing."""

    def __init__(self, core: EstimatorSupervisor) -> None:
        self.core = core
        self.silent: set[str] = set()
        self.outputs = []

    def round(self, k: int, receive_s: float | None = None) -> None:
        core = self.core
        t_now = now(k) if receive_s is None else receive_s
        core.on_platform(t_now, stamp(k), PLATFORM)
        core.on_inputs(t_now, AppliedInputs(stamp(k), THRUST_N, 0.0, -LINK_FORCE_N, 0.0))
        if 'mag' not in self.silent:
            core.on_mag(t_now, stamp(k), MAG_FLU)
        if 'winch' not in self.silent:
            core.on_link_length(t_now, LinkLengthMeasurement(stamp(k), Q[0]))
        if 'gimbal' not in self.silent:
            core.on_gimbal(t_now, GimbalMeasurement(stamp(k), Q[1], Q[2]))
        if 'imu' not in self.silent:
            self._keep(core.on_imu(t_now, imu(k)))
        self._keep(core.on_watchdog(t_now))

    def _keep(self, output) -> None:
        if output is not None:
            self.outputs.append(output)


def started(rounds: int = 10) -> Feeder:
    feeder = Feeder(make())
    for k in range(rounds):
        feeder.round(k)
    return feeder


def test_start_up_waits_for_mag_then_every_sensor_and_initialises_by_triad():
    core = make()
    assert core.mag_for_imu() is None and 'imu/mag' in core.withheld_reason
    core.on_mag(now(0), stamp(0), MAG_FLU)
    assert np.array_equal(core.mag_for_imu(), MAG_FLU)
    assert core.on_imu(now(0), imu(0)) is None and not core.initialized
    assert core.withheld_reason == 'waiting for the first samples of winch, gimbal'
    core.on_link_length(now(0), LinkLengthMeasurement(stamp(0), Q[0]))
    core.on_gimbal(now(0), GimbalMeasurement(stamp(0), Q[1], Q[2]))
    assert core.initialized and core.events and 'observer initialised' in core.events[0]
    core.on_platform(now(0), stamp(0), PLATFORM)
    core.on_inputs(now(0), AppliedInputs(stamp(0), THRUST_N, 0.0, -LINK_FORCE_N, 0.0))
    output = core.on_imu(now(1), imu(1))
    assert output is not None and output.quality is Quality.NOMINAL
    np.testing.assert_allclose(output.estimate.state.q, Q, atol=1e-9)
    # The accelerometer read as gravity: the TRIAD attitude of the hover.
    np.testing.assert_allclose(output.estimate.state.rotation_wr, R_R, atol=1e-9)


def test_out_of_order_samples_are_dropped_and_counted():
    feeder = started()
    core = feeder.core
    assert not core.on_link_length(now(10), LinkLengthMeasurement(stamp(5), 2.5))
    assert core.on_imu(now(10), imu(3)) is None
    assert core.out_of_order['winch'] == 1 and core.out_of_order['imu'] == 1
    core.count_malformed('gimbal')
    assert core.malformed['gimbal'] == 1


def test_estimates_at_the_publish_rate_on_imu_stamps_never_twice():
    feeder = started(41)
    stamps = [o.estimate.t_s for o in feeder.outputs]
    # IMU at 100 Hz, publish_rate_hz 50: every other IMU sample, 20 ms apart.
    assert np.allclose(np.diff(stamps), 0.02) and len(set(stamps)) == len(stamps)
    assert all(o.quality is Quality.NOMINAL and not o.by_watchdog for o in feeder.outputs)
    assert feeder.core.health.quality is Quality.NOMINAL


def test_an_encoder_gap_is_bridged_up_to_the_horizon_then_withheld_then_nominal_again():
    feeder = started()
    core = feeder.core
    feeder.silent = {'gimbal'}
    qualities = {}
    for k in range(10, 80):
        count = len(feeder.outputs)
        feeder.round(k)
        if len(feeder.outputs) > count:
            qualities[k] = (feeder.outputs[-1].quality, feeder.outputs[-1].degraded_by)
    gap_s = {k: (k - 9) * PERIOD_S for k in qualities}
    # The last gimbal sample arrived at k = 9: fresh up to 0.1 s, degraded_by up to 0.5 s.
    assert all(q == (Quality.NOMINAL, ()) for k, q in qualities.items() if gap_s[k] <= 0.1)
    degraded_by = [k for k, q in qualities.items() if q == (Quality.DEGRADED, ('gimbal',))]
    assert degraded_by and all(0.1 < gap_s[k] <= HORIZON_S for k in degraded_by)
    assert max(gap_s.values()) <= HORIZON_S + 1e-9
    assert core.health.quality is Quality.WITHHELD and 'stale: gimbal' in core.withheld_reason
    # The predicted estimate of a static hover stays the hover.
    np.testing.assert_allclose(feeder.outputs[-1].estimate.state.q, Q, atol=1e-6)
    # The gimbal back: the estimate is recovering (DEGRADED) for recovery_s (0.35 s), then
    # nominal again.
    feeder.silent = set()
    count = len(feeder.outputs)
    for k in range(80, 130):
        feeder.round(k)
    back = feeder.outputs[count:]
    recovering = [o for o in back if o.degraded_by == ('recovering',)]
    assert recovering and recovering[0] is back[0]
    span = recovering[-1].estimate.t_s - back[0].estimate.t_s
    assert 0.3 <= span <= 0.35
    assert back[-1].quality is Quality.NOMINAL and core.health.quality is Quality.NOMINAL
    first_nominal = next(o for o in back if o.quality is Quality.NOMINAL)
    assert core.health.stamp_s == first_nominal.estimate.t_s


def test_an_imu_gap_is_bridged_by_the_watchdog_predicting_to_the_receive_time():
    feeder = started()
    feeder.silent = {'imu'}
    for k in range(10, 40):
        feeder.round(k)
    watchdog = [o for o in feeder.outputs if o.by_watchdog]
    assert watchdog and all(o.quality is Quality.DEGRADED and 'imu' in o.degraded_by
                            for o in watchdog)
    # With the encoders still arriving the newest sample is theirs (stamp(k)); the receive
    # clock maps onto it exactly here, so the prediction lands on the encoders' stamps.
    last = watchdog[-1]
    assert last.estimate.t_s == pytest.approx(stamp(39))
    # A total silence: only the watchdog, predicting to the mapped receive time.
    feeder.silent = {'imu', 'mag', 'winch', 'gimbal'}
    count = len(feeder.outputs)
    for step in range(1, 5):
        feeder.core.on_platform(now(39 + step), stamp(39 + step), PLATFORM)
        output = feeder.core.on_watchdog(now(39) + 0.03 * step)
        if output is not None:
            feeder.outputs.append(output)
    predicted = feeder.outputs[count:]
    assert predicted and all(o.estimate.t_s > stamp(39) for o in predicted)
    assert np.all(np.diff([o.estimate.t_s for o in predicted]) > 0.0)
    # Past the horizon (0.5 s since the IMU's last sample at k = 9): withheld.
    assert feeder.core.on_watchdog(now(9) + HORIZON_S + 0.01) is None
    assert feeder.core.health.quality is Quality.WITHHELD


def test_a_zero_horizon_withholds_at_once_and_a_given_start_is_not_withheld():
    feeder = Feeder(make(gap_horizon_s=0.0))
    for k in range(10):
        feeder.round(k)
    feeder.silent = {'winch'}
    for k in range(10, 30):
        feeder.round(k)
    assert all(o.quality is Quality.NOMINAL for o in feeder.outputs)
    assert feeder.core.health.quality is Quality.WITHHELD
    observer = GeneralObserver(PARAMS, GeneralObserverConfig())
    observer.initialize(0.0, TetherState(q=Q, q_dot=np.zeros(3), rotation_wr=R_R,
                                         omega_r=np.zeros(3)))
    core = EstimatorSupervisor(PARAMS, observer, EstimatorSupervisorConfig(start='given'))
    assert core.estimate_at(0.0, 0.0) is None
    core.on_platform(0.0, 0.0, PLATFORM)
    core.start_given(0.0)
    output = core.estimate_at(0.05, 0.05)
    assert output is not None and output.quality is Quality.NOMINAL
    np.testing.assert_allclose(output.estimate.state.q, Q, atol=1e-9)
    assert core.estimate_at(0.2, 0.2).quality is Quality.DEGRADED
    with pytest.raises(RuntimeError, match='given'):
        make().start_given(0.0)


def test_configuration_is_validated():
    with pytest.raises(ValueError, match='mode'):
        EstimatorSupervisorConfig(mode='kalman')
    with pytest.raises(ValueError, match='gap_horizon_s'):
        EstimatorSupervisorConfig(gap_horizon_s=-1.0)
    with pytest.raises(ValueError, match='unknown input'):
        EstimatorSupervisorConfig(stale_timeouts_s={'lidar': 0.1})
    with pytest.raises(ValueError, match='stale_timeouts_s'):
        EstimatorSupervisorConfig(stale_timeouts_s={'imu': math.nan})


def test_an_observer_without_a_finite_estimate_withholds_then_recovers():
    from tethered_uav_ros.estimation.base import EstimatorFailure
    feeder = started(20)
    core = feeder.core
    published = len(feeder.outputs)
    estimate = core.observer.estimate

    def failing(t_s):
        raise EstimatorFailure('state_not_finite', 'q is nan')

    core.observer.estimate = failing
    for k in range(20, 30):
        feeder.round(k)
    # Nothing is published, nothing raises: WITHHELD with the cause, counted, one event.
    assert len(feeder.outputs) == published
    assert core.health.quality is Quality.WITHHELD and 'state_not_finite' in core.health.reason
    assert core.failures >= 5 and 'state_not_finite' in core.withheld_reason
    assert sum('state_not_finite' in text for text in core.events) == 1
    core.observer.estimate = estimate
    for k in range(30, 80):
        feeder.round(k)
    # A finite estimate again: recovering (DEGRADED) for recovery_s, then NOMINAL.
    qualities = [o.quality for o in feeder.outputs[published:]]
    assert qualities[0] is Quality.DEGRADED and qualities[-1] is Quality.NOMINAL
    assert feeder.outputs[published].degraded_by == ('recovering',)


def test_after_a_watchdog_estimate_the_next_imu_sample_waits_a_period():
    feeder = started(21)
    core = feeder.core
    # A stall of the IMU (0.15 s, under its 0.1 s timeout + horizon: bridged) after k = 20:
    # the watchdog publishes at the newest stamp; the IMU sample 10 ms after that stamp is
    # then not due (publish_rate_hz 50: 20 ms), the one 20 ms after it is.
    feeder.silent = {'imu'}
    feeder.round(21, receive_s=now(21) + 0.15)
    by_watchdog = feeder.outputs[-1]
    assert by_watchdog.by_watchdog
    feeder.silent = set()
    t_s = by_watchdog.estimate.t_s
    k = round((t_s - STAMP0_S) / PERIOD_S)
    assert core.on_imu(now(k + 1) + 0.15, imu(k + 1)) is None
    output = core.on_imu(now(k + 2) + 0.15, imu(k + 2))
    assert output is not None and output.estimate.t_s == pytest.approx(stamp(k + 2))


def test_every_imu_sample_publishes_an_estimate_when_asked():
    feeder = Feeder(make(every_imu_sample=True))
    for k in range(41):
        feeder.round(k)
    stamps = [o.estimate.t_s for o in feeder.outputs if not o.by_watchdog]
    # IMU at 100 Hz, publish_rate_hz 50 (the default schedule would give every other one).
    assert len(stamps) >= 39 and np.allclose(np.diff(stamps), PERIOD_S)


def test_an_estimate_is_at_its_imu_sample_when_an_encoder_sample_is_newer():
    """Encoders 4 ms ahead of the IMU sample that makes the estimate due (arrived first): the
    estimate is at the IMU time, its l channel predicted back from the encoder time. The
    back step checked against the first-order formulation ``l - dt l'``."""
    core = make(every_imu_sample=True)
    speed_m_s, lead_s = 0.5, 0.004
    for k in range(80):
        t_now = now(k)
        core.on_platform(t_now, stamp(k), PLATFORM)
        core.on_inputs(t_now, AppliedInputs(stamp(k), THRUST_N, 0.0, -LINK_FORCE_N, 0.0))
        core.on_mag(t_now, stamp(k), MAG_FLU)
        t_encoder = stamp(k) + lead_s
        core.on_link_length(t_now, LinkLengthMeasurement(
            t_encoder, Q[0] + speed_m_s * (t_encoder - STAMP0_S)))
        core.on_gimbal(t_now, GimbalMeasurement(t_encoder, Q[1], Q[2]))
        output = core.on_imu(t_now, imu(k))
    assert output is not None and output.estimate.t_s == stamp(79)
    hgo = core.observer.hgo
    assert hgo.time(0) == stamp(79) + lead_s
    z = hgo.z
    assert z[0, 1] > 0.5 * speed_m_s  # the channel moves: a missing back step shows
    # Second-order term of the step: dt^2 / 2 |l''| <= 8e-6 * 10 m/s^2 (the model's l'' at
    # this hover is far smaller), so 1e-4 m separates it from the 1 mm a missing step leaves.
    assert abs(output.estimate.state.q[0] - (z[0, 0] - lead_s * z[0, 1])) < 1e-4
    assert abs(z[0, 0] - output.estimate.state.q[0]) > 0.5 * lead_s * speed_m_s
