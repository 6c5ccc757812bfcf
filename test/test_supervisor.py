"""The control supervisor without ROS: every transition of its mode machine, its holds and dt.

The system is ``config/cable.yaml``; the state a static hover of the tethered vehicle (link
``q = (2.0, 0.8, 0.1)``, tension 5 N, yaw 0.3 rad) above a displaced and yawed platform, an
exact equilibrium of (4.10), so the quasi-static hold thrust is known in closed form. The
control law is a recording stand-in (its commands are marked, its ``engage`` calls counted):
the tests are about the supervisor, the laws have their own tests. Time is passed in, so
every transition happens at a chosen instant; nothing depends on a wall clock.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tethered_uav_ros.control.base import Command
from tethered_uav_ros.control.extended_model import OUTPUT_SETS
from tethered_uav_ros.control.reference_manager import ReferenceConfig
from tethered_uav_ros.control.supervisor import (COMMANDS, ENTRY_ACTIONS, MODE_CONFIRM_S,
                                                 MODE_OF, RESUME_RETRY_S, ControlSupervisor, Mode,
                                                 Situation, StateEstimate, SupervisorConfig,
                                                 failsafe_link_force_n, output_of)
from tethered_uav_ros.core.flatness import FlatnessMap
from tethered_uav_ros.core.frames import (E3, link_direction, rot_z,
                                          rotation_from_thrust_axis_and_yaw)
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.trajectories import Constant

PARAMS = load_system_params(config_path('cable'))
FLATNESS = FlatnessMap(PARAMS, 'a')
G, MASS = PARAMS.gravity_m_s2, PARAMS.vehicle.mass_kg
Q = np.array([2.0, 0.8, 0.1])
LINK_FORCE_N = 5.0
YAW = 0.3
PLATFORM = PlatformState.static(position_w=[0.3, -0.2, 0.1], rotation_wc=rot_z(0.2))
D_W = PLATFORM.rotation_wc @ link_direction(Q[1], Q[2])
THRUST_VECTOR = MASS * G * E3 + LINK_FORCE_N * D_W
THRUST_N = float(np.linalg.norm(THRUST_VECTOR))
STATE = TetherState(q=Q, q_dot=np.zeros(3),
                    rotation_wr=rotation_from_thrust_axis_and_yaw(THRUST_VECTOR / THRUST_N, YAW),
                    omega_r=np.zeros(3))
RATE_HZ = 50.0
PERIOD_S = 1.0 / RATE_HZ
# Stamps are whole milliseconds on a sensors' clock far from the receive clock (as in a
# flight), so a mix-up of the two shows.
STAMP0_S = 1000.0
#: The law's marker thrust: a command with it came from the law, not from a hold.
LAW_THRUST_N = 16.0


class RecordingLaw:
    """A controller of the ``Controller`` protocol that records what it is asked."""

    output_names = OUTPUT_SETS['a']

    def __init__(self) -> None:
        self.engages: list[dict] = []
        self.updates: list[tuple[float, float]] = []

    def engage(self, t, state, platform, link_force_estimate=None, thrust_n=None):
        self.engages.append(dict(t=t, link_force=link_force_estimate, thrust=thrust_n))

    def update(self, t, state, platform, reference, dt):
        self.updates.append((t, dt))
        return Command(thrust_n=LAW_THRUST_N, thrust_rate_n_s=0.0,
                       body_rates_flu=[0.1, -0.1, 0.0], torque_flu_nm=np.zeros(3),
                       winch_force_n=-4.0, winch_force_rate_n_s=0.0, status='tracking',
                       singularity_margin=2.0)


def make(**overrides) -> tuple[ControlSupervisor, RecordingLaw]:
    settings = dict(rate_hz=RATE_HZ, estimate_timeout_s=0.1, platform_timeout_s=0.5,
                    hold_until_armed=True, stale_hold_s=0.5, safe_hold_blend_s=0.5,
                    reference=ReferenceConfig(transition_duration_s=1.0,
                                              feasibility_horizon_s=2.0))
    settings.update(overrides)
    law = RecordingLaw()
    return ControlSupervisor(PARAMS, law, SupervisorConfig(**settings), FLATNESS), law


def estimate(k: int, state: TetherState = STATE, link_force: float | None = LINK_FORCE_N,
             degraded_by=()) -> StateEstimate:
    """The estimate ``k`` periods after STAMP0_S."""
    return StateEstimate(STAMP0_S + k * PERIOD_S, state, link_force, degraded_by)


def now(k: int) -> float:
    """The receive time of estimate ``k`` (another clock than the stamps)."""
    return 5.0 + k * PERIOD_S


def feed(sup: ControlSupervisor, k: int, **kwargs):
    sup.on_platform(now(k), PLATFORM)
    return sup.on_estimate(now(k), estimate(k, **kwargs))


def engaged(armed: bool = True, **overrides) -> tuple[ControlSupervisor, RecordingLaw]:
    sup, law = make(**overrides)
    sup.armed = armed
    feed(sup, 0)
    ok, message = sup.engage(now(0))
    assert ok, message
    return sup, law


def is_hold(command: Command) -> bool:
    return command.status == 'hold' and not np.any(command.body_rates_flu) \
        and not np.any(command.torque_flu_nm)


def test_the_tables_cover_every_situation_and_name_real_methods():
    assert set(MODE_OF) == set(Situation)
    assert set(COMMANDS) == set(Mode) - {Mode.DISENGAGED}
    sup, _ = make()
    for (old, new), name in ENTRY_ACTIONS.items():
        assert callable(getattr(sup, name)), name
        assert old is not new
    assert output_of(OUTPUT_SETS['b']) == 'b' and output_of(('elevation', 'thrust_angle')) \
        == 'planar'
    with pytest.raises(ValueError, match='not an output set'):
        output_of(('link_length',))


def test_engage_needs_a_fresh_estimate():
    sup, law = make()
    assert sup.engage(now(0)) == (False, 'cannot engage: no fresh estimate (tether/state)')
    feed(sup, 1)
    # 0.2 s later the estimate (timeout 0.1 s) is stale.
    ok, message = sup.engage(now(1) + 0.2)
    assert not ok and 'no fresh estimate' in message
    sup.on_platform(now(1) + 0.6, PLATFORM)
    assert sup.engage(now(1) + 0.6)[0] is False
    # Stale platform (timeout 0.5 s) with a fresh estimate.
    sup.on_estimate(now(2) + 0.6, estimate(2))
    sup.on_platform(now(2), PLATFORM)
    ok, message = sup.engage(now(2) + 0.6)
    assert not ok and 'platform' in message
    assert sup.mode is Mode.DISENGAGED and law.engages == []
    # A reference is refused while disengaged.
    assert not sup.setpoint(np.full(5, math.nan)).accepted
    assert 'not engaged' in sup.reference.last_rejection


def test_engage_on_a_degraded_estimate_tracks_degraded():
    sup, law = make(hold_until_armed=False)
    feed(sup, 0, degraded_by=('gimbal',))
    ok, message = sup.engage(now(0))
    assert ok, message
    assert sup.mode is Mode.DEGRADED and 'gimbal' in sup.reason and len(law.engages) == 1
    assert feed(sup, 1).mode is Mode.TRACKING


def test_engage_armed_tracks_at_once_and_holds_the_current_outputs():
    sup, law = engaged(armed=True)
    assert sup.mode is Mode.TRACKING and sup.reason == 'estimate nominal'
    assert law.engages == [dict(t=0.0, link_force=LINK_FORCE_N, thrust=None)]
    np.testing.assert_allclose(sup.reference.values(0.0), [*Q, LINK_FORCE_N, YAW], atol=1e-12)
    assert sup.engage(now(0)) == (True, 'already engaged')
    output = feed(sup, 1)
    assert output.mode is Mode.TRACKING and output.command.thrust_n == LAW_THRUST_N
    assert output.t_s == pytest.approx(PERIOD_S) and output.stamp_s == estimate(1).stamp_s
    np.testing.assert_allclose(output.error, 0.0, atol=1e-12)


def test_prearm_hold_then_tracking_from_the_estimate_at_the_arming():
    sup, law = engaged(armed=False)
    assert sup.mode is Mode.PREARM_HOLD and law.engages == []
    output = feed(sup, 1)
    command = output.command
    assert output.mode is Mode.PREARM_HOLD and is_hold(command)
    # The winch keeps the cable taut at link.force_min (1 N): an idle drum let it go slack
    # before the release, and the ramp-in snapped it taut (30-40 N in SITL).
    assert command.thrust_n == pytest.approx(MASS * G) and command.winch_force_n == -1.0
    assert law.updates == []
    # The vehicle was held; it is armed with the estimate elsewhere.
    moved = TetherState(q=Q + [0.05, -0.02, 0.0], q_dot=np.zeros(3),
                        rotation_wr=STATE.rotation_wr, omega_r=np.zeros(3))
    sup.armed = True
    output = feed(sup, 2, state=moved, link_force=0.2)
    assert output.mode is Mode.TRACKING and output.command.thrust_n == LAW_THRUST_N
    t = 2 * PERIOD_S
    # The compensator starts at the hold thrust (no jump), the reference at the estimate.
    assert law.engages == [dict(t=pytest.approx(t), link_force=0.2, thrust=sup.hover_thrust_n)]
    np.testing.assert_allclose(sup.reference.values(t), [*moved.q, 0.2, YAW], atol=1e-9)
    # ... and reaches them with the link force clipped into its bounds (>= 1 N) after 1 s
    # (no setpoint arrived during the hold).
    np.testing.assert_allclose(sup.reference.values(t + 1.0), [*moved.q, 1.0, YAW], atol=1e-9)
    # A disarm returns to the pre-arm hold; the next arming starts again.
    sup.armed = False
    assert feed(sup, 3).mode is Mode.PREARM_HOLD
    assert any('disarmed while tracking' in e.text for e in sup.drain_events())
    sup.armed = True
    assert feed(sup, 4).mode is Mode.TRACKING and len(law.engages) == 2


def test_the_ramp_in_at_the_arming_starts_from_the_values_without_the_release_rates():
    """At the release the rates are those of a slack link reeled in, not a motion to go on.

    Ramped in with them (l' -0.2 m/s here), the SITL reference's link length went to 1.55 m
    and its link force to -1.4 N within 0.8 s, and the vehicle fell.
    """
    sup, _ = engaged(armed=False)
    feed(sup, 1)
    reeled_in = TetherState(q=Q, q_dot=np.array([-0.2, 0.05, 0.0]),
                            rotation_wr=STATE.rotation_wr, omega_r=np.zeros(3))
    sup.armed = True
    assert feed(sup, 2, state=reeled_in).mode is Mode.TRACKING
    t = 2 * PERIOD_S
    values, rates = sup.reference.jet(t, 1)
    np.testing.assert_allclose(values[:3], Q, atol=1e-9)
    np.testing.assert_allclose(rates, 0.0, atol=1e-12)
    # The length moves only towards its target (no setpoint: it stays where it was).
    lengths = [sup.reference.values(t + dt)[0] for dt in np.linspace(0.0, 3.0, 31)]
    assert min(lengths) == pytest.approx(Q[0], abs=1e-9)


def test_arming_without_defined_outputs_stops_before_any_flight():
    sup, law = engaged(armed=False)
    sup.armed = True
    assert feed(sup, 1, link_force=None) is None
    assert sup.mode is Mode.DISENGAGED and 'tracking cannot start' in sup.reason
    assert law.engages == []


def test_prearm_hold_streams_a_stale_estimate_for_stale_hold_s_then_stops():
    sup, _ = engaged(armed=False)
    feed(sup, 1)
    # The watchdog steps only once the estimate is stale (0.1 s), 1.5 periods after a step.
    assert sup.on_watchdog(now(1) + 0.02) is None
    held = sup.on_watchdog(now(1) + 0.2)
    assert held.mode is Mode.PREARM_HOLD and is_hold(held.command)
    assert held.stamp_s == estimate(1).stamp_s and 'no fresh estimate' in sup.reason
    assert sup.on_watchdog(now(1) + 0.55).mode is Mode.PREARM_HOLD
    # Stale (since +0.1 s) for more than stale_hold_s (0.5 s) while disarmed: stop.
    assert sup.on_watchdog(now(1) + 0.65) is None
    assert sup.mode is Mode.DISENGAGED and 'stale_hold_s while disarmed' in sup.reason
    assert any(e.level == 'warn' and 'stops commanding' in e.text for e in sup.drain_events())


def test_a_disarm_with_a_long_stale_estimate_stops_from_any_mode():
    sup, _ = engaged()
    feed(sup, 1)
    sup.armed = False
    # One step that sees both (e.g. the first after a long stall of the process).
    assert sup.on_watchdog(now(1) + 1.0) is None
    assert sup.mode is Mode.DISENGAGED and 'while disarmed' in sup.reason
    assert any('stops commanding' in e.text for e in sup.drain_events())


def test_degraded_keeps_tracking_without_a_new_engage():
    sup, law = engaged()
    feed(sup, 1)
    output = feed(sup, 2, degraded_by=('gimbal',))
    assert output.mode is Mode.DEGRADED and output.command.thrust_n == LAW_THRUST_N
    assert 'gimbal' in sup.reason and len(law.updates) == 2
    assert feed(sup, 3).mode is Mode.TRACKING
    assert len(law.engages) == 1 and len(law.updates) == 3
    levels = [(e.level, e.text.split(':')[0]) for e in sup.drain_events()]
    assert ('warn', 'tracking -> degraded') in levels and ('info', 'degraded -> tracking') \
        in levels


@pytest.mark.parametrize('degraded_before', [False, True])
def test_safe_hold_blends_to_hover_with_the_link_force_and_keeps_streaming(degraded_before):
    sup, law = engaged()
    feed(sup, 1, degraded_by=('imu',) if degraded_before else ())
    last = sup.last_command
    # No estimate: while it is fresh (0.1 s) the watchdog never steps (no extra step on an
    # old estimate while estimates flow, issue 10); once stale it does -> SAFE_HOLD.
    assert sup.on_watchdog(now(1) + 0.05) is None and sup.watchdog_steps == 0
    t_hold = now(1) + 0.15
    first = sup.on_watchdog(t_hold)
    assert first.mode is Mode.SAFE_HOLD and is_hold(first.command)
    assert 'no fresh estimate' in sup.reason
    # Blended from the last command ...
    assert first.command.thrust_n == pytest.approx(last.thrust_n)
    assert first.command.winch_force_n == pytest.approx(last.winch_force_n)
    # ... to z_R . (m g e3 + f_L d_W) with the reference's f_L (5 N): at this equilibrium the
    # hover thrust THRUST_N; the winch holds -5 N. Linear over safe_hold_blend_s (0.5 s).
    middle = sup.on_watchdog(t_hold + 0.25).command
    assert middle.thrust_n == pytest.approx(0.5 * (last.thrust_n + THRUST_N))
    assert middle.thrust_rate_n_s == pytest.approx((THRUST_N - last.thrust_n) / 0.5)
    assert middle.winch_force_n == pytest.approx(0.5 * (last.winch_force_n - LINK_FORCE_N))
    for dt in (0.6, 5.0, 60.0):
        held = sup.on_watchdog(t_hold + dt)
        assert held.mode is Mode.SAFE_HOLD and held.stamp_s == estimate(1).stamp_s
        assert held.command.thrust_n == pytest.approx(THRUST_N, abs=1e-9)
        assert held.command.thrust_rate_n_s == 0.0
        assert held.command.winch_force_n == pytest.approx(-LINK_FORCE_N)
    assert len(law.engages) == 1
    errors = [e for e in sup.drain_events() if e.level == 'error']
    assert len(errors) == 1 and 'safe hold' in errors[0].text


def test_a_safe_hold_from_a_badly_tilted_attitude_keeps_the_height():
    """The hold thrust balances vertically the weight and the link's pull (closed form).

    Tilted 0.9 rad away from the link (within vehicle.max_tilt, 1.0 rad): ``f_R = (m g +
    f_L d_W,z) / cos(0.9)``, 29.4 N. The projection ``z_R . F`` the hold used before is 8.6 N,
    far below the 14.7 N weight: the hold sank with zero rates keeping the tilt.
    """
    sup, _ = engaged()
    axis = np.array([-np.sin(0.9), 0.0, np.cos(0.9)])
    tilted = TetherState(q=Q, q_dot=np.zeros(3), omega_r=np.zeros(3),
                         rotation_wr=rotation_from_thrust_axis_and_yaw(axis, YAW))
    feed(sup, 1, state=tilted)
    assert sup.on_watchdog(now(1) + 0.15).mode is Mode.SAFE_HOLD
    held = sup.on_watchdog(now(1) + 0.15 + 1.0)  # after the 0.5 s blend
    assert held.mode is Mode.SAFE_HOLD and is_hold(held.command)
    force_z = MASS * G + LINK_FORCE_N * D_W[2]
    expected = force_z / np.cos(0.9)
    # 1e-9 N: rounding; the vertical component is the weight plus the link's pull.
    assert held.command.thrust_n == pytest.approx(expected, abs=1e-9)
    assert held.command.thrust_n * tilted.rotation_wr[2, 2] == pytest.approx(force_z, abs=1e-9)
    projection = float(tilted.rotation_wr[:, 2] @ THRUST_VECTOR)
    assert projection == pytest.approx(8.62, abs=0.01) and expected > MASS * G


def test_safe_hold_resumes_from_the_estimate_without_a_new_engage():
    sup, law = engaged()
    feed(sup, 1)
    sup.on_watchdog(now(1) + 0.15)
    sup.on_watchdog(now(1) + 1.0)
    assert sup.mode is Mode.SAFE_HOLD
    # Data return 1.5 s later with the vehicle moved; the estimate's clock moved on as well.
    k = 1 + int(round(1.5 / PERIOD_S))
    moved = TetherState(q=Q + [0.1, 0.05, -0.02], q_dot=np.zeros(3),
                        rotation_wr=STATE.rotation_wr, omega_r=np.zeros(3))
    output = feed(sup, k, state=moved, link_force=4.0)
    assert output.mode is Mode.TRACKING and output.command.thrust_n == LAW_THRUST_N
    t = k * PERIOD_S
    # The compensator restarts at the held thrust; the reference at the outputs estimated now
    # and back on the plan (the held outputs) one transition (1 s) later.
    assert law.engages[1] == dict(t=pytest.approx(t), link_force=4.0,
                                  thrust=pytest.approx(THRUST_N))
    np.testing.assert_allclose(sup.reference.values(t), [*moved.q, 4.0, YAW], atol=1e-9)
    np.testing.assert_allclose(sup.reference.values(t + 1.0), [*Q, LINK_FORCE_N, YAW],
                               atol=1e-9)
    np.testing.assert_allclose(output.error, 0.0, atol=1e-9)
    assert any('tracking resumed without a new engage' in e.text for e in sup.drain_events())
    # After another hold a fresh but degraded estimate (the observer recovering) keeps the
    # hold; the first nominal one resumes.
    sup.on_watchdog(now(k) + 0.2)
    assert sup.mode is Mode.SAFE_HOLD
    output = feed(sup, k + 20, degraded_by=('recovering',))
    assert output.mode is Mode.SAFE_HOLD and is_hold(output.command)
    assert 'until it is nominal' in sup.reason and len(law.engages) == 2
    assert feed(sup, k + 21).mode is Mode.TRACKING and len(law.engages) == 3


def test_safe_hold_goes_on_when_no_feasible_rebase_exists():
    sup, law = make()
    feed(sup, 0)
    # A plan (taken as checked) that asks for 40 N > link.force_max = 30 N.
    plan = Constant(OUTPUT_SETS['a'], np.array([*Q, 40.0, YAW]))
    assert sup.engage(now(0), plan=plan)[0]
    feed(sup, 1)
    sup.on_watchdog(now(1) + 0.15)
    assert sup.mode is Mode.SAFE_HOLD
    # Beyond link.length_max (8 m): neither the plan nor holding the outputs is feasible.
    far = TetherState(q=np.array([9.0, 0.8, 0.1]), q_dot=np.zeros(3),
                      rotation_wr=STATE.rotation_wr, omega_r=np.zeros(3))
    output = feed(sup, 20, state=far)
    assert output.mode is Mode.SAFE_HOLD and is_hold(output.command)
    assert sup.reason.startswith('cannot resume') and 'link_length_max' in sup.reason
    assert len(law.engages) == 1
    # Not retried at every estimate, but after RESUME_RETRY_S: the plan is still infeasible,
    # so the current outputs (now feasible) are held.
    assert feed(sup, 21).mode is Mode.SAFE_HOLD and sup.reason.startswith('cannot resume')
    back = 21 + int(round(RESUME_RETRY_S / PERIOD_S))
    assert feed(sup, back).mode is Mode.TRACKING and len(law.engages) == 2
    t = back * PERIOD_S
    np.testing.assert_allclose(sup.reference.values(t + 1.0), [*Q, LINK_FORCE_N, YAW],
                               atol=1e-9)
    assert any('holding the current outputs' in e.text for e in sup.drain_events())


def test_safe_hold_on_a_stale_platform_and_disarm_in_the_hold():
    sup, _ = engaged()
    feed(sup, 1)
    # Estimates go on, the platform stops (timeout 0.5 s).
    for k in range(2, 40):
        output = sup.on_estimate(now(k), estimate(k))
    assert output.mode is Mode.SAFE_HOLD and sup.reason == 'no fresh platform/odom'
    sup.armed = False
    assert sup.on_estimate(now(40), estimate(40)).mode is Mode.PREARM_HOLD
    assert any('disarmed in the safe hold' in e.text for e in sup.drain_events())


def test_disengage_stops_every_output():
    sup, _ = engaged()
    feed(sup, 1)
    assert sup.disengage() is True and sup.mode is Mode.DISENGAGED
    assert sup.reason == 'disengaged by request'
    assert feed(sup, 2) is None and sup.on_watchdog(now(2) + 1.0) is None
    assert sup.disengage() is False


def test_dt_is_the_mean_interval_and_the_rate_is_bounded():
    sup, law = engaged()
    # Estimates 10 ms apart at rate_hz 50: every other one is stepped (10 ms < 0.75 periods).
    stepped = [sup.on_estimate(now(0) + 0.01 * i,
                               StateEstimate(STAMP0_S + 0.01 * i, STATE, LINK_FORCE_N))
               is not None for i in range(1, 41)]
    assert stepped == [i % 2 == 1 for i in range(1, 41)]
    assert all(dt == pytest.approx(PERIOD_S) for _, dt in law.updates)
    # Estimates 40 ms apart: dt follows the mean interval towards 40 ms; a gap (longer than
    # 3 times dt and than estimate_timeout_s, 0.1 s) is left out of the mean.
    base = 0.4
    for i in range(1, 60):
        sup.on_estimate(now(0) + base + 0.04 * i,
                        StateEstimate(STAMP0_S + base + 0.04 * i, STATE, LINK_FORCE_N))
    assert sup.dt_s == pytest.approx(0.04, abs=1e-3)
    before = sup.dt_s
    sup.on_estimate(now(0) + 10.0, StateEstimate(STAMP0_S + 10.0, STATE, LINK_FORCE_N))
    assert sup.dt_s == before
    # An older or repeated stamp is ignored.
    assert sup.on_estimate(now(0) + 10.1, StateEstimate(STAMP0_S + 9.0, STATE)) is None


def test_references_go_through_the_reference_manager_in_supervisor_time():
    sup, _ = engaged()
    feed(sup, 5)
    decision = sup.setpoint(np.array([2.2, math.nan, math.nan, math.nan, YAW + 2 * math.pi]))
    assert decision.accepted, decision.reason
    t = 5 * PERIOD_S
    # From now (the newest estimate's stamp) on; the yaw goes the short way (no turn).
    np.testing.assert_allclose(sup.reference.values(t)[0], Q[0], atol=1e-12)
    np.testing.assert_allclose(sup.reference.values(t + 1.0), [2.2, Q[1], Q[2], 5.0, YAW],
                               atol=1e-9)
    assert not sup.setpoint(np.array([2.0, math.nan, math.nan, 40.0, math.nan])).accepted
    assert 'link_force_max' in sup.reference.last_rejection
    # A trajectory while the transition runs is refused.
    times, values = np.array([0.5, 1.0]), np.array([[2.2], [2.3]])
    decision = sup.trajectory(('link_length',), times, values, stamp_s=0.0)
    assert not decision.accepted and 'runs until' in decision.reason


def test_dt_is_the_mean_held_time_when_estimates_are_slower_than_the_rate_and_jitter():
    """Control on every estimate asked at 250 Hz (4 ms), estimates 4-20 ms apart (uniform,
    seeded: a loaded estimator): each command is held 12 ms on average and the law
    integrates its compensator over dt, so dt is 12 ms. A gap threshold of 3 control periods
    (12 ms), as before, kept only the intervals below it and gave 8 ms. A stall (0.15 s,
    under the estimate timeout) is still left out."""
    sup, law = make(rate_hz=250.0, every_estimate=True, estimate_timeout_s=0.2)
    sup.armed = True
    sup.on_platform(now(0), PLATFORM)
    sup.on_estimate(now(0), StateEstimate(STAMP0_S, STATE, LINK_FORCE_N))
    assert sup.engage(now(0))[0]
    rng = np.random.default_rng(1012)
    t, means = 0.0, []
    for interval in rng.uniform(0.004, 0.020, 600):
        t += interval
        sup.on_platform(now(0) + t, PLATFORM)
        sup.on_estimate(now(0) + t, StateEstimate(STAMP0_S + t, STATE, LINK_FORCE_N))
        means.append(sup.dt_s)
    # The running mean (weight 0.1) of uniform intervals has a standard deviation of
    # sqrt(0.1 / 1.9) * 4.6 ms = 1.1 ms; its median over the last 400 steps is within 1 ms.
    assert float(np.median(means[200:])) == pytest.approx(0.012, abs=1e-3)
    assert law.updates[-1][1] == sup.dt_s
    before = sup.dt_s
    t += 0.15
    sup.on_platform(now(0) + t, PLATFORM)
    sup.on_estimate(now(0) + t, StateEstimate(STAMP0_S + t, STATE, LINK_FORCE_N))
    assert sup.dt_s == before


@pytest.mark.parametrize('every_estimate', [False, True])
def test_the_rate_bound_and_stepping_on_every_estimate(every_estimate):
    sup, law = engaged(every_estimate=every_estimate)
    # Estimates half a control period apart (an estimator at twice rate_hz).
    steps = 0
    for k in range(2, 22):
        sup.on_platform(now(k) / 2, PLATFORM)
        state = StateEstimate(STAMP0_S + k * PERIOD_S / 2, STATE, LINK_FORCE_N)
        steps += sup.on_estimate(now(k) / 2, state) is not None
    # Bounded: every other one (0.5 period < MIN_STEP_PERIODS); unbounded: each one.
    assert steps == (20 if every_estimate else 10)
    # dt follows the stepped intervals: half a period when each estimate is stepped.
    assert sup.dt_s == pytest.approx(PERIOD_S / 2 if every_estimate else PERIOD_S, rel=0.2)


#: The failsafe link force of config/cable.yaml: link.force_min (1 N), the bound nearest 0.
FAILSAFE_FORCE_N = PARAMS.link.force_min_n
#: The hold thrust with that force along the link: the vertical component of
#: m g e3 + f d_W (4.5) over that of the last z_R, which is tilted for the 5 N of tracking (the
#: projection z_R . F, 15.28 N, is short of holding the height: 15.70 N).
FAILSAFE_THRUST_N = float((MASS * G * E3 + FAILSAFE_FORCE_N * D_W)[2] / STATE.rotation_wr[2, 2])


@pytest.mark.parametrize('bounds, expected', [((1.0, 30.0), 1.0), ((-20.0, 20.0), 0.0),
                                              ((-25.0, -0.5), -0.5)])
def test_the_failsafe_link_force_is_the_bound_nearest_zero(bounds, expected):
    # Cable: just taut; bar: no force; strut: its smallest push.
    assert failsafe_link_force_n(*bounds) == expected


def test_autopilot_out_of_offboard_gives_the_failsafe_hold_then_resumes_on_offboard():
    sup, law = engaged()
    sup.on_autopilot_mode('OFFBOARD')
    assert feed(sup, 1).mode is Mode.TRACKING
    last = sup.last_command
    sup.on_autopilot_mode('AUTO.LOITER')
    first = feed(sup, 2)
    assert first.mode is Mode.FAILSAFE_HOLD and is_hold(first.command)
    assert sup.reason == 'autopilot in AUTO.LOITER, not OFFBOARD'
    # Blended from the last command to the failsafe force (the winch no longer pulls with the
    # reference's 5 N against the autopilot's hold) and its quasi-static thrust.
    assert first.command.winch_force_n == pytest.approx(last.winch_force_n)
    assert first.command.thrust_n == pytest.approx(last.thrust_n)
    k_blended = 2 + int(round(0.6 / PERIOD_S))
    for k in range(3, k_blended + 20):
        output = feed(sup, k)
        assert output.mode is Mode.FAILSAFE_HOLD and is_hold(output.command)
    assert output.command.winch_force_n == pytest.approx(-FAILSAFE_FORCE_N)
    assert output.command.thrust_n == pytest.approx(FAILSAFE_THRUST_N, abs=1e-9)
    assert len(law.engages) == 1
    errors = [e.text for e in sup.drain_events() if e.level == 'error']
    assert len(errors) == 1 and 'failsafe hold' in errors[0] and '-1 N' in errors[0]
    # Nothing but the mode keeps it holding: the mission's re-entry may request OFFBOARD.
    assert sup.waiting_for_offboard(now(k_blended + 19))
    assert not sup.waiting_for_offboard(now(k_blended + 19) + 0.2)  # the estimate stale
    # OFFBOARD again (the mission re-entered it): tracking resumes without a new engage of
    # the supervisor, the compensator at the held thrust.
    sup.on_autopilot_mode('OFFBOARD')
    k = k_blended + 20
    output = feed(sup, k)
    assert output.mode is Mode.TRACKING and output.command.thrust_n == LAW_THRUST_N
    assert len(law.engages) == 2
    assert law.engages[1]['thrust'] == pytest.approx(FAILSAFE_THRUST_N)


def test_a_stale_autopilot_stream_gives_the_failsafe_hold_even_with_a_fresh_estimate():
    sup, _ = engaged(stream_timeout_s=0.5)
    sup.on_autopilot_mode('OFFBOARD')
    # Without any stream message the stream is not judged (no autopilot: a bench set-up).
    for k in range(1, 60):
        assert feed(sup, k).mode is Mode.TRACKING
    sup.on_autopilot_stream(now(60))
    assert feed(sup, 60).mode is Mode.TRACKING
    # 0.5 s of stream age is still fresh; the first estimate after it is not.
    k_limit = 60 + int(round(0.5 / PERIOD_S))
    assert feed(sup, k_limit).mode is Mode.TRACKING
    output = feed(sup, k_limit + 1)
    assert output.mode is Mode.FAILSAFE_HOLD
    assert sup.reason.startswith('autopilot stream stale')
    # The stream is back, but the latched OFFBOARD is from before the stall (PX4 may have
    # left it meanwhile): confirmed by a new mode message or MODE_CONFIRM_S later.
    for k in range(k_limit + 2, k_limit + 2 + int(MODE_CONFIRM_S / PERIOD_S)):
        sup.on_autopilot_stream(now(k))
        assert feed(sup, k).mode is Mode.FAILSAFE_HOLD, k
    assert 'not confirmed yet' in sup.reason
    k = k_limit + 3 + int(MODE_CONFIRM_S / PERIOD_S)
    sup.on_autopilot_stream(now(k))
    assert feed(sup, k).mode is Mode.TRACKING


def test_a_bridge_stall_goes_safe_hold_then_failsafe_hold_and_disarmed_is_prearm():
    sup, law = engaged(stream_timeout_s=0.5)
    sup.on_autopilot_mode('OFFBOARD')
    sup.on_autopilot_stream(now(1))
    feed(sup, 1)
    # Nothing arrives (the bridge stopped): the estimate is stale first (0.1 s) ...
    assert sup.on_watchdog(now(1) + 0.15).mode is Mode.SAFE_HOLD
    assert sup.on_watchdog(now(1) + 0.4).command.winch_force_n < -FAILSAFE_FORCE_N - 1.0
    # ... the stream 0.5 s after its last message: the winch goes to the failsafe force.
    first = sup.on_watchdog(now(1) + 0.55)
    assert first.mode is Mode.FAILSAFE_HOLD and 'no fresh estimate' in sup.reason
    held = sup.on_watchdog(now(1) + 1.5).command
    assert held.winch_force_n == pytest.approx(-FAILSAFE_FORCE_N)
    assert held.thrust_n == pytest.approx(FAILSAFE_THRUST_N, abs=1e-9)
    # The stream back, the mode not yet confirmed; then the autopilot in OFFBOARD again (a
    # new mode message), the estimate not yet: the hold keeps its values.
    sup.on_autopilot_stream(now(1) + 1.6)
    assert sup.on_watchdog(now(1) + 1.6).mode is Mode.FAILSAFE_HOLD
    sup.on_autopilot_mode('OFFBOARD', now(1) + 1.65)
    sup.on_autopilot_stream(now(1) + 1.7)
    output = sup.on_watchdog(now(1) + 1.7)
    assert output.mode is Mode.SAFE_HOLD
    assert output.command.winch_force_n == pytest.approx(-FAILSAFE_FORCE_N)
    # Disarmed in any mode: the pre-arm hold, whatever the autopilot's mode.
    sup.on_autopilot_mode('AUTO.LOITER')
    sup.armed = False
    assert feed(sup, 200).mode is Mode.PREARM_HOLD
    assert len(law.engages) == 1


def test_each_step_checks_the_reference_ahead_and_a_violation_stops_it_before_use():
    sup, _ = engaged(reference=ReferenceConfig(transition_duration_s=1.0,
                                               feasibility_horizon_s=120.0,
                                               feasibility_ahead_s=0.5,
                                               feasibility_step_samples=10))
    feed(sup, 5)
    before = sup.reference.checked_samples
    # Feasible for 8 s, then the link force ramps to 40 N (> link.force_max 30 N): only the
    # first 0.5 s is checked on arrival, so it is taken.
    times = np.arange(0.0, 40.5, 0.5)
    force = np.where(times < 8.0, LINK_FORCE_N,
                     LINK_FORCE_N + (40.0 - LINK_FORCE_N) * np.clip((times - 8.0) / 2, 0, 1))
    decision = sup.trajectory(('link_force',), times + 0.5, force[:, None], stamp_s=0.0)
    assert decision.accepted, decision.reason
    checked = sup.reference.checked_samples
    assert checked - before == 26
    sup.drain_events()
    k, events = 5, []
    while not any('refused before it is used' in e.text for e in events) and k < 200:
        k += 1
        feed(sup, k)
        events += sup.drain_events()
        # Each step of the law checks at most its step's samples (10: the check gains 0.2 s
        # a 0.02 s period, and stays ahead of the time), the refusing one its stop too (11).
        refusing = any('refused before it is used' in e.text for e in events)
        assert sup.reference.checked_samples - checked <= 10 + (11 if refusing else 0)
        checked = sup.reference.checked_samples
    (event,) = [e for e in events if 'refused before it is used' in e.text]
    assert event.level == 'error'
    assert event.text.startswith('reference: the trajectory is infeasible')
    # Found while the reference was still at its start (the ramp begins 8.5 s after it).
    t = k * PERIOD_S
    assert t < 8.5 - 1.0
    assert sup.reference.rejected == 1 and sup.reference.refused_ahead == 1
    # At rest where it was when refused (5 N up to the spline's ringing before the ramp,
    # < 1e-3 N), never on the ramp.
    np.testing.assert_allclose(sup.reference.values(t + 30.0), sup.reference.values(t),
                               atol=1e-9)
    assert abs(sup.reference.values(t + 30.0)[3] - LINK_FORCE_N) < 1e-3
