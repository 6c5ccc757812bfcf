"""The operation's phases in the control supervisor and the estimator's ground mode (ROS-free).

:class:`~tethered_uav_ros.control.operation_host.OperationHost` inside
:class:`~tethered_uav_ros.control.supervisor.ControlSupervisor` (what the ``controller`` node
runs with ``operation.enabled``), on a vehicle standing on a 30 degree slope: the pre-arm hold
and the safe hold on the feet command idle thrust with the winch at the hold tension (never
the hover thrust of the ordinary holds, which would lift the vehicle off blind), requests are
refused out of their phase, and in a tracking phase the law of the manager's output set
commands with the thrust gain applied. :class:`~tethered_uav_ros.estimation.ground.
SurfaceSwitchingEstimator`: the ground estimate on the feet, the hand-overs both ways. The
whole operation through the real node set is ``test_sitl_operation.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tethered_uav_ros.control.base import Command
from tethered_uav_ros.control.extended_model import OUTPUT_SETS
from tethered_uav_ros.control.operation import OperationConfig, Phase
from tethered_uav_ros.control.operation_host import OperationHost, OperationSettings
from tethered_uav_ros.control.reference_manager import ReferenceConfig
from tethered_uav_ros.control.supervisor import (ControlSupervisor, Mode, StateEstimate,
                                                 SupervisorConfig)
from tethered_uav_ros.core.frames import E3, rot_y
from tethered_uav_ros.core.measurements import (GimbalMeasurement, ImuMeasurement,
                                                LinkLengthMeasurement)
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.estimation.ground import SurfaceSwitchingEstimator
from tethered_uav_ros.estimation.hgo import (DEFAULT_MAGNETIC_FIELD_ENU_T, GeneralObserver,
                                             GeneralObserverConfig)

PARAMS = load_system_params(config_path('cable'))
MASS, G = PARAMS.vehicle.mass_kg, PARAMS.gravity_m_s2
IDLE_N = PARAMS.vehicle.thrust_min_n
SLOPE = math.radians(30.0)
PLATFORM = PlatformState.static(rotation_wc=rot_y(SLOPE))
CONFIG = OperationConfig()
# Standing on the slope at the touchdown point: the centre of mass standing_height above the
# surface, the body aligned with it (R_R = R_C), at rest.
_POINT_C = np.array([*CONFIG.touchdown_xy_c_m, CONFIG.standing_height_m])
Q_STANDING = np.array([float(np.linalg.norm(_POINT_C)),
                       math.atan2(_POINT_C[2], _POINT_C[0]), 0.0])
STANDING = TetherState(q=Q_STANDING, q_dot=np.zeros(3), rotation_wr=PLATFORM.rotation_wc,
                       omega_r=np.zeros(3))
#: The accelerometer at rest on the slope: gravity's reaction in the body frame.
SPECIFIC_FORCE_FLU = PLATFORM.rotation_wc.T @ (G * E3)
RATE_HZ = 50.0
PERIOD_S = 1.0 / RATE_HZ
STAMP0_S = 1000.0
LAW_THRUST_N = 16.0


class RecordingLaw:
    """A tracking law that records its engages and updates (output set ``output``)."""

    def __init__(self, output: str) -> None:
        self.output_names = OUTPUT_SETS[output]
        self.engages: list[dict] = []
        self.updates: list = []

    def engage(self, t, state, platform, link_force_estimate=None, thrust_n=None):
        self.engages.append(dict(t=t, link_force=link_force_estimate, thrust=thrust_n))

    def update(self, t, state, platform, reference, dt):
        self.updates.append((t, reference))
        return Command(thrust_n=LAW_THRUST_N, thrust_rate_n_s=1.0,
                       body_rates_flu=[0.1, -0.1, 0.0], torque_flu_nm=np.zeros(3),
                       winch_force_n=-4.0, winch_force_rate_n_s=0.0, status='tracking',
                       singularity_margin=2.0)


def make(armed: bool) -> tuple[ControlSupervisor, OperationHost]:
    laws = {'a': RecordingLaw('a'), 'b': RecordingLaw('b')}
    host = OperationHost(PARAMS, CONFIG, OperationSettings(enabled=True, slope_rad=SLOPE), laws)
    host.on_imu(SPECIFIC_FORCE_FLU)
    supervisor = ControlSupervisor(
        PARAMS, laws['a'], SupervisorConfig(rate_hz=RATE_HZ, estimate_timeout_s=0.1,
                                            safe_hold_blend_s=0.5,
                                            reference=ReferenceConfig()),
        operation=host)
    supervisor.armed = armed
    feed(supervisor, 0)
    ok, message = supervisor.engage(now(0))
    assert ok, message
    return supervisor, host


def now(k: int) -> float:
    return 5.0 + k * PERIOD_S


def feed(supervisor: ControlSupervisor, k: int, state: TetherState = STANDING):
    supervisor.on_platform(now(k), PLATFORM)
    return supervisor.on_estimate(now(k), StateEstimate(STAMP0_S + k * PERIOD_S, state, 2.0))


def test_the_pre_arm_hold_on_the_feet_is_idle_thrust_with_the_winch_holding():
    supervisor, host = make(armed=False)
    output = feed(supervisor, 1)
    assert supervisor.mode is Mode.PREARM_HOLD
    # m g sin(30 deg) = 7.35 N holds the parked vehicle on the slope (not friction).
    hold = MASS * G * math.sin(SLOPE)
    assert output.command.thrust_n == IDLE_N
    assert output.command.winch_force_n == pytest.approx(-hold, rel=1e-12)
    assert not np.any(output.command.body_rates_flu)
    # The ordinary pre-arm hold would command the weight, m g.
    assert output.command.thrust_n < 0.1 * MASS * G


def test_requests_are_taken_only_in_their_phase_and_the_take_off_starts_on_the_feet():
    supervisor, host = make(armed=True)
    assert host.phase is Phase.GROUNDED
    output = feed(supervisor, 1)
    assert supervisor.mode is Mode.TRACKING and output.command.thrust_n == IDLE_N
    accepted, message = host.land()
    assert not accepted and 'grounded' in message
    assert host.take_off()[0]
    winches, k = [], 2
    # The tension-up: idle thrust while the winch ramps (static slope: no window to wait for).
    while k < 2 + int(1.5 * CONFIG.tension_up_time_s * RATE_HZ):
        command = feed(supervisor, k).command
        k += 1
        if host.phase is not Phase.TENSION_UP:
            break
        winches.append(command.winch_force_n)
        assert command.status == 'hold' and command.thrust_n == IDLE_N
    assert host.phase is Phase.THRUST_RAMP
    assert len(winches) >= CONFIG.tension_up_time_s * RATE_HZ - 1
    # Then the thrust ramps on the feet, still a direct command.
    ramp = [feed(supervisor, k + i).command for i in range(10)]
    assert all(c.status == 'hold' for c in ramp)
    assert np.all(np.diff([c.thrust_n for c in ramp]) > 0.0)
    accepted, message = host.take_off()
    assert not accepted and 'thrust_ramp' in message
    # The winch went from the hold tension m g sin(a) to the balancing tension without a
    # jump: f_L = m g sin(a) / cos(phi), the link rising at phi = atan(0.08 / 1.0) from the
    # surface (the closed form; the flatness map's value within 1e-4 of it).
    balance = MASS * G * math.sin(SLOPE) / math.cos(Q_STANDING[1])
    assert winches[-1] == pytest.approx(-balance, rel=1e-3)
    assert max(abs(np.diff(winches))) < 0.1
    assert not host.may_disarm


def test_a_stale_estimate_on_the_feet_holds_idle_thrust_not_the_hover():
    supervisor, host = make(armed=True)
    for k in range(1, 5):
        feed(supervisor, k)
    # No estimate for 0.3 s (timeout 0.1 s): the watchdog's safe hold, blended over 0.5 s.
    supervisor.on_watchdog(now(4) + 0.3)
    assert supervisor.mode is Mode.SAFE_HOLD
    output = supervisor.on_watchdog(now(4) + 1.0)
    assert output.command.thrust_n == pytest.approx(IDLE_N, abs=1e-12)
    assert output.command.winch_force_n == pytest.approx(-MASS * G * math.sin(SLOPE),
                                                         rel=1e-12)
    # Fresh again: the operation commands where it stopped (still grounded).
    assert feed(supervisor, 60).command.thrust_n == IDLE_N
    assert supervisor.mode is Mode.TRACKING and host.phase is Phase.GROUNDED


def test_a_tracking_phase_runs_the_law_of_its_output_with_the_thrust_gain():
    supervisor, host = make(armed=True)
    feed(supervisor, 1)
    # In the air at the flight point (as the in-process runner's landing-only start).
    host.manager.phase = Phase.FLIGHT
    host.manager.thrust_gain = 1.1
    flight = TetherState(q=np.array(CONFIG.flight_q), q_dot=np.zeros(3),
                         rotation_wr=np.eye(3), omega_r=np.zeros(3))
    law = host.controllers['a']
    first = feed(supervisor, 2, flight).command
    second = feed(supervisor, 3, flight).command
    assert len(law.engages) == 1 and len(law.updates) == 2
    assert not host.controllers['b'].updates
    # Engaged from what was applied on the feet: idle thrust, the winch's hold tension.
    assert law.engages[0]['thrust'] == IDLE_N
    assert law.engages[0]['link_force'] == pytest.approx(MASS * G * math.sin(SLOPE))
    for command in (first, second):
        assert command.thrust_n == pytest.approx(1.1 * LAW_THRUST_N, rel=1e-12)
        assert command.thrust_rate_n_s == pytest.approx(1.1, rel=1e-12)
    # The flight reference: the configured flight point and link force (y^a).
    reference = law.updates[-1][1]
    assert reference.q[0] == pytest.approx(CONFIG.flight_q)
    assert reference.force[0] == CONFIG.flight_link_force_n
    assert host.land()[0]


def test_the_host_needs_both_laws_and_finite_imu_samples():
    with pytest.raises(ValueError, match=r"\['b'\]"):
        OperationHost(PARAMS, CONFIG, OperationSettings(enabled=True), {'a': RecordingLaw('a')})
    host = OperationHost(PARAMS, CONFIG, OperationSettings(enabled=True),
                         {'a': RecordingLaw('a'), 'b': RecordingLaw('b')})
    with pytest.raises(ValueError, match='3 finite'):
        host.on_imu([0.0, math.nan, 9.8])


def _measurements(t_s: float, q) -> tuple:
    field_flu = PLATFORM.rotation_wc.T @ np.asarray(DEFAULT_MAGNETIC_FIELD_ENU_T)
    return (ImuMeasurement(t_s, SPECIFIC_FORCE_FLU, np.zeros(3), field_flu),
            LinkLengthMeasurement(t_s, float(q[0])),
            GimbalMeasurement(t_s, float(q[1]), float(q[2])))


def test_the_ground_estimate_on_the_feet_and_the_hand_overs_both_ways():
    observer = GeneralObserver(PARAMS, GeneralObserverConfig())
    estimator = SurfaceSwitchingEstimator(PARAMS, observer, on_surface=True)
    start = TetherState(q=Q_STANDING, q_dot=np.zeros(3), rotation_wr=np.eye(3),
                        omega_r=np.zeros(3))
    estimator.initialize(0.0, start, attitude_trusted=True)
    estimator.set_platform(PLATFORM, 0.0)
    estimator.set_inputs(0.0, IDLE_N, 0.0, -7.0)
    for k in range(1, 1200):
        imu, length, gimbal = _measurements(k * 0.005, Q_STANDING)
        estimator.update_imu(imu)
        estimator.update_link_length(length)
        estimator.update_gimbal(gimbal)
    on_feet = estimator.estimate(6.0)
    # The encoders and zero rates; the attitude from the deck point's specific force and the
    # magnetometer (the general observer's (4.80) would read the surface's force as the
    # link's); the link force is the winch's, at rest.
    np.testing.assert_allclose(on_feet.state.q, Q_STANDING, atol=1e-12)
    assert not np.any(on_feet.state.q_dot)
    angle = math.acos(min(1.0, (np.trace(on_feet.state.rotation_wr.T @ PLATFORM.rotation_wc)
                                - 1.0) / 2.0))
    # 6 s of the complementary filter from a 30 deg error (measured 0.6 deg after 2 s, a
    # time constant of ~0.5 s with the bias loop): converged to the TRIAD's exact attitude.
    assert angle < math.radians(0.05), math.degrees(angle)
    assert on_feet.link_force_n == 7.0
    # Lift-off: the general observer starts from the ground estimate.
    assert estimator.set_on_surface(False, 6.0)
    airborne = estimator.estimate(6.0)
    np.testing.assert_allclose(airborne.state.q, Q_STANDING, atol=1e-9)
    np.testing.assert_allclose(airborne.state.rotation_wr, on_feet.state.rotation_wr,
                               atol=1e-9)
    assert not estimator.set_on_surface(False, 6.0)
    # Touchdown: the ground estimator starts from the observer's estimate.
    assert estimator.set_on_surface(True, 6.0)
    # Within 1e-6: the ground filter predicts 5 ms on from its last sample with its own
    # gyro-bias estimate (measured 1.6e-7).
    np.testing.assert_allclose(estimator.estimate(6.0).state.rotation_wr,
                               airborne.state.rotation_wr, atol=1e-6)
    assert estimator.hand_overs == 2


def test_a_diverged_tracking_phase_aborts_into_the_hold_and_is_never_flown_on():
    supervisor, host = make(armed=True)
    feed(supervisor, 1)
    host.manager.phase = Phase.FLIGHT
    # 1.2 rad of elevation off the flight point (bound 1.0): not yet at once, after 0.3 s.
    off = TetherState(q=np.array(CONFIG.flight_q) + [0.0, -1.2, 0.0], q_dot=np.zeros(3),
                      rotation_wr=np.eye(3), omega_r=np.zeros(3))
    k = 2
    while k * PERIOD_S < 2 * PERIOD_S + 0.3 - 1e-9:
        feed(supervisor, k, off)
        assert host.phase is Phase.FLIGHT, k
        k += 1
    command = feed(supervisor, k + 1, off).command
    assert host.phase is Phase.ABORT_HOLD
    # 1.2 rad plus the manager's integral on the q reference (k_i 0.6 1/s, clamped at 0.15).
    assert 'flight: the estimate left the reference by 1.3' in host.failure, host.failure
    # The hold in the air is a y^b reference at the pose of the abort (never idle thrust).
    assert command.thrust_n == pytest.approx(1.0 * LAW_THRUST_N)
    assert host.controllers['b'].updates and not host.land()[0]


def test_in_flight_the_reference_manager_flies_setpoints_from_the_flight_point():
    supervisor, host = make(armed=True)
    feed(supervisor, 1)
    host.manager.phase = Phase.FLIGHT
    flight = TetherState(q=np.array(CONFIG.flight_q), q_dot=np.zeros(3),
                         rotation_wr=np.eye(3), omega_r=np.zeros(3))
    feed(supervisor, 2, flight)
    assert host.flight_from_references is True
    law = host.controllers['a']
    held = law.updates[-1][1]
    assert held.q[0] == pytest.approx(CONFIG.flight_q) and not np.any(held.q[1:])
    assert held.force[0] == pytest.approx(CONFIG.flight_link_force_n)
    # reference/setpoint while flying: the reference manager's transition (1 s here, the
    # ReferenceConfig default 3 s), followed by the operation's y^a law.
    target = np.array([np.nan, CONFIG.flight_q[1] + 0.1, np.nan, np.nan, np.nan])
    decision = supervisor.setpoint(target)
    assert decision.accepted, decision.reason
    plan, flown = [], []
    for k in range(3, 3 + int(4.0 * RATE_HZ)):
        output = feed(supervisor, k, flight)
        plan.append(output.reference[0][1])
        flown.append(law.updates[-1][1].q[0][1])
    assert plan[0] < CONFIG.flight_q[1] + 0.01
    assert plan[-1] == pytest.approx(CONFIG.flight_q[1] + 0.1, abs=1e-9)
    assert np.all(np.diff(plan) >= -1e-12)
    # The law flies the plan plus the manager's integral on the q references (the estimate
    # here stays at the flight point, so it winds up to its clamp, 0.15 rad).
    offsets = np.array(flown) - np.array(plan)
    limit = CONFIG.reference_integral_limit + 1e-12
    assert np.all(offsets >= -1e-12) and np.all(offsets <= limit)


def test_a_stale_estimate_in_the_thrust_ramp_holds_its_thrust_below_the_hover():
    supervisor, host = make(armed=True)
    feed(supervisor, 1)
    host.take_off()
    k = 2
    while host.phase is not Phase.THRUST_RAMP:
        feed(supervisor, k)
        k += 1
    for _ in range(int(2.0 * RATE_HZ)):
        last = feed(supervisor, k).command
        k += 1
    assert host.phase is Phase.THRUST_RAMP and last.thrust_n > 0.5 * MASS * G
    # The estimate late (the vehicle may be lifting off unseen): neither idle (a drop) nor
    # the hover (a blind climb): the ramp's thrust, at most 0.9 of the hover thrust.
    supervisor.on_watchdog(now(k - 1) + 0.3)
    held = supervisor.on_watchdog(now(k - 1) + 1.0).command
    assert supervisor.mode is Mode.SAFE_HOLD
    cap = 0.9 * host.manager.hover_thrust_n
    assert held.thrust_n == pytest.approx(min(last.thrust_n, cap), rel=1e-12)
    assert held.winch_force_n == pytest.approx(last.winch_force_n, rel=1e-12)
