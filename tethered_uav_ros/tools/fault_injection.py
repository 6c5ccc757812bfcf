"""Faults injected into short SITL flights, each with an asserted outcome, and a table.

usage: ``python benchmarks/fault_injection.py [--config cable] [--duration 25] [--out DIR]
[--only NAME ...] [--list]``

Each fault is one ``scripts/run_sim.sh CONFIG --duration S --run-dir DIR/NAME --ports free``
flight. Once the mission has armed and published its setpoint (``setpoint {`` in its
output) the fault is injected ``at_s`` later, by PID from the run's ``pids`` file (only
processes of that run are ever signalled).

A fault hits a process, and what a process is depends on the launch. By default the
launchers compose ``imu_ingest``, ``estimator`` and ``controller`` into one process,
``composed`` (the ``/**/launch`` block of ``config/base.yaml``); a signal to it hits all three
at once, so its faults are named ``kill9_composed``, ``stop1.5_composed`` and
``stop5_composed``, and the table's ``process`` column lists the nodes it ran. The per-node
faults of those three nodes (``kill9_estimator``, ``stop1.5_controller``, ...) fly the
separate launch (``run_sim.sh --compose separate``: each node its own process; the table's
``launch`` column says ``separate``). The other nodes have their own process in both.

- ``kill9_<process>``: SIGKILL. Expected: the flight fails (exit != 0) naming the process,
  and the vehicle is never disarmed above the deck.
- ``stop1.5_<process>``, ``stop5_<process>``: SIGSTOP, then SIGCONT after 1.5 s / 5 s.
  Expected: never disarmed in the air, still airborne, the link force within
  ``link.force_max``; the table says whether the flight recovered (exit 0) or failed naming
  the cause.
- ``link_loss2_mavlink``: the MAVLink link between the bridge and the autopilot is cut for
  2 s (both directions): the flight runs with ``--mavlink-proxy`` through a
  :class:`UdpLinkProxy` that drops every packet meanwhile. Expected: as for a stop.
- ``drop_tcp_winch``, ``drop_tcp_gimbal``: the device emulator drops its client's TCP
  connection (``SIGUSR1`` / ``SIGUSR2`` to the ``sim`` node). Expected: as for a stop, and the
  driver reconnects (the simulator's ``<device>_connections`` grows past 1 after the drop).
- ``cpu_hog``: two busy processes (one per core of the 2-core machine) for 10 s. Expected:
  as for a stop, and the flight should recover.
- ``sigint``, ``sigterm``: the signal to ``run_sim.sh``'s PID alone. Expected: exit 130 / 143,
  the mission's safe ending within 2 s of the signal (``stop_s``: until its ``ENDED`` or
  ``success`` line), the bag finalised and the report written.

The outcome is read from the exit status, ``DIR/NAME/mission.json`` (how the mission left
the vehicle), the report's ``summary.json`` (``failure``) and the bag itself: the simulator's
true link state gives the height above the anchor (``l cos(delta) sin(phi)``), and every
``mavlink/armed`` change to false is checked against it (a disarm above
``landed.max_height_m`` is a motor cut in the air).

The ``run_*`` functions are used by the CI subset (``test/test_fault_injection.py``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Callable, Sequence

REPO_ROOT = Path(__file__).resolve().parents[2]
RUN_SIM = REPO_ROOT / 'scripts' / 'run_sim.sh'
NODES = ('sim', 'winch_driver', 'gimbal_driver', 'imu_ingest', 'estimator', 'controller',
         'mavlink_bridge', 'recorder')
#: The launcher's name of the process that runs the composed nodes (scripts/launch_stack.sh).
COMPOSED = 'composed'
#: ``launch`` of a fault that needs every node in its own process (``run_sim.sh --compose``).
SEPARATE = 'separate'
#: A flight that hangs fails after this long [s] (start-up, flight, stop, analysis).
RUN_TIMEOUT_S = 300.0
#: Height above the anchor up to which a disarm may be a landing [m] (LandedConfig's).
LANDED_HEIGHT_M = 0.15
#: The signal that makes the ``sim`` node's emulator of a device drop its client (nodes/sim.py).
DROP_SIGNALS = {'winch': signal.SIGUSR1, 'gimbal': signal.SIGUSR2}


@dataclass(frozen=True)
class Fault:
    """One fault: its ``kind``, process, duration, (``drop_tcp``) device and launch.

    Kinds: kill9, stop, link_loss, drop_tcp, cpu_hog, sigint, sigterm. ``node`` is the name of
    the process in the run's ``pids`` file: a node's name, or ``composed``. ``launch``: ''
    for the config's launch (composed by default), ``separate`` for every node in its own
    process.
    """

    name: str
    kind: str
    node: str = ''
    duration_s: float = 0.0
    device: str = ''
    at_s: float = 4.0
    launch: str = ''
    #: 'fails_named' (exit != 0 naming the node), 'safe' (airborne, never disarmed in the
    #: air), 'interrupted' (exit 130 / 143, stop within 2 s), 'recovers' (safe and exit 0).
    expect: str = 'safe'


def composed_nodes(config: str) -> tuple[str, ...]:
    """The nodes the launchers compose for ``config``; empty for ``separate``.

    ``compose`` of the stacked ``/**/launch`` block, as ``scripts/launch_stack.sh`` reads it.
    """
    from tethered_uav_ros.core.params import load_params_document

    document = load_params_document(REPO_ROOT / 'config' / f'{config}.yaml')
    value = ((document.get('/**/launch') or {}).get('ros__parameters') or {}).get('compose', '')
    names = tuple(value) if isinstance(value, list) else tuple(str(value).split())
    names = tuple(n for n in names if n in NODES and n != 'recorder')
    return names if len(names) >= 2 else ()


def all_faults(config: str = 'cable') -> list[Fault]:
    """The whole set of the module docstring, for the launch of ``config``."""
    composed = composed_nodes(config)
    processes = [n for n in NODES if n not in composed]
    if composed:
        processes.insert(NODES.index(composed[0]), COMPOSED)

    def each(make) -> list[Fault]:
        # The processes of the config's launch, then the composed nodes one by one, apart.
        return ([make(p, '') for p in processes]
                + [make(n, SEPARATE) for n in NODES if n in composed])

    faults = each(lambda n, launch: Fault(f'kill9_{n}', 'kill9', n, expect='fails_named',
                                          launch=launch))
    for duration in (1.5, 5.0):
        faults += each(lambda n, launch, d=duration: Fault(f'stop{d:g}_{n}', 'stop', n, d,
                                                           launch=launch))
    faults += [Fault('link_loss2_mavlink', 'link_loss', duration_s=2.0)]
    faults += [Fault(f'drop_tcp_{d}', 'drop_tcp', 'sim', device=d) for d in DROP_SIGNALS]
    faults += [Fault('cpu_hog', 'cpu_hog', duration_s=10.0, expect='recovers'),
               Fault('sigint', 'sigint', expect='interrupted'),
               Fault('sigterm', 'sigterm', expect='interrupted')]
    return faults


@dataclass
class Outcome:
    """What one faulted flight did."""

    fault: Fault
    exit_code: int | None = None
    failure: str = ''
    vehicle: str = ''
    stop_s: float = math.nan
    min_height_m: float = math.nan
    max_link_force_n: float = math.nan
    min_link_force_n: float = math.nan
    disarms_in_air: int = 0
    #: drop_tcp: the connections the device emulator accepted and dropped (last diagnostics).
    connections: int = 0
    drops: int = 0
    problems: list[str] = field(default_factory=list)
    output: str = ''
    run_dir: Path = Path()
    #: The nodes the faulted process ran (from the run's ``pids`` file), e.g.
    #: ``('imu_ingest', 'estimator', 'controller')`` for ``composed``.
    process_nodes: tuple[str, ...] = ()

    @property
    def passed(self) -> bool:
        return not self.problems


class UdpLinkProxy:
    """A UDP relay between the autopilot emulator and the bridge that can cut the link.

    The emulator sends to :attr:`autopilot_port` (its ``px4.remote_port``); the relay forwards
    from its own socket to the bridge on :attr:`bridge_port` (``udpin``), and the bridge's
    replies back to the emulator's address. :meth:`cut` drops every packet both ways for a
    while (counted in :attr:`dropped`). Loopback only; a thread until :meth:`close`.
    """

    def __init__(self) -> None:
        self._autopilot_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._autopilot_side.bind(('127.0.0.1', 0))
        self._bridge_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._bridge_side.bind(('127.0.0.1', 0))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(('127.0.0.1', 0))
            self.bridge_port = int(probe.getsockname()[1])
        self.autopilot_port = int(self._autopilot_side.getsockname()[1])
        self._autopilot_address: tuple[str, int] | None = None
        self._cut_until_s = -math.inf
        self.forwarded = self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='udp_link_proxy', daemon=True)
        self._thread.start()

    def cut(self, duration_s: float) -> None:
        """Drop every packet, both ways, for ``duration_s`` from now."""
        self._cut_until_s = time.monotonic() + duration_s

    def _run(self) -> None:
        sockets = [self._autopilot_side, self._bridge_side]
        while not self._stop.is_set():
            readable, _, _ = select.select(sockets, [], [], 0.1)
            for sock in readable:
                try:
                    data, address = sock.recvfrom(65535)
                except OSError:
                    continue
                if time.monotonic() < self._cut_until_s:
                    self.dropped += 1
                    continue
                try:
                    if sock is self._autopilot_side:
                        self._autopilot_address = address
                        self._bridge_side.sendto(data, ('127.0.0.1', self.bridge_port))
                    elif self._autopilot_address is not None:
                        self._autopilot_side.sendto(data, self._autopilot_address)
                    self.forwarded += 1
                except OSError:
                    # The peer is not bound yet (start-up) or gone: a lost datagram, as on UDP.
                    self.dropped += 1

    def close(self) -> None:
        """Stop the relay and release its sockets."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._autopilot_side.close()
        self._bridge_side.close()


def _pids(run_dir: Path) -> dict[str, tuple[int, tuple[str, ...]]]:
    from tethered_uav_ros.tools.flight_safety import read_pid_file

    return read_pid_file(run_dir / 'pids')


def _alive(pid: int) -> bool:
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return False
    return stat[stat.rfind(')') + 2:][:1] not in ('Z', 'X')


def _signal(pid: int, signum: int) -> bool:
    """Send ``signum`` to ``pid``; False when the process has already gone.

    Between a check that a process lives and the signal it may exit (the launcher stops every
    node within 1 s of a failure): a ``ProcessLookupError`` there ended the whole table
    (kill9_mavlink_bridge, in the cleanup after its flight).
    """
    try:
        os.kill(pid, signum)
    except ProcessLookupError:
        return False
    return True


def _hog(duration_s: float) -> list[subprocess.Popen]:
    code = ('import time\n'
            f'end = time.monotonic() + {duration_s}\nwhile time.monotonic() < end: pass')
    return [subprocess.Popen([sys.executable, '-c', code]) for _ in range(os.cpu_count() or 2)]


def link_force_max_n(config: str) -> float:
    """``link.force_max`` [N] of ``config/<config>.yaml`` read over ``config/base.yaml``.

    The stack, not the file alone: the shared bound lives in the base file, and reading only
    the per-link file gave no bound at all (the force check of every fault passed unseen).
    """
    from tethered_uav_ros.core.params import load_system_params

    return float(load_system_params(REPO_ROOT / 'config' / f'{config}.yaml').link.force_max_n)


def _bag_checks(run_dir: Path, outcome: Outcome, force_max_n: float) -> None:
    """Height, link force and disarms from the bag (a broken bag is a note, not a crash)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    bag = run_dir / 'bag'
    truth_topic, armed_topic = '/tether/sim/truth/tether_state', '/tether/mavlink/armed'
    device = outcome.fault.device
    topics = (truth_topic, armed_topic) + (('/diagnostics',) if device else ())
    typestore = get_typestore(Stores.ROS2_JAZZY)
    heights: list[tuple[int, float]] = []
    forces: list[float] = []
    armed: list[tuple[int, bool]] = []
    try:
        with Reader(bag) as reader:
            connections = [c for c in reader.connections if c.topic in topics]
            for connection, t_ns, raw in reader.messages(connections=connections):
                msg = typestore.deserialize_cdr(raw, connection.msgtype)
                if connection.topic == armed_topic:
                    armed.append((t_ns, bool(msg.data)))
                    continue
                if connection.topic == '/diagnostics':
                    _device_counts(msg, device, outcome)
                    continue
                names = list(msg.name)
                length, elevation, azimuth = (msg.position[names.index(n)] for n in (
                    'link_length', 'elevation', 'azimuth'))
                heights.append((t_ns, length * math.cos(azimuth) * math.sin(elevation)))
                forces.append(msg.effort[names.index('link_length')])
    except Exception as exc:  # noqa: BLE001 - a bag cut by a fault is reported, not fatal
        if outcome.fault.kind != 'kill9':
            outcome.problems.append(f'bag unreadable: {exc!r}')
        return
    arm_times = [t for t, value in armed if value]
    if not heights or not arm_times:
        return
    armed_from = arm_times[0]
    flight = [(t, h) for t, h in heights if t >= armed_from]
    flight_forces = [f for (t, _), f in zip(heights, forces) if t >= armed_from]
    if flight:
        outcome.min_height_m = min(h for _, h in flight)
        outcome.max_link_force_n = max(flight_forces)
        outcome.min_link_force_n = min(flight_forces)
    for t_ns, value in armed:
        if value or t_ns < armed_from:
            continue
        near = min(heights, key=lambda th: abs(th[0] - t_ns))
        if near[1] > LANDED_HEIGHT_M:
            outcome.disarms_in_air += 1
    if outcome.max_link_force_n > force_max_n:
        outcome.problems.append(f'link force {outcome.max_link_force_n:.1f} N > '
                                f'link.force_max {force_max_n} N')


def _device_counts(msg, device: str, outcome: Outcome) -> None:
    """The emulator's accepted and dropped connections from the sim's ``devices`` status."""
    for status in msg.status:
        if status.name.endswith('sim: devices'):
            values = {kv.key: kv.value for kv in status.values}
            outcome.connections = int(values.get(f'{device}_connections', outcome.connections))
            outcome.drops = int(values.get(f'{device}_drops', outcome.drops))


def run_fault(fault: Fault, config: str, duration_s: float, out_dir: Path,
              env: dict[str, str] | None = None,
              log: Callable[[str], None] = print) -> Outcome:
    """Fly once with ``fault`` and judge the outcome (module docstring)."""
    run_dir = out_dir / fault.name
    run_dir.mkdir(parents=True, exist_ok=True)
    out_path = run_dir / 'run_sim.out'
    outcome = Outcome(fault, run_dir=run_dir)
    env = dict(os.environ if env is None else env)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('TETHERED_UAV_PROGRESS', 'off')
    force_max_n = link_force_max_n(config)
    hogs: list[subprocess.Popen] = []
    proxy = UdpLinkProxy() if fault.kind == 'link_loss' else None
    proxy_args = ([] if proxy is None else
                  ['--mavlink-proxy', f'{proxy.autopilot_port}:{proxy.bridge_port}'])
    with open(out_path, 'w') as sink:
        proc = subprocess.Popen(
            ['bash', str(RUN_SIM), config, '--duration', str(duration_s), '--run-dir',
             str(run_dir), '--ports', 'free', '--replay-fps', '1', *proxy_args,
             *(['--compose', fault.launch] if fault.launch else [])], cwd=REPO_ROOT,
            env=env, stdout=sink, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    stopped: list[int] = []
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while proc.poll() is None and time.monotonic() < deadline \
                and 'setpoint {' not in out_path.read_text(errors='replace'):
            time.sleep(0.1)
        if proc.poll() is not None or 'setpoint {' not in out_path.read_text(errors='replace'):
            outcome.problems.append('the flight never armed')
        else:
            time.sleep(fault.at_s)
            pid, outcome.process_nodes = _pids(run_dir).get(fault.node, (None, ())) \
                if fault.node else (None, ())
            inside = ('' if outcome.process_nodes in ((), (fault.node,))
                      else f' [{" ".join(outcome.process_nodes)}]')
            log(f'fault {fault.name}: injecting'
                + (f' into {fault.node}{inside} (pid {pid})' if fault.node else '')
                + (f' ({fault.device})' if fault.device else ''))
            sent_s = time.monotonic()
            if fault.kind in ('kill9', 'stop') and pid and not _alive(pid):
                outcome.problems.append(f'{fault.node} (pid {pid}) had exited before the fault')
            elif fault.kind == 'kill9' and pid:
                _signal(pid, signal.SIGKILL)
            elif fault.kind == 'stop' and pid:
                if _signal(pid, signal.SIGSTOP):
                    stopped.append(pid)
                time.sleep(fault.duration_s)
                _signal(pid, signal.SIGCONT)
                stopped.clear()
            elif fault.kind == 'link_loss' and proxy is not None:
                proxy.cut(fault.duration_s)
                time.sleep(fault.duration_s)
            elif fault.kind == 'drop_tcp' and pid:
                _signal(pid, DROP_SIGNALS[fault.device])
            elif fault.kind == 'cpu_hog':
                hogs = _hog(fault.duration_s)
            elif fault.kind in ('sigint', 'sigterm'):
                proc.send_signal(signal.SIGINT if fault.kind == 'sigint' else signal.SIGTERM)
                # Until the mission's last line: the hold or the disarm of a landed vehicle.
                while proc.poll() is None and time.monotonic() < sent_s + 30.0:
                    ending = out_path.read_text(errors='replace').split(
                        'interrupted: the safe ending runs', 1)
                    if len(ending) == 2 and ('ENDED AIRBORNE' in ending[1]
                                             or 'mavlink/arm(false)' in ending[1]):
                        break
                    time.sleep(0.05)
                outcome.stop_s = time.monotonic() - sent_s
            elif fault.node:
                from tethered_uav_ros.tools.flight_safety import process_of

                host = process_of(fault.node, _pids(run_dir))
                outcome.problems.append(
                    f'no process {fault.node} in {run_dir / "pids"}' + (
                        f' ({fault.node} runs in {host}: fault {host}, or fly the separate '
                        'launch)' if host else ''))
        outcome.exit_code = proc.wait(timeout=max(deadline - time.monotonic(), 1.0))
    except subprocess.TimeoutExpired:
        outcome.problems.append(f'run_sim.sh did not end within {RUN_TIMEOUT_S} s')
    finally:
        for pid in stopped:
            _signal(pid, signal.SIGCONT)
        for hog in hogs:
            hog.kill()
            hog.wait()
        if proxy is not None:
            proxy.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid, _ in _pids(run_dir).values():
            if _alive(pid):
                _signal(pid, signal.SIGKILL)
    outcome.output = out_path.read_text(errors='replace')
    _judge(outcome, force_max_n)
    return outcome


def _judge(outcome: Outcome, force_max_n: float) -> None:
    fault, run_dir = outcome.fault, outcome.run_dir
    try:
        outcome.vehicle = json.loads((run_dir / 'mission.json').read_text())['vehicle']
    except (OSError, ValueError, KeyError):
        outcome.vehicle = 'unknown'
    try:
        outcome.failure = json.loads((run_dir / 'report' / 'summary.json').read_text()).get(
            'failure', '')
    except (OSError, ValueError):
        outcome.failure = next((line.split(': ', 2)[-1] for line in reversed(
            outcome.output.splitlines()) if 'FLIGHT FAILED' in line), '')
    if (run_dir / 'bag' / 'metadata.yaml').is_file():
        _bag_checks(run_dir, outcome, force_max_n)
    elif fault.node != 'recorder':
        outcome.problems.append('no finalised bag')
    if outcome.disarms_in_air:
        outcome.problems.append(f'{outcome.disarms_in_air} disarm(s) above '
                                f'{LANDED_HEIGHT_M} m')
    if fault.device and not (outcome.drops >= 1 and outcome.connections >= 2):
        outcome.problems.append(f'the {fault.device} driver did not reconnect (emulator: '
                                f'{outcome.drops} drop(s), {outcome.connections} '
                                'connection(s))')
    if fault.kind != 'kill9' or fault.node not in ('sim', 'recorder'):
        if outcome.min_height_m < 0.3:
            outcome.problems.append(f'fell: height {outcome.min_height_m:.2f} m')
    code = outcome.exit_code
    if fault.expect == 'fails_named':
        if not code:
            outcome.problems.append(f'exit {code}: a failed flight must not exit 0')
        if fault.node not in outcome.failure and fault.node not in outcome.output.split(
                'FLIGHT FAILED')[-1]:
            outcome.problems.append(f'the failure does not name {fault.node}')
    elif fault.expect == 'interrupted':
        if code not in (130, 143):
            outcome.problems.append(f'exit {code}, expected 130 / 143')
        if not outcome.stop_s <= 2.0:
            outcome.problems.append(f'the mission took {outcome.stop_s:.2f} s to end (> 2 s)')
        if not (run_dir / 'report' / 'summary.md').is_file():
            outcome.problems.append('no report')
    elif fault.expect == 'recovers' and code != 0:
        outcome.problems.append(f'exit {code}: did not recover ({outcome.failure})')
    elif fault.expect == 'safe' and code != 0 and not outcome.failure:
        outcome.problems.append(f'exit {code} without a named failure')


def process_label(outcome: Outcome) -> str:
    """The faulted process and the nodes it ran: ``composed (imu_ingest+estimator+controller)``."""
    name, nodes = outcome.fault.node, outcome.process_nodes
    if not name:
        return ''
    return name if nodes in ((), (name,)) else f'{name} ({"+".join(nodes)})'


def table(outcomes: Sequence[Outcome]) -> str:
    """The results as a Markdown table; launch ``default`` is the config's (composed)."""
    lines = ['| fault | launch | process | exit | vehicle | stop [s] | min height [m] | '
             'f_L min..max [N] | disarms in air | failure | verdict |',
             '|---|---|---|---|---|---|---|---|---|---|---|']
    for o in outcomes:
        verdict = 'PASS' if o.passed else 'FAIL: ' + '; '.join(o.problems)
        stop = '' if math.isnan(o.stop_s) else f'{o.stop_s:.2f}'
        launch = o.fault.launch or 'default'
        lines.append(f'| {o.fault.name} | {launch} | {process_label(o)} | {o.exit_code} | '
                     f'{o.vehicle} | {stop} | '
                     f'{o.min_height_m:.2f} | {o.min_link_force_n:.1f}..{o.max_link_force_n:.1f}'
                     f' | {o.disarms_in_air} | {o.failure[:80]} | {verdict} |')
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the chosen faults one after the other; print the table; 1 if any failed."""
    parser = argparse.ArgumentParser(prog='fault_injection', description=__doc__.split('\n\n')[0])
    parser.add_argument('--config', default='cable')
    parser.add_argument('--duration', type=float, default=25.0,
                        help='seconds of flight after arming (default 25)')
    parser.add_argument('--out', type=Path, default=None,
                        help='run folders go here (default runs/faults-<date>-<time>)')
    parser.add_argument('--only', nargs='*', default=None, help='fault names to run')
    parser.add_argument('--list', action='store_true', help='list the faults and exit')
    args = parser.parse_args(argv)
    faults = all_faults(args.config)
    if args.list:
        print('\n'.join(f'{f.name}: {f.kind} {f.node} {f.duration_s or ""} -> {f.expect}'
                        f' (launch: {f.launch or "default"})' for f in faults))
        return 0
    if args.only:
        unknown = sorted(set(args.only) - {f.name for f in faults})
        if unknown:
            print(f'fault_injection: unknown faults {unknown} (see --list)', file=sys.stderr)
            return 2
        faults = [f for f in faults if f.name in args.only]
    out = args.out or REPO_ROOT / 'runs' / time.strftime('faults-%Y%m%d-%H%M%S')
    env = dict(os.environ)
    env.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randrange(60, 100)))
    from tethered_uav_ros.tools.progress import Progress

    outcomes = []
    with Progress(len(faults), 'fault injection', unit='flights') as progress:
        for fault in faults:
            outcome = run_fault(fault, args.config, args.duration, out, env, progress.print)
            outcomes.append(outcome)
            verdict = 'PASS' if outcome.passed else 'FAIL ' + '; '.join(outcome.problems)
            progress.print(f'{fault.name}: exit {outcome.exit_code}, {verdict}')
            progress.advance()
    text = table(outcomes)
    print(text)
    (out / 'faults.md').write_text(text + '\n')
    print(f'fault injection: {sum(o.passed for o in outcomes)}/{len(outcomes)} passed; '
          f'runs in {out}')
    return 0 if all(o.passed for o in outcomes) else 1
