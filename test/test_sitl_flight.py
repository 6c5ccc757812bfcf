"""End-to-end software-in-the-loop flights: the main job, short, for the cable and bar configs.

Each test runs ``scripts/run_sim.sh CONFIG --duration 20`` (the main job) as a user does: the
simulator node (plant, moving platform, PX4-like autopilot over MAVLink/UDP, ODrive-ASCII
winch and encoder board over TCP, all on 127.0.0.1), the whole node set as the launchers
start it by default (imu_ingest, estimator and controller in one process, ``composed``; the
others each in its own), the mission client (engage, OFFBOARD, arm, setpoint, trajectory
relative to the moving platform, disarm), the bag recorder, and the offline analysis of that
bag. The assertions read the analysis' ``summary.json`` (tracking and link force against the
simulator's ground truth, estimator errors, message rates) and the bag itself.

The flights use free ports (``--ports free``) and the session's ROS domain, so they keep out
of the way of a stack running beside the suite.
"""

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import time

import pytest

from conftest import ros_subprocess_env
from tethered_uav_ros.core.params import load_params_document

REPO_ROOT = Path(__file__).resolve().parents[1]
RUN_SIM = REPO_ROOT / 'scripts' / 'run_sim.sh'
FLIGHT_S = 20.0
# The report's 3D replay at 2 frames per second of bag time instead of run_sim.sh's 10: it is
# still rendered and checked (MP4, key frames, links) after every flight, and
# test/test_replay.py checks the rendering itself. Analysis of a 27 s bag of this flight on
# the 2-core machine (load 4-6, three runs each): 16-24 s at 10 fps (279 frames), 6-7 s at
# 2 fps (56 frames), 3 s without the replay (`analyze_bag BAG --replay-fps F` / --no-replay).
CI_REPLAY_FPS = 2.0
# Start-up (~8 s), the flight, the stop and the analysis take ~45 s on the 2-core machine;
# the bound only turns a hang into a failure.
RUN_TIMEOUT_S = 240.0

# Tracking bounds (actual = simulator truth, reference = controller/reference) over the
# mission: the reference is rebased on the estimate and ramps in, then follows a +-2 N
# tension profile and a figure-eight relative to the moving platform. Measured on the
# 2-core machine in six flights (closing note of issue 6): RMS link_length 0.017-0.06 m,
# elevation 0.012-0.035 rad, azimuth 0.007-0.045 rad, link force 0.07-0.2 N, except for two
# flights of ten where the cable snatched taut just after the release (two samples of 6-12 N
# within 0.05 s: 0.55 N RMS over the flight). The bounds are about 2x the worst of those, so
# a diverging or oscillating flight (RMS of metres, radians and 5-8 N) fails while the
# run-to-run spread of a real-time stack on 2 cores passes.
TRACKING_RMS_BOUNDS = {'link_length': 0.15, 'elevation': 0.08, 'azimuth': 0.10,
                       'link_force': 1.0}
# Estimator errors (estimate - truth), measured 0.004-0.012 m, 0.003-0.004 rad,
# 0.0005-0.002 rad and an attitude of 0.012-0.03 rad; bounds 2.5x the worst.
ESTIMATION_RMS_BOUNDS = {'position.link_length': 0.03, 'position.elevation': 0.01,
                         'position.azimuth': 0.005, 'attitude_angle': 0.075}
# Rates: the simulator and nine Python processes share the 2 cores, and rclpy costs ~0.5 ms of
# CPU per message; measured mean rates are 78-100 % of the configured ones (the estimator and
# controller, which drop samples when late, the lowest). Means must reach 70 % (a stalled or
# halved stream fails), none may exceed 110 % (a doubled publisher fails), and no 1 s window
# may fall below 30 % (a stall of a second fails).
MEAN_RATE_FRACTION = 0.7
WINDOW_RATE_FRACTION = 0.3


def _node_block(config: dict, node: str) -> dict:
    return config.get(f'/**/{node}', {}).get('ros__parameters', {})


def expected_rates_hz(config_name: str) -> dict[str, float]:
    """Topic -> rate [Hz] the config asks for (node defaults where the file is silent)."""
    config = load_params_document(REPO_ROOT / 'config' / f'{config_name}.yaml')
    sim, est = _node_block(config, 'sim'), _node_block(config, 'estimator')
    ctrl, bridge = _node_block(config, 'controller'), _node_block(config, 'mavlink_bridge')
    winch = _node_block(config, 'winch_driver')
    sim_hz, est_hz, ctrl_hz = sim['publish_rate_hz'], est['publish_rate_hz'], ctrl['rate_hz']
    # controller/reference, /error and cmd/wrench: decimated to monitor_rate_hz (node default
    # 10 Hz) on the estimate stamps, each at least 0.75 / monitor_rate_hz after the last:
    # every n-th step.
    monitor_hz = ctrl.get('monitor_rate_hz', 10.0)
    if monitor_hz:
        monitor_hz = ctrl_hz / max(1, math.ceil(0.75 * ctrl_hz / monitor_hz))
    else:
        monitor_hz = ctrl_hz
    # vehicle/odom: decimated the same way to vehicle_odom_rate_hz (0: every estimate).
    odom_hz = est.get('vehicle_odom_rate_hz', 0.0)
    odom_hz = est_hz / max(1, math.ceil(0.75 * est_hz / odom_hz)) if odom_hz else est_hz
    return {
        'tether/state': est_hz, 'vehicle/odom': odom_hz,
        'sim/truth/tether_state': sim_hz, 'sim/truth/vehicle_odom': sim_hz,
        'sim/truth/wrench': sim_hz, 'platform/odom': sim_hz,
        'controller/reference': monitor_hz, 'controller/error': monitor_hz,
        'controller/compensator': ctrl_hz, 'cmd/body_rate_thrust': ctrl_hz,
        'cmd/wrench': monitor_hz, 'winch/command': ctrl_hz,
        # The winch driver's default feedback rate (50 Hz) unless the file sets one.
        'winch/joint_state': winch.get('feedback_rate_hz', 50.0),
        'gimbal/joint_state': sim['gimbal']['rate_hz'],
        'imu/data': bridge['highres_imu_rate_hz'],
        # The markers' default rate (markers.rate_hz), on the sim's and estimator's stamps.
        'sim/truth/markers': sim.get('markers', {}).get('rate_hz', 10.0),
        'tether/markers': est.get('markers', {}).get('rate_hz', 10.0),
    }


@pytest.fixture(scope='module')
def flights(tmp_path_factory, ros_domain_id):
    """Run each config's flight once (lazily) and keep its outcome for the tests."""
    results = {}

    def fly(config_name: str):
        if config_name not in results:
            run_dir = tmp_path_factory.mktemp(f'sitl_{config_name}')
            proc = subprocess.run(
                ['bash', str(RUN_SIM), config_name, '--duration', str(FLIGHT_S), '--run-dir',
                 str(run_dir), '--ports', 'free', '--replay-fps', str(CI_REPLAY_FPS)],
                cwd=REPO_ROOT, env=ros_subprocess_env(ros_domain_id), capture_output=True,
                text=True, timeout=RUN_TIMEOUT_S)
            summary_path = run_dir / 'report' / 'summary.json'
            summary = None
            if summary_path.exists():
                summary = json.loads(summary_path.read_text())
            results[config_name] = (proc, run_dir, summary)
        return results[config_name]

    return fly


def _explain(proc, run_dir: Path) -> str:
    logs = run_dir / 'logs'
    tails = []
    if logs.is_dir():
        for log in sorted(logs.glob('*.log')):
            lines = log.read_text(errors='replace').splitlines()
            tails.append(f'--- {log.name}\n' + '\n'.join(lines[-8:]))
    return (f'run_sim.sh exit {proc.returncode}\nstdout:\n{proc.stdout[-4000:]}\n'
            f'stderr:\n{proc.stderr[-2000:]}\n' + '\n'.join(tails))


@pytest.mark.parametrize('config_name', ['cable', 'bar'])
def test_sitl_flight_reaches_and_tracks_the_reference(flights, config_name):
    proc, run_dir, summary = flights(config_name)
    assert proc.returncode == 0, _explain(proc, run_dir)
    assert 'mission' in proc.stdout and 'success' in proc.stdout, _explain(proc, run_dir)
    assert summary is not None, _explain(proc, run_dir)
    # The default launch: the chain in one process (config/base.yaml's /**/launch block).
    processes = [line.split() for line in (run_dir / 'pids').read_text().splitlines()]
    assert ['imu_ingest', 'estimator', 'controller'] in [p[2:] for p in processes
                                                         if p[0] == 'composed'], processes
    assert not {'imu_ingest', 'estimator', 'controller'} & {p[0] for p in processes}
    tracking = summary['tracking']
    for name, bound in TRACKING_RMS_BOUNDS.items():
        assert tracking[name]['n'] > 0.5 * FLIGHT_S * expected_rates_hz(config_name)[
            'controller/reference'], (name, tracking[name])
        assert tracking[name]['rms'] < bound, (name, tracking[name], _explain(proc, run_dir))
    estimation = summary['estimation']
    for name, bound in ESTIMATION_RMS_BOUNDS.items():
        assert estimation[name]['rms'] < bound, (name, estimation[name])
    for name in ('outputs_vs_reference.png', 'estimator_errors.png', 'link_force.png'):
        assert (run_dir / 'report' / name).stat().st_size > 10_000, name


@pytest.mark.parametrize('config_name', ['cable', 'bar'])
def test_sitl_bag_holds_every_expected_topic_at_its_rate(flights, config_name):
    proc, run_dir, summary = flights(config_name)
    assert summary is not None, _explain(proc, run_dir)
    rates = summary['rates']
    # In flight (from the arming to the last controller/reference): before it the controller
    # holds (no reference) and the simulator holds the vehicle.
    flight = summary['flight_rates']
    namespace = '/tether/'
    for topic, rate_hz in expected_rates_hz(config_name).items():
        assert namespace + topic in rates, f'{topic} missing from the bag: {sorted(rates)}'
        stats = flight[namespace + topic]
        mean_hz = stats.get('mean_hz', 0.0)
        assert mean_hz > MEAN_RATE_FRACTION * rate_hz, (topic, rate_hz, stats)
        # No topic runs faster than configured either (a doubled publisher would).
        assert mean_hz < 1.1 * rate_hz, (topic, rate_hz, stats)
        assert stats.get('min_window_hz', 0.0) >= WINDOW_RATE_FRACTION * rate_hz, (
            topic, rate_hz, stats)
    assert rates['/diagnostics']['count'] > FLIGHT_S, rates['/diagnostics']
    for latched in ('mavlink/armed', 'mavlink/mode'):
        assert rates[namespace + latched]['count'] >= 2, (latched, rates[namespace + latched])
    assert os.path.isfile(run_dir / 'bag' / 'metadata.yaml')


@pytest.mark.parametrize('config_name', ['cable', 'bar'])
def test_sitl_latency_is_measured_from_the_imu_sample_of_each_command(flights, config_name):
    """The bridge matches the commands to their IMU samples by the stamp that travels through
    imu/data, the estimate and the command, and the bag analysis reports the figures first."""
    proc, run_dir, summary = flights(config_name)
    assert summary is not None, _explain(proc, run_dir)
    realtime = summary['realtime']
    stats, matches = realtime['latency_imu_to_setpoint'], realtime['latency_matches']
    # One measurement per command in flight: as many as the command rate gives, within the
    # rate tolerance of the other tests (a stamp lost on the way gives none at all).
    command_hz = expected_rates_hz(config_name)['cmd/body_rate_thrust']
    assert stats['n'] > MEAN_RATE_FRACTION * command_hz * FLIGHT_S, (stats, matches)
    measured = matches['matched_exact'] + matches['matched_preceding']
    # Unmatched: commands whose sample the bridge no longer holds or never had (measured 0-25
    # of 600-1900 in flights on the loaded machine); a broken chain would leave all unmatched.
    assert matches['unmatched'] <= 0.1 * measured, matches
    assert 0.0 < stats['p50_ms'] <= stats['p90_ms'] <= stats['p99_ms'] <= stats['max_ms']
    # Every process of the stack reported its CPU; composed nodes share one key (a+b+c).
    reported = {node for key in realtime['cpu_percent'] for node in key.split('+')}
    assert {'sim', 'mavlink_bridge', 'recorder', 'controller', 'estimator',
            'imu_ingest'} <= reported, realtime['cpu_percent']
    markdown = (run_dir / 'report' / 'summary.md').read_text()
    assert markdown.index('## Real-time path') < markdown.index('## Tracking')


def test_sitl_every_command_carries_the_exact_stamp_of_its_imu_sample(flights):
    """The estimator copies the IMU sample's stamp into the estimate it makes due, the
    controller copies the estimate's into the command: the bridge matches every measured
    command to its sample exactly (before, about half the estimates carried a newer encoder
    sample's stamp and matched only the preceding IMU sample)."""
    proc, run_dir, summary = flights('cable')
    assert summary is not None, _explain(proc, run_dir)
    matches = summary['realtime']['latency_matches']
    assert matches['matched_exact'] > 0 and matches['matched_preceding'] == 0, matches
    assert matches['unmatched'] == 0, matches


def _ignoring_int_and_term() -> None:
    """``preexec_fn``: the child starts with SIGINT and SIGTERM ignored, as a background job
    of a script, a process under ``nohup`` or some service managers start it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _alive(pid: int) -> bool:
    status = Path(f'/proc/{pid}/status')
    return status.exists() and 'zombie' not in status.read_text().lower()


def test_sigint_to_run_sim_pid_stops_mission_and_stack_and_analyses_the_bag(
        tmp_path, ros_domain_id):
    """SIGINT to run_sim.sh's PID alone (not its group), with SIGINT ignored by its parent:
    the mission is interrupted (its stop sequence runs), every node stops, the bag is
    analysed, and the exit code says the run was interrupted. Before the fix the trap waited
    for the foreground mission, and the whole stack flew on for the rest of the flight."""
    run_dir = tmp_path / 'run'
    out = tmp_path / 'run_sim.out'
    with open(out, 'w') as sink:
        proc = subprocess.Popen(
            ['bash', str(RUN_SIM), 'cable', '--duration', '120', '--run-dir', str(run_dir),
             '--ports', 'free', '--replay-fps', str(CI_REPLAY_FPS)],
            cwd=REPO_ROOT, env=ros_subprocess_env(ros_domain_id),
            stdout=sink, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            preexec_fn=_ignoring_int_and_term)
    pids = {}
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        # In flight: the mission reports the vehicle armed in OFFBOARD.
        while time.monotonic() < deadline and proc.poll() is None \
                and 'armed=True' not in out.read_text(errors='replace'):
            time.sleep(0.2)
        assert proc.poll() is None and 'armed=True' in out.read_text(), out.read_text()
        pids = {line.split()[0]: int(line.split()[1])
                for line in (run_dir / 'pids').read_text().splitlines() if line}
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in pids.values():
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    text = out.read_text(errors='replace')
    assert code == 130, text
    assert 'interrupted' in text, text
    assert not [name for name, pid in pids.items() if _alive(pid)], text
    assert (run_dir / 'bag' / 'metadata.yaml').is_file(), text
    assert (run_dir / 'report' / 'summary.md').is_file(), text


@pytest.mark.parametrize('config_name', ['cable'])
def test_sitl_report_holds_the_3d_replay_and_its_key_frames(flights, config_name):
    proc, run_dir, summary = flights(config_name)
    assert summary is not None, _explain(proc, run_dir)
    replay = summary['replay']
    report = run_dir / 'report'
    # The pinned imageio-ffmpeg makes it an MP4; a fallback would be named in the notes.
    assert replay['format'] == 'mp4', summary['notes']
    assert (report / 'replay.mp4').stat().st_size > 100_000
    # At the requested rate over the whole bag (start-up, the flight, the stop): at least
    # the flight.
    assert replay['fps'] == CI_REPLAY_FPS
    assert replay['frames'] >= FLIGHT_S * CI_REPLAY_FPS
    names = [key['name'] for key in replay['key_frames']]
    assert names == ['release', 'peak_load', 'end'], replay['key_frames']
    markdown = (report / 'summary.md').read_text()
    assert '[replay.mp4](replay.mp4)' in markdown
    for key in replay['key_frames']:
        assert (report / key['file']).stat().st_size > 50_000, key
        assert f"]({key['file']})" in markdown


def _bag_messages(bag: Path, topics: set[str]) -> dict[str, list]:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    found: dict[str, list] = {topic: [] for topic in topics}
    with Reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic in topics]
        for connection, _, raw in reader.messages(connections=connections):
            found[connection.topic].append(typestore.deserialize_cdr(raw, connection.msgtype))
    return found


@pytest.mark.parametrize('config_name', ['cable'])
def test_sitl_bag_markers_hold_the_link_length_of_the_same_instant(flights, config_name):
    proc, run_dir, summary = flights(config_name)
    assert summary is not None, _explain(proc, run_dir)
    pairs = (('/tether/sim/truth/markers', '/tether/sim/truth/tether_state'),
             ('/tether/tether/markers', '/tether/tether/state'))
    found = _bag_messages(run_dir / 'bag', {topic for pair in pairs for topic in pair})
    for markers_topic, state_topic in pairs:
        lengths = {}
        for msg in found[state_topic]:
            stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            lengths[stamp] = msg.position[list(msg.name).index('link_length')]
        matched = 0
        for array in found[markers_topic]:
            link = next(m for m in array.markers if m.ns == 'link')
            stamp = (link.header.stamp.sec, link.header.stamp.nanosec)
            if stamp not in lengths:
                continue  # that state sample was not recorded (best effort, 2 busy cores)
            a, b = link.points
            length = math.dist((a.x, a.y, a.z), (b.x, b.y, b.z))
            # The drawn link is |p_R - O_C| of the data the state was published with: the
            # link length l within 1e-6 m (they differ by rounding only).
            assert length == pytest.approx(lengths[stamp], abs=1e-6), (markers_topic, stamp)
            matched += 1
        # Markers at 10 Hz over the 20 s flight alone give 200; most must find their state.
        assert matched > 0.5 * FLIGHT_S * 10, (markers_topic, matched)
