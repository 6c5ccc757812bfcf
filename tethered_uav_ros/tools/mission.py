"""Fly one mission against a running stack: engage, offboard, arm, setpoint, trajectory, stop.

usage: ``python -m tethered_uav_ros.tools.mission [--config NAME|FILE] [--duration S]
[--ns NAME] [--stack-timeout S]``

An rclpy client of the stack started by ``scripts/launch_stack.sh`` (same namespace, default
``tether``; same ``ROS_DOMAIN_ID``, default 42, and LOCALHOST discovery unless set). It streams
no command itself; the controller does. The sequence:

1. wait until ``tether/state``, ``mavlink/imu/raw`` and ``mavlink/armed`` have published and
   the services ``controller/engage``, ``mavlink/set_offboard``, ``mavlink/arm`` exist
   (``stack_timeout_s``);
2. ``controller/engage(true)``: the controller initialises from the current estimate and
   streams ``cmd/body_rate_thrust``; wait ``engage_settle_s`` (> 1 s: PX4 only accepts
   OFFBOARD after the setpoint stream has run for a while, PX4_OFFBOARD.md) and check that
   commands arrive;
3. ``mavlink/set_offboard``, then ``mavlink/arm`` (each at most ``attempts`` times);
4. publish ``reference/setpoint`` (the controller plans a smooth transition) and hold it for
   ``setpoint_hold_s``;
5. publish ``reference/trajectory`` until ``duration_s`` after arming: waypoints every
   ``waypoint_dt_s`` of a smooth tension profile (raised cosine of period ``period_s`` and
   amplitude ``tension_amplitude_n`` on ``link_force``) and a figure-eight of the elevation
   (twice the frequency) and azimuth around the setpoint. Elevation and azimuth are angles
   in the platform frame ``F_C``, so the motion is relative to the moving platform;
6. ``controller/engage(false)``, ``mavlink/arm(false)``; also on any failure after step 2.

Progress (time, |tracking error| per output from ``controller/error``, armed, mode) is printed
every ``progress_period_s``. Parameters: the defaults of :class:`MissionParams`, overridden
by a ``mission`` block of the config file (``mission:``, ``/**/mission:`` or
``/<ns>/mission:``, with ``ros__parameters:``; ``setpoint`` is a map name -> value), then by
the command line.

Exit status: 0 success; 2 invalid parameters; 3 timeout waiting for the stack or a service;
4 a service refused (after the retries); 5 aborted in flight (disarmed or left OFFBOARD);
130 interrupted (Ctrl-C; the stop sequence still runs).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

EXIT_OK = 0
EXIT_INVALID = 2
EXIT_TIMEOUT = 3
EXIT_REFUSED = 4
EXIT_ABORTED = 5
EXIT_INTERRUPTED = 130

#: Same default domain as scripts/lib_launch.sh, so a stack started there is found.
DEFAULT_DOMAIN_ID = '42'
CONFIG_DIR = Path(__file__).resolve().parents[2] / 'config'
TENSION_NAME = 'link_force'


@dataclass(frozen=True)
class MissionParams:
    """Mission parameters (SI units, radians; angles in the platform frame ``F_C``)."""

    duration_s: float = 40.0
    stack_timeout_s: float = 30.0
    service_timeout_s: float = 5.0
    engage_settle_s: float = 1.5
    attempts: int = 3
    retry_delay_s: float = 1.0
    setpoint_hold_s: float = 10.0
    progress_period_s: float = 2.0
    #: Desired flat outputs by name (ARCHITECTURE_BRIEF ``reference/setpoint``).
    setpoint: Mapping[str, float] = field(default_factory=lambda: {
        'link_length': 2.0, 'elevation': 0.8, 'azimuth': 0.0, 'link_force': 5.0, 'yaw': 0.0})
    tension_amplitude_n: float = 2.0
    elevation_amplitude_rad: float = 0.1
    azimuth_amplitude_rad: float = 0.3
    period_s: float = 10.0
    waypoint_dt_s: float = 0.5

    def __post_init__(self) -> None:
        positive = ('duration_s', 'stack_timeout_s', 'service_timeout_s', 'retry_delay_s',
                    'progress_period_s', 'period_s', 'waypoint_dt_s')
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f'{name}={value!r}: must be a finite number > 0')
        for name in ('setpoint_hold_s', 'tension_amplitude_n', 'elevation_amplitude_rad',
                     'azimuth_amplitude_rad'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f'{name}={value!r}: must be a finite number >= 0')
        if not self.engage_settle_s > 1.0:
            raise ValueError(f'engage_settle_s={self.engage_settle_s!r}: must be > 1 s (PX4 '
                             'needs a running setpoint stream before OFFBOARD)')
        if not (isinstance(self.attempts, int) and 1 <= self.attempts <= 20):
            raise ValueError(f'attempts={self.attempts!r}: must be an integer in 1..20')
        if self.setpoint_hold_s >= self.duration_s:
            raise ValueError(f'setpoint_hold_s={self.setpoint_hold_s!r}: must be < '
                             f'duration_s={self.duration_s!r} (the trajectory needs time)')
        if self.waypoint_dt_s > self.period_s / 4:
            raise ValueError(f'waypoint_dt_s={self.waypoint_dt_s!r}: must be <= period_s / 4 '
                             f'= {self.period_s / 4!r} to resolve the figure-eight')
        if not self.setpoint or not all(isinstance(k, str) for k in self.setpoint):
            raise ValueError(f'setpoint={self.setpoint!r}: must map output names to values')
        for name, value in self.setpoint.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f'setpoint={dict(self.setpoint)!r}: {name} must be finite')
        for name in ('link_length', 'elevation', 'azimuth'):
            if name not in self.setpoint:
                raise ValueError(f'setpoint={dict(self.setpoint)!r}: must include {name}')
        if self.tension_amplitude_n > 0 and TENSION_NAME not in self.setpoint:
            raise ValueError(f'tension_amplitude_n={self.tension_amplitude_n!r}: needs '
                             f'{TENSION_NAME} in setpoint (else set it to 0)')

    @property
    def trajectory_duration_s(self) -> float:
        """Time left for the trajectory after the setpoint hold [s]."""
        return self.duration_s - self.setpoint_hold_s


def _mission_block(document: Mapping[str, Any], namespace: str) -> dict[str, Any]:
    for key in ('mission', '/**/mission', f'/{namespace}/mission'):
        block = document.get(key)
        if isinstance(block, Mapping):
            return dict(block.get('ros__parameters', {}) or {})
    return {}


def resolve_config(config: str) -> Path:
    """A params file path, or ``config/<name>.yaml`` of the package."""
    path = Path(config)
    if path.is_file():
        return path
    candidate = CONFIG_DIR / f'{config}.yaml'
    if candidate.is_file():
        return candidate
    raise ValueError(f'config={config!r}: neither a file nor {candidate}')


def load_params(config_path: Path | None, namespace: str = 'tether',
                overrides: Mapping[str, Any] | None = None) -> MissionParams:
    """Defaults, then the config's ``mission`` block, then ``overrides``; validated.

    Also checks the tension profile against ``link.force_min`` / ``link.force_max`` of the
    config's ``/**`` block when both are given.
    """
    import yaml

    document: Mapping[str, Any] = {}
    if config_path is not None:
        with open(config_path) as stream:
            document = yaml.safe_load(stream) or {}
    values = _mission_block(document, namespace)
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    known = {f.name for f in fields(MissionParams)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f'mission parameters {unknown}: unknown (known: {sorted(known)})')
    if 'attempts' in values and isinstance(values['attempts'], float) \
            and values['attempts'].is_integer():
        values['attempts'] = int(values['attempts'])
    params = MissionParams(**values)
    link = document.get('/**', {}).get('ros__parameters', {}).get('link', {}) \
        if isinstance(document.get('/**'), Mapping) else {}
    if TENSION_NAME in params.setpoint and 'force_min' in link and 'force_max' in link:
        low = params.setpoint[TENSION_NAME]
        high = low + params.tension_amplitude_n
        if low < link['force_min'] or high > link['force_max']:
            raise ValueError(f'setpoint.{TENSION_NAME}={low!r} with tension_amplitude_n='
                             f'{params.tension_amplitude_n!r}: the profile [{low}, {high}] N '
                             f"must lie in link.force_min..force_max = [{link['force_min']}, "
                             f"{link['force_max']}] N")
    return params


def trajectory_waypoints(params: MissionParams) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The trajectory as ``(names, times_s, positions[k, name])``, from and back to the setpoint.

    ``f_L(t) = f0 + A_f w(t) (1 - cos(2 pi t / T)) / 2``, ``elevation = e0 + A_e w(t)
    sin(4 pi t / T)`` and ``azimuth = a0 + A_a w(t) sin(2 pi t / T)`` over the trajectory's
    duration ``D``, with the envelope ``w(t) = sin(pi t / D)^4``: every output leaves and
    returns to the setpoint with zero velocity, acceleration and jerk, whatever ``D`` is. The
    DFL's position channels are of relative degree 4 (Sect. 4.5): a trajectory that stopped
    mid-motion (a velocity step when the controller holds the last waypoint) would ask for an
    unbounded snap; measured in the SITL flight, where the last second of a figure-eight cut
    at full speed diverged. Other outputs stay constant.
    """
    names = list(params.setpoint)
    duration_s = params.trajectory_duration_s
    n = int(math.floor(duration_s / params.waypoint_dt_s + 1e-9)) + 1
    t = params.waypoint_dt_s * np.arange(n)
    period = params.period_s
    envelope = np.sin(np.pi * np.clip(t / duration_s, 0.0, 1.0)) ** 4
    positions = np.tile([float(params.setpoint[name]) for name in names], (n, 1))
    motion = {
        TENSION_NAME: (params.tension_amplitude_n * envelope * 0.5
                       * (1.0 - np.cos(2 * np.pi * t / period))),
        'elevation': params.elevation_amplitude_rad * envelope * np.sin(4 * np.pi * t / period),
        'azimuth': params.azimuth_amplitude_rad * envelope * np.sin(2 * np.pi * t / period),
    }
    for name, offset in motion.items():
        if name in names:
            positions[:, names.index(name)] += offset
    return names, t, positions


class MissionError(Exception):
    """A failed mission step: ``exit_code`` and a reason for the user."""

    def __init__(self, exit_code: int, reason: str) -> None:
        super().__init__(reason)
        self.exit_code = exit_code


class MissionClient:
    """The rclpy side: subscriptions, publishers, service clients and a spin-with-deadline."""

    def __init__(self, namespace: str, log: Callable[[str], None] = print) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from geometry_msgs.msg import TwistStamped
        from sensor_msgs.msg import Imu, JointState
        from std_msgs.msg import Bool, String
        from std_srvs.srv import SetBool, Trigger
        from trajectory_msgs.msg import JointTrajectory

        from tethered_uav_ros.ros.qos import LATCHED, SENSOR

        self._rclpy = rclpy
        self.log = log
        self.node = Node('mission', namespace=namespace)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.counts = {'tether/state': 0, 'mavlink/imu/raw': 0, 'mavlink/armed': 0,
                       'cmd/body_rate_thrust': 0}
        self.armed: bool | None = None
        self.mode: str | None = None
        self.error: dict[str, float] = {}
        self.error_sq_sum: dict[str, float] = {}
        self.error_count = 0

        def count(topic: str) -> Callable[[Any], None]:
            def on_message(_msg: Any) -> None:
                self.counts[topic] += 1
            return on_message

        # Best effort receives from reliable and best-effort publishers alike; the latched
        # topics need transient local to get the value published before we joined.
        # The counted streams (50-100 Hz) only show that the stack is up and commanding;
        # :meth:`stop_counting` drops them then, since every message costs this client an
        # executor callback on the CPU the flight stack shares.
        self._counted = {
            topic: self.node.create_subscription(msg_type, topic, count(topic), SENSOR)
            for topic, msg_type in (('tether/state', JointState), ('mavlink/imu/raw', Imu),
                                    ('cmd/body_rate_thrust', TwistStamped))}
        self.node.create_subscription(Bool, 'mavlink/armed', self._on_armed, LATCHED)
        self.node.create_subscription(String, 'mavlink/mode', self._on_mode, LATCHED)
        self.node.create_subscription(JointState, 'controller/error', self._on_error, SENSOR)
        # Latched: reaches volatile and transient-local subscribers, and a controller that
        # (re)subscribes late still gets the current reference.
        self.setpoint_pub = self.node.create_publisher(JointState, 'reference/setpoint',
                                                       LATCHED)
        self.trajectory_pub = self.node.create_publisher(JointTrajectory,
                                                         'reference/trajectory', LATCHED)
        self.engage_client = self.node.create_client(SetBool, 'controller/engage')
        self.offboard_client = self.node.create_client(Trigger, 'mavlink/set_offboard')
        self.arm_client = self.node.create_client(SetBool, 'mavlink/arm')
        self.SetBool, self.Trigger = SetBool, Trigger

    def _on_armed(self, msg: Any) -> None:
        self.counts['mavlink/armed'] += 1
        self.armed = bool(msg.data)

    def _on_mode(self, msg: Any) -> None:
        self.mode = str(msg.data)

    def _on_error(self, msg: Any) -> None:
        self.error = {name: float(v) for name, v in zip(msg.name, msg.position)}
        for name, value in self.error.items():
            self.error_sq_sum[name] = self.error_sq_sum.get(name, 0.0) + value * value
        self.error_count += 1

    def spin_for(self, duration_s: float, until: Callable[[], bool] | None = None,
                 every: Callable[[], None] | None = None) -> bool:
        """Spin for ``duration_s`` or until ``until()``; returns whether ``until`` held."""
        deadline = time.monotonic() + duration_s
        while True:
            if until is not None and until():
                return True
            if every is not None:
                every()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self.executor.spin_once(timeout_sec=min(0.05, remaining))

    def stop_counting(self, *topics: str) -> None:
        """Unsubscribe from counted ``topics`` (their counts stay as they are)."""
        for topic in topics:
            subscription = self._counted.pop(topic, None)
            if subscription is not None:
                self.node.destroy_subscription(subscription)

    def call(self, client: Any, request: Any, timeout_s: float) -> Any:
        """Call a service and return its response (None on timeout)."""
        if not client.service_is_ready() and not self.spin_for(timeout_s,
                                                               client.service_is_ready):
            return None
        future = client.call_async(request)
        self.spin_for(timeout_s, future.done)
        return future.result() if future.done() else None

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


class Mission:
    """The mission sequence of the module docstring on a :class:`MissionClient`."""

    def __init__(self, params: MissionParams, client: MissionClient) -> None:
        self.params = params
        self.client = client
        self.engaged = False
        self.arm_requested = False
        self._start_s = time.monotonic()
        self._next_progress_s = 0.0
        self._offboard_seen = False

    def log(self, text: str) -> None:
        self.client.log(f'mission [{time.monotonic() - self._start_s:6.1f} s] {text}')

    def _call_with_retries(self, what: str, client: Any, request: Any) -> None:
        p = self.params
        reason = 'no answer'
        for attempt in range(1, p.attempts + 1):
            response = self.client.call(client, request, p.service_timeout_s)
            if response is None:
                reason = f'no answer within {p.service_timeout_s} s'
            elif response.success:
                self.log(f'{what}: ok ({response.message})')
                return
            else:
                reason = f'refused: {response.message!r}'
            self.log(f'{what}: attempt {attempt}/{p.attempts} failed ({reason})')
            if attempt < p.attempts:
                self.client.spin_for(p.retry_delay_s)
        code = EXIT_TIMEOUT if reason.startswith('no answer') else EXIT_REFUSED
        raise MissionError(code, f'{what} failed after {p.attempts} attempts: {reason}')

    def wait_for_stack(self) -> None:
        c = self.client
        needed = ('tether/state', 'mavlink/imu/raw', 'mavlink/armed')
        services = {'controller/engage': c.engage_client,
                    'mavlink/set_offboard': c.offboard_client, 'mavlink/arm': c.arm_client}

        def ready() -> bool:
            return (all(c.counts[t] > 0 for t in needed)
                    and all(s.service_is_ready() for s in services.values()))
        self.log(f'waiting for the stack ({", ".join(needed)} and services) in '
                 f'{c.node.get_namespace()}')
        if not c.spin_for(self.params.stack_timeout_s, ready):
            silent = [t for t in needed if c.counts[t] == 0]
            missing = [n for n, s in services.items() if not s.service_is_ready()]
            raise MissionError(EXIT_TIMEOUT, f'stack not ready after {self.params.stack_timeout_s}'
                               f' s: no messages on {silent}, no services {missing}')
        c.stop_counting('tether/state', 'mavlink/imu/raw')
        self.log('stack is up')

    def _joint_state(self, names: Sequence[str], values: Sequence[float]) -> Any:
        from sensor_msgs.msg import JointState

        msg = JointState()
        msg.header.stamp = self.client.node.get_clock().now().to_msg()
        msg.name = list(names)
        msg.position = [float(v) for v in values]
        return msg

    def _trajectory(self) -> Any:
        from builtin_interfaces.msg import Duration
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        names, times, positions = trajectory_waypoints(self.params)
        msg = JointTrajectory()
        msg.header.stamp = self.client.node.get_clock().now().to_msg()
        msg.joint_names = names
        for t, row in zip(times, positions):
            point = JointTrajectoryPoint()
            point.positions = [float(v) for v in row]
            sec = int(math.floor(t))
            point.time_from_start = Duration(sec=sec, nanosec=int(round((t - sec) * 1e9)))
            msg.points.append(point)
        return msg

    def _check_in_flight(self) -> None:
        c = self.client
        if c.armed is False:
            raise MissionError(EXIT_ABORTED, 'the vehicle disarmed during the mission')
        if c.mode == 'OFFBOARD':
            self._offboard_seen = True
        elif self._offboard_seen and c.mode is not None:
            raise MissionError(EXIT_ABORTED, f'the autopilot left OFFBOARD (mode {c.mode})')

    def _progress(self) -> None:
        now = time.monotonic()
        if now < self._next_progress_s:
            return
        self._next_progress_s = now + self.params.progress_period_s
        c = self.client
        errors = ' '.join(f'{n}={abs(v):.3g}' for n, v in c.error.items()) or 'none yet'
        self.log(f'|error| {errors}; armed={c.armed} mode={c.mode}')

    def _fly(self, duration_s: float) -> None:
        def check() -> None:
            self._check_in_flight()
            self._progress()
        self.client.spin_for(duration_s, every=check)

    def run(self) -> None:
        """Run the sequence; raises :class:`MissionError` (the stop sequence runs anyway)."""
        p, c = self.params, self.client
        self.wait_for_stack()
        try:
            self.engaged = True
            self._call_with_retries('controller/engage(true)', c.engage_client,
                                    c.SetBool.Request(data=True))
            before = c.counts['cmd/body_rate_thrust']
            c.spin_for(p.engage_settle_s)
            if c.counts['cmd/body_rate_thrust'] == before:
                raise MissionError(EXIT_ABORTED, 'engaged, but no cmd/body_rate_thrust arrived '
                                   f'within {p.engage_settle_s} s')
            c.stop_counting('cmd/body_rate_thrust')
            self._call_with_retries('mavlink/set_offboard', c.offboard_client,
                                    c.Trigger.Request())
            self.arm_requested = True
            self._call_with_retries('mavlink/arm(true)', c.arm_client,
                                    c.SetBool.Request(data=True))
            # The in-flight check treats armed=False as a disarm, so first see the arm itself
            # on mavlink/armed (published from the HEARTBEAT, possibly after the ACK).
            if not c.spin_for(p.service_timeout_s, lambda: c.armed is True):
                raise MissionError(EXIT_ABORTED, 'mavlink/arm succeeded but mavlink/armed did '
                                   f'not report armed within {p.service_timeout_s} s')
            c.setpoint_pub.publish(self._joint_state(list(p.setpoint), p.setpoint.values()))
            self.log(f'setpoint {dict(p.setpoint)}; holding {p.setpoint_hold_s} s')
            self._fly(p.setpoint_hold_s)
            trajectory = self._trajectory()
            c.trajectory_pub.publish(trajectory)
            self.log(f'trajectory: {len(trajectory.points)} waypoints over '
                     f'{p.trajectory_duration_s:.1f} s')
            self._fly(p.trajectory_duration_s)
            rms = {n: math.sqrt(s / c.error_count) for n, s in c.error_sq_sum.items()}
            self.log('done; RMS tracking error over the mission: '
                     + (' '.join(f'{n}={v:.3g}' for n, v in rms.items()) or 'no controller/error'))
        finally:
            self.stop()

    def stop(self) -> None:
        """Disengage, then disarm (whatever was started); failures are reported, not raised."""
        c, timeout = self.client, self.params.service_timeout_s
        if self.engaged:
            self.engaged = False
            response = c.call(c.engage_client, c.SetBool.Request(data=False), timeout)
            self.log(f'controller/engage(false): {_outcome(response)}')
        if self.arm_requested:
            self.arm_requested = False
            response = c.call(c.arm_client, c.SetBool.Request(data=False), timeout)
            self.log(f'mavlink/arm(false): {_outcome(response)}')


def _outcome(response: Any) -> str:
    if response is None:
        return 'no answer'
    return f"{'ok' if response.success else 'refused'} ({response.message})"


def _raise_keyboard_interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog='mission', description=__doc__.split('\n\n')[0],
        epilog='Exit status: 0 success, 2 invalid parameters, 3 timeout, 4 refused, '
        '5 aborted in flight, 130 interrupted.')
    parser.add_argument('--config', default='cable',
                        help='config/<NAME>.yaml or a params file (default: cable)')
    parser.add_argument('--duration', type=float, default=None, dest='duration_s',
                        help='seconds from arming to the stop (default: the mission block)')
    parser.add_argument('--stack-timeout', type=float, default=None, dest='stack_timeout_s',
                        help='seconds to wait for the stack to come up')
    parser.add_argument('--setpoint-hold', type=float, default=None, dest='setpoint_hold_s',
                        help='seconds to hold the setpoint before the trajectory')
    parser.add_argument('--ns', default='tether', help='namespace of the stack (default tether)')
    args, ros_args = parser.parse_known_args(argv)
    try:
        params = load_params(resolve_config(args.config), args.ns.strip('/'), {
            'duration_s': args.duration_s, 'stack_timeout_s': args.stack_timeout_s,
            'setpoint_hold_s': args.setpoint_hold_s})
    except (ValueError, TypeError, OSError) as exc:
        print(f'mission: invalid parameters: {exc}', file=sys.stderr)
        return EXIT_INVALID

    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', DEFAULT_DOMAIN_ID)
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    # rclpy's own handler would shut the context down on Ctrl-C, and the stop sequence
    # (disengage, disarm) could no longer call a service. Without it SIGINT raises
    # KeyboardInterrupt, which unwinds through Mission.run's stop; SIGTERM does the same.
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    rclpy.init(args=['mission', *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    client = MissionClient('/' + args.ns.strip('/'), log=lambda s: print(s, flush=True))
    mission = Mission(params, client)
    status = EXIT_OK
    try:
        mission.run()
        mission.log('success')
    except MissionError as exc:
        mission.log(f'FAILED: {exc}')
        status = exc.exit_code
    except (KeyboardInterrupt, ExternalShutdownException):
        mission.log('interrupted')
        status = EXIT_INTERRUPTED
    finally:
        client.close()
        rclpy.try_shutdown()
    return status


def console_main() -> None:
    """Console-script entry point: exit with the status of :func:`main`."""
    sys.exit(main())


if __name__ == '__main__':
    sys.exit(main())
