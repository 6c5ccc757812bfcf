"""tools/flight_safety.py without ROS: the landed condition, node liveness, live evidence,
the OFFBOARD re-entry gate. Time is passed in, so nothing here sleeps or depends on load."""

import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.tools import flight_safety as fs

MASS_KG, G = 1.5, 9.80665
WEIGHT_N = MASS_KG * G


def _detector(**config) -> fs.LandedDetector:
    return fs.LandedDetector(fs.LandedConfig(**config), MASS_KG, G)


def _feed(detector, t, q=(0.3, 0.0, 0.0), q_dot=(0.0, 0.0, 0.0), thrust=0.0, contact=None):
    detector.observe_estimate(t, q, q_dot)
    detector.observe_thrust(t, thrust)
    if contact is not None:
        detector.observe_contact(t, contact)


def test_height_and_speed_match_the_cartesian_position_of_4_1():
    """Closed form against finite differences of ``l d(phi, delta)`` (4.1) on seeded random
    link states; 1e-6 is the central difference's error at h = 1e-6 s for these rates."""
    from tethered_uav_ros.core.frames import link_direction

    rng = np.random.default_rng(11)
    for _ in range(200):
        q = rng.uniform([0.3, -1.5, -1.5], [8.0, 1.5, 1.5])
        q_dot = rng.uniform(-2.0, 2.0, 3)
        height, speed = fs.height_and_speed(q, q_dot)
        assert height == pytest.approx(q[0] * link_direction(q[1], q[2])[2], abs=1e-12)
        h = 1e-6

        def position(t):
            qt = q + t * q_dot
            return qt[0] * link_direction(qt[1], qt[2])
        velocity = (position(h) - position(-h)) / (2 * h)
        assert speed == pytest.approx(np.linalg.norm(velocity), abs=1e-6)


def test_landed_needs_the_whole_condition_for_confirm_s():
    detector = _detector(confirm_s=1.0)
    for k in range(10):
        _feed(detector, 0.1 * k)
        assert not detector.landed(0.1 * k), detector.reason
    _feed(detector, 1.0)
    assert detector.landed(1.0), detector.reason
    assert detector.reason.startswith('landed')


@pytest.mark.parametrize('change, reason', [
    ({'q': (2.0, 0.8, 0.0)}, 'height 1.43 m > 0.15 m'),
    ({'q_dot': (0.2, 0.0, 0.0)}, 'speed 0.20 m/s > 0.1 m/s'),
    ({'thrust': 0.31 * WEIGHT_N}, 'thrust 4.6 N > 0.3 m g = 4.4 N'),
    ({'contact': False}, 'contact evidence says airborne'),
])
def test_one_violation_resets_the_confirmation(change, reason):
    detector = _detector(confirm_s=0.5)
    _feed(detector, 0.0)
    assert not detector.landed(0.0)
    _feed(detector, 0.4, **change)
    assert not detector.landed(0.4)
    assert detector.reason == reason and detector.evidence_against
    # The clock restarts at the next good sample: 0.5 s after it, not after the first (a
    # contact sample stays evidence for max_age_s, so the good ones say "in contact").
    good = {'contact': True} if 'contact' in change else {}
    _feed(detector, 0.6, **good)
    assert not detector.landed(0.6)
    _feed(detector, 1.05, **good)
    assert not detector.landed(1.05)
    _feed(detector, 1.1, **good)
    assert detector.landed(1.1), detector.reason


def test_missing_or_stale_evidence_is_never_landed():
    detector = _detector(confirm_s=0.0, max_age_s=0.5)
    assert not detector.landed(0.0) and detector.reason == 'no fresh estimate'
    detector.observe_estimate(0.0, (0.3, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert not detector.landed(0.0) and detector.reason == 'no fresh thrust command'
    assert not detector.evidence_against
    detector.observe_thrust(0.0, 0.0)
    assert detector.landed(0.0)
    # Half a second later nothing new arrived: unknown, so not landed.
    assert not detector.landed(0.51) and detector.reason == 'no fresh estimate'
    # Non-finite evidence is ignored (it neither refreshes nor decides).
    detector.observe_estimate(0.6, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))
    detector.observe_thrust(0.6, math.inf)
    assert not detector.landed(0.6)


def test_require_contact_needs_true_contact_evidence():
    detector = _detector(confirm_s=0.0, require_contact=True)
    _feed(detector, 0.0)
    assert not detector.landed(0.0) and 'require_contact' in detector.reason
    _feed(detector, 0.1, contact=True)
    assert detector.landed(0.1)


def test_landed_config_refuses_invalid_thresholds():
    with pytest.raises(InvalidParameterError, match='max_thrust_fraction'):
        fs.LandedConfig(max_thrust_fraction=1.5)
    with pytest.raises(InvalidParameterError, match='max_age_s'):
        fs.LandedConfig(max_age_s=0.0)
    with pytest.raises(InvalidParameterError, match='settle_s'):
        fs.ReentryConfig(settle_s=0.5)
    with pytest.raises(ValueError, match='mass_kg'):
        fs.LandedDetector(fs.LandedConfig(), math.nan, G)


def test_node_watch_sees_a_dead_a_zombie_and_a_reused_pid(tmp_path):
    pids = tmp_path / 'pids'
    alive = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)',
                              'tethered_uav_ros.nodes.estimator'])
    zombie = subprocess.Popen([sys.executable, '-c', 'pass', 'tethered_uav_ros.nodes.winch'])
    other = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])
    try:
        # zombie exits and is not reaped until wait(): /proc shows state Z.
        while open(f'/proc/{zombie.pid}/stat').read().rsplit(')', 1)[1].split()[0] != 'Z':
            pass
        pids.write_text(f'estimator 1\nestimator {alive.pid}\nwinch {zombie.pid}\n'
                        f'controller {other.pid}\nbroken line\n')
        watch = fs.NodeWatch(pids)
        dead = watch.dead(0.0)
        # The last line of a name wins; 'other' runs, but not the controller's module.
        assert dead == [('winch', zombie.pid), ('controller', other.pid)]
        assert watch.pids == {'estimator': alive.pid, 'winch': zombie.pid,
                              'controller': other.pid}
    finally:
        for proc in (alive, zombie, other):
            proc.kill()
            proc.wait()
    assert fs.read_pids(tmp_path / 'missing') == {}


def test_node_watch_takes_a_forked_launcher_subshell_for_a_starting_node(tmp_path):
    """Before its exec a node's PID shows the launcher's command line: starting, not dead.

    Before, at load 20, a flight failed 1.1 s after the start with "node controller ...
    died" while the controller was still being started (fault table, kill9_gimbal_driver).
    """
    pids = tmp_path / 'pids'
    # A bash subshell that never execs: its command line is its parent's.
    launcher = subprocess.Popen(['bash', '-c', '( while :; do sleep 0.05; done ) & echo $!; '
                                 'wait'], stdout=subprocess.PIPE, text=True)
    try:
        subshell = int(launcher.stdout.readline())
        pids.write_text(f'controller {subshell}\n')
        assert fs.process_alive(subshell, 'nodes.controller')
        assert fs.NodeWatch(pids).dead(0.0) == []
    finally:
        os.kill(subshell, signal.SIGKILL)
        launcher.kill()
        launcher.wait()
    assert fs.NodeWatch(pids).dead(0.0) == [('controller', subshell)]


def test_node_watch_knows_the_composed_process_by_its_module(tmp_path):
    """launch_stack.sh --compose names the process ``composed``; its command line runs
    ``tethered_uav_ros.ros.composition`` (before, the watch looked for ``nodes.composed``
    and every composed flight ended at once with "node composed ... died")."""
    pids = tmp_path / 'pids'
    composed = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)',
                                 'tethered_uav_ros.ros.composition',
                                 'tethered_uav_ros.nodes.estimator'])
    try:
        pids.write_text(f'composed {composed.pid}\n')
        assert fs.NodeWatch(pids).dead(0.0) == []
    finally:
        composed.kill()
        composed.wait()
    assert fs.NodeWatch(pids).dead(0.0) == [('composed', composed.pid)]


def test_node_watch_names_the_nodes_of_the_composed_process_and_asks_it_for_them(tmp_path):
    """The composed line of the pids file lists its nodes: the watch says the controller is
    dead when that process is, and names the nodes with it; a node's own process is named
    alone."""
    pids = tmp_path / 'pids'
    composed = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)',
                                 'tethered_uav_ros.ros.composition'])
    bridge = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)',
                               'tethered_uav_ros.nodes.mavlink_bridge'])
    try:
        pids.write_text(f'mavlink_bridge {bridge.pid}\n'
                        f'composed {composed.pid} imu_ingest estimator controller\n')
        assert fs.read_pid_file(pids) == {
            'mavlink_bridge': (bridge.pid, ('mavlink_bridge',)),
            'composed': (composed.pid, ('imu_ingest', 'estimator', 'controller'))}
        assert fs.read_pids(pids) == {'mavlink_bridge': bridge.pid, 'composed': composed.pid}
        assert fs.process_of('estimator', fs.read_pid_file(pids)) == 'composed'
        assert fs.process_of('mavlink_bridge', fs.read_pid_file(pids)) == 'mavlink_bridge'
        assert fs.process_of('gimbal_driver', fs.read_pid_file(pids)) is None
        watch = fs.NodeWatch(pids)
        assert not watch.runs_dead_node('controller', 0.0)
        composed.kill()
        composed.wait()
        assert watch.runs_dead_node('controller', 0.0)
        assert not watch.runs_dead_node('mavlink_bridge', 0.0)
        [(name, pid)] = watch.dead(0.0)
        assert watch.describe(name, pid) == (
            f'composed [imu_ingest estimator controller] (pid {composed.pid})')
        assert watch.describe('mavlink_bridge', bridge.pid) == (
            f'mavlink_bridge (pid {bridge.pid})')
    finally:
        for proc in (composed, bridge):
            proc.kill()
            proc.wait()


def test_node_watch_grace_allows_a_restart(tmp_path):
    pids = tmp_path / 'pids'
    pids.write_text('controller 999999999\n')
    watch = fs.NodeWatch(pids, grace_s=2.0)
    assert watch.dead(10.0) == []
    assert watch.dead(11.9) == []
    assert watch.dead(12.0) == [('controller', 999999999)]


def _diag(view, t, published=None, commands=None, setpoints=None, state='fresh',
          quality=None, controller_mode='tracking', waiting_for_offboard=None):
    if commands is not None:
        view.observe(t, '/tether/mavlink_bridge: command', 0, 'ok', {
            'commands_received': str(commands), 'setpoints_sent': str(setpoints or commands),
            'command_state': state})
    if published is not None:
        values = {'published': str(published), 'publishing': 'True'}
        if quality is not None:
            values['quality'] = quality
        view.observe(t, 'estimator: estimate', 0, 'converged', values)
    control = {'mode': controller_mode}
    if waiting_for_offboard is not None:
        control['waiting_for_offboard'] = str(waiting_for_offboard)
    view.observe(t, 'controller: control', 0, controller_mode, control)


def test_liveness_judges_counters_that_stop_growing_not_latched_values():
    view = fs.DiagnosticsView()
    live = fs.Liveness(view, timeout_s=3.0, required=('commands', 'estimates'))
    assert live.stale(100.0) == []  # not started
    live.start(0.0)
    for k in range(1, 6):
        _diag(view, float(k), published=10 * k, commands=10 * k)
        assert live.stale(float(k)) == []
    # The estimator's counter freezes at t=5 (a dead or stopped estimator), commands go on.
    for k in range(6, 10):
        _diag(view, float(k), published=50, commands=10 * k)
    stale = live.stale(9.0)
    assert [name for name, _ in stale] == ['estimates'] and stale[0][1] == pytest.approx(4.0)
    assert 'the estimator published no estimate for 4.0 s' in fs.describe_stale(stale)
    # Evidence never seen is stale timeout_s after the start.
    fresh = fs.Liveness(fs.DiagnosticsView(), timeout_s=3.0, required=('autopilot',))
    fresh.start(0.0)
    assert fresh.stale(2.9) == [] and fresh.stale(3.1)[0][0] == 'autopilot'
    with pytest.raises(ValueError, match='unknown evidence'):
        fs.Liveness(view, 3.0, required=('telepathy',))


def test_reentry_needs_stream_and_estimate_healthy_together_for_settle_s():
    config = fs.ReentryConfig(settle_s=1.5, timeout_s=20.0, attempts=2, status_max_age_s=2.5)
    gate = fs.ReentryGate(config)
    view = fs.DiagnosticsView()
    gate.lost(0.0)

    def ready(t, health=None):
        return gate.ready(t, fs.stream_fresh(view, t, config.status_max_age_s),
                          fs.estimate_healthy(view, health, t, config.status_max_age_s))
    # The stream is back (t=1..), the estimate only recovering until t=3.
    for k in range(1, 4):
        _diag(view, float(k), published=10 * k, commands=10 * k)
        assert not ready(float(k), 'degraded')
        assert gate.reason == 'estimate degraded'
    _diag(view, 4.0, published=40, commands=40)
    assert not ready(4.0, 'nominal')
    _diag(view, 5.0, published=50, commands=50)
    assert not ready(5.0, 'nominal') and 'for 1.0 of 1.5 s' in gate.reason
    assert ready(5.5, 'nominal')
    gate.requested(5.5)
    # A request restarts the settling; two requests exhaust the attempts.
    assert not ready(5.6, 'nominal')
    gate.requested(7.5)
    assert gate.expired(7.5)
    gate.recovered()
    assert not gate.expired(100.0)
    gate.lost(100.0)
    assert not gate.expired(119.0) and gate.expired(120.5)


@pytest.mark.parametrize('change, reason', [
    ({'state': 'stale'}, 'bridge command stale'),
    ({'controller_mode': 'safe_hold'}, 'controller safe_hold'),
    ({'controller_mode': 'failsafe_hold', 'waiting_for_offboard': False},
     'controller failsafe_hold'),
    # The failsafe hold waiting only for OFFBOARD is ready: the re-entry is what it needs.
    ({'controller_mode': 'failsafe_hold', 'waiting_for_offboard': True}, ''),
    ({'quality': 'withheld'}, 'estimate withheld'),
])
def test_reentry_refuses_a_stale_stream_a_holding_controller_a_withheld_estimate(change,
                                                                                 reason):
    view = fs.DiagnosticsView()
    for k in range(1, 4):
        _diag(view, float(k), published=10 * k, commands=10 * k, **change)
    why = (fs.stream_fresh(view, 3.0, 2.5)
           or fs.estimate_healthy(view, None, 3.0, 2.5))
    assert why == reason


def test_reentry_without_estimator_health_and_with_the_old_controller_status():
    """Before ``estimator/health`` exists: the estimator's diagnostics decide; a controller
    without ``mode`` reports ``engaged`` and ``status``."""
    view = fs.DiagnosticsView()
    for k in range(1, 3):
        view.observe(float(k), 'estimator: estimate', 0, 'converged',
                     {'published': str(k), 'publishing': 'True'})
        view.observe(float(k), 'controller: control', 0, 'tracking',
                     {'engaged': 'True', 'status': 'tracking'})
    assert fs.estimate_healthy(view, None, 2.0, 2.5) == ''
    view.observe(3.0, 'controller: control', 2, 'stale_stopped',
                 {'engaged': 'False', 'status': 'stale_stopped'})
    view.observe(3.0, 'estimator: estimate', 0, 'converged',
                 {'published': '3', 'publishing': 'True'})
    assert fs.estimate_healthy(view, None, 3.0, 2.5) == 'controller stale_stopped'
    # Diagnostics older than status_max_age_s count as missing.
    assert fs.estimate_healthy(view, None, 10.0, 2.5) == 'no estimates being published'


def test_a_position_error_beyond_the_bound_is_a_diverged_flight_and_nan_is_no_error():
    assert fs.diverged({'link_length': 0.02, 'elevation': -0.3, 'link_force': 50.0}, 1.0) == ''
    why = fs.diverged({'link_length': -6.1, 'elevation': 0.2, 'azimuth': 1.5}, 1.0)
    assert 'link_length' in why and 'azimuth' in why and 'elevation' not in why, why
    # A force error is not a position error: 50 N off the tension profile is not a fall.
    assert fs.diverged({'link_force': 50.0}, 1.0) == ''
    # NaN: no error of this output (the operation on the feet); infinity is beyond any bound.
    assert fs.diverged({'elevation': float('nan')}, 1.0) == ''
    assert 'elevation' in fs.diverged({'elevation': float('inf')}, 1.0)
    assert fs.diverged({}, 1.0) == ''


def test_reentry_needs_the_estimate_near_the_hold_point():
    plan = (2.0, 0.8, 0.0)
    assert fs.near_plan((2.1, 0.7, 0.3), plan, 0.5) == ''
    # The state of a measured failed re-entry: the deck had moved on under PX4's hold.
    why = fs.near_plan((3.07, 2.52, 0.1), plan, 0.5)
    assert 'more than reentry.max_offset 0.5' in why and '1.72' in why, why
    assert 'no estimate' in fs.near_plan(None, plan, 0.5)
    assert fs.near_plan((2.0, float('nan'), 0.0), plan, 0.5) != ''


def test_reentry_accepts_a_far_state_only_with_a_feasible_replan_of_the_controller():
    """Far from the plan the third condition holds when the controller's resume has a
    feasible replan from the estimate (``resume_replan``); refused, it names both reasons."""
    plan, far = (2.0, 0.8, 0.0), (3.07, 2.52, 0.1)
    view = fs.DiagnosticsView()
    assert 'no recent controller diagnostics' in fs.replan_feasible(view, 1.0, 2.5)
    view.observe(1.0, 'controller: control', 2, 'failsafe_hold: autopilot in AUTO.LOITER',
                 {'mode': 'failsafe_hold', 'waiting_for_offboard': 'True',
                  'resume_replan': 'no feasible replan from the estimate: infeasible during '
                                   'the fade: thrust_max at t+0.4 s'})
    why = fs.reachable(far, plan, 0.5, fs.replan_feasible(view, 1.0, 2.5))
    assert 'more than reentry.max_offset 0.5' in why and 'thrust_max at t+0.4 s' in why, why
    view.observe(2.0, 'controller: control', 2, 'failsafe_hold: autopilot in AUTO.LOITER',
                 {'mode': 'failsafe_hold', 'waiting_for_offboard': 'True',
                  'resume_replan': 'feasible'})
    assert fs.replan_feasible(view, 2.0, 2.5) == ''
    assert fs.reachable(far, plan, 0.5, fs.replan_feasible(view, 2.0, 2.5)) == ''
    # A report older than status_max_age_s does not count; near the plan it is not needed.
    assert fs.reachable(far, plan, 0.5, fs.replan_feasible(view, 5.0, 2.5)) != ''
    assert fs.reachable((2.1, 0.7, 0.3), plan, 0.5, 'no recent controller diagnostics') == ''
    # A controller without the report (an older build) keeps the near-plan rule.
    old = fs.DiagnosticsView()
    old.observe(1.0, 'controller: control', 2, 'failsafe_hold', {'mode': 'failsafe_hold'})
    assert 'reports no resume replan' in fs.replan_feasible(old, 1.0, 2.5)


def test_a_controller_holding_in_offboard_is_named_and_a_tracking_one_is_not():
    """The mission fails a flight whose controller holds in OFFBOARD beyond
    ``reentry.track_timeout_s`` (measured: a resume with no feasible replan held 16 s and
    the flight was reported a success)."""
    view = fs.DiagnosticsView()
    assert fs.controller_holding(view, 1.0, 2.5) == ''
    view.observe(1.0, 'controller: control', 2, 'safe_hold: cannot resume',
                 {'mode': 'safe_hold', 'reason': 'cannot resume: the plan is infeasible'})
    why = fs.controller_holding(view, 1.0, 2.5)
    assert why == 'controller safe_hold: cannot resume: the plan is infeasible', why
    view.observe(2.0, 'controller: control', 0, 'tracking', {'mode': 'tracking'})
    assert fs.controller_holding(view, 2.0, 2.5) == ''
    # The failsafe hold is the re-entry's business (the autopilot is not taking commands;
    # the mission's latched mode may still say OFFBOARD during a link cut).
    view.observe(3.0, 'controller: control', 2, 'failsafe_hold', {'mode': 'failsafe_hold'})
    assert fs.controller_holding(view, 3.0, 2.5) == ''
    assert fs.ReentryConfig().track_timeout_s == 3.0
