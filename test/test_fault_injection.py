"""The CI subset of the fault-injection suite (tools/fault_injection.py): SITL flights of
``scripts/run_sim.sh`` with one fault each, judged from the exit status, the mission's result,
the report and the bag (the simulator's true link state and ``mavlink/armed``).

- ``kill -9`` of the composed process (the default launch runs imu_ingest, estimator and
  controller in one process, ``composed``): the flight fails with a non-zero exit naming that
  process, and the vehicle is never disarmed above the deck;
- controller SIGSTOP 1.5 s, in the separate launch (``--compose separate``: the controller
  its own process): the link stays taut (the winch driver's stale command ramps to the
  failsafe tension) and within ``link.force_max``;
- estimator SIGSTOP 1.5 s, in the separate launch: the estimate goes DEGRADED
  (``estimator/health``, the controller's ``mode``), then tracking resumes without a new
  engage;
- bridge SIGSTOP 1.5 s: PX4's failsafe leaves OFFBOARD, the vehicle stays airborne and the
  mission re-enters OFFBOARD (or ends in a controlled hold), never disarming in the air.

The last two rest on the degradation ladder (``control/supervisor.py``); the bridge case also
on the supervisor's ``FAILSAFE_HOLD`` (the winch at the failsafe link force while PX4 is not in
OFFBOARD or its stream is stale) and on the emulator's hold being PX4's position hold. The
bridge flight is judged twice: during PX4's hold (airborne, the winch slack: asserted), and
as a whole (the recovery after the re-entry: an expected failure, its marker says why).
"""

import json
import math
from pathlib import Path

import pytest

from conftest import ros_subprocess_env
from tethered_uav_ros.tools import fault_injection as fi

FLIGHT_S = 20.0


def _explain(outcome: fi.Outcome) -> str:
    logs = outcome.run_dir / 'logs'
    tails = []
    for log in sorted(logs.glob('*.log')) if logs.is_dir() else ():
        tails.append(f'--- {log.name}\n' + '\n'.join(log.read_text(
            errors='replace').splitlines()[-6:]))
    return (f'problems {outcome.problems}\nexit {outcome.exit_code}\n'
            f'{outcome.output[-5000:]}\n' + '\n'.join(tails))


def _fly(fault: fi.Fault, tmp_path: Path, ros_domain_id) -> fi.Outcome:
    return fi.run_fault(fault, 'cable', FLIGHT_S, tmp_path, ros_subprocess_env(ros_domain_id),
                        log=lambda _text: None)


def _statuses(run_dir: Path, topic: str, name: str) -> list[dict[str, str]]:
    """The key values of every DiagnosticStatus ``name`` on ``topic`` in the bag, in order."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    found = []
    with Reader(run_dir / 'bag') as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        for connection, _, raw in reader.messages(connections=connections):
            for status in typestore.deserialize_cdr(raw, connection.msgtype).status:
                if status.name.endswith(name):
                    found.append({kv.key: kv.value for kv in status.values})
    return found


def _modes(run_dir: Path) -> list[str]:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(run_dir / 'bag') as reader:
        connections = [c for c in reader.connections if c.topic == '/tether/mavlink/mode']
        return [typestore.deserialize_cdr(raw, c.msgtype).data
                for c, _, raw in reader.messages(connections=connections)]


def test_composed_process_kill_9_fails_the_flight_naming_it_without_a_disarm_in_the_air(
        tmp_path, ros_domain_id):
    outcome = _fly(fi.Fault('kill9_composed', 'kill9', 'composed', expect='fails_named'),
                   tmp_path, ros_domain_id)
    assert outcome.passed, _explain(outcome)
    # The process that was killed ran the three nodes of the chain, and the table says so.
    assert outcome.process_nodes == ('imu_ingest', 'estimator', 'controller'), _explain(
        outcome)
    assert fi.process_label(outcome) == 'composed (imu_ingest+estimator+controller)'
    assert outcome.exit_code == 6, _explain(outcome)
    assert 'node composed' in outcome.failure, _explain(outcome)
    assert 'run_sim.sh: FLIGHT FAILED (exit 6): node composed' in outcome.output
    # Airborne all along (the simulator flew on under the autopilot's failsafe hold), never
    # disarmed above the deck, and the mission said it left the vehicle holding.
    assert outcome.disarms_in_air == 0 and outcome.min_height_m > 0.3, _explain(outcome)
    assert outcome.vehicle == 'airborne, armed, holding', _explain(outcome)
    summary = (outcome.run_dir / 'report' / 'summary.md').read_text().splitlines()
    assert summary[2].startswith('**FLIGHT FAILED: node composed'), summary[:4]


def test_estimator_stop_1_5_s_degrades_then_tracks_again_without_a_new_engage(
        tmp_path, ros_domain_id):
    outcome = _fly(fi.Fault('stop1.5_estimator', 'stop', 'estimator', 1.5, expect='recovers',
                            launch=fi.SEPARATE), tmp_path, ros_domain_id)
    assert outcome.passed and outcome.exit_code == 0, _explain(outcome)
    assert outcome.process_nodes == ('estimator',), _explain(outcome)
    qualities = [s.get('quality') for s in _statuses(outcome.run_dir, '/tether/estimator/health',
                                                     'estimate quality')]
    assert 'nominal' in qualities and qualities[-1] == 'nominal', qualities
    modes = [s.get('mode') for s in _statuses(outcome.run_dir, '/diagnostics',
                                              'controller: control')]
    after_fault = modes[modes.index('tracking'):]
    assert any(m in ('degraded', 'safe_hold') for m in after_fault), modes
    last_hold = max(i for i, m in enumerate(after_fault) if m in ('degraded', 'safe_hold'))
    assert 'tracking' in after_fault[last_hold:], modes
    assert 'disengaged' not in after_fault, modes
    assert outcome.output.count('controller/engage(true): ok') == 1, _explain(outcome)


def test_controller_stop_1_5_s_keeps_the_link_taut_and_within_its_bounds(
        tmp_path, ros_domain_id):
    """SIGSTOP of the controller: the winch driver ramps to the failsafe tension, not idle.

    Before (winch stale target 0 N m): the drum went idle 0.9 s into the stall while PX4
    still flew the last setpoint, the cable was slack (truth f_L 0.00 N for 0.45 s) and the
    first command after the stall snapped it taut; such snaps peaked at 30-64 N, above
    link.force_max (30 N).
    """
    outcome = _fly(fi.Fault('stop1.5_controller', 'stop', 'controller', 1.5,
                            launch=fi.SEPARATE), tmp_path, ros_domain_id)
    assert outcome.passed, _explain(outcome)  # airborne, never disarmed, f_L <= 30 N
    commands = [t for t, _ in _series(outcome.run_dir, '/tether/winch/command',
                                      lambda m: m.effort[0])]
    # The stall: the longest gap between two winch commands (1.5 s less the recorder's own
    # delays on the loaded machine, at least 0.8 s).
    gap, start_s, _ = max((b - a, a, b) for a, b in zip(commands, commands[1:]))
    assert gap >= 0.8, gap
    # Until PX4's offboard-loss failsafe (COM_OF_LOSS_T after the bridge stops streaming) the
    # vehicle flies the last setpoint, and the winch alone keeps the link taut.
    failsafe_s = next((t for t, mode in _series(outcome.run_dir, '/tether/mavlink/mode',
                                                lambda m: m.data)
                       if t > start_s and mode != 'OFFBOARD'), start_s + gap)
    forces = [f for t, f in _series(outcome.run_dir, '/tether/sim/truth/tether_state',
                                    lambda m: m.effort[list(m.name).index('link_length')])
              if start_s <= t <= failsafe_s]
    # 0.2 N, a fifth of the 1 N failsafe tension: room for the drum's transients (the least
    # seen in 5 flights: 0.40 N). After PX4's hold the drum, paying out at ~1 m/s under
    # 1 N, can overrun the stopped vehicle for a moment (0 N seen, 3 N at the take-up).
    assert forces and min(forces) > 0.2, (min(forces, default=None), _explain(outcome))


@pytest.fixture(scope='module')
def bridge_stop(tmp_path_factory, ros_domain_id) -> fi.Outcome:
    """One flight with the bridge stopped for 1.5 s, judged by the two tests below."""
    return _fly(fi.Fault('stop1.5_mavlink_bridge', 'stop', 'mavlink_bridge', 1.5),
                tmp_path_factory.mktemp('bridge_stop'), ros_domain_id)


def _series(run_dir: Path, topic: str, value) -> list[tuple[float, object]]:
    """``(receive time [s], value(msg))`` of every message on ``topic`` in the bag."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(run_dir / 'bag') as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        return [(t_ns * 1e-9, value(typestore.deserialize_cdr(raw, c.msgtype)))
                for c, t_ns, raw in reader.messages(connections=connections)]


def test_bridge_stop_1_5_s_the_failsafe_hold_keeps_the_vehicle_up_with_the_winch_slack(
        bridge_stop):
    """While PX4's failsafe holds, the winch is at the failsafe force and the vehicle stays up.

    Before the failsafe hold of the supervisor and the emulator's position hold, the winch
    kept the reference's 5 N and pulled the vehicle 2.97 m below the anchor in this window.
    """
    outcome = bridge_stop
    modes = _series(outcome.run_dir, '/tether/mavlink/mode', lambda m: m.data)
    names = [m for _, m in modes]
    first = names.index('OFFBOARD')
    left = next(i for i in range(first, len(names)) if names[i] != 'OFFBOARD')
    start_s = modes[left][0]
    back = next((t for t, m in modes[left:] if m == 'OFFBOARD'), math.inf)
    heights = _series(outcome.run_dir, '/tether/sim/truth/tether_state',
                      lambda m: m.position[0] * math.cos(m.position[2])
                      * math.sin(m.position[1]))
    held = [h for t, h in heights if start_s <= t <= back]
    assert held and min(held) > 0.3, (min(held, default=None), _explain(outcome))
    assert outcome.disarms_in_air == 0, _explain(outcome)
    # The winch command after the 0.5 s blend: the failsafe force of config/cable.yaml,
    # link.force_min = 1 N (winch force -1 N); 1e-6 N of float slack.
    winch = _series(outcome.run_dir, '/tether/winch/command', lambda m: m.effort[0])
    slack = [w for t, w in winch if start_s + 0.5 <= t <= back]
    assert slack and min(slack) >= -1.0 - 1e-6, (min(slack, default=None), _explain(outcome))


def test_bridge_stop_1_5_s_the_mission_then_recovers_or_holds_under_control(bridge_stop):
    """After PX4's failsafe the whole flight stays airborne: OFFBOARD again, or a named abort.

    Before the re-entry gate's ``max_offset``, the mission re-entered OFFBOARD from a state
    the moving deck had carried far from the plan, and 3 of 4 such flights fell. With the
    replan the gate also accepts a far state the controller can replan from; a recovery
    must then show the controller tracking again (once, the resume found no feasible replan
    in OFFBOARD, held 16 s, and the flight was reported a success).
    """
    outcome = bridge_stop
    assert outcome.passed, _explain(outcome)
    modes = [m for _, m in _series(outcome.run_dir, '/tether/mavlink/mode', lambda m: m.data)]
    first = modes.index('OFFBOARD')
    assert any(m != 'OFFBOARD' for m in modes[first:]), modes  # PX4's failsafe acted
    assert outcome.disarms_in_air == 0 and outcome.min_height_m > 0.3, _explain(outcome)
    result = json.loads((outcome.run_dir / 'mission.json').read_text())
    control = [v.get('mode') for v in _statuses(outcome.run_dir, '/diagnostics', 'control')]
    held = control.index('failsafe_hold') if 'failsafe_hold' in control else None
    assert held is not None, control  # the controller saw the autopilot's failsafe
    if outcome.exit_code == 0:
        # Recovered: OFFBOARD re-entered (a fresh stream, a healthy estimate near the plan or
        # with a feasible replan) and the controller tracked again, to the end.
        assert modes[-1] == 'OFFBOARD' and result['offboard_reentries'] >= 1, (modes, result)
        assert 'tracking' in control[held:] and control[-1] in ('tracking', 'degraded'), \
            control
    else:
        # Or ended in a controlled hold, the reason named (OFFBOARD not regained: the gate's
        # reason; or regained and then failed: the vehicle left its reference, the
        # controller did not track).
        assert result['vehicle'] == 'airborne, armed, holding' and outcome.failure, result


def test_the_fault_set_names_processes_of_the_launch_it_flies():
    """The default launch composes the chain: its faults hit ``composed``; the chain's
    per-node faults fly the separate launch; every fault name is unique."""
    assert fi.composed_nodes('cable') == ('imu_ingest', 'estimator', 'controller')
    faults = {f.name: f for f in fi.all_faults('cable')}
    assert len(faults) == len(fi.all_faults('cable'))
    assert faults['kill9_composed'].node == 'composed' and faults['kill9_composed'].launch == ''
    assert faults['stop5_composed'].duration_s == 5.0
    for node in ('imu_ingest', 'estimator', 'controller'):
        assert faults[f'kill9_{node}'].launch == fi.SEPARATE
        assert faults[f'stop1.5_{node}'].launch == fi.SEPARATE
    for node in ('sim', 'mavlink_bridge', 'recorder'):
        assert faults[f'kill9_{node}'].launch == ''


def test_the_force_bound_of_the_verdict_comes_from_the_stacked_config():
    """``link.force_max`` lives in config/base.yaml; the per-link file alone has none."""
    assert fi.link_force_max_n('cable') == 30.0


def test_the_udp_link_proxy_relays_both_ways_and_cuts_the_link_on_request():
    """No ROS: an 'autopilot' and a 'bridge' socket on loopback talk through the relay."""
    import socket
    import time

    def receive(sock):
        sock.settimeout(2.0)
        return sock.recvfrom(2048)

    proxy = fi.UdpLinkProxy()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as autopilot, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as bridge:
        bridge.bind(('127.0.0.1', proxy.bridge_port))
        autopilot.bind(('127.0.0.1', 0))
        try:
            autopilot.sendto(b'heartbeat', ('127.0.0.1', proxy.autopilot_port))
            data, relay = receive(bridge)
            assert data == b'heartbeat'
            bridge.sendto(b'setpoint', relay)  # the bridge replies to where it came from
            data, source = receive(autopilot)
            assert data == b'setpoint' and source[1] == proxy.autopilot_port
            proxy.cut(1.0)
            autopilot.sendto(b'lost', ('127.0.0.1', proxy.autopilot_port))
            bridge.sendto(b'lost too', relay)
            bridge.settimeout(0.1)
            with pytest.raises(socket.timeout):
                bridge.recvfrom(2048)
            time.sleep(1.0)  # the cut is over (not a timed assertion: only its end is waited)
            autopilot.sendto(b'back', ('127.0.0.1', proxy.autopilot_port))
            assert receive(bridge)[0] == b'back'
        finally:
            proxy.close()
    # After close (the relay's thread joined): the thread counts a packet after sending it, so
    # a count read as soon as the packet arrived could still miss it (forwarded 2 of 3, seen).
    assert proxy.dropped == 2 and proxy.forwarded == 3
