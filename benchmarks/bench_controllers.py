"""Benchmark of the tracking controllers on the Cartesian plant (prints figures, no asserts).

(a) HC^a vs DFL^a on an aggressive y^a reference on a ship-like platform: RMS errors.
(b) Peers: RotorPy's ``SE3Control`` (pip package ``rotorpy``, used when importable, its
    default gains) and an in-file SE(3) geometric controller (Lee, Leok, McClamroch, CDC 2010,
    with the HC's bandwidths), flying the same plant and reference converted to world
    positions by the flatness map, blind to the tether: the link force is an unmodelled
    disturbance. Their winch gets the nominal winch force of the flatness map (an open-loop
    tension drive). Reported: position RMS ratio against DFL^a and the tension error.
(c) Body-rate output through a PX4-like rate loop (rate PID, motor lag): HC^a, DFL^a with
    its torque model (rate = the rate its angular acceleration reaches in one period) and
    DFL^a with the first-order rate-loop model (docs/conventions_and_model.md, section 4),
    against torque-level output.
(d) Robustness table (``docs/robust_control.md``): mass +-10 %, inertia +-20 %, winch
    inertia +-20 %, thrust-model error +-10 %, a constant 2 N wind, gusts, sensor noise, the
    PX4-like rate loop with 20 and 30 ms motor lag, and all of them at once; each for HC^a,
    HC^a + I (``ki_q = 9``) and the robust DFL^a, with the robust DFL's ratio to the better
    HC variant (controllers keep the nominal values). The rate loop the robust DFL uses is
    identified from a simulated doublet manoeuvre (``tools/identify_rate_loop.py``).
(e) Step time of each controller (median, p99) from the runs above.
(f) Steady error under a constant disturbance (2 N wind, mass +10 %, constant reference).

Usage: ``python benchmarks/bench_controllers.py [--out results/bench_controllers/]
[--duration 8] [--sections abcdef] [--jobs N]``; on a terminal a progress bar counts the runs
and the time left. ``--jobs`` (default: the CPU count) flies the runs of (d) in that many
processes (``concurrent.futures``); the figures do not depend on it (each run is seeded on
its own), only the wall time does. (d) also writes ``robust_ratios.png`` (the two ratios
per row against the targets).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import math
import os
import time
from pathlib import Path

import numpy as np

from tethered_uav_ros.control.base import Command
from tethered_uav_ros.control.dfl import DflController
from tethered_uav_ros.control.hierarchical import HierarchicalController, HierarchicalGains
from tethered_uav_ros.control.robust import RobustDflConfig, RobustDflController
from tethered_uav_ros.core.flatness import (FlatnessMap, check_feasibility,
                                            flat_outputs_from_trajectory)
from tethered_uav_ros.core.frames import E3, quaternion_xyzw_from_rotation, rot_z, vee
from tethered_uav_ros.core.model import TetherState, vehicle_position_w, vehicle_velocity_w
from tethered_uav_ros.core.params import ActuatorParams, LinkParams, SystemParams, VehicleParams
from tethered_uav_ros.core.trajectories import Sinusoid
from tethered_uav_ros.sim.disturbances import GustModel, PlantDisturbance
from tethered_uav_ros.sim.platform_motion import ConstantVelocityPlatform, ShipPlatform
from tethered_uav_ros.tools.closed_loop import ClosedLoopConfig, plot_closed_loop, run_closed_loop
from tethered_uav_ros.tools.identify_rate_loop import (fit_rate_loop, identification_manoeuvre,
                                                       record_simulated_response)
from tethered_uav_ros.tools.progress import Progress

NAMES = ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')
Q_NAMES = NAMES[:3]
SHIP = ShipPlatform(heave_amplitude_m=0.15, heave_frequency_rad_s=0.8,
                    roll_amplitude_rad=0.08, roll_frequency_rad_s=0.9,
                    pitch_amplitude_rad=0.05, pitch_frequency_rad_s=0.6,
                    forward_speed_m_s=1.0, yaw_rate_rad_s=0.05)
#: Aggressive: 0.25..0.5 Hz, +-0.3 rad elevation, +-0.5 m length, 3..7 N tension.
AGGRESSIVE = Sinusoid(names=NAMES, offset=[2.5, 0.7, 0.0, 5.0, 0.0],
                      amplitude=[0.5, 0.3, 0.3, 2.0, 0.5],
                      frequency_hz=[0.25, 0.4, 0.3, 0.5, 0.2],
                      phase_rad=[0.0, 0.0, 0.0, 0.0, 0.0])


def make_params(mass_scale=1.0, inertia_scale=1.0, winch_scale=1.0) -> SystemParams:
    inertia = np.diag([0.029, 0.029, 0.055]) * inertia_scale
    vehicle = VehicleParams(mass_kg=1.5 * mass_scale, inertia_kg_m2=tuple(map(tuple, inertia)),
                            thrust_min_n=0.5, thrust_max_n=35.0, max_tilt_rad=1.0,
                            max_body_rate_rad_s=6.0)
    return SystemParams(vehicle=vehicle, link=LinkParams('cable', force_min_n=1.0,
                                                         force_max_n=30.0),
                        actuator=ActuatorParams(mode='active', inertia_kg_m2=1e-4 * winch_scale,
                                                radius_m=0.02, max_torque_nm=0.5))


class Se3Controller:
    """Lee et al. (2010) SE(3) tracking in ENU/FLU, blind to the tether (module docstring).

    ``F = m (p_d'' + g e3) - k_x (p - p_d) - k_v (p' - p_d')``, ``f_R = F . R e3``,
    ``R_d`` from ``F / |F|`` and the heading ``psi_d``, ``e_R = 1/2 vee(R_d^T R - R^T R_d)``,
    ``tau = -k_R e_R - k_w omega + omega x J omega`` with ``omega_d = 0`` (as RotorPy's
    ``SE3Control``); rate command ``-k_r e_R``. Gains with the HC's bandwidths.
    """

    output_names = NAMES

    def __init__(self, params: SystemParams) -> None:
        self.params = params
        self.map = FlatnessMap(params, 'a')
        m, inertia = params.vehicle.mass_kg, params.vehicle.inertia
        self.kx, self.kv = 9.0 * m, 6.0 * m
        self.k_att, self.k_w = 400.0 * inertia, 40.0 * inertia
        self.k_rate = np.array([20.0, 20.0, 10.0])

    def engage(self, t, state, platform, link_force_estimate=None, thrust_n=None) -> None:
        """Stateless."""

    def update(self, t, state: TetherState, platform, reference, dt) -> Command:
        """The SE(3) command; the winch gets the flatness map's nominal force."""
        nominal = self.map.evaluate(reference, platform)
        p_d, v_d, a_d = nominal.position_w, *nominal.position_w_derivs[:2]
        p = vehicle_position_w(state.q, platform)
        v = vehicle_velocity_w(state.q, state.q_dot, platform)
        m, g = self.params.vehicle.mass_kg, self.params.gravity_m_s2
        force = m * (a_d + g * E3) - self.kx * (p - p_d) - self.kv * (v - v_d)
        rotation, omega = state.rotation_wr, state.omega_r
        b3 = force / np.linalg.norm(force)
        yaw = reference.yaw[0]
        b2 = np.cross(b3, [np.cos(yaw), np.sin(yaw), 0.0])
        b2 /= np.linalg.norm(b2)
        rotation_d = np.column_stack((np.cross(b2, b3), b2, b3))
        e_r = 0.5 * vee(rotation_d.T @ rotation - rotation.T @ rotation_d)
        inertia = self.params.vehicle.inertia
        torque = np.clip(-self.k_att @ e_r - self.k_w @ omega + np.cross(omega, inertia @ omega),
                         -2.0, 2.0)
        vehicle = self.params.vehicle
        thrust = float(np.clip(force @ rotation[:, 2], vehicle.thrust_min_n,
                               vehicle.thrust_max_n))
        return Command(thrust_n=thrust, thrust_rate_n_s=0.0, body_rates_flu=-self.k_rate * e_r,
                       torque_flu_nm=torque, winch_force_n=nominal.inputs.winch_force_n,
                       winch_force_rate_n_s=0.0, status='tracking', singularity_margin=1.0,
                       thrust_bounds_n=(vehicle.thrust_min_n, vehicle.thrust_max_n))


class RotorPySe3Peer:
    """RotorPy's ``SE3Control`` (ENU world, FLU body, ``[x, y, z, w]`` quaternions, like us).

    Its ``quad_params`` are RotorPy's hummingbird file with our mass and inertia (the rotor
    data only feed its motor-speed allocation, which is not used); the plant gets its
    ``cmd_thrust`` (clamped), ``cmd_moment`` and, for rate-level runs, ``cmd_w``. RotorPy uses
    ``g = 9.81`` internally (ours 9.80665: 0.03 % of the weight).
    """

    output_names = NAMES

    def __init__(self, params: SystemParams) -> None:
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.vehicles.hummingbird_params import quad_params
        inertia = params.vehicle.inertia
        values = dict(quad_params, mass=params.vehicle.mass_kg, Ixx=inertia[0, 0],
                      Iyy=inertia[1, 1], Izz=inertia[2, 2], Ixy=inertia[0, 1],
                      Ixz=inertia[0, 2], Iyz=inertia[1, 2])
        self.controller = SE3Control(values)
        self.params = params
        self.map = FlatnessMap(params, 'a')

    def engage(self, t, state, platform, link_force_estimate=None, thrust_n=None) -> None:
        """Stateless."""

    def update(self, t, state: TetherState, platform, reference, dt) -> Command:
        """One ``SE3Control.update`` on the world-position reference of the flatness map."""
        nominal = self.map.evaluate(reference, platform)
        derivs = nominal.position_w_derivs
        flat = {'x': nominal.position_w, 'x_dot': derivs[0], 'x_ddot': derivs[1],
                'x_dddot': derivs[2], 'x_ddddot': derivs[3], 'yaw': float(reference.yaw[0]),
                'yaw_dot': float(reference.yaw[1])}
        vehicle_state = {'x': vehicle_position_w(state.q, platform),
                         'v': vehicle_velocity_w(state.q, state.q_dot, platform),
                         'q': quaternion_xyzw_from_rotation(state.rotation_wr),
                         'w': state.omega_r}
        out = self.controller.update(t, vehicle_state, flat)
        vehicle = self.params.vehicle
        thrust = float(np.clip(out['cmd_thrust'], vehicle.thrust_min_n, vehicle.thrust_max_n))
        return Command(thrust_n=thrust, thrust_rate_n_s=0.0,
                       body_rates_flu=np.clip(out['cmd_w'], -6.0, 6.0),
                       torque_flu_nm=np.clip(out['cmd_moment'], -2.0, 2.0),
                       winch_force_n=nominal.inputs.winch_force_n, winch_force_rate_n_s=0.0,
                       status='tracking', singularity_margin=1.0,
                       thrust_bounds_n=(vehicle.thrust_min_n, vehicle.thrust_max_n))


def initial(params: SystemParams):
    nominal = FlatnessMap(params, 'a').evaluate(flat_outputs_from_trajectory(AGGRESSIVE, 0.0),
                                                SHIP.state(0.0))
    state = TetherState(q=nominal.state.q + np.array([0.05, 0.05, -0.05]),
                        q_dot=nominal.state.q_dot,
                        rotation_wr=rot_z(0.05) @ nominal.state.rotation_wr,
                        omega_r=nominal.state.omega_r)
    return state, nominal


def fly(name: str, controller, config: ClosedLoopConfig, out: Path, plant_params=None,
        rng=None, plot=True, disturbance=None, progress: Progress | None = None):
    params = plant_params or make_params()
    state, nominal = initial(make_params())
    if progress is None:
        progress = Progress(1, name, style='off')
    progress.set_status(name)
    start = time.perf_counter()
    log = run_closed_loop(params, controller, AGGRESSIVE, SHIP, state, config, rng=rng,
                          link_force_estimate=nominal.link_force,
                          initial_thrust_n=nominal.inputs.thrust_n,
                          plant_disturbance=disturbance)
    wall = time.perf_counter() - start
    if plot:
        plot_closed_loop(log, str(out / f'{name}.png'), title=name)
    status = 'ok' if log.completed else f'FAILED ({log.failure})'
    progress.print(f'  {name:<28s} {wall:6.1f} s wall, {status}')
    progress.advance()
    return log


def position_rms_m(log) -> float:
    """RMS of the world position error [m] after the settle time (from q and the platform)."""
    window = log.t >= log.metrics.settle_time_s
    errors = []
    for t, q, reference in zip(log.t[window], log.q[window], log.reference[window]):
        platform = SHIP.state(float(t))
        errors.append(vehicle_position_w(q, platform) - vehicle_position_w(reference[:3],
                                                                           platform))
    return float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))


def q_rms(log) -> float:
    return max(log.metrics.rms_error[n] for n in Q_NAMES)


ROBUST_KEYS = ('HC^a', 'HC^a+I', 'robust DFL^a')
#: The robust DFL^a with its mass and winch-inertia estimate (``estimate_inertias``, off by
#: default), flown on the rows of :data:`INERTIA_ROWS` only.
INERTIA_KEY = 'robust DFL^a, inertias'
INERTIA_ROWS = ('ideal', 'mass +10%', 'mass -10%', 'winch J +20%', 'winch J -20%', 'wind 2 N')
#: Targets of the robust DFL^a's ratios to the better HC variant (docs/robust_control.md).
TARGET_RATIO_Q, TARGET_RATIO_FORCE = 0.2, 0.5
ROBUST_HELP = """(d) Robustness table: each row one plant condition the controllers do not
know, flown by HC^a, HC^a + I (``ki_q = 9``) and the robust DFL^a (``control/robust.py``:
integral action, its own disturbance observer, at rate level the identified rate loop and
the motor lag); max q RMS and f_L RMS [N] after 3 s, and the robust DFL's ratio to the
better HC variant."""


def robust_rows(rate_fit, motor_lag_s: float) -> list:
    """``(label, plant params, disturbance, config changes, rate level)`` per row."""
    gusts = GustModel(rms_n=(0.5, 0.5, 0.25), band_hz=(0.1, 2.0), components=8, seed=11)
    wind = (1.6, 1.2, 0.0)   # 2 N, horizontal
    rows = [('ideal', {}, None, {}, False),
            ('mass +10%', dict(mass_scale=1.1), None, {}, False),
            ('mass -10%', dict(mass_scale=0.9), None, {}, False),
            ('inertia +20%', dict(inertia_scale=1.2), None, {}, False),
            ('inertia -20%', dict(inertia_scale=0.8), None, {}, False),
            ('winch J +20%', dict(winch_scale=1.2), None, {}, False),
            ('winch J -20%', dict(winch_scale=0.8), None, {}, False),
            ('thrust +10%', {}, PlantDisturbance(thrust_scale=1.1), {}, False),
            ('thrust -10%', {}, PlantDisturbance(thrust_scale=0.9), {}, False),
            ('wind 2 N', {}, PlantDisturbance(wind_force_w_n=wind), {}, False),
            ('gusts 0.5 N RMS', {}, PlantDisturbance(gusts=gusts), {}, False),
            ('sensor noise', {}, None, dict(sensors='noisy'), False)]
    for lag in (0.02, 0.03):
        rows.append((f'PX4 rate loop, {1e3 * lag:.0f} ms lag', {}, None,
                     dict(actuators='px4_rate_loop', motor_time_constant_s=lag), True))
    rows.append(('all at once', dict(mass_scale=1.1, inertia_scale=1.2, winch_scale=1.2),
                 PlantDisturbance(wind_force_w_n=wind, gusts=gusts, thrust_scale=0.9),
                 dict(sensors='noisy', actuators='px4_rate_loop',
                      motor_time_constant_s=motor_lag_s), True))
    return rows


def identify_px4_like_loop(config: ClosedLoopConfig, motor_lag_s: float):
    """Fit the simulator's PX4-like loop from a doublet manoeuvre (tools/identify_rate_loop)."""
    t = np.arange(0.0, 4.8, config.plant_dt_s)
    command = identification_manoeuvre(t)
    measured = record_simulated_response(t, command, config.rate_loop_gains,
                                         make_params().vehicle.inertia, motor_lag_s,
                                         noise_rad_s=0.005, rng=np.random.default_rng(5))
    return fit_rate_loop(t, command, measured)


def _robust_factory(key: str, rate_level: bool, bandwidth, lag: float):
    """The controller ``key`` of a robustness row (built in the worker that flies it)."""
    params = make_params()
    if key == 'HC^a':
        return HierarchicalController(params, 'a')
    if key == 'HC^a+I':
        return HierarchicalController(params, 'a', gains=HierarchicalGains(ki_q=9.0))
    config = RobustDflConfig(enabled=True, estimate_inertias=key == INERTIA_KEY)
    if not rate_level:
        return RobustDflController(params, 'a', config=config)
    return RobustDflController(params, 'a', rotation_model='rate',
                               rate_loop_bandwidth_rad_s=np.asarray(bandwidth),
                               config=dataclasses.replace(config, thrust_lag_s=lag))


@dataclasses.dataclass(frozen=True)
class RobustRun:
    """What one run of the robustness table keeps (picklable, small)."""

    label: str
    key: str
    q_rms: float
    force_rms_n: float
    completed: bool
    failure: str
    wall_s: float
    step_time_median_s: float
    step_time_p99_s: float


def _fly_robust_row(task: tuple) -> RobustRun:
    """Fly one (row, controller) of the table; module level so a process pool can run it."""
    label, key, scales, disturbance, config, rate_level, bandwidth, lag = task
    rng = np.random.default_rng(7) if config.sensors == 'noisy' else None
    state, nominal = initial(make_params())
    start = time.perf_counter()
    log = run_closed_loop(make_params(**scales), _robust_factory(key, rate_level, bandwidth, lag),
                          AGGRESSIVE, SHIP, state, config, rng=rng,
                          link_force_estimate=nominal.link_force,
                          initial_thrust_n=nominal.inputs.thrust_n,
                          plant_disturbance=disturbance)
    wall = time.perf_counter() - start
    metrics = log.metrics
    return RobustRun(label, key, q_rms(log) if log.completed else math.inf,
                     metrics.rms_error['link_force'] if log.completed else math.inf,
                     log.completed, log.failure, wall, metrics.step_time_median_s,
                     metrics.step_time_p99_s)


def run_robust_table(ideal: ClosedLoopConfig, out: Path, progress: Progress,
                     jobs: int = 1) -> dict:
    """Fly every (row, controller) of the table, ``jobs`` runs at a time (processes)."""
    print(ROBUST_HELP.splitlines()[0] + f' ({jobs} job{"s" if jobs > 1 else ""})')
    motor_lag = 0.025
    fits = {lag: identify_px4_like_loop(ideal, lag) for lag in (0.02, 0.025, 0.03)}
    for lag, fit in fits.items():
        print(f'  identified loop, {1e3 * lag:.0f} ms motor lag: K_w '
              f'{[round(v, 1) for v in fit.bandwidth_rad_s]} rad/s, T_d '
              f'{[round(1e3 * v) for v in fit.dead_time_s]} ms, fit error '
              f'{[round(100 * v, 1) for v in fit.relative_error]} % of the rate RMS')
    tasks = []
    for label, scales, disturbance, changes, rate_level in robust_rows(fits, motor_lag):
        config = dataclasses.replace(ideal, **changes)
        lag = changes.get('motor_time_constant_s', motor_lag)
        bandwidth = tuple(fits[lag].bandwidth_rad_s)
        for key in ROBUST_KEYS + ((INERTIA_KEY,) if label in INERTIA_ROWS else ()):
            tasks.append((label, key, scales, disturbance, config, rate_level, bandwidth, lag))
    # The robust DFL and the rate-loop rows take longest: start them first.
    order = sorted(range(len(tasks)), key=lambda i: (
        tasks[i][1] not in ('robust DFL^a', INERTIA_KEY), not tasks[i][5]))
    # The generated kernels are built (or found in the cache) once here, not per worker.
    _robust_factory('robust DFL^a', False, None, 0.0)
    _robust_factory('robust DFL^a', True, tasks[-1][6], motor_lag)
    results = {}

    def collect(run: RobustRun) -> None:
        results[(run.label, run.key)] = run
        status = 'ok' if run.completed else f'FAILED ({run.failure})'
        progress.print(f'  d_{run.key}_{run.label:<24s} {run.wall_s:6.1f} s wall, {status}')
        progress.advance()

    if jobs <= 1:
        for i in order:
            progress.set_status(f'{tasks[i][1]} {tasks[i][0]}')
            collect(_fly_robust_row(tasks[i]))
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(_fly_robust_row, tasks[i]) for i in order]
            for future in concurrent.futures.as_completed(futures):
                collect(future.result())
    return {(task[0], task[1]): results[(task[0], task[1])] for task in tasks}


def robust_ratios(results: dict) -> dict:
    """``label -> (ratio q, ratio f_L)``: robust DFL^a over the better HC variant."""
    ratios = {}
    for label in dict.fromkeys(label for label, _ in results):
        runs = [results[(label, key)] for key in ROBUST_KEYS]
        ratios[label] = (runs[2].q_rms / min(run.q_rms for run in runs[:2]),
                         runs[2].force_rms_n / min(run.force_rms_n for run in runs[:2]))
    return ratios


def print_inertia_rows(results: dict) -> None:
    """The rows flown also with the mass and winch-inertia estimate on."""
    print('robust DFL^a with estimate_inertias (off in the table above): max q RMS, f_L RMS '
          'and the ratios to the better HC variant')
    print('| case | q | ratio q | f_L | ratio f_L |')
    print('|---|---|---|---|---|')
    for label in INERTIA_ROWS:
        if (label, INERTIA_KEY) not in results:
            continue
        run = results[(label, INERTIA_KEY)]
        best_q = min(results[(label, key)].q_rms for key in ROBUST_KEYS[:2])
        best_f = min(results[(label, key)].force_rms_n for key in ROBUST_KEYS[:2])
        print(f'| {label} | {run.q_rms:.2e} | {run.q_rms / best_q:.3f} | '
              f'{run.force_rms_n:.2e} | {run.force_rms_n / best_f:.3f} |')


def print_robust_table(results: dict) -> None:
    print(ROBUST_HELP)
    print('| case | HC^a q | HC^a+I q | robust DFL^a q | ratio q | HC^a f_L | HC^a+I f_L | '
          'robust DFL^a f_L | ratio f_L |')
    print('|---|---|---|---|---|---|---|---|---|')
    ratios = robust_ratios(results)
    for label, (ratio_q, ratio_f) in ratios.items():
        runs = [results[(label, key)] for key in ROBUST_KEYS]
        qs, forces = [run.q_rms for run in runs], [run.force_rms_n for run in runs]
        print(f'| {label} | {qs[0]:.2e} | {qs[1]:.2e} | {qs[2]:.2e} | {ratio_q:.3f} | '
              f'{forces[0]:.2e} | {forces[1]:.2e} | {forces[2]:.2e} | {ratio_f:.3f} |')
    met_q = [label for label, (ratio_q, _) in ratios.items() if ratio_q <= TARGET_RATIO_Q]
    met_f = [label for label, (_, ratio_f) in ratios.items() if ratio_f <= TARGET_RATIO_FORCE]
    print(f'target ratio q <= {TARGET_RATIO_Q}: {len(met_q)} of {len(ratios)} rows; '
          f'ratio f_L <= {TARGET_RATIO_FORCE}: {len(met_f)} of {len(ratios)} rows')


def plot_robust_ratios(results: dict, path: Path) -> None:
    """Bar chart of the two ratios per row (log scale) with the targets."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    ratios = robust_ratios(results)
    labels = list(ratios)
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(11, 4.8))
    ax.bar(x - 0.2, [ratios[label][0] for label in labels], 0.4, label='max q RMS ratio')
    ax.bar(x + 0.2, [ratios[label][1] for label in labels], 0.4, label='f_L RMS ratio')
    ax.axhline(TARGET_RATIO_Q, color='C0', linestyle='--', label=f'target q {TARGET_RATIO_Q}')
    ax.axhline(TARGET_RATIO_FORCE, color='C1', linestyle='--',
               label=f'target f_L {TARGET_RATIO_FORCE}')
    ax.axhline(1.0, color='k', linewidth=0.8)
    ax.set_yscale('log')
    ax.set_xticks(x, labels, rotation=35, ha='right')
    ax.set_ylabel('robust DFL^a / best HC')
    ax.set_title('Robustness table: robust DFL^a over the better of HC^a and HC^a + I')
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def steady_error_check(duration_s: float = 12.0) -> None:
    """(f) Constant reference, 2 N wind and +10 % mass: max error after 10 s."""
    params, plant = make_params(), make_params(mass_scale=1.1)
    names = NAMES
    hover = Sinusoid(names=names, offset=[2.5, 0.7, 0.0, 5.0, 0.0], amplitude=[0.0] * 5,
                     frequency_hz=[0.1] * 5, phase_rad=[0.0] * 5)
    platform = ConstantVelocityPlatform([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    nominal = FlatnessMap(params, 'a').evaluate(flat_outputs_from_trajectory(hover, 0.0),
                                                platform.state(0.0))
    config = ClosedLoopConfig(control_period_s=2e-3, plant_dt_s=1e-3, duration_s=duration_s,
                              settle_time_s=10.0)
    print('(f) constant reference, platform at 1 m/s, 2 N wind, mass +10 %: '
          'max |error| after 10 s')
    for key, controller in (('HC^a+I', HierarchicalController(
            params, 'a', gains=HierarchicalGains(ki_q=9.0))),
            ('DFL^a', DflController(params, 'a')),
            ('robust DFL^a', RobustDflController(params, 'a'))):
        log = run_closed_loop(plant, controller, hover, platform, nominal.state, config,
                              link_force_estimate=nominal.link_force,
                              initial_thrust_n=nominal.inputs.thrust_n,
                              plant_disturbance=PlantDisturbance(wind_force_w_n=(1.6, 1.2, 0.0)))
        late = log.t >= 10.0
        worst = {name: float(np.max(np.abs(log.error_of(name)[late]))) for name in names[:4]}
        print(f'  {key:<13s} ' + '  '.join(f'{name} {value:.1e}' for name, value in
                                           worst.items()), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', default='results/bench_controllers/')
    parser.add_argument('--duration', type=float, default=8.0, help='simulated s per run')
    parser.add_argument('--sections', default='abcdef', help='which sections to run')
    parser.add_argument('--jobs', type=int, default=os.cpu_count() or 1,
                        help='processes flying the rows of (d) at once (default: the CPU count)')
    args = parser.parse_args()
    if args.jobs < 1:
        parser.error(f'--jobs={args.jobs}: must be >= 1')
    sections = set(args.sections)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        import rotorpy
        have_rotorpy = True
        print(f'rotorpy {getattr(rotorpy, "__version__", "")} importable: peer = its SE3Control')
    except ImportError:
        have_rotorpy = False
        print('rotorpy is not installed (pip install rotorpy==3.0.0): only the in-file SE(3) '
              'controller (Lee et al. 2010)')
    params = make_params()
    report = check_feasibility(FlatnessMap(params, 'a'), AGGRESSIVE, SHIP.state, 0.0,
                               args.duration, 0.01)
    print(f'aggressive reference feasible: {report.feasible} '
          f'{[v.bound for v in report.violations]}')
    ideal = ClosedLoopConfig(control_period_s=2e-3, plant_dt_s=1e-3, duration_s=args.duration,
                             settle_time_s=3.0)
    rate_cfg = dataclasses.replace(ideal, actuators='px4_rate_loop')
    logs = {}
    runs = ((8 + int(have_rotorpy)) if sections & set('abce') else 0) + (
        3 * len(robust_rows(None, 0.025)) + len(INERTIA_ROWS) if 'd' in sections else 0)
    progress = Progress(max(runs, 1), 'bench_controllers')
    run = functools.partial(fly, progress=progress)

    if sections & set('abce'):
        print('(a) HC^a vs DFL^a, ideal actuators, torque level')
        logs['hc'] = run('a_hc_a', HierarchicalController(params, 'a'), ideal, out)
        logs['dfl'] = run('a_dfl_a', DflController(params, 'a'), ideal, out)
        print('(b) SE(3) geometric controller, tether unmodelled')
        logs['se3'] = run('b_se3', Se3Controller(params), ideal, out)
        if have_rotorpy:
            logs['rotorpy'] = run('b_rotorpy_se3control', RotorPySe3Peer(params), ideal, out)
        print('(c) body rates through a PX4-like rate loop (PID, 20 ms motor lag)')
        logs['hc_px4'] = run('c_hc_a_px4', HierarchicalController(params, 'a'), rate_cfg, out)
        logs['dfl_px4'] = run('c_dfl_a_torque_model_px4', DflController(params, 'a'), rate_cfg,
                              out)
        bandwidth = np.array(rate_cfg.rate_loop_gains.kp)
        logs['dfl_rate_px4'] = run('c_dfl_a_rate_model_px4', DflController(
            params, 'a', rotation_model='rate', rate_loop_bandwidth_rad_s=bandwidth), rate_cfg,
            out)
        fit = identify_px4_like_loop(ideal, rate_cfg.motor_time_constant_s)
        identified = np.array(fit.bandwidth_rad_s)
        logs['dfl_torque_inv_px4'] = run('c_dfl_a_torque_model_loop_inverse_px4', DflController(
            params, 'a', rate_loop_bandwidth_rad_s=identified), rate_cfg, out)
        logs['dfl_rate_id_px4'] = run('c_dfl_a_rate_model_identified_px4', DflController(
            params, 'a', rotation_model='rate', rate_loop_bandwidth_rad_s=identified), rate_cfg,
            out)
    robust = run_robust_table(ideal, out, progress, args.jobs) if 'd' in sections else {}
    progress.close()

    print()
    if logs:
        print('(a) RMS errors after 3 s (aggressive reference, ideal actuators)')
        print(f'  {"output":<12s} {"HC^a":>10s} {"DFL^a":>10s}')
        for name in NAMES:
            print(f'  {name:<12s} {logs["hc"].metrics.rms_error[name]:10.2e} '
                  f'{logs["dfl"].metrics.rms_error[name]:10.2e}')
        print('(b) SE(3) peers (tether unmodelled) vs DFL^a')
        dfl_pos = position_rms_m(logs['dfl'])
        print(f'  DFL^a position RMS {dfl_pos:.3e} m, tension RMS error '
              f'{logs["dfl"].metrics.rms_error["link_force"]:.3e} N')
        for key, label in (('rotorpy', 'RotorPy SE3Control'), ('se3', 'in-file SE(3)')):
            if key in logs:
                peer_pos = position_rms_m(logs[key])
                print(f'  {label:<19s} position RMS {peer_pos:.3e} m (x{peer_pos / dfl_pos:.3g}'
                      f' DFL^a), tension RMS error '
                      f'{logs[key].metrics.rms_error["link_force"]:.3e} N')
        print('(c) rate-level output (PX4-like loop) vs torque level: max q RMS, f_L RMS')
        for key, label in (('hc_px4', 'HC^a'), ('dfl_px4', 'DFL^a torque model, 1 period'),
                           ('dfl_torque_inv_px4', 'DFL^a torque model, loop inverse (id.)'),
                           ('dfl_rate_px4', 'DFL^a rate model, K_w = kp'),
                           ('dfl_rate_id_px4', 'DFL^a rate model, K_w identified')):
            base = 'hc' if key == 'hc_px4' else 'dfl'
            print(f'  {label:<40s} q {q_rms(logs[key]):.2e} (torque level '
                  f'{q_rms(logs[base]):.2e}, x{q_rms(logs[key]) / q_rms(logs[base]):.3g}), f_L '
                  f'{logs[key].metrics.rms_error["link_force"]:.2e} N')
    if robust:
        print_robust_table(robust)
        print_inertia_rows(robust)
        plot_robust_ratios(robust, out / 'robust_ratios.png')
        print(f'row ratios plotted in {(out / "robust_ratios.png").resolve()}')
    if logs:
        print('(e) controller step time [us] (median / p99)')
        timed = [(logs[key], label) for key, label in (
            ('hc', 'HC^a'), ('dfl', 'DFL^a'), ('se3', 'in-file SE(3)'),
            ('rotorpy', 'RotorPy SE3Control'), ('dfl_rate_px4', 'DFL^a rate model'))
            if key in logs]
        timed = [(label, log.metrics.step_time_median_s, log.metrics.step_time_p99_s)
                 for log, label in timed]
        if robust:
            run = robust[('ideal', 'robust DFL^a')]
            timed.append(('robust DFL^a', run.step_time_median_s, run.step_time_p99_s))
        for label, median, p99 in timed:
            print(f'  {label:<18s} {1e6 * median:7.0f} / {1e6 * p99:7.0f}')
    if 'f' in sections:
        steady_error_check()
    print(f'PNG files in {out.resolve()}')


if __name__ == '__main__':
    main()
