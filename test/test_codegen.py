"""Generated C code of the real-time kernels against CasADi's interpreted functions.

Every kernel (the DFL law of each output set and rotation model, the observer's model of each
link actuator, the trajectory jets) is evaluated by both backends on seeded random inputs
(``numpy.random.default_rng``). Norm: the largest entry of ``|compiled - interpreted| /
max(1, |interpreted|)`` (absolute below 1, relative above, so E's entries of order 1e3 and
margins of order 1 are compared alike), at most 1e-12: both run the same IEEE operations in
the same order (the code is compiled without fused multiply-add), so they agree to the last
bit on this machine, and 1e-12 leaves room for another libm's last bit. Non-finite entries
must sit at the same places.

The fallback: with the compiler setting pointing to a missing executable and an empty cache,
the controllers and observers run on the interpreted backend and say so.
"""

from __future__ import annotations

import math
import os
import shutil

import casadi as ca
import numpy as np
import pytest

from tethered_uav_ros.control.base import PoleGains
from tethered_uav_ros.control.dfl import (JACOBI_SWEEPS, DflController, DflLimits, dfl_law,
                                          singular_values)
from tethered_uav_ros.control.extended_model import ExtendedModel, OUTPUT_SETS
from tethered_uav_ros.core import codegen
from tethered_uav_ros.core.codegen import CodegenSettings, Kernel
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.core.platform import PLATFORM_VECTOR_SIZE, PlatformState
from tethered_uav_ros.core.symbolic import model_constant_vector
from tethered_uav_ros.core.trajectories import SetpointSchedule, _jet_function
from tethered_uav_ros.estimation.attitude import so3_exp
from tethered_uav_ros.estimation.hgo import (GeneralObserver, GeneralObserverConfig,
                                             OBSERVER_MODEL_INPUTS, observer_model_function)

TOLERANCE = 1e-12
CONFIG_OF_OUTPUT = {'a': 'cable', 'b': 'cable', 'c': 'passive_leash', 'fixed': 'fixed_cable'}
NO_COMPILER = '/nonexistent/bin/cc'

pytestmark = pytest.mark.skipif(shutil.which('cc') is None and shutil.which('gcc') is None,
                                reason='no C compiler on this machine: nothing to compare')


@pytest.fixture(scope='module')
def compiled_settings(tmp_path_factory) -> CodegenSettings:
    """A cache of this test module's own, so the libraries are built by this run."""
    return CodegenSettings(cache_dir=str(tmp_path_factory.mktemp('codegen_cache')))


INTERPRETED = CodegenSettings(enabled=False)


def mixed_error(compiled: np.ndarray, interpreted: np.ndarray) -> float:
    """The module docstring's norm; non-finite entries must coincide."""
    assert np.array_equal(np.isfinite(compiled), np.isfinite(interpreted))
    finite = np.isfinite(interpreted)
    return float(np.max(np.abs(compiled[finite] - interpreted[finite])
                        / np.maximum(1.0, np.abs(interpreted[finite])), initial=0.0))


def random_rotation(rng) -> np.ndarray:
    return so3_exp(rng.normal(0.0, 0.6, 3))


def random_platform_vector(rng) -> np.ndarray:
    vector = rng.normal(0.0, 0.3, PLATFORM_VECTOR_SIZE)
    vector[3:12] = random_rotation(rng).reshape(-1, order='F')
    return vector


def law_input(law, params, rng) -> np.ndarray:
    """A law input near the operating region: random state, platform, reference, gains."""
    part = law.inputs.slices()
    x = np.zeros(law.inputs.size)
    nc = part['state'].stop - part['state'].start - 18
    state = np.concatenate(([rng.uniform(1.0, 3.0), rng.uniform(0.2, 1.2),
                             rng.uniform(-0.6, 0.6)], rng.normal(0.0, 0.3, 3),
                            random_rotation(rng).reshape(-1, order='F'),
                            rng.normal(0.0, 0.5, 3), [rng.uniform(10.0, 25.0)],
                            rng.normal(0.0, 2.0, nc - 1)))
    x[part['state']] = state
    x[part['platform']] = random_platform_vector(rng)
    x[part['model']] = model_constant_vector(params)
    x[part['rate_loop_bandwidth']] = rng.uniform(5.0, 25.0, 3)
    x[part['reference']] = rng.normal(0.0, 0.3, part['reference'].stop
                                      - part['reference'].start)
    x[part['gains']] = rng.uniform(0.1, 30.0, part['gains'].stop - part['gains'].start)
    x[part['virtual_input_offset']] = rng.normal(0.0, 0.1, part['virtual_input_offset'].stop
                                                 - part['virtual_input_offset'].start)
    # thrust min/max, torque, rate and winch bounds, max cond(E); then the guards.
    x[part['limits']] = [0.5, rng.uniform(15.0, 40.0), rng.uniform(0.1, 20.0),
                         rng.uniform(1.0, 60.0), rng.uniform(1.0, 30.0), 1e7]
    x[part['guards']] = 0.05
    x[part['dt']] = rng.uniform(1e-3, 2e-2)
    x[part['previous_ubar']] = rng.normal(0.0, 1.0, part['previous_ubar'].stop
                                          - part['previous_ubar'].start)
    x[part['has_previous']] = float(rng.integers(0, 2))
    return x


def evaluate(kernel: Kernel, x: np.ndarray) -> np.ndarray:
    kernel.input[:] = x
    return kernel().copy()


@pytest.mark.parametrize('output', sorted(OUTPUT_SETS))
@pytest.mark.parametrize('rotation_model', ['torque', 'rate'])
def test_generated_law_equals_interpreted(output, rotation_model, compiled_settings):
    law = dfl_law(output, rotation_model)
    compiled = Kernel(law.function, compiled_settings)
    interpreted = Kernel(law.function, INTERPRETED)
    assert (compiled.backend, interpreted.backend) == ('compiled', 'interpreted')
    params = load_system_params(config_path(CONFIG_OF_OUTPUT[output]))
    rng = np.random.default_rng(100 + len(output) + len(rotation_model))
    worst, saturated = 0.0, 0
    out = law.outputs.slices()
    for _ in range(200):
        x = law_input(law, params, rng)
        a, b = evaluate(compiled, x), evaluate(interpreted, x)
        worst = max(worst, mixed_error(a, b))
        saturated += int(b[out['thrust_saturated']][0] or b[out['rotation_saturated']][0])
    assert worst <= TOLERANCE, worst
    # The random limits make the clamps act in some samples: both branches are compared.
    assert 0 < saturated < 200


@pytest.mark.parametrize('mode', ['active', 'passive', 'fixed'])
def test_generated_observer_model_equals_interpreted(mode, compiled_settings):
    function = observer_model_function(mode)
    compiled, interpreted = Kernel(function, compiled_settings), Kernel(function, INTERPRETED)
    assert compiled.backend == 'compiled'
    part = OBSERVER_MODEL_INPUTS.slices()
    params = load_system_params(config_path({'active': 'cable', 'passive': 'passive_leash',
                                             'fixed': 'fixed_cable'}[mode]))
    rng = np.random.default_rng(7)
    worst = 0.0
    for k in range(200):
        x = np.zeros(OBSERVER_MODEL_INPUTS.size)
        x[part['q']] = [rng.uniform(1.0, 3.0), rng.uniform(0.2, 1.2), rng.uniform(-0.6, 0.6)]
        x[part['q_dot']] = rng.normal(0.0, 0.3, 3)
        x[part['rotation']] = random_rotation(rng).reshape(-1)
        # Every tenth sample exercises the small-angle branch of the attitude prediction.
        x[part['rate']] = rng.normal(0.0, 1e-9 if k % 10 == 0 else 1.0, 3)
        x[part['dt']] = rng.uniform(0.0, 0.02)
        x[part['thrust']], x[part['winch']] = rng.uniform(5.0, 30.0), rng.normal(0.0, 5.0)
        x[part['platform']] = random_platform_vector(rng)
        x[part['model']] = model_constant_vector(params)
        worst = max(worst, mixed_error(evaluate(compiled, x), evaluate(interpreted, x)))
    assert worst <= TOLERANCE, worst


def test_generated_trajectory_jets_equal_interpreted(compiled_settings):
    function = _jet_function(5)
    compiled, interpreted = Kernel(function, compiled_settings), Kernel(function, INTERPRETED)
    assert compiled.backend == 'compiled'
    rng = np.random.default_rng(3)
    worst = max(mixed_error(evaluate(compiled, x), evaluate(interpreted, x))
                for x in rng.normal(0.0, 10.0, (100, compiled.input.size)))
    assert worst <= TOLERANCE, worst


def test_law_model_part_equals_the_extended_model_function(compiled_settings):
    """The law's packed ``[b; vec E; xi; margins]`` (constants as inputs) equals the
    extended model's function with the constants bound (folded into the graph): the same
    expressions up to the rounding of the folding, 1e-12 in the module's norm."""
    for output in sorted(OUTPUT_SETS):
        params = load_system_params(config_path(CONFIG_OF_OUTPUT[output]))
        model = ExtendedModel(params, output, 'rate', [9.0, 9.0, 8.5])
        law = dfl_law(output, 'rate')
        kernel = Kernel(law.function, compiled_settings)
        part, out = law.inputs.slices(), law.outputs.slices()
        rng = np.random.default_rng(11)
        for _ in range(20):
            x = law_input(law, params, rng)
            x[part['rate_loop_bandwidth']] = [9.0, 9.0, 8.5]
            packed = evaluate(kernel, x)[out['packed']]
            expected = np.asarray(model.function(x[part['state']],
                                                 x[part['platform']])).reshape(-1)
            assert mixed_error(packed, expected) <= TOLERANCE


def test_jacobi_singular_values_match_lapack():
    """cond(E) of the generated law (one-sided Jacobi, JACOBI_SWEEPS sweeps) against
    LAPACK's SVD on random 4x4 and 5x5 matrices with condition numbers up to 1e8: LAPACK's
    own error is cond * eps ~ 1e-8 relative, so 1e-6 shows convergence."""
    rng = np.random.default_rng(5)
    for n in (4, 5):
        symbol = ca.SX.sym('m', n, n)
        values = ca.Function('sv', [symbol], [ca.vertcat(*singular_values(symbol,
                                                                          JACOBI_SWEEPS))])
        for _ in range(200):
            u, _ = np.linalg.qr(rng.normal(size=(n, n)))
            v, _ = np.linalg.qr(rng.normal(size=(n, n)))
            sigma = np.logspace(0.0, -rng.uniform(0.0, 8.0), n)
            rng.shuffle(sigma)
            matrix = u @ np.diag(sigma) @ v.T * 10.0 ** rng.uniform(-3.0, 3.0)
            found = np.sort(np.asarray(values(matrix)).reshape(-1))
            np.testing.assert_allclose(found[-1] / found[0], np.linalg.cond(matrix), rtol=1e-6)


def test_missing_compiler_runs_interpreted_and_says_so(tmp_path):
    settings = CodegenSettings(compiler=NO_COMPILER, cache_dir=str(tmp_path / 'empty'))
    params = load_system_params(config_path('cable'))
    controller = DflController(params, 'a', rotation_model='rate',
                               rate_loop_bandwidth_rad_s=[9.0, 9.0, 8.5], codegen=settings)
    assert controller.backend == 'interpreted'
    assert 'no C compiler' in controller.backend_reason
    assert NO_COMPILER in controller.backend_reason
    observer = GeneralObserver(params, GeneralObserverConfig(), codegen=settings)
    assert observer.backend == 'interpreted' and 'no C compiler' in observer.backend_reason
    # The interpreted controller computes the compiled one's command.
    compiled = DflController(params, 'a', rotation_model='rate',
                             rate_loop_bandwidth_rad_s=[9.0, 9.0, 8.5],
                             codegen=CodegenSettings(cache_dir=str(tmp_path / 'full')))
    assert compiled.backend == 'compiled'
    names = OUTPUT_SETS['a']
    reference = SetpointSchedule(names, [2.0, 0.8, 0.1, 3.0, 0.2]).append(
        0.0, [2.3, 0.9, 0.0, 4.0, 0.0], 4.0)
    platform = PlatformState.static()
    nominal = FlatnessMap(params, 'a').evaluate(flat_outputs_from_trajectory(reference, 1.0),
                                                platform)
    for c in (controller, compiled):
        c.engage(1.0, nominal.state, platform, nominal.link_force, nominal.inputs.thrust_n)
    for k in range(5):
        t = 1.0 + 0.004 * k
        flat = flat_outputs_from_trajectory(reference, t)
        a = controller.update(t, nominal.state, platform, flat, 0.004)
        b = compiled.update(t, nominal.state, platform, flat, 0.004)
        assert a.status == b.status == 'tracking'
        np.testing.assert_allclose(a.body_rates_flu, b.body_rates_flu, rtol=0, atol=1e-12)
        assert abs(a.thrust_rate_n_s - b.thrust_rate_n_s) <= 1e-12 * max(
            1.0, abs(b.thrust_rate_n_s))


def test_environment_settings_and_disabled_code_generation():
    settings = CodegenSettings.from_environment({codegen.ENV_COMPILER: NO_COMPILER,
                                                 codegen.ENV_CACHE: '/tmp/x'})
    assert settings.compiler_path() is None and str(settings.cache_path()) == '/tmp/x'
    assert not CodegenSettings.from_environment({codegen.ENV_MODE: 'off'}).enabled
    with pytest.raises(ValueError, match='TETHERED_UAV_ROS_CODEGEN'):
        CodegenSettings.from_environment({codegen.ENV_MODE: 'fast'})
    kernel = Kernel(_jet_function(1), CodegenSettings(enabled=False))
    assert kernel.backend == 'interpreted' and 'disabled' in kernel.backend_reason


def test_failing_compiler_and_broken_library_fall_back(tmp_path):
    failing = shutil.which('false')
    kernel = Kernel(_jet_function(2), CodegenSettings(compiler=failing,
                                                      cache_dir=str(tmp_path / 'a')))
    assert kernel.backend == 'interpreted' and 'exited 1' in kernel.backend_reason
    # A truncated library in the cache (e.g. a full disk) is rebuilt once.
    directory = tmp_path / 'b'
    directory.mkdir()
    function = _jet_function(3)
    key = codegen.cache_key(codegen.generated_source(function), codegen.DEFAULT_FLAGS)
    library = directory / f'{function.name()}-{key[:16]}.so'
    library.write_bytes(b'\x7fELF truncated')
    kernel = Kernel(function, CodegenSettings(cache_dir=str(directory)))
    assert kernel.backend == 'compiled' and library.stat().st_size > 1000
    # A "compiler" that writes garbage: the library never loads, interpreted with the reason.
    fake = tmp_path / 'fake-cc'
    fake.write_text('#!/bin/sh\nwhile [ "$1" != -o ]; do shift; done\necho junk > "$2"\n')
    fake.chmod(0o755)
    kernel = Kernel(_jet_function(5), CodegenSettings(compiler=str(fake),
                                                      cache_dir=str(tmp_path / 'c')))
    assert kernel.backend == 'interpreted' and 'loading' in kernel.backend_reason


def test_cached_library_is_used_without_a_compiler(tmp_path):
    cache = str(tmp_path)
    first = Kernel(_jet_function(4), CodegenSettings(cache_dir=cache))
    assert first.backend == 'compiled'
    libraries = sorted(os.listdir(cache))
    assert len(libraries) == 1 and libraries[0].endswith('.so')
    second = Kernel(_jet_function(4), CodegenSettings(cache_dir=cache, compiler=NO_COMPILER))
    assert second.backend == 'compiled' and libraries[0] in second.backend_reason


def _controller(params, **kw) -> DflController:
    return DflController(params, 'a', rotation_model='rate',
                         rate_loop_bandwidth_rad_s=[9.0, 9.0, 8.5], **kw)


def _steps(controller, reference, params, count=20):
    platform = PlatformState.static()
    nominal = FlatnessMap(params, 'a').evaluate(flat_outputs_from_trajectory(reference, 0.5),
                                                platform)
    state = nominal.state
    controller.engage(0.5, state, platform, nominal.link_force, nominal.inputs.thrust_n)
    commands = []
    for k in range(count):
        t = 0.5 + 0.004 * k
        commands.append(controller.update(t, state, platform,
                                          flat_outputs_from_trajectory(reference, t), 0.004))
    return commands


def _reference():
    names = OUTPUT_SETS['a']
    return SetpointSchedule(names, [2.0, 0.8, 0.1, 3.0, 0.2]).append(
        0.0, [2.4, 0.95, -0.1, 4.0, 0.3], 3.0)


def test_live_gains_limits_and_offset_need_no_new_code(compiled_settings):
    """Changing poles or limits on a running controller equals building one with them
    (bit for bit: same kernel, same inputs), and reuses the loaded library."""
    params = load_system_params(config_path('cable'))
    poles = PoleGains.uniform(OUTPUT_SETS['a'], (-1.0, -2.0, -3.0, -4.0), (-2.0, -5.0))
    limits = DflLimits.from_params(params, body_rate_max_rad_s=0.05)
    fresh = _steps(_controller(params, gains=poles, limits=limits, codegen=compiled_settings),
                   _reference(), params)
    changed = _controller(params, codegen=compiled_settings)
    reason = changed.backend_reason
    changed.gains, changed.limits = poles, limits
    live = _steps(changed, _reference(), params)
    assert changed.backend_reason == reason
    assert any(c.status == 'saturated' for c in live)
    for a, b in zip(fresh, live):
        assert a.status == b.status
        np.testing.assert_array_equal(a.body_rates_flu, b.body_rates_flu)
        assert a.thrust_rate_n_s == b.thrust_rate_n_s
    with pytest.raises(ValueError, match='no poles'):
        changed.gains = PoleGains({'yaw': (-1.0, -2.0)})


def test_virtual_input_offset_enters_v():
    """An offset ``o`` on ``v`` (4.56) is the same as raising the reference's highest
    derivative ``y_d^(r)`` by ``o``."""
    params = load_system_params(config_path('cable'))
    offset = np.array([0.3, -0.2, 0.1, 0.5, -0.4])
    shifted = _controller(params)
    shifted.virtual_input_offset = offset
    plain = _controller(params)
    platform = PlatformState.static()
    reference = _reference()
    flat = flat_outputs_from_trajectory(reference, 0.7)
    nominal = FlatnessMap(params, 'a').evaluate(flat, platform)
    raised = dict(q=flat.q.copy(), force=flat.force.copy(), yaw=flat.yaw.copy())
    raised['q'][4] += offset[:3]
    raised['force'][2] += offset[3]
    raised['yaw'][2] += offset[4]
    raised_flat = type(flat)(**raised)
    for c in (shifted, plain):
        c.engage(0.7, nominal.state, platform, nominal.link_force, nominal.inputs.thrust_n)
    a = shifted.update(0.7, nominal.state, platform, flat, 0.004)
    b = plain.update(0.7, nominal.state, platform, raised_flat, 0.004)
    np.testing.assert_allclose(a.body_rates_flu, b.body_rates_flu, rtol=1e-12, atol=1e-15)
    assert a.thrust_accel_n_s2 == pytest.approx(b.thrust_accel_n_s2, rel=1e-12, abs=1e-12)
    with pytest.raises(ValueError, match='virtual_input_offset'):
        shifted.virtual_input_offset = [0.0, math.nan, 0.0, 0.0, 0.0]


def test_update_from_trajectory_equals_update_on_flat_outputs():
    params = load_system_params(config_path('cable'))
    reference = _reference()
    direct, via_flat = _controller(params), _controller(params)
    platform = PlatformState.static()
    nominal = FlatnessMap(params, 'a').evaluate(flat_outputs_from_trajectory(reference, 0.5),
                                                platform)
    for c in (direct, via_flat):
        c.engage(0.5, nominal.state, platform, nominal.link_force, nominal.inputs.thrust_n)
    for k in range(10):
        t = 0.5 + 0.004 * k
        a = direct.update_from_trajectory(t, nominal.state, platform, reference, 0.004)
        b = via_flat.update(t, nominal.state, platform,
                            flat_outputs_from_trajectory(reference, t), 0.004)
        np.testing.assert_array_equal(a.body_rates_flu, b.body_rates_flu)
        assert (a.thrust_n, a.thrust_rate_n_s, a.winch_force_n) == (
            b.thrust_n, b.thrust_rate_n_s, b.winch_force_n)
    with pytest.raises(ValueError, match="no channel 'yaw'"):
        direct.update_from_trajectory(1.0, nominal.state, platform,
                                      SetpointSchedule(OUTPUT_SETS['a'][:4], [2, 1, 0, 3]),
                                      0.004)


def test_prebuild_builds_every_kernel(compiled_settings):
    kernels = codegen.prebuild(compiled_settings)
    names = {kernel.name for kernel in kernels}
    assert {f'dfl_law_{o}_{r}' for o in OUTPUT_SETS for r in ('torque', 'rate')} <= names
    assert {f'observer_model_{m}' for m in ('active', 'passive', 'fixed')} <= names
    assert all(kernel.backend == 'compiled' for kernel in kernels), [
        (k.name, k.backend_reason) for k in kernels if k.backend != 'compiled']


def numpy_law(law, model: ExtendedModel, x: np.ndarray) -> dict | None:
    """The DFL step as it was written in numpy before the law was generated (LAPACK's LU
    solve and SVD condition number, the model's interpreted function, float clamps):
    an independent formulation of :func:`dfl_law`. ``None`` where it would hold."""
    from tethered_uav_ros.control.dfl import _clamped_polynomial
    from tethered_uav_ros.core.frames import wrap_angle
    part = {name: x[piece] for name, piece in law.inputs.slices().items()}
    s, n = part['state'], model.input_size
    packed = np.asarray(model.function(s, part['platform'])).reshape(-1)
    layout = model.layout
    b, e_matrix = packed[layout.b], packed[layout.e].reshape(n, n, order='F')
    tmin, tmax, torque_max, rate_max, winch_max, max_cond = part['limits']
    margin = min(float(np.min(packed[layout.margins] / part['guards'])),
                 max_cond / np.linalg.cond(e_matrix))
    if not margin >= 1.0:
        return None
    v, ref_at, gain_at = np.empty(n), 0, 0
    for i, (name, degree) in enumerate(zip(model.output_names, model.relative_degrees)):
        jet = part['reference'][ref_at:ref_at + degree + 1]
        error = jet[:degree] - packed[layout.xi[i]]
        if name == 'yaw':
            error[0] = wrap_angle(error[0])
        v[i] = jet[degree] + part['gains'][gain_at:gain_at + degree] @ error
        ref_at, gain_at = ref_at + degree + 1, gain_at + degree
    ubar = np.linalg.solve(e_matrix, v + part['virtual_input_offset'] - b)
    applied = 1.5 * ubar - 0.5 * part['previous_ubar'] if part['has_previous'][0] else ubar
    inertia = params_inertia = part['model'][4:13].reshape(3, 3, order='F')
    omega, dt = s[15:18], part['dt'][0]
    gyroscopic = np.cross(omega, inertia @ omega)
    w = applied[1:4]

    def clamp(rates):
        norm = float(np.linalg.norm(rates))
        return (rates * (rate_max / norm), True) if norm > rate_max else (rates, False)

    if model.rotation_model == 'torque':
        torque = np.clip(w, -torque_max, torque_max)
        rates, clamped = clamp(omega + np.linalg.solve(params_inertia, torque - gyroscopic) * dt)
        rotation_saturated = bool(np.any(torque != w)) or clamped
    else:
        rates, rotation_saturated = clamp(w)
        torque = inertia @ (part['rate_loop_bandwidth'] * (rates - omega)) + gyroscopic
    comp = s[18:]
    rate, accel, end, end_rate, thrust_saturated = _clamped_polynomial(
        comp[0], comp[1], applied[0], dt, tmin, tmax)
    result = dict(margin=margin, ubar=ubar, thrust_rate=rate, thrust_accel=accel,
                  thrust_saturated=float(thrust_saturated), body_rates=rates, torque=torque,
                  rotation_saturated=float(rotation_saturated), compensator=[end, end_rate])
    if model.compensator_size == 4:
        w_rate, w_accel, w_end, w_end_rate, winch_saturated = _clamped_polynomial(
            comp[2], comp[3], applied[4], dt, -winch_max, winch_max)
        result.update(winch_rate=w_rate, winch_accel=w_accel,
                      winch_saturated=float(winch_saturated))
        result['compensator'] += [w_end, w_end_rate]
    return result


@pytest.mark.parametrize('output', sorted(OUTPUT_SETS))
@pytest.mark.parametrize('rotation_model', ['torque', 'rate'])
def test_generated_law_reproduces_the_numpy_law(output, rotation_model, compiled_settings):
    """Tolerances: the solves differ (CasADi's QR vs LAPACK's LU), so the inputs agree to
    about cond(E) eps; over samples with cond(E) < 1e5 that is < 1e-11, and 1e-9 (mixed
    norm) leaves a margin. The margins agree to the condition numbers' 1e-6 (Jacobi vs
    LAPACK, test above). Saturation flags must be equal (random data never ties a bound)."""
    params = load_system_params(config_path(CONFIG_OF_OUTPUT[output]))
    law = dfl_law(output, rotation_model)
    kernel = Kernel(law.function, compiled_settings)
    model = ExtendedModel(params, output, rotation_model, [9.0, 9.0, 8.5])
    out = law.outputs.slices()
    rng = np.random.default_rng(20 + len(output))
    compared = 0
    for _ in range(300):
        x = law_input(law, params, rng)
        x[law.inputs.slices()['rate_loop_bandwidth']] = [9.0, 9.0, 8.5]
        expected = numpy_law(law, model, x)
        y = evaluate(kernel, x)
        if expected is None or y[out['condition_number']][0] > 1e5:
            continue
        assert y[out['finite']][0] == 1.0
        assert y[out['margin']][0] == pytest.approx(expected.pop('margin'), rel=1e-6)
        for name, value in expected.items():
            got = y[out[name]]
            if name.endswith('saturated'):
                assert got[0] == value, name
            else:
                assert mixed_error(got, np.atleast_1d(np.asarray(value, dtype=float))) \
                    <= 1e-9, name
        compared += 1
    assert compared > 100
