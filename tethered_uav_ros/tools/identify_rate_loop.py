"""Identify the autopilot's body-rate loop (rate PID plus rotor lag) from a recorded response.

The DFL's rate model (``control/dfl.py``, ``rotation_model='rate'``) takes the loop as first
order per FLU axis, ``omega' = K_w (omega_cmd - omega)``. The real loop (PX4's rate PID, the
ESCs and rotors) adds a lag of 20-30 ms; the model fitted here is first order with a dead
time ``T_d`` per axis::

    omega_i'(t) = K_w,i (omega_cmd,i(t - T_d,i) - omega_i(t))

fitted to the commanded and measured rates of an identification manoeuvre (rate doublets
per axis, :func:`identification_manoeuvre`) by output-error least squares: for each dead
time on a grid the bandwidth is the best fit of the simulated response (scipy's bounded
scalar minimisation), the pair with the smallest residual wins. The DFL uses ``K_w``; the
dead time is reported (the rate model has no delay state) and is what the fitted first-order
model cannot represent.

Input: a rosbag2 bag with the command (``cmd/body_rate_thrust``, ``TwistStamped``,
``twist.angular`` = FLU rates) and the measured rates (``imu/data``, ``sensor_msgs/Imu``,
or ``sim/truth/vehicle_odom``, ``nav_msgs/Odometry``, body FLU twist), or arrays
(:func:`fit_rate_loop`).

Usage: ``python -m tethered_uav_ros.tools.identify_rate_loop BAG [--rates-topic imu/data]
[--out DIR]``: prints ``K_w``, ``T_d``, the fit's RMS per axis and the parameter line for the
controller, and writes ``rate_loop_fit.png``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.signal import lfilter

AXES = ('roll', 'pitch', 'yaw')
#: Search ranges of the fit: bandwidth [rad/s] and dead time [s].
BANDWIDTH_RANGE_RAD_S = (1.0, 200.0)
DEAD_TIME_RANGE_S = (0.0, 0.1)


@dataclass(frozen=True)
class RateLoopFit:
    """The fitted first-order-plus-dead-time rate loop (module docstring).

    Attributes:
        bandwidth_rad_s: ``K_w`` per FLU axis [rad/s].
        dead_time_s: ``T_d`` per FLU axis [s].
        rms_error_rad_s: RMS of measured minus simulated rates per axis [rad/s].
        relative_error: that RMS over the RMS of the measured rates per axis.
    """

    bandwidth_rad_s: tuple
    dead_time_s: tuple
    rms_error_rad_s: tuple
    relative_error: tuple


def simulate_first_order(t_s: np.ndarray, command: np.ndarray, bandwidth_rad_s: float,
                         dead_time_s: float, initial: float) -> np.ndarray:
    """``omega`` of ``omega' = K (omega_cmd(t - T_d) - omega)`` on the samples ``t_s``.

    The delayed command is linearly interpolated (held at its first value before ``t_0``)
    and held over each sample interval, whose step is exact for the median interval ``h``
    (``omega_i = a omega_(i-1) + (1 - a) u_(i-1)``, ``a = exp(-K h)``; scipy's ``lfilter``).
    """
    delayed = np.interp(np.asarray(t_s) - dead_time_s, t_s, command)
    h = float(np.median(np.diff(t_s)))
    a = math.exp(-bandwidth_rad_s * h)
    out, _ = lfilter([0.0, 1.0 - a], [1.0, -a], delayed, zi=[a * initial])
    out = np.concatenate(([initial], out[1:]))
    return out


def _fit_axis(t_s: np.ndarray, command: np.ndarray, measured: np.ndarray,
              dead_time_step_s: float) -> tuple[float, float, float]:
    best = (math.inf, 0.0, 0.0)
    for dead_time in np.arange(DEAD_TIME_RANGE_S[0], DEAD_TIME_RANGE_S[1] + 1e-12,
                               dead_time_step_s):
        def cost(log_k: float, dead_time=dead_time) -> float:
            simulated = simulate_first_order(t_s, command, math.exp(log_k), dead_time,
                                             measured[0])
            return float(np.mean((measured - simulated) ** 2))
        result = minimize_scalar(cost, bounds=tuple(map(math.log, BANDWIDTH_RANGE_RAD_S)),
                                 method='bounded', options={'xatol': 1e-4})
        if result.fun < best[0]:
            best = (float(result.fun), math.exp(result.x), float(dead_time))
    return best[1], best[2], math.sqrt(best[0])


def fit_rate_loop(t_s, command_flu, measured_flu, dead_time_step_s: float = 0.002
                  ) -> RateLoopFit:
    """Fit :class:`RateLoopFit` to rates sampled at ``t_s`` (shape (N,), increasing).

    ``command_flu``, ``measured_flu``: shape (N, 3) [rad/s]. An axis whose measured rates
    do not move (RMS < 1e-6 rad/s) cannot be identified and raises ``ValueError``.
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    command = np.asarray(command_flu, dtype=float).reshape(-1, 3)
    measured = np.asarray(measured_flu, dtype=float).reshape(-1, 3)
    if not (len(t) == len(command) == len(measured) and len(t) >= 10):
        raise ValueError(f'fit_rate_loop: need >= 10 samples of equal length (t {len(t)}, '
                         f'command {len(command)}, measured {len(measured)})')
    if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0.0)):
        raise ValueError('fit_rate_loop: t_s must be finite and strictly increasing')
    if not (np.all(np.isfinite(command)) and np.all(np.isfinite(measured))):
        raise ValueError('fit_rate_loop: rates must be finite')
    bandwidth, dead_time, rms, relative = [], [], [], []
    for axis in range(3):
        scale = float(np.sqrt(np.mean(measured[:, axis] ** 2)))
        if scale < 1e-6:
            raise ValueError(f'fit_rate_loop: the {AXES[axis]} rate does not move (RMS '
                             f'{scale:.1e} rad/s): excite every axis (identification_manoeuvre)')
        k, delay, error = _fit_axis(t, command[:, axis], measured[:, axis], dead_time_step_s)
        bandwidth.append(k)
        dead_time.append(delay)
        rms.append(error)
        relative.append(error / scale)
    return RateLoopFit(tuple(bandwidth), tuple(dead_time), tuple(rms), tuple(relative))


def identification_manoeuvre(t_s, amplitude_rad_s: float = 0.5, hold_s: float = 0.5,
                             start_s: float = 0.2) -> np.ndarray:
    """Rate doublets, one axis after the other: ``+A`` then ``-A`` for ``hold_s`` each.

    Returns the FLU command [rad/s] at ``t_s``, shape (N, 3); zero before ``start_s`` and
    between the axes. The vehicle's attitude returns close to where it started.
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    command = np.zeros((len(t), 3))
    for axis in range(3):
        begin = start_s + axis * 3.0 * hold_s
        command[(t >= begin) & (t < begin + hold_s), axis] = amplitude_rad_s
        command[(t >= begin + hold_s) & (t < begin + 2.0 * hold_s), axis] = -amplitude_rad_s
    return command


def record_simulated_response(t_s, command_flu, gains, inertia_kg_m2,
                              motor_time_constant_s: float, torque_limit_nm: float = 2.0,
                              noise_rad_s: float = 0.0, rng=None) -> np.ndarray:
    """The body rates of the simulator's PX4-like loop flying ``command_flu`` (the manoeuvre).

    :class:`~tethered_uav_ros.sim.actuators.RateLoop` (``gains``) and the rotors' first-order
    lag of :class:`~tethered_uav_ros.sim.actuators.RotorActuators` on the rigid body (4.3),
    ``J omega' = tau - omega x J omega``, integrated with the samples' steps (semi-implicit
    Euler; use 1 ms or less). ``noise_rad_s``: white noise on the returned rates (gyro),
    drawn from ``rng``.
    """
    from tethered_uav_ros.core.model import Inputs
    from tethered_uav_ros.core.params import VehicleParams
    from tethered_uav_ros.sim.actuators import RateLoop, RotorActuators

    t = np.asarray(t_s, dtype=float).reshape(-1)
    command = np.asarray(command_flu, dtype=float).reshape(-1, 3)
    inertia = np.asarray(inertia_kg_m2, dtype=float)
    vehicle = VehicleParams(mass_kg=1.0, inertia_kg_m2=tuple(map(tuple, inertia)))
    loop = RateLoop(gains, inertia, torque_limit_nm)
    rotors = RotorActuators(motor_time_constant_s, vehicle, torque_limit_nm,
                            Inputs(vehicle.thrust_min_n, np.zeros(3)))
    omega = np.zeros(3)
    out = np.empty((len(t), 3))
    out[0] = omega
    inverse = np.linalg.inv(inertia)
    for i in range(1, len(t)):
        h = t[i] - t[i - 1]
        wanted = loop.torque(command[i - 1], omega, h)
        torque = rotors.update(h, Inputs(vehicle.thrust_min_n, wanted)).torque_flu_nm
        omega = omega + h * (inverse @ (torque - np.cross(omega, inertia @ omega)))
        out[i] = omega
    if noise_rad_s > 0.0:
        out = out + noise_rad_s * rng.standard_normal(out.shape)
    return out


def rates_from_bag(bag_dir: Path, command_topic: str = 'cmd/body_rate_thrust',
                   rates_topic: str = 'imu/data') -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t_s, command_flu, measured_flu)`` of a bag, the command held onto the rate stamps.

    Times are the messages' header stamps (the bag's receive times when a stamp is 0).
    """
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    commands, rates = [], []
    with Reader(bag_dir) as reader:
        def matches(topic: str, relative: str) -> bool:
            return topic == relative or topic.endswith('/' + relative.lstrip('/'))
        wanted = [c for c in reader.connections
                  if matches(c.topic, command_topic) or matches(c.topic, rates_topic)]
        for connection, bag_ns, raw in reader.messages(connections=wanted):
            msg = typestore.deserialize_cdr(raw, connection.msgtype)
            # Integer nanoseconds: a float of 1.7e9 s keeps only ~0.2 us.
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            t = stamp if stamp > 0 else int(bag_ns)
            if matches(connection.topic, command_topic):
                w = msg.twist.angular
                commands.append((t, w.x, w.y, w.z))
            elif connection.msgtype == 'sensor_msgs/msg/Imu':
                w = msg.angular_velocity
                rates.append((t, w.x, w.y, w.z))
            elif connection.msgtype == 'nav_msgs/msg/Odometry':
                w = msg.twist.twist.angular
                rates.append((t, w.x, w.y, w.z))
    if len(commands) < 2 or len(rates) < 10:
        raise ValueError(f'{bag_dir}: need commands on {command_topic!r} and rates on '
                         f'{rates_topic!r} (found {len(commands)} and {len(rates)} messages)')
    commands.sort(key=lambda row: row[0])
    rates.sort(key=lambda row: row[0])
    command_ns = np.array([row[0] for row in commands], dtype=np.int64)
    rate_ns = np.array([row[0] for row in rates], dtype=np.int64)
    keep = (rate_ns >= command_ns[0]) & (np.diff(rate_ns, prepend=rate_ns[0] - 1) > 0)
    rate_ns = rate_ns[keep]
    rate_values = np.array([row[1:] for row in rates], dtype=float)[keep]
    # The command is a zero-order hold: the last command at or before each rate sample.
    index = np.searchsorted(command_ns, rate_ns, side='right') - 1
    command_values = np.array([row[1:] for row in commands], dtype=float)[index]
    return (rate_ns - rate_ns[0]) * 1e-9, command_values, rate_values


def plot_fit(t_s, command, measured, fit: RateLoopFit, path_png: str) -> None:
    """Measured, commanded and fitted rates per axis."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for axis, ax in enumerate(axes):
        simulated = simulate_first_order(t_s, command[:, axis], fit.bandwidth_rad_s[axis],
                                         fit.dead_time_s[axis], measured[0, axis])
        ax.plot(t_s, command[:, axis], 'k:', label='command')
        ax.plot(t_s, measured[:, axis], label='measured')
        ax.plot(t_s, simulated, '--', label=f'fit K_w={fit.bandwidth_rad_s[axis]:.1f} rad/s, '
                f'T_d={1e3 * fit.dead_time_s[axis]:.0f} ms')
        ax.set_ylabel(f'{AXES[axis]} [rad/s]')
        ax.legend(loc='upper right', fontsize=8)
    axes[-1].set_xlabel('t [s]')
    figure.tight_layout()
    figure.savefig(path_png, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    """Command line (module docstring); exit 0 on a fit, 2 on unusable input."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('bag', type=Path)
    parser.add_argument('--command-topic', default='cmd/body_rate_thrust')
    parser.add_argument('--rates-topic', default='imu/data')
    parser.add_argument('--out', type=Path, default=Path('.'))
    args = parser.parse_args(argv)
    try:
        t, command, measured = rates_from_bag(args.bag, args.command_topic, args.rates_topic)
        fit = fit_rate_loop(t, command, measured)
    except (OSError, ValueError) as error:
        print(f'identify_rate_loop: {error}', file=sys.stderr)
        return 2
    for axis, name in enumerate(AXES):
        print(f'{name:<6s} K_w {fit.bandwidth_rad_s[axis]:7.2f} rad/s  T_d '
              f'{1e3 * fit.dead_time_s[axis]:5.1f} ms  fit RMS {fit.rms_error_rad_s[axis]:.2e} '
              f'rad/s ({100 * fit.relative_error[axis]:.1f} % of the measured RMS)')
    bandwidth = ', '.join(f'{v:.2f}' for v in fit.bandwidth_rad_s)
    print(f'controller: rate_loop_bandwidth_rad_s = [{bandwidth}]')
    args.out.mkdir(parents=True, exist_ok=True)
    plot_fit(t, command, measured, fit, str(args.out / 'rate_loop_fit.png'))
    print(f'plot: {args.out / "rate_loop_fit.png"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
