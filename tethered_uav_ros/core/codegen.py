"""Generated C code for the CasADi functions of the real-time paths, with the interpreted fallback.

A :class:`Kernel` evaluates a ``casadi.Function`` with one dense input vector and one dense
output vector on two numpy buffers it owns (:attr:`Kernel.input`, :attr:`Kernel.output`),
through ``casadi.Function.buffer`` (no conversion to ``casadi.DM`` per call). Two backends
give the same numbers (the generated code performs the virtual machine's operations in the
same order, without fused multiply-add; tested to 1e-12):

- ``'compiled'``: CasADi's C code generation (``casadi.CodeGenerator``) compiled once with the
  system C compiler into a shared library, loaded with ``casadi.external``; about 1 us of
  call overhead plus the arithmetic.
- ``'interpreted'``: the same function in CasADi's virtual machine. It is used when code
  generation is off, no compiler is found, the compilation fails, the library does not
  load (a cached one that does not is rebuilt once first), or the loaded library disagrees
  with the interpreted function at a self-test point;
  :attr:`Kernel.backend_reason` says which, so a node can report it.

Cache: the libraries live in ``$TETHERED_UAV_ROS_CODEGEN_CACHE``, else
``$XDG_CACHE_HOME/tethered_uav_ros/codegen``, else ``~/.cache/tethered_uav_ros/codegen``, named
``<function>-<key>.so`` with ``key`` the SHA-256 of the generated source, the CasADi version
and the compiler flags: a changed model or law is a new file, an unchanged one is built once
per machine (at first use, or by :func:`main` from ``scripts/setup_venv.sh``). A library is
compiled under a temporary name in the cache directory and renamed into place, so processes
building the same kernel at the same time never load a half-written file. The functions of
this package keep their numbers (model parameters, gains, limits) as inputs, so a changed
parameter never needs a new library.

Settings (:class:`CodegenSettings`, by default from the environment): ``TETHERED_UAV_ROS_CC``
the compiler (default: the first of ``cc``, ``gcc``, ``clang`` on ``PATH``),
``TETHERED_UAV_ROS_CODEGEN=off`` the interpreted backend everywhere.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

ENV_COMPILER = 'TETHERED_UAV_ROS_CC'
ENV_CACHE = 'TETHERED_UAV_ROS_CODEGEN_CACHE'
ENV_MODE = 'TETHERED_UAV_ROS_CODEGEN'
BACKENDS = ('compiled', 'interpreted')
#: Compilers tried in this order when ``TETHERED_UAV_ROS_CC`` is not set.
DEFAULT_COMPILERS = ('cc', 'gcc', 'clang')
#: ``-ffp-contract=off``: no fused multiply-add, so the compiled results stay those of the
#: interpreted function (FMA would change the rounding even on targets that have it).
DEFAULT_FLAGS = ('-O2', '-ffp-contract=off')
#: Self-test tolerance between the loaded library and the interpreted function (relative to
#: ``max(1, |value|)``): both perform the same IEEE operations, so they agree to the last
#: bit on this machine; 1e-12 leaves room for a libm that rounds differently.
SELF_TEST_TOLERANCE = 1e-12
#: Modules with a ``prebuild_kernels(settings)`` function, built by :func:`main`. Named, not
#: imported, so that the core does not depend on the controllers and observers.
PREBUILD_MODULES = ('tethered_uav_ros.core.trajectories', 'tethered_uav_ros.control.dfl',
                    'tethered_uav_ros.estimation.hgo', 'tethered_uav_ros.estimation.disturbance')


@dataclass(frozen=True)
class CodegenSettings:
    """Where and how kernels are compiled.

    Attributes:
        enabled: ``False`` selects the interpreted backend without trying to compile.
        compiler: the C compiler (a name on ``PATH`` or a path); ``None``: the first of
            :data:`DEFAULT_COMPILERS` found.
        cache_dir: directory of the compiled libraries; ``None``: the module docstring's
            default.
        flags: compiler flags (``-shared -fPIC`` and ``-lm`` are always added).
        timeout_s: longest compilation [s] before the interpreted backend is used.
    """

    enabled: bool = True
    compiler: str | None = None
    cache_dir: str | None = None
    flags: tuple = DEFAULT_FLAGS
    timeout_s: float = 300.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f'CodegenSettings.enabled={self.enabled!r}: must be a bool')
        for name in ('compiler', 'cache_dir'):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (str, os.PathLike))
                                      or not str(value)):
                raise ValueError(f'CodegenSettings.{name}={value!r}: must be a non-empty path '
                                 'or None')
        flags = tuple(self.flags)
        if not all(isinstance(flag, str) and flag for flag in flags):
            raise ValueError(f'CodegenSettings.flags={self.flags!r}: must be non-empty strings')
        object.__setattr__(self, 'flags', flags)
        if not (isinstance(self.timeout_s, (int, float)) and self.timeout_s > 0.0):
            raise ValueError(f'CodegenSettings.timeout_s={self.timeout_s!r}: must be > 0 s')

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None) -> 'CodegenSettings':
        """Settings from ``TETHERED_UAV_ROS_CODEGEN``, ``_CC`` and ``_CODEGEN_CACHE``."""
        env = os.environ if environ is None else environ
        mode = env.get(ENV_MODE, 'auto').strip().lower() or 'auto'
        if mode not in ('auto', 'off'):
            raise ValueError(f'{ENV_MODE}={mode!r}: must be auto or off')
        return cls(enabled=mode == 'auto', compiler=env.get(ENV_COMPILER) or None,
                   cache_dir=env.get(ENV_CACHE) or None)

    def compiler_path(self) -> str | None:
        """The compiler's executable, or ``None`` when it cannot be found."""
        names = DEFAULT_COMPILERS if self.compiler is None else (str(self.compiler),)
        for name in names:
            found = shutil.which(name)
            if found:
                return found
        return None

    def cache_path(self) -> Path:
        """The cache directory (module docstring)."""
        if self.cache_dir is not None:
            return Path(self.cache_dir).expanduser()
        base = os.environ.get('XDG_CACHE_HOME') or os.path.join(Path.home(), '.cache')
        return Path(base) / 'tethered_uav_ros' / 'codegen'


@dataclass(frozen=True)
class VectorLayout:
    """Named consecutive pieces of a flat vector: ``((name, size), ...)``."""

    entries: tuple

    def __post_init__(self) -> None:
        entries = tuple((str(name), int(size)) for name, size in self.entries)
        names = [name for name, _ in entries]
        if len(set(names)) != len(names) or any(size < 0 for _, size in entries):
            raise ValueError(f'VectorLayout{entries!r}: names must be unique and sizes >= 0')
        object.__setattr__(self, 'entries', entries)

    @property
    def size(self) -> int:
        """Total length."""
        return sum(size for _, size in self.entries)

    def slices(self) -> dict:
        """``name -> slice`` into the vector."""
        out, start = {}, 0
        for name, size in self.entries:
            out[name] = slice(start, start + size)
            start += size
        return out

    def split(self, vector) -> dict:
        """``name -> piece`` of a vector (numpy array or CasADi column)."""
        return {name: vector[piece] for name, piece in self.slices().items()}


def generated_source(function: ca.Function) -> str:
    """The C code CasADi generates for ``function`` (one translation unit, no header)."""
    generator = ca.CodeGenerator(f'{function.name()}.c', {'with_header': False,
                                                          'casadi_real': 'double'})
    generator.add(function)
    return generator.dump()


def cache_key(source: str, flags: Sequence[str]) -> str:
    """SHA-256 of the generated source, the CasADi version and the flags."""
    digest = hashlib.sha256()
    for part in (source, ca.__version__, '\0'.join(flags)):
        digest.update(part.encode())
        digest.update(b'\0')
    return digest.hexdigest()


class CompileError(RuntimeError):
    """The C compiler failed or is missing; the message is the reason the kernel reports."""


def compile_library(source: str, name: str, settings: CodegenSettings) -> Path:
    """The cached library of ``source`` (compiled now if absent); :class:`CompileError`."""
    key = cache_key(source, settings.flags)
    directory = settings.cache_path()
    target = directory / f'{name}-{key[:16]}.so'
    if target.is_file():
        return target
    compiler = settings.compiler_path()
    if compiler is None:
        wanted = settings.compiler or ', '.join(DEFAULT_COMPILERS)
        raise CompileError(f'no C compiler found ({wanted}; set {ENV_COMPILER})')
    try:
        directory.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=f'.{name}-', dir=directory))
    except OSError as exc:
        raise CompileError(f'cache directory {directory} is not writable: {exc}') from exc
    try:
        source_path, library = work / f'{name}.c', work / f'{name}.so'
        source_path.write_text(source)
        command = [compiler, *settings.flags, '-shared', '-fPIC', '-o', str(library),
                   str(source_path), '-lm']
        try:
            result = subprocess.run(command, capture_output=True, text=True,
                                    stdin=subprocess.DEVNULL, timeout=settings.timeout_s)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise CompileError(f'{compiler} failed: {exc}') from exc
        if result.returncode != 0:
            tail = (result.stderr or result.stdout).strip().splitlines()[-3:]
            raise CompileError(f'{compiler} exited {result.returncode}: ' + ' | '.join(tail))
        os.replace(library, target)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return target


def _self_test(function: ca.Function, compiled: ca.Function) -> str:
    """Empty when both agree at a deterministic point, else the reason they do not."""
    point = np.random.default_rng(0).uniform(0.5, 1.5, function.size1_in(0))
    results = []
    for candidate in (function, compiled):
        out = np.zeros(function.size1_out(0))
        buffer, evaluate = candidate.buffer()
        buffer.set_arg(0, memoryview(point))
        buffer.set_res(0, memoryview(out))
        evaluate()
        results.append(out)
    want, got = results
    same_nan = np.array_equal(np.isnan(want), np.isnan(got))
    finite = np.isfinite(want) & np.isfinite(got)
    error = np.abs(got - want)[finite] / np.maximum(1.0, np.abs(want[finite]))
    if not same_nan or (error.size and error.max() > SELF_TEST_TOLERANCE) \
            or not np.array_equal(np.isinf(want), np.isinf(got)):
        return 'the compiled library disagrees with the interpreted function (self-test)'
    return ''


_LOADED: dict = {}
_LOCK = threading.Lock()


def _compiled_backend(function: ca.Function, settings: CodegenSettings) -> tuple:
    """``(function, backend, reason)`` of the compiled library, or the interpreted fallback.

    A cached library that cannot be loaded (e.g. truncated by a full disk) is removed and
    built again, once.
    """
    source = generated_source(function)
    rebuilt = False
    while True:
        try:
            library = compile_library(source, function.name(), settings)
        except CompileError as exc:
            return function, 'interpreted', str(exc)
        try:
            compiled = ca.external(function.name(), str(library))
        except RuntimeError as exc:
            if not rebuilt:
                library.unlink(missing_ok=True)
                rebuilt = True
                continue
            return function, 'interpreted', (f'loading the compiled library {library} '
                                             f'failed: {str(exc).strip().splitlines()[-1]}')
        problem = _self_test(function, compiled)
        if problem:
            return function, 'interpreted', problem
        return compiled, 'compiled', f'generated C code in {library}'


def _backend(function: ca.Function, settings: CodegenSettings) -> tuple:
    """``(evaluated function, backend, reason)``, cached per function and settings."""
    key = (id(function), settings)
    with _LOCK:
        if key in _LOADED:
            return _LOADED[key][1:]
        if not settings.enabled:
            result = (function, 'interpreted', f'code generation disabled ({ENV_MODE}=off or '
                      'CodegenSettings.enabled=False)')
        else:
            result = _compiled_backend(function, settings)
        # The function itself is kept in the entry so that its id is not reused.
        _LOADED[key] = (function,) + result
        return result


class KernelBacked:
    """``backend`` and ``backend_reason`` of an object that evaluates its model with a kernel.

    The object keeps its :class:`Kernel` as ``self._kernel`` (the DFL law, the general
    observer); a node reports both on ``/diagnostics``.
    """

    _kernel: 'Kernel'

    @property
    def backend(self) -> str:
        """``'compiled'`` (generated C code) or ``'interpreted'`` (CasADi's virtual machine)."""
        return self._kernel.backend

    @property
    def backend_reason(self) -> str:
        """Why :attr:`backend` is used (the library, or why it could not be compiled)."""
        return self._kernel.backend_reason


class Kernel:
    """One ``casadi.Function`` ``x -> y`` (dense column vectors) on preallocated buffers.

    Write the input into :attr:`input` in place (never rebind it), call the kernel, read
    :attr:`output` (overwritten by the next call). Not thread-safe: one kernel per user.

    Args:
        function: one dense column input, one dense column output.
        settings: :class:`CodegenSettings`; ``None``: :meth:`CodegenSettings.from_environment`.
    """

    def __init__(self, function: ca.Function, settings: CodegenSettings | None = None) -> None:
        if function.n_in() != 1 or function.n_out() != 1:
            raise ValueError(f'Kernel({function.name()}): needs one input and one output, '
                             f'got {function.n_in()} and {function.n_out()}')
        for kind, sparsity in (('input', function.sparsity_in(0)),
                               ('output', function.sparsity_out(0))):
            if not sparsity.is_dense() or sparsity.size2() != 1:
                raise ValueError(f'Kernel({function.name()}): the {kind} must be a dense '
                                 f'column, got {sparsity.size1()}x{sparsity.size2()} with '
                                 f'{sparsity.nnz()} entries')
        settings = CodegenSettings.from_environment() if settings is None else settings
        self.function = function
        self.input = np.zeros(function.size1_in(0))
        self.output = np.zeros(function.size1_out(0))
        evaluated, self.backend, self.backend_reason = _backend(function, settings)
        self._buffer, self._evaluate = evaluated.buffer()
        self._buffer.set_arg(0, memoryview(self.input))
        self._buffer.set_res(0, memoryview(self.output))

    @property
    def name(self) -> str:
        """The function's name."""
        return self.function.name()

    def __call__(self) -> np.ndarray:
        """Evaluate :attr:`input` into :attr:`output` and return :attr:`output`."""
        self._evaluate()
        return self.output


def prebuild(settings: CodegenSettings | None = None) -> list:
    """Build (or find in the cache) every kernel of :data:`PREBUILD_MODULES`."""
    settings = CodegenSettings.from_environment() if settings is None else settings
    kernels = []
    for module in PREBUILD_MODULES:
        kernels.extend(importlib.import_module(module).prebuild_kernels(settings))
    return kernels


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: build every kernel into the cache and print each one's backend."""
    parser = argparse.ArgumentParser(
        description='Compile the generated C code of the controllers and observers into the '
                    'cache (scripts/setup_venv.sh runs this once per source change).')
    parser.parse_args(argv)
    settings = CodegenSettings.from_environment()
    print(f'codegen: cache {settings.cache_path()}, compiler {settings.compiler_path()}',
          flush=True)
    kernels = prebuild(settings)
    for kernel in kernels:
        print(f'  {kernel.name:<28s} {kernel.backend:<11s} {kernel.backend_reason}')
    compiled = sum(kernel.backend == 'compiled' for kernel in kernels)
    print(f'codegen: {compiled} of {len(kernels)} kernels compiled')
    return 0


if __name__ == '__main__':
    sys.exit(main())
