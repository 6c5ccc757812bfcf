"""viz/replay: key frames from known events, and the replay rendered from a recorded bag.

The bag is written with rosbags' Writer (MCAP, the Jazzy typestore), as the recorder writes
it, with the topics a SITL flight records: a moving, heaving platform, the truth and the
estimate of a vehicle on a 2 m link, the applied and commanded thrust, the controller's
reference, the armed flag and the autopilot mode, optionally a contact and a phase topic. The
events are placed at known times (arming, a tension peak, the disarm, contact changes,
phase names), so the key-frame finder's answer is exact. Rendering runs the real writers:
MP4 through the pinned ffmpeg, the GIF and the PNG strip, each checked by reading it back.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from tethered_uav_ros.core.frames import link_direction, quaternion_xyzw_from_rotation, rot_x
from tethered_uav_ros.core.params import LinkParams
from tethered_uav_ros.tools import analyze_bag
from tethered_uav_ros.viz import replay as rp

TS = get_typestore(Stores.ROS2_JAZZY)
T0_NS = 1_700_000_000 * 1_000_000_000
NS = '/tether/'
DURATION_S = 4.0
RATE_HZ = 25.0
ARM_S, PEAK_S, DISARM_S = 1.0, 2.6, 3.6
CONTACT = ((0.0, True), (1.4, False), (3.2, True))
PHASES = ((0.0, 'on_deck'), (1.2, 'takeoff'), (2.0, 'tethered_flight'), (3.0, 'landing'),
          (3.3, 'landed'))
CABLE = LinkParams('cable', force_min_n=1.0, force_max_n=30.0)
#: Receive time minus stamp in the bag. Bool and String have no header: their time is the
#: bag's (receive) time, so their events come back this much later.
RECEIVE_DELAY_S = 1e-3
# The replay's times are relative to the first sample, so float64 resolves them to 1e-15 s;
# the stamps are integer nanoseconds: 1e-6 s is far above both.
T_TOL_S = 1e-6


def _stamp(t_s: float) -> int:
    return T0_NS + int(round(t_s * 1e9))


def _header(stamp_ns: int, frame: str = 'world'):
    return TS.types['std_msgs/msg/Header'](
        stamp=TS.types['builtin_interfaces/msg/Time'](sec=stamp_ns // 1_000_000_000,
                                                      nanosec=stamp_ns % 1_000_000_000),
        frame_id=frame)


def _odom(stamp_ns: int, position, rotation):
    t = TS.types
    x, y, z, w = quaternion_xyzw_from_rotation(rotation)
    pose = t['geometry_msgs/msg/PoseWithCovariance'](
        pose=t['geometry_msgs/msg/Pose'](
            position=t['geometry_msgs/msg/Point'](x=float(position[0]), y=float(position[1]),
                                                  z=float(position[2])),
            orientation=t['geometry_msgs/msg/Quaternion'](x=x, y=y, z=z, w=w)),
        covariance=np.zeros(36))
    zero = t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)
    twist = t['geometry_msgs/msg/TwistWithCovariance'](
        twist=t['geometry_msgs/msg/Twist'](linear=zero, angular=zero), covariance=np.zeros(36))
    return t['nav_msgs/msg/Odometry'](header=_header(stamp_ns), child_frame_id='base_link',
                                      pose=pose, twist=twist)


def _joint_state(stamp_ns: int, names, position, effort=()):
    return TS.types['sensor_msgs/msg/JointState'](
        header=_header(stamp_ns, ''), name=list(names), position=np.array(position, float),
        velocity=np.array([], float), effort=np.array(effort, float))


def _wrench(stamp_ns: int, thrust: float):
    t = TS.types
    v = t['geometry_msgs/msg/Vector3']
    return t['geometry_msgs/msg/WrenchStamped'](
        header=_header(stamp_ns, 'base_link'),
        wrench=t['geometry_msgs/msg/Wrench'](force=v(x=0.0, y=0.0, z=thrust),
                                             torque=v(x=0.0, y=0.0, z=0.0)))


def link_force(t_s: float) -> float:
    """5 N, slack before the arming, a 3 N peak at PEAK_S (a sample instant)."""
    if t_s < ARM_S:
        return 0.0
    return 5.0 + 3.0 * math.exp(-((t_s - PEAK_S) / 0.2) ** 2)


def platform(t_s: float):
    """A ship moving east at 1 m/s, heaving 0.1 m and rolling 0.1 rad."""
    return (np.array([t_s, 0.0, 0.1 * math.sin(2.0 * t_s)]), rot_x(0.1 * math.sin(1.5 * t_s)))


def write_flight_bag(path: Path, contact: bool = False, phase: bool = False) -> None:
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}

        def write(topic: str, msgtype: str, t_s: float, msg) -> None:
            if topic not in connections:
                connections[topic] = writer.add_connection(NS + topic, msgtype, typestore=TS)
            writer.write(connections[topic], _stamp(t_s + RECEIVE_DELAY_S),
                         TS.serialize_cdr(msg, msgtype))

        for i in range(int(DURATION_S * RATE_HZ) + 1):
            t = i / RATE_HZ
            stamp = _stamp(t)
            anchor, rotation = platform(t)
            q = (2.0, 0.9 + 0.1 * math.sin(t), 0.2 * math.sin(0.5 * t))
            vehicle = anchor + q[0] * rotation @ link_direction(q[1], q[2])
            body = rot_x(0.05 * math.sin(3.0 * t))
            write('platform/odom', 'nav_msgs/msg/Odometry', t, _odom(stamp, anchor, rotation))
            write('sim/truth/vehicle_odom', 'nav_msgs/msg/Odometry', t,
                  _odom(stamp, vehicle, body))
            write('vehicle/odom', 'nav_msgs/msg/Odometry', t,
                  _odom(stamp, vehicle + 0.01, body))
            write('sim/truth/tether_state', 'sensor_msgs/msg/JointState', t,
                  _joint_state(stamp, ('link_length', 'elevation', 'azimuth'), q,
                               (link_force(t), 0.0, 0.0)))
            write('tether/state', 'sensor_msgs/msg/JointState', t,
                  _joint_state(stamp, ('link_length', 'elevation', 'azimuth'), q,
                               (link_force(t) + 0.1, math.nan, math.nan)))
            write('sim/truth/wrench', 'geometry_msgs/msg/WrenchStamped', t,
                  _wrench(stamp, 0.0 if t < ARM_S else 16.0))
            if ARM_S <= t <= DISARM_S:
                write('controller/compensator', 'sensor_msgs/msg/JointState', t,
                      _joint_state(stamp, ('thrust', 'winch_force'), (16.0, 0.0)))
                write('controller/reference', 'sensor_msgs/msg/JointState', t,
                      _joint_state(stamp, ('link_length', 'elevation', 'azimuth', 'link_force',
                                           'yaw'), (2.0, 0.9, 0.0, 5.0, 0.0)))
        # Latched, on change only, as the bridge publishes them.
        for t, armed in ((0.1, False), (ARM_S, True), (DISARM_S, False)):
            write('mavlink/armed', 'std_msgs/msg/Bool', t, TS.types['std_msgs/msg/Bool'](
                data=armed))
        for t, mode in ((0.1, 'POSCTL'), (ARM_S - 0.2, 'OFFBOARD')):
            write('mavlink/mode', 'std_msgs/msg/String', t, TS.types['std_msgs/msg/String'](
                data=mode))
        if contact:
            for t, value in CONTACT:
                write('sim/truth/contact', 'std_msgs/msg/Bool', t,
                      TS.types['std_msgs/msg/Bool'](data=value))
        if phase:
            for t, name in PHASES:
                write('mission/phase', 'std_msgs/msg/String', t,
                      TS.types['std_msgs/msg/String'](data=name))


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('replay')
    made = {}
    for name, options in (('plain', {}), ('contact', {'contact': True, 'phase': True}),
                          ('phase', {'phase': True})):
        write_flight_bag(root / name, **options)
        made[name] = analyze_bag.read_bag(root / name, 'off')
    return root, made


def _keys(topics) -> list[rp.KeyFrame]:
    data = rp.load_replay_data(topics)
    return rp.find_key_frames(data, CABLE)


def test_key_frames_fall_back_to_arming_peak_tension_and_disarm(bags):
    _, topics = bags
    keys = _keys(topics['plain'])
    assert [k.name for k in keys] == ['release', 'peak_load', 'end']
    times = [k.t_s for k in keys]
    assert times == pytest.approx([ARM_S + RECEIVE_DELAY_S, PEAK_S, DISARM_S + RECEIVE_DELAY_S],
                                  abs=T_TOL_S)
    assert keys[1].title == 'peak tension 8.00 N (truth)'
    assert keys[2].source == 'mavlink/armed'


def test_key_frames_use_the_contact_topic_before_the_phase_topic(bags):
    _, topics = bags
    keys = _keys(topics['contact'])
    assert [k.name for k in keys] == ['take_off', 'peak_load', 'touchdown']
    times = [k.t_s for k in keys]
    assert times == pytest.approx([CONTACT[1][0] + RECEIVE_DELAY_S, PEAK_S,
                                   CONTACT[2][0] + RECEIVE_DELAY_S], abs=T_TOL_S)
    assert {keys[0].source, keys[2].source} == {'contact topic'}


def test_key_frames_from_phase_names_prefer_the_touchdown_to_the_landing_phase(bags):
    _, topics = bags
    keys = _keys(topics['phase'])
    assert [k.name for k in keys] == ['take_off', 'peak_load', 'touchdown']
    times = [k.t_s for k in keys]
    # 'takeoff' at 1.2 s; 'landed' at 3.3 s (not the landing phase's start at 3.0 s).
    assert times == pytest.approx([1.2 + RECEIVE_DELAY_S, PEAK_S, 3.3 + RECEIVE_DELAY_S],
                                  abs=T_TOL_S)
    assert keys[2].title == 'touchdown (landed)'


def test_phase_label_follows_the_data(bags):
    _, topics = bags
    plain = rp.load_replay_data(topics['plain'])
    t0 = 0.0
    assert rp.phase_label(plain, t0 + 0.5) == 'held, disarmed, POSCTL'
    assert rp.phase_label(plain, t0 + 2.0) == 'armed, OFFBOARD'
    assert rp.phase_label(plain, t0 + 3.9) == 'disarmed, OFFBOARD'
    contact = rp.load_replay_data(topics['contact'])
    assert rp.phase_label(contact, t0 + 2.5) == 'tethered_flight; airborne'
    assert rp.phase_label(contact, t0 + 3.5) == 'landed; in contact'


def test_frames_hold_the_bag_geometry(bags):
    _, topics = bags
    data = rp.load_replay_data(topics['plain'])
    times, speed = rp.frame_times(data, 5.0, 600)
    assert speed == 1.0 and len(times) == int(DURATION_S * 5.0) + 1
    frames = rp.sample_frames(data, times, CABLE)
    for index, frame in enumerate(frames):
        # Frames every 0.2 s from the first sample fall on sample instants of the 25 Hz
        # stream: the interpolation returns the samples.
        t = index / 5.0
        assert frame.t_s == pytest.approx(t, abs=T_TOL_S)
        scene = frame.scenes['truth']
        anchor, rotation = platform(t)
        np.testing.assert_allclose(scene.anchor_w, anchor, atol=1e-6)
        assert scene.link_length_m == pytest.approx(2.0, abs=1e-6)
        assert scene.link_force_n == pytest.approx(link_force(t), abs=1e-6)
        if ARM_S < t < DISARM_S:
            assert scene.reference_w is not None
            np.testing.assert_allclose(
                scene.reference_w, anchor + 2.0 * rotation @ link_direction(0.9, 0.0),
                atol=1e-6)
            assert frame.scenes['estimate'].thrust_tip_w is not None
    # A bag longer than max_frames / fps plays faster, the frames still spanning it.
    times, speed = rp.frame_times(data, 5.0, 11)
    assert len(times) == 11 and speed == pytest.approx(2.0)
    assert times[-1] == pytest.approx(data.end_s)


def _video_frames(exe: str, path: Path) -> int:
    """The frames ffmpeg decodes back (its machine-readable ``-progress`` report)."""
    result = subprocess.run([exe, '-hide_banner', '-nostats', '-i', str(path), '-map', '0:v:0',
                             '-f', 'null', '-', '-progress', 'pipe:1'],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    counts = [line.split('=', 1)[1] for line in result.stdout.splitlines()
              if line.startswith('frame=')]
    return int(counts[-1])


def test_analysis_renders_the_replay_and_links_it_from_the_report(bags):
    root, _ = bags
    out = root / 'report_plain'
    assert analyze_bag.main([str(root / 'plain'), '--out', str(out), '--replay-fps', '5',
                             '--progress', 'off']) == 0
    summary = json.loads((out / 'summary.json').read_text())
    replay = summary['replay']
    exe = rp.find_ffmpeg()
    assert exe is not None, 'the pinned imageio-ffmpeg provides an ffmpeg'
    assert replay['format'] == 'mp4' and replay['video'] == 'replay.mp4'
    assert _video_frames(exe, out / 'replay.mp4') == replay['frames'] == 21
    markdown = (out / 'summary.md').read_text()
    assert '[replay.mp4](replay.mp4)' in markdown
    names = [key['file'] for key in replay['key_frames']]
    assert names == ['keyframe_1_release.png', 'keyframe_2_peak_load.png',
                     'keyframe_3_end.png']
    from PIL import Image
    for name in names:
        assert f']({name})' in markdown
        with Image.open(out / name) as image:
            assert image.size == (1280, 720)
    # No --config: the link is drawn with the default cable's bounds, and the report says so.
    assert any('no --config' in note for note in summary['notes'])


@pytest.mark.parametrize('video_format, file_name', [('gif', 'replay.gif'),
                                                     ('strip', 'replay_strip.png')])
def test_fallback_formats_are_written(bags, tmp_path, video_format, file_name):
    _, topics = bags
    result = rp.render_replay(topics['plain'], tmp_path, CABLE,
                              rp.ReplayOptions(video_format=video_format, fps=5.0),
                              progress_style='off')
    assert result.video == file_name and result.video_format == video_format
    from PIL import Image
    with Image.open(tmp_path / file_name) as image:
        if video_format == 'gif':
            assert image.n_frames == 21 and image.size == (640, 360)
        else:
            # Eight half-size frames, two a row.
            assert image.size == (1280, 4 * 360)
    assert len(result.key_frames) == 3


def test_without_ffmpeg_the_replay_falls_back_to_a_gif_and_says_why(
        bags, tmp_path, monkeypatch):
    _, topics = bags
    monkeypatch.setattr(rp, 'find_ffmpeg', lambda: None)
    result = rp.render_replay(topics['plain'], tmp_path, CABLE, rp.ReplayOptions(fps=5.0),
                              progress_style='off')
    assert result.video == 'replay.gif'
    assert any('no ffmpeg' in note for note in result.notes)


def test_a_bag_without_poses_skips_the_replay_with_a_note(tmp_path):
    bag = tmp_path / 'imu_only'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(NS + 'mavlink/armed', 'std_msgs/msg/Bool',
                                           typestore=TS)
        writer.write(connection, T0_NS, TS.serialize_cdr(TS.types['std_msgs/msg/Bool'](
            data=True), 'std_msgs/msg/Bool'))
    result = rp.render_replay(analyze_bag.read_bag(bag, 'off'), tmp_path, CABLE)
    assert result.video is None and not result.key_frames
    assert 'no vehicle pose' in result.notes[0]


def test_replay_takes_the_sims_marker_settings_from_the_params_file(bags, tmp_path):
    _, topics = bags
    config = tmp_path / 'params.yaml'
    config.write_text('/**:\n  ros__parameters:\n    link: {type: cable, force_min: 1.0}\n'
                      '/**/sim:\n  ros__parameters:\n'
                      '    markers: {near_minimum_margin_n: 4.5, deck_size_m: 2.0}\n')
    settings, note = analyze_bag.viz_settings(config)
    assert note is None
    assert (settings.near_minimum_margin_n, settings.deck_size_m) == (4.5, 2.0)
    # In flight f_L is 5-8 N: green with the default 1 N margin, amber below 1 + 4.5 N.
    data = rp.load_replay_data(topics['plain'])
    times = np.array([2.0])
    assert rp.sample_frames(data, times, CABLE)[0].scenes['truth'].status == 'tension'
    assert rp.sample_frames(data, times, CABLE, settings)[0].scenes['truth'].status \
        == 'near_minimum'
    # An invalid value: the defaults, and a note naming the parameter and its rule.
    config.write_text('/**/sim:\n  ros__parameters:\n    markers: {deck_size_m: -1.0}\n')
    settings, note = analyze_bag.viz_settings(config)
    assert settings == analyze_bag.viz_settings(None)[0]
    assert 'markers.deck_size_m=-1.0' in note and 'must lie in' in note


def test_replay_options_are_validated():
    with pytest.raises(ValueError, match='video_format'):
        rp.ReplayOptions(video_format='avi')
    with pytest.raises(ValueError, match='fps'):
        rp.ReplayOptions(fps=0.0)
    with pytest.raises(ValueError, match='max_frames'):
        rp.ReplayOptions(max_frames=1)
    assert rp.ReplayOptions(video_format='gif').writer_order() == ['gif', 'strip']
