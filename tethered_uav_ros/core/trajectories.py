"""Reference trajectories of the flat outputs, with time derivatives up to the 4th order.

The flatness maps of Sect. 4.4 give the nominal state and inputs as algebraic functions of the
flat output and a finite number of its derivatives, (4.22)-(4.23). Following the chain
(4.19)-(4.21): the configuration ``q = (l, phi, delta)`` enters the thrust vector (4.21) through
``q''``, the body rates through its derivative and the body torque through the next one, so
``(l, phi, delta)`` is needed up to its **4th** derivative; ``f_L`` (y^a), ``theta_A`` (y^b,
Sect. 4.4.2) and the yaw ``psi`` (the ``eta_i`` of the chapter) enter the thrust vector
directly and are needed up to their **2nd** derivative. Every trajectory here therefore returns
the jet ``[y, y', y'', y''', y'''']`` of each channel and is C^4 in time everywhere, including
where it starts from or comes back to rest, so the feed-forward of the tracking controllers
(Sect. 4.6) never sees a jump.

Channels are named like the shared topics (``link_length`` [m], ``elevation`` [rad],
``azimuth`` [rad], ``link_force`` [N], ``thrust_angle`` [rad], ``yaw`` [rad]); the classes do
not restrict the names. Time is in seconds; ``[t_start, t_end]`` is the interval over which a
trajectory is specified (infinite for periodic or constant ones) and outside it every channel
holds its boundary value with zero derivatives.

Evaluation: the polynomial pieces (:class:`WaypointSpline`, :class:`SetpointSchedule`) are
evaluated by Horner's rule on tables of derivative coefficients built once per piece
(:func:`_derivative_table`), vectorised in numpy for many times and, for one time (the
controllers' path), in generated code (:class:`_JetEvaluator`, a
:class:`~tethered_uav_ros.core.codegen.Kernel`) that performs the same operations in the same
order, so both return the same numbers.

No ROS import.
"""

from __future__ import annotations

import functools
import math
import threading
import weakref
from abc import ABC, abstractmethod
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Protocol, runtime_checkable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import make_interp_spline

from tethered_uav_ros.core.codegen import CodegenSettings, Kernel

MAX_ORDER = 4
"""Highest derivative returned: the 4th of ``(l, phi, delta)`` needed by (4.22)-(4.23)."""

SPLINE_DEGREE = 9
"""Degree of :class:`WaypointSpline`: the lowest odd degree whose ``k - 1 = 8`` boundary
conditions can pin the 1st..4th derivatives to zero at both ends."""

_TAU = 2.0 * math.pi


@runtime_checkable
class Trajectory(Protocol):
    """A reference for named channels with derivatives up to :data:`MAX_ORDER`."""

    @property
    def names(self) -> tuple[str, ...]:
        """Channel names, one per column of the returned jets."""

    @property
    def t_start(self) -> float:
        """Start of the specified interval [s] (may be ``-inf``)."""

    @property
    def t_end(self) -> float:
        """End of the specified interval [s] (may be ``inf``)."""

    def evaluate(self, t: float, order: int = MAX_ORDER) -> np.ndarray:
        """Jet at time ``t`` [s]: shape ``(order + 1, n_channels)``, row k = k-th derivative."""

    def evaluate_many(self, ts: ArrayLike, order: int = MAX_ORDER) -> np.ndarray:
        """Jets at times ``ts`` [s]: shape ``(len(ts), order + 1, n_channels)``."""


# ---------------------------------------------------------------------------------------------
# Validation helpers: every error names the field, the offending value and the rule.
# ---------------------------------------------------------------------------------------------


def _check_names(field_name: str, names: Iterable[str]) -> tuple[str, ...]:
    if isinstance(names, str):
        raise ValueError(f"{field_name}={names!r}: must be a sequence of names, not one string")
    result = tuple(names)
    if not result:
        raise ValueError(f"{field_name}={result!r}: must contain at least one channel name")
    for name in result:
        if not isinstance(name, str) or not name:
            raise ValueError(f"{field_name}={result!r}: every name must be a non-empty str, "
                             f"got {name!r}")
    if len(set(result)) != len(result):
        duplicates = sorted({n for n in result if result.count(n) > 1})
        raise ValueError(f"{field_name}={result!r}: names must be unique, "
                         f"duplicated {duplicates}")
    return result


def _check_scalar(field_name: str, value: float) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{field_name}={value!r}: must be a real number, not a bool")
    try:
        result = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{field_name}={value!r}: must be a real number") from None
    if not math.isfinite(result):
        raise ValueError(f"{field_name}={value!r}: must be finite")
    return result


def _check_duration(value: float, what: str) -> float:
    """A finite duration > 0 [s]; ``what`` a zero length would be (named in the error)."""
    duration = _check_scalar("duration", value)
    if duration <= 0.0:
        raise ValueError(f"duration={value!r}: must be > 0 (a zero-length {what})")
    return duration


def _check_vector(field_name: str, value: ArrayLike, n: int, *,
                  allow_nan: bool = False) -> np.ndarray:
    """A read-only float copy of shape ``(n,)``; a scalar is broadcast to every channel."""
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{field_name}={value!r}: must be numeric") from None
    if array.ndim == 0:
        array = np.full(n, float(array))
    if array.shape != (n,):
        raise ValueError(f"{field_name}={value!r}: must have shape ({n},) (one entry per "
                         f"channel) or be a scalar, got shape {array.shape}")
    bad = np.isinf(array) if allow_nan else ~np.isfinite(array)
    if np.any(bad):
        rule = "must be finite or NaN" if allow_nan else "must be finite"
        raise ValueError(f"{field_name}={value!r}: {rule}")
    array.setflags(write=False)
    return array


def _check_order(order: int) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
        raise ValueError(f"order={order!r}: must be an int")
    if not 0 <= order <= MAX_ORDER:
        raise ValueError(f"order={order!r}: must be in [0, {MAX_ORDER}]")
    return int(order)


def _check_times(ts: ArrayLike) -> np.ndarray:
    try:
        array = np.asarray(ts, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"ts={ts!r}: must be numeric") from None
    if array.ndim != 1:
        raise ValueError(f"ts with shape {array.shape}: must be one-dimensional")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"ts={ts!r}: every time must be finite")
    return array


# ---------------------------------------------------------------------------------------------
# The C^4 smoothstep and the degree-9 Hermite segment
# ---------------------------------------------------------------------------------------------


_SMOOTHSTEP_COEFFS = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 126.0, -420.0, 540.0, -315.0, 70.0])


def smoothstep_c4(tau: ArrayLike, order: int = MAX_ORDER) -> np.ndarray:
    """The degree-9 (C^4) smoothstep and its derivatives in the normalised time ``tau``.

    ``s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9`` is the lowest-degree
    polynomial with ``s(0) = 0``, ``s(1) = 1`` and zero 1st..4th derivatives at both ends
    (10 conditions, degree 9). Returns ``d^k s / d tau^k`` for ``k = 0..order``, shape
    ``(order + 1, len(tau))``; ``tau`` is clipped to ``[0, 1]`` so the profile holds outside.
    The derivatives use the factored forms in ``u = tau (1 - tau)``
    (``s' = 630 u^4``, ``s'' = 2520 u^3 (1 - 2 tau)``, ...), which vanish exactly at the ends;
    the peak of ``s'`` is ``630 / 4^4 = 315 / 128`` at ``tau = 1/2``.
    """
    k_max = _check_order(order)
    x = np.clip(np.atleast_1d(np.asarray(tau, dtype=float)), 0.0, 1.0)
    u = x * (1.0 - x)
    v = 1.0 - 2.0 * x
    # The symmetry s(tau) = 1 - s(1 - tau) evaluates the value near tau = 1 from the small
    # side, where it is accurate, so the profile never overshoots 1 by rounding and stays
    # monotone on any grid.
    from_near = np.polynomial.polynomial.polyval(np.minimum(x, 1.0 - x), _SMOOTHSTEP_COEFFS)
    rows = [np.where(x <= 0.5, from_near, 1.0 - from_near),
            630.0 * u ** 4,
            2520.0 * u ** 3 * v,
            2520.0 * u ** 2 * (3.0 * v ** 2 - 2.0 * u),
            15120.0 * u * v * (v ** 2 - 3.0 * u)]
    return np.stack(rows[:k_max + 1])


def _falling_factorial(i: int, k: int) -> float:
    """``i! / (i - k)!`` (zero when ``k > i``): the factor of ``tau^(i-k)`` in ``d^k tau^i``."""
    return float(math.perm(i, k)) if k <= i else 0.0


_HERMITE_DEGREE = 2 * MAX_ORDER + 1
# Rows k = 0..4 of d^k/dtau^k at tau = 1 of [tau^5 .. tau^9] (the unknown coefficients) and
# of [tau^0 .. tau^4] (fixed by the start jet): the end conditions of a segment.
_HIGH_POWERS = range(MAX_ORDER + 1, _HERMITE_DEGREE + 1)
_END_MATRIX = np.array([[_falling_factorial(i, k) for i in _HIGH_POWERS]
                        for k in range(MAX_ORDER + 1)])
_START_AT_END = np.array([[_falling_factorial(i, k) for i in range(MAX_ORDER + 1)]
                          for k in range(MAX_ORDER + 1)])


def _hermite_to_rest(start_jet: np.ndarray, goal: float, duration: float) -> np.ndarray:
    """Coefficients ``c_0..c_9`` in ``tau = (t - t_a) / duration`` of the degree-9 polynomial.

    It starts with the jet ``start_jet`` (derivatives 0..4 in physical time) and ends at
    ``goal`` with zero 1st..4th derivatives: 10 conditions, 10 coefficients, unique. From rest
    it reduces to ``start + (goal - start) s(tau)`` of :func:`smoothstep_c4`.
    """
    scale = duration ** np.arange(MAX_ORDER + 1)
    low = start_jet * scale / np.array([math.factorial(k) for k in range(MAX_ORDER + 1)])
    end_target = np.zeros(MAX_ORDER + 1)
    end_target[0] = goal
    high = np.linalg.solve(_END_MATRIX, end_target - _START_AT_END @ low)
    return np.concatenate([low, high])


def _polynomial_jets(coeffs: np.ndarray, tau: np.ndarray, duration: np.ndarray,
                     order: int) -> np.ndarray:
    """Physical-time jets of per-sample polynomials: ``coeffs`` (m, 10), ``tau`` (m,).

    Returns shape ``(m, order + 1)``; row k is ``p^(k)(tau) / duration^k`` (chain rule).
    """
    tables = np.array([_derivative_table(c) for c in coeffs]).reshape(
        -1, _HERMITE_DEGREE + 1, MAX_ORDER + 1)
    divisors = np.array([_duration_powers(float(d)) for d in duration]).reshape(
        -1, MAX_ORDER + 1)
    return _horner(tables, tau, divisors)[:, :order + 1]


_TERMS = _HERMITE_DEGREE + 1
_DERIVATIVE_FACTORS = np.array([[_falling_factorial(k + j, k) for k in range(MAX_ORDER + 1)]
                                for j in range(_TERMS)])
#: ``_SHIFT[j, k] = k + j``: the coefficient index of row ``j`` of the ``k``-th derivative.
_SHIFT = np.arange(_TERMS)[:, None] + np.arange(MAX_ORDER + 1)[None, :]


def _derivative_table(coefficients: np.ndarray) -> np.ndarray:
    """``D[j, k] = c_{k+j} (k+j)!/j!`` (zero for ``k + j > 9``), shape (10, 5).

    Column ``k`` holds the coefficients of the ``k``-th derivative of ``sum c_i u^i``, so
    ``p^(k)(u) = sum_j D[j, k] u^j``; zero-padded, every column runs the same Horner loop
    (``0 * u + x`` is ``x`` exactly).
    """
    padded = np.zeros(_TERMS + MAX_ORDER)
    padded[:_TERMS] = coefficients
    shifted = np.array([[padded[k + j] for k in range(MAX_ORDER + 1)] for j in range(_TERMS)])
    return shifted * _DERIVATIVE_FACTORS


def _derivative_tables(coefficients: np.ndarray) -> np.ndarray:
    """:func:`_derivative_table` of every row of ``coefficients`` (..., 10): (..., 10, 5).

    The same products, vectorised: a 1181-waypoint spline's 3540 tables took ~110 ms one by
    one, which blocked the controller's callback that received the trajectory.
    """
    padded = np.zeros(coefficients.shape[:-1] + (_TERMS + MAX_ORDER,))
    padded[..., :_TERMS] = coefficients
    return padded[..., _SHIFT] * _DERIVATIVE_FACTORS


def _duration_powers(duration: float) -> list:
    """``duration^k`` for ``k = 0..4``: the chain-rule divisors of a piece in ``tau``."""
    return [duration ** k for k in range(MAX_ORDER + 1)]


def _horner(tables: np.ndarray, u: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Jets ``(m, 5)`` of ``m`` pieces: tables (m, 10, 5), local times (m,), divisors (m, 5).

    Horner's rule from the highest power: ``v = D[9]; v = v u + D[j]`` for ``j = 8..0``,
    then ``v / scale`` (:func:`_jet_function` performs the same operations).
    """
    value = tables[:, _TERMS - 1, :].copy()
    for j in range(_TERMS - 2, -1, -1):
        value = value * u[:, None] + tables[:, j, :]
    return value / scales


@functools.lru_cache(maxsize=None)
def _jet_function(n: int) -> ca.Function:
    """``x = [u (n); tables (n, 10, 5); divisors (n, 5)] -> jets (5, n)`` row-major.

    The operations of :func:`_horner`, in the same order.
    """
    x = ca.SX.sym('x', n * (1 + _TERMS * (MAX_ORDER + 1) + MAX_ORDER + 1))
    tables = n
    divisors = n + n * _TERMS * (MAX_ORDER + 1)
    out = []
    for k in range(MAX_ORDER + 1):
        for c in range(n):
            entry = tables + c * _TERMS * (MAX_ORDER + 1) + k
            value = x[entry + (_TERMS - 1) * (MAX_ORDER + 1)]
            for j in range(_TERMS - 2, -1, -1):
                value = value * x[c] + x[entry + j * (MAX_ORDER + 1)]
            out.append(value / x[divisors + c * (MAX_ORDER + 1) + k])
    return ca.Function(f'trajectory_jets_{n}', [x], [ca.vertcat(*out)], ['x'], ['jets'])


class _JetEvaluator:
    """One time's jets of ``n`` channels, each on its current piece, in generated code.

    :meth:`set_piece` loads a channel's table and divisors when its piece changes (keyed by
    the caller); :meth:`jets` evaluates at the given local times. A lock keeps concurrent
    evaluations of one trajectory apart (the buffers are shared).
    """

    def __init__(self, n: int, settings: CodegenSettings | None = None) -> None:
        self.kernel = Kernel(_jet_function(n), settings)
        x = self.kernel.input
        width = _TERMS * (MAX_ORDER + 1)
        self._u = x[:n]
        self._tables = x[n:n + n * width].reshape(n, _TERMS, MAX_ORDER + 1)
        self._divisors = x[n + n * width:].reshape(n, MAX_ORDER + 1)
        self._jets = self.kernel.output.reshape(MAX_ORDER + 1, n)
        self._keys: list = [None] * n
        self.lock = threading.Lock()

    def loaded(self, channel: int, key) -> bool:
        """Whether ``channel``'s loaded piece is the one named ``key``."""
        return self._keys[channel] == key

    def set_piece(self, channel: int, key, table: np.ndarray, divisors) -> None:
        """Load ``channel``'s piece (its table and divisors) under the name ``key``."""
        self._tables[channel] = table
        self._divisors[channel] = divisors
        self._keys[channel] = key

    def jets(self, u: list, order: int) -> np.ndarray:
        """Jets ``(order + 1, n)`` at the local times ``u`` of the loaded pieces."""
        self._u[:] = u
        self.kernel()
        return self._jets[:order + 1].copy()


_EVALUATORS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_EVALUATORS_LOCK = threading.Lock()


def _evaluator_of(trajectory) -> _JetEvaluator:
    """The jet evaluator of one trajectory object, made at its first one-time evaluation.

    Kept outside the (frozen) trajectory, so copying or pickling a trajectory is unaffected.
    """
    evaluator = _EVALUATORS.get(trajectory)
    if evaluator is None:
        with _EVALUATORS_LOCK:
            evaluator = _EVALUATORS.get(trajectory)
            if evaluator is None:
                evaluator = _EVALUATORS[trajectory] = _JetEvaluator(trajectory.n_channels)
    return evaluator


def _held_table(value: float) -> np.ndarray:
    """The table of the constant ``value`` (with ``u = 0`` and unit divisors)."""
    table = np.zeros((_TERMS, MAX_ORDER + 1))
    table[0, 0] = value
    return table


_UNIT_DIVISORS = [1.0] * (MAX_ORDER + 1)


def prebuild_kernels(settings: CodegenSettings | None = None) -> list:
    """The jet kernels of trajectories with 1..8 channels."""
    return [_JetEvaluator(n, settings).kernel for n in range(1, 9)]


# ---------------------------------------------------------------------------------------------
# Trajectories
# ---------------------------------------------------------------------------------------------


def _jet_of(trajectory, t: float, order: int) -> np.ndarray:
    """A part's jet at a ``t`` and ``order`` its owner validated (no second validation)."""
    if isinstance(trajectory, _TrajectoryBase):
        return trajectory._jet(t, order)
    return np.asarray(trajectory.evaluate(t, order))


class _TrajectoryBase(ABC):
    """Shared input checking; subclasses implement :meth:`_jets` on validated times."""

    names: tuple[str, ...]

    @property
    def n_channels(self) -> int:
        """Number of channels (columns of the jets)."""
        return len(self.names)

    def evaluate(self, t: float, order: int = MAX_ORDER) -> np.ndarray:
        """Jet at time ``t`` [s]: shape ``(order + 1, n_channels)``, row k = k-th derivative."""
        return self._jet(_check_scalar("t", t), _check_order(order))

    def evaluate_many(self, ts: ArrayLike, order: int = MAX_ORDER) -> np.ndarray:
        """Jets at times ``ts`` [s]: shape ``(len(ts), order + 1, n_channels)``, vectorised."""
        return self._jets(_check_times(ts), _check_order(order))

    @abstractmethod
    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        """Jets at finite 1-D ``ts`` for a validated ``order``."""

    def _jet(self, t: float, order: int) -> np.ndarray:
        """Jet at one finite ``t`` for a validated ``order`` (overridden where cheaper)."""
        return self._jets(np.array([t]), order)[0]


@dataclass(frozen=True, eq=False)
class Constant(_TrajectoryBase):
    """Every channel held at ``values`` for all time (zero derivatives)."""

    names: tuple[str, ...]
    values: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", _check_names("names", self.names))
        object.__setattr__(self, "values", _check_vector("values", self.values,
                                                         len(self.names)))

    @property
    def t_start(self) -> float:
        """Constant for all time: ``-inf``."""
        return -math.inf

    @property
    def t_end(self) -> float:
        """Constant for all time: ``inf``."""
        return math.inf

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        out = np.zeros((ts.shape[0], order + 1, self.n_channels))
        out[:, 0, :] = self.values
        return out

    def _jet(self, t: float, order: int) -> np.ndarray:
        out = np.zeros((order + 1, self.n_channels))
        out[0] = self.values
        return out


@dataclass(frozen=True, eq=False)
class RestToRest(_TrajectoryBase):
    """``start`` at rest before ``t0`` [s], ``goal`` at rest after ``t1`` [s], C^4 in between.

    Per channel ``y(t) = start + (goal - start) s((t - t0) / (t1 - t0))`` with the degree-9
    smoothstep :func:`smoothstep_c4`: the minimum-order polynomial with zero 1st..4th
    derivatives at both ends, so the flat-output jet needed by (4.22)-(4.23) is continuous.
    It is monotone and its peak rate, at the midpoint, is ``315/128 (goal - start)/(t1 - t0)``.
    """

    names: tuple[str, ...]
    t0: float
    t1: float
    start: np.ndarray
    goal: np.ndarray

    def __post_init__(self) -> None:
        names = _check_names("names", self.names)
        n = len(names)
        object.__setattr__(self, "names", names)
        t0 = _check_scalar("t0", self.t0)
        t1 = _check_scalar("t1", self.t1)
        if not t1 > t0:
            raise ValueError(f"t1={self.t1!r}: must be greater than t0={self.t0!r}")
        object.__setattr__(self, "t0", t0)
        object.__setattr__(self, "t1", t1)
        object.__setattr__(self, "start", _check_vector("start", self.start, n))
        object.__setattr__(self, "goal", _check_vector("goal", self.goal, n))

    @property
    def t_start(self) -> float:
        """Start of the transition [s]."""
        return self.t0

    @property
    def t_end(self) -> float:
        """End of the transition [s]."""
        return self.t1

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        duration = self.t1 - self.t0
        profile = smoothstep_c4((ts - self.t0) / duration, order)
        scale = duration ** -np.arange(order + 1.0)
        out = (profile.T * scale)[:, :, None] * (self.goal - self.start)
        # Past t1 return the goal bit-exactly rather than start + (goal - start) * 1.
        out[:, 0, :] = np.where((ts >= self.t1)[:, None], self.goal,
                                self.start + out[:, 0, :])
        return out


def _leibniz(envelope: np.ndarray, carrier: np.ndarray) -> np.ndarray:
    """Jets of the product ``e(t) g(t)``: ``(e g)^(k) = sum_j C(k, j) e^(j) g^(k-j)``.

    ``envelope`` (m, K) is per sample, ``carrier`` (m, K, n) per sample and channel.
    """
    out = np.zeros_like(carrier)
    for k in range(carrier.shape[1]):
        for j in range(k + 1):
            out[:, k, :] += math.comb(k, j) * envelope[:, j, None] * carrier[:, k - j, :]
    return out


@dataclass(frozen=True, eq=False)
class Sinusoid(_TrajectoryBase):
    """``y(t) = offset + e(t) amplitude sin(2 pi frequency_hz (t - t0) + phase_rad)``.

    Without a ramp ``e = 1`` and the formula holds for every ``t``. With ``ramp_time > 0`` [s]
    the envelope ``e(t) = s((t - t0) / ramp_time)`` (the C^4 smoothstep, zero before ``t0``, one
    after ``t0 + ramp_time``) makes the trajectory start at rest at ``offset`` at ``t0``: every
    derivative up to the 4th of the product vanishes there because every term of the Leibniz
    sum carries a derivative 0..4 of the envelope, all zero at ``tau = 0``.
    """

    names: tuple[str, ...]
    offset: np.ndarray
    amplitude: np.ndarray
    frequency_hz: np.ndarray
    phase_rad: np.ndarray
    ramp_time: float = 0.0
    t0: float = 0.0

    def __post_init__(self) -> None:
        names = _check_names("names", self.names)
        n = len(names)
        object.__setattr__(self, "names", names)
        for name in ("offset", "amplitude", "frequency_hz", "phase_rad"):
            object.__setattr__(self, name, _check_vector(name, getattr(self, name), n))
        if np.any(self.frequency_hz < 0.0):
            raise ValueError(f"frequency_hz={self.frequency_hz!r}: must be >= 0")
        ramp_time = _check_scalar("ramp_time", self.ramp_time)
        if ramp_time < 0.0:
            raise ValueError(f"ramp_time={self.ramp_time!r}: must be >= 0 (0 = no ramp)")
        object.__setattr__(self, "ramp_time", ramp_time)
        object.__setattr__(self, "t0", _check_scalar("t0", self.t0))

    @property
    def t_start(self) -> float:
        """Time origin ``t0`` [s] (the start of the ramp, if any)."""
        return self.t0

    @property
    def t_end(self) -> float:
        """Periodic: ``inf``."""
        return math.inf

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        omega = _TAU * self.frequency_hz
        argument = np.outer(ts - self.t0, omega) + self.phase_rad
        # d^k/dt^k sin(w t + p) = w^k sin(w t + p + k pi/2).
        carrier = np.stack([self.amplitude * omega ** k * np.sin(argument + k * math.pi / 2.0)
                            for k in range(order + 1)], axis=1)
        if self.ramp_time > 0.0:
            profile = smoothstep_c4((ts - self.t0) / self.ramp_time, order)
            envelope = profile.T * self.ramp_time ** -np.arange(order + 1.0)
            carrier = _leibniz(envelope, carrier)
        carrier[:, 0, :] += self.offset
        return carrier


@dataclass(frozen=True, eq=False)
class FigureEightOnSphere(_TrajectoryBase):
    """A lemniscate-like figure eight of the link direction (4.1) on the sphere of radius l.

    ``phi(t) = elevation_center + elevation_amplitude sin(2 w (t - t0))`` and
    ``delta(t) = azimuth_amplitude sin(w (t - t0))`` with ``w = 2 pi / period``: a 1:2
    Lissajous curve crossing itself at ``(elevation_center, 0)`` twice per period. Angles in
    rad, ``period`` and ``ramp_time`` in s; the optional ramp works as in :class:`Sinusoid`.
    ``|azimuth_amplitude| < pi/2`` keeps the path off the parametrisation singularity
    ``delta = +-pi/2`` (link along ``+-y_C``).
    """

    elevation_center: float
    elevation_amplitude: float
    azimuth_amplitude: float
    period: float
    names: tuple[str, ...] = ("elevation", "azimuth")
    ramp_time: float = 0.0
    t0: float = 0.0
    _sinusoid: Sinusoid = field(init=False, repr=False)

    def __post_init__(self) -> None:
        names = _check_names("names", self.names)
        if len(names) != 2:
            raise ValueError(f"names={self.names!r}: must name exactly two channels "
                             "(elevation, azimuth)")
        center = _check_scalar("elevation_center", self.elevation_center)
        amp_phi = _check_scalar("elevation_amplitude", self.elevation_amplitude)
        amp_delta = _check_scalar("azimuth_amplitude", self.azimuth_amplitude)
        if amp_phi < 0.0:
            raise ValueError(f"elevation_amplitude={self.elevation_amplitude!r}: must be >= 0")
        if not 0.0 <= amp_delta < math.pi / 2.0:
            raise ValueError(f"azimuth_amplitude={self.azimuth_amplitude!r}: must be in "
                             "[0, pi/2) to avoid the singularity delta = +-pi/2 of (4.1)")
        period = _check_scalar("period", self.period)
        if period <= 0.0:
            raise ValueError(f"period={self.period!r}: must be > 0")
        for name, value in (("names", names), ("elevation_center", center),
                            ("elevation_amplitude", amp_phi),
                            ("azimuth_amplitude", amp_delta), ("period", period)):
            object.__setattr__(self, name, value)
        sinusoid = Sinusoid(names, offset=[center, 0.0], amplitude=[amp_phi, amp_delta],
                            frequency_hz=[2.0 / period, 1.0 / period], phase_rad=0.0,
                            ramp_time=self.ramp_time, t0=self.t0)
        object.__setattr__(self, "ramp_time", sinusoid.ramp_time)
        object.__setattr__(self, "t0", sinusoid.t0)
        object.__setattr__(self, "_sinusoid", sinusoid)

    @property
    def t_start(self) -> float:
        """Time origin ``t0`` [s]."""
        return self.t0

    @property
    def t_end(self) -> float:
        """Periodic: ``inf``."""
        return math.inf

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        return self._sinusoid.evaluate_many(ts, order)


@dataclass(frozen=True, eq=False)
class WaypointSpline(_TrajectoryBase):
    """An interpolating B-spline of degree 9 through timed waypoints, at rest at both ends.

    ``times`` (m,) [s] strictly increasing, ``values`` (m, n) (or (m,) for one channel).
    The brief's degree-7 spline with zero 1st..3rd end derivatives would leave a jump of the
    4th derivative where the spline meets the held end value; degree 9 has ``k - 1 = 8`` free
    boundary conditions, used to set the 1st..4th derivatives to zero at both ends, so the
    jet required by (4.22)-(4.23) is continuous at the ends too. Inside, a degree-9 spline with
    simple knots is C^8. Interpolating splines of high degree can overshoot between widely
    uneven waypoints; the flatness-based feasibility check of the controller catches that.
    With two waypoints it is exactly :class:`RestToRest` (the same unique polynomial).
    """

    names: tuple[str, ...]
    times: np.ndarray
    values: np.ndarray
    _tables: np.ndarray = field(init=False, repr=False)
    _times_list: list = field(init=False, repr=False)

    def __post_init__(self) -> None:
        names = _check_names("names", self.names)
        n = len(names)
        object.__setattr__(self, "names", names)
        try:
            times = np.array(self.times, dtype=float)
            values = np.array(self.values, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"times={self.times!r}, values={self.values!r}: must be "
                             "numeric") from None
        if times.ndim != 1 or times.shape[0] < 2:
            raise ValueError(f"times={self.times!r}: must be one-dimensional with at least "
                             "2 waypoints")
        if not np.all(np.isfinite(times)):
            raise ValueError(f"times={self.times!r}: must be finite")
        if np.any(np.diff(times) <= 0.0):
            raise ValueError(f"times={self.times!r}: must be strictly increasing")
        if values.ndim == 1 and n == 1:
            values = values[:, None]
        if values.shape != (times.shape[0], n):
            raise ValueError(f"values with shape {values.shape}: must have shape "
                             f"({times.shape[0]}, {n}) (waypoints x channels)")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"values={self.values!r}: must be finite")
        times.setflags(write=False)
        values.setflags(write=False)
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "values", values)
        rest = [(k, np.zeros(n)) for k in range(1, MAX_ORDER + 1)]
        spline = make_interp_spline(times, values, k=SPLINE_DEGREE, bc_type=(rest, rest))
        # The spline's pieces between waypoints (its knots) in the local time u = t - t_i:
        # Taylor coefficients f^(j)(t_i+) / j! from the B-spline (right limits at the knots),
        # then the derivative tables of _horner, shape (pieces, channels, 10, 5).
        left = times[:-1]
        taylor = np.stack([spline(left, nu=j) / math.factorial(j)
                           for j in range(SPLINE_DEGREE + 1)], axis=-1)
        tables = _derivative_tables(taylor)
        tables.setflags(write=False)
        object.__setattr__(self, "_tables", tables)
        object.__setattr__(self, "_times_list", times.tolist())

    @property
    def t_start(self) -> float:
        """Time of the first waypoint [s]."""
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        """Time of the last waypoint [s]."""
        return float(self.times[-1])

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        inside = (ts > self.times[0]) & (ts < self.times[-1])
        out = np.zeros((ts.shape[0], order + 1, self.n_channels))
        # The waypoint values exactly where the spline holds them (ends and outside).
        out[ts <= self.times[0], 0, :] = self.values[0]
        out[ts >= self.times[-1], 0, :] = self.values[-1]
        if np.any(inside):
            piece = np.searchsorted(self.times, ts[inside], side="right") - 1
            u = ts[inside] - self.times[piece]
            n = self.n_channels
            jets = _horner(self._tables[piece].reshape(-1, _TERMS, MAX_ORDER + 1),
                           np.repeat(u, n), np.ones((u.size * n, MAX_ORDER + 1)))
            out[inside] = jets.reshape(u.size, n, MAX_ORDER + 1)[:, :, :order + 1] \
                .transpose(0, 2, 1)
        return out

    def _jet(self, t: float, order: int) -> np.ndarray:
        times = self.times
        if not times[0] < t < times[-1]:
            out = np.zeros((order + 1, self.n_channels))
            out[0] = self.values[0] if t <= times[0] else self.values[-1]
            return out
        evaluator = _evaluator_of(self)
        piece = bisect_right(self._times_list, t) - 1
        with evaluator.lock:
            if not evaluator.loaded(0, piece):
                for channel in range(self.n_channels):
                    evaluator.set_piece(channel, piece, self._tables[piece, channel],
                                        _UNIT_DIVISORS)
            return evaluator.jets([t - self._times_list[piece]] * self.n_channels, order)


@dataclass(frozen=True, eq=False, init=False)
class Stacked(_TrajectoryBase):
    """Trajectories side by side: ``Stacked(a, b)`` has channels ``a.names + b.names``.

    The specified interval is the union hull ``[min t_start, max t_end]`` of the parts (each
    part holds its own end values outside its interval).
    """

    parts: tuple[Trajectory, ...]
    names: tuple[str, ...]

    def __init__(self, *trajectories: Trajectory) -> None:
        object.__setattr__(self, "parts", tuple(trajectories))
        object.__setattr__(self, "names", ())
        self.__post_init__()

    def __post_init__(self) -> None:
        if not self.parts:
            raise ValueError("trajectories=(): must stack at least one trajectory")
        for index, part in enumerate(self.parts):
            if not isinstance(part, Trajectory):
                raise ValueError(f"trajectories[{index}]={part!r}: must implement Trajectory")
        names = [name for part in self.parts for name in part.names]
        object.__setattr__(self, "names", _check_names("names (concatenated)", names))

    @property
    def t_start(self) -> float:
        """Earliest start of the parts [s]."""
        return min(part.t_start for part in self.parts)

    @property
    def t_end(self) -> float:
        """Latest end of the parts [s]."""
        return max(part.t_end for part in self.parts)

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        return np.concatenate([part.evaluate_many(ts, order) for part in self.parts], axis=2)

    def _jet(self, t: float, order: int) -> np.ndarray:
        return np.concatenate([_jet_of(part, t, order) for part in self.parts], axis=1)


@dataclass(frozen=True, eq=False)
class Selected(_TrajectoryBase):
    """Channels ``names`` of ``source``, in that order; built by :func:`select`."""

    source: Trajectory
    names: tuple[str, ...]
    _columns: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.source, Trajectory):
            raise ValueError(f"source={self.source!r}: must implement Trajectory")
        names = _check_names("names", self.names)
        available = tuple(self.source.names)
        for name in names:
            if name not in available:
                raise KeyError(f"channel {name!r} is not in the trajectory's names {available}")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "_columns", np.array([available.index(n) for n in names]))

    @property
    def t_start(self) -> float:
        """Start of the source [s]."""
        return self.source.t_start

    @property
    def t_end(self) -> float:
        """End of the source [s]."""
        return self.source.t_end

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        return self.source.evaluate_many(ts, order)[:, :, self._columns]

    def _jet(self, t: float, order: int) -> np.ndarray:
        return _jet_of(self.source, t, order)[:, self._columns]


@dataclass(frozen=True, eq=False)
class Summed(_TrajectoryBase):
    """``first + second``, channel by channel (a reference plus its offsets).

    Both must have the same channels in the same order; the jets add (every derivative), so
    the sum is as smooth as the rougher part.
    """

    first: Trajectory
    second: Trajectory

    def __post_init__(self) -> None:
        for label in ("first", "second"):
            if not isinstance(getattr(self, label), Trajectory):
                raise ValueError(f"{label}={getattr(self, label)!r}: must implement Trajectory")
        if tuple(self.first.names) != tuple(self.second.names):
            raise ValueError(f"second.names={tuple(self.second.names)}: must equal "
                             f"first.names={tuple(self.first.names)}")

    @property
    def names(self) -> tuple[str, ...]:  # type: ignore[override]
        """The channels of both parts."""
        return tuple(self.first.names)

    @property
    def t_start(self) -> float:
        """Earlier start of the parts [s]."""
        return min(self.first.t_start, self.second.t_start)

    @property
    def t_end(self) -> float:
        """Later end of the parts [s]."""
        return max(self.first.t_end, self.second.t_end)

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        return self.first.evaluate_many(ts, order) + self.second.evaluate_many(ts, order)

    def _jet(self, t: float, order: int) -> np.ndarray:
        return _jet_of(self.first, t, order) + _jet_of(self.second, t, order)


def select(trajectory: Trajectory, names: Iterable[str]) -> Selected:
    """Reorder / subset the channels of ``trajectory`` by name.

    Raises ``KeyError`` naming the first requested channel that ``trajectory`` lacks.
    """
    return Selected(trajectory, tuple(names))


@dataclass(frozen=True, eq=False)
class Transition:
    """Move towards ``setpoint`` starting at ``time`` [s], arriving ``duration`` [s] later.

    ``setpoint`` has one entry per channel of the schedule; ``NaN`` leaves that channel's
    current plan (including a transition in progress) untouched.
    """

    time: float
    setpoint: np.ndarray
    duration: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "time", _check_scalar("time", self.time))
        duration = _check_duration(self.duration, "transition would be a jump")
        object.__setattr__(self, "duration", duration)
        setpoint = np.array(self.setpoint, dtype=float)
        if setpoint.ndim != 1 or setpoint.shape[0] == 0:
            raise ValueError(f"setpoint={self.setpoint!r}: must be a non-empty 1-D array")
        object.__setattr__(self, "setpoint", _check_vector("setpoint", setpoint,
                                                           setpoint.shape[0], allow_nan=True))
        if np.all(np.isnan(self.setpoint)):
            raise ValueError(f"setpoint={self.setpoint!r}: must set at least one channel "
                             "(all entries are NaN)")


@dataclass(frozen=True, eq=False)
class _ChannelPlan:
    """Degree-9 segments of one channel, sorted by start time (the latest started one rules)."""

    initial: float
    starts: np.ndarray
    durations: np.ndarray
    goals: np.ndarray
    coeffs: np.ndarray
    tables: np.ndarray = field(init=False, repr=False)
    divisors: np.ndarray = field(init=False, repr=False)
    bounds: tuple = field(init=False, repr=False)
    durations_list: list = field(init=False, repr=False)

    def __post_init__(self) -> None:
        tables = np.array([_derivative_table(c) for c in self.coeffs]).reshape(
            -1, _TERMS, MAX_ORDER + 1)
        divisors = np.array([_duration_powers(d) for d in self.durations.tolist()]).reshape(
            -1, MAX_ORDER + 1)
        object.__setattr__(self, "tables", tables)
        object.__setattr__(self, "divisors", divisors)
        # (starts, ends, goals) and the durations as floats for the one-time path.
        object.__setattr__(self, "bounds", (self.starts.tolist(),
                                            (self.starts + self.durations).tolist(),
                                            self.goals.tolist()))
        object.__setattr__(self, "durations_list", self.durations.tolist())

    def jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        """Jets of this channel at ``ts``, shape ``(len(ts), order + 1)``."""
        out = np.zeros((ts.shape[0], order + 1))
        out[:, 0] = self.initial
        index = np.searchsorted(self.starts, ts, side="right") - 1
        started = index >= 0
        # Before any segment: the initial value; after the ruling segment ends: its goal.
        out[started, 0] = self.goals[index[started]]
        ends = self.starts + self.durations
        active = started.copy()
        active[started] = ts[started] < ends[index[started]]
        if np.any(active):
            segment = index[active]
            tau = (ts[active] - self.starts[segment]) / self.durations[segment]
            out[active] = _horner(self.tables[segment], tau,
                                  self.divisors[segment])[:, :order + 1]
        return out

    def piece_at(self, t: float) -> tuple[int, float]:
        """``(key, tau)`` of the piece ruling at ``t``.

        ``key >= 0``: that segment, at the normalised time ``tau``; ``key = -1``: the initial
        value held; ``key = -2 - i``: segment ``i``'s goal held (``tau = 0`` for both).
        """
        starts, ends, _ = self.bounds
        index = bisect_right(starts, t) - 1
        if index < 0:
            return -1, 0.0
        if t < ends[index]:
            return index, (t - starts[index]) / self.durations_list[index]
        return -2 - index, 0.0

    def load(self, evaluator: _JetEvaluator, channel: int, key: int) -> None:
        """Load the piece ``key`` of :meth:`piece_at` into ``evaluator``'s ``channel``."""
        if key >= 0:
            evaluator.set_piece(channel, key, self.tables[key], self.divisors[key])
        else:
            value = self.initial if key == -1 else self.bounds[2][-2 - key]
            evaluator.set_piece(channel, key, _held_table(value), _UNIT_DIVISORS)


@dataclass(frozen=True, eq=False)
class SetpointSchedule(_TrajectoryBase):
    """Consecutive smooth transitions between setpoints (the controller's ``reference/setpoint``).

    Each channel starts at rest at ``initial``. A :class:`Transition` (or a
    ``(time, setpoint, duration)`` tuple) starting at ``time`` replaces the channel's plan from
    then on by the degree-9 polynomial that starts from the jet reached at ``time`` (value and
    derivatives 1..4 of the plan in force) and arrives at rest at the setpoint ``duration``
    later. From rest this is the polynomial of :class:`RestToRest`; a setpoint interrupting a
    transition in progress is joined C^4, so the reference stays as smooth as (4.22)-(4.23)
    need. Transitions must be sorted by ``time`` (equal times: the later one wins).
    """

    names: tuple[str, ...]
    initial: np.ndarray
    transitions: tuple[Transition, ...] = ()
    _plans: tuple[_ChannelPlan, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        names = _check_names("names", self.names)
        n = len(names)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "initial", _check_vector("initial", self.initial, n))
        transitions = tuple(self._as_transition(index, item)
                            for index, item in enumerate(self.transitions))
        for index, item in enumerate(transitions):
            if item.setpoint.shape != (n,):
                raise ValueError(f"transitions[{index}].setpoint={item.setpoint!r}: must have "
                                 f"one entry per channel ({n})")
            if index > 0 and item.time < transitions[index - 1].time:
                raise ValueError(f"transitions[{index}].time={item.time!r}: must be >= the "
                                 f"previous transition time {transitions[index - 1].time!r}")
        object.__setattr__(self, "transitions", transitions)
        object.__setattr__(self, "_plans", tuple(self._plan(c) for c in range(n)))

    @staticmethod
    def _as_transition(index: int, item: Transition | tuple) -> Transition:
        if isinstance(item, Transition):
            return item
        if not isinstance(item, (tuple, list)) or len(item) != 3:
            raise ValueError(f"transitions[{index}]={item!r}: must be a Transition or a "
                             "(time, setpoint, duration) triple")
        return Transition(*item)

    def _plan(self, channel: int) -> _ChannelPlan:
        starts: list[float] = []
        durations: list[float] = []
        goals: list[float] = []
        coeffs: list[np.ndarray] = []
        for item in self.transitions:
            goal = float(item.setpoint[channel])
            if math.isnan(goal):
                continue
            start_jet = np.zeros(MAX_ORDER + 1)
            start_jet[0] = goals[-1] if goals else float(self.initial[channel])
            # Transitions are time-sorted, so the plan in force at item.time is the last
            # segment; if it has not finished yet, start from its full jet.
            if starts and item.time < starts[-1] + durations[-1]:
                tau = np.array([(item.time - starts[-1]) / durations[-1]])
                start_jet = _polynomial_jets(coeffs[-1][None, :], tau,
                                             np.array([durations[-1]]), MAX_ORDER)[0]
            starts.append(item.time)
            durations.append(item.duration)
            goals.append(goal)
            coeffs.append(_hermite_to_rest(start_jet, goal, item.duration))
        return _ChannelPlan(initial=float(self.initial[channel]), starts=np.array(starts),
                            durations=np.array(durations), goals=np.array(goals),
                            coeffs=np.array(coeffs).reshape(len(coeffs),
                                                            _HERMITE_DEGREE + 1))

    def append(self, time: float, setpoint: Mapping[str, float] | ArrayLike,
               duration: float) -> SetpointSchedule:
        """A new schedule with one more transition.

        ``setpoint`` is either one value per channel (NaN = keep) or a mapping from channel
        name to value (channels not named are kept); an unknown name raises ``KeyError``.
        """
        if isinstance(setpoint, Mapping):
            vector = np.full(self.n_channels, np.nan)
            for name, value in setpoint.items():
                if name not in self.names:
                    raise KeyError(f"channel {name!r} is not in the schedule's names "
                                   f"{self.names}")
                vector[self.names.index(name)] = _check_scalar(f"setpoint[{name!r}]", value)
        else:
            vector = np.asarray(setpoint, dtype=float)
        return SetpointSchedule(self.names, self.initial,
                                self.transitions + (Transition(time, vector, duration),))

    @property
    def t_start(self) -> float:
        """Start of the first transition [s] (``-inf`` without transitions)."""
        return self.transitions[0].time if self.transitions else -math.inf

    @property
    def t_end(self) -> float:
        """Latest arrival of any transition [s] (``inf`` without transitions)."""
        if not self.transitions:
            return math.inf
        return max(item.time + item.duration for item in self.transitions)

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        return np.stack([plan.jets(ts, order) for plan in self._plans], axis=2)

    def _jet(self, t: float, order: int) -> np.ndarray:
        evaluator = _evaluator_of(self)
        local = []
        with evaluator.lock:
            for channel, plan in enumerate(self._plans):
                key, tau = plan.piece_at(t)
                if not evaluator.loaded(channel, key):
                    plan.load(evaluator, channel, key)
                local.append(tau)
            return evaluator.jets(local, order)


@dataclass(frozen=True, eq=False)
class Rebased(_TrajectoryBase):
    """``source`` shifted by ``offset`` at ``t0``, the shift fading out C^4 over ``duration``.

    ``y(t) = y_source(t) + offset (1 - s(tau)) + h(tau)``, ``tau = (t - t0) / duration``, with
    the smoothstep ``s`` of :func:`smoothstep_c4` and ``h`` the degree-9 polynomial (one per
    channel) that starts with the 1st..k-th derivatives ``derivatives`` (rows, physical time,
    ``k <= 4``; the rest zero) and no value, and ends with zero value and 1st..4th derivatives
    after ``derivative_duration`` (default ``duration``; at most it: 10 conditions, the
    Hermite segment of :class:`SetpointSchedule`). A short ``derivative_duration`` bounds
    what the derivatives do: the excursion of ``h`` grows with the duration to the power of
    the derivative's order. So at
    ``t0`` the jet is the source's plus ``offset`` in value and ``derivatives`` in the
    derivatives: choose ``offset = y_now - y_source(t0)`` and ``derivatives[k-1] = y_now^(k)
    - y_source^(k)(t0)`` to start from a measured state (``derivatives`` ``None``: the
    source's derivatives). From ``t0 + duration`` on it is the source itself, joined C^4.
    With no ``derivatives`` it stays between the source and the shifted source. Before
    ``t0`` the full offset applies (and no derivative offset).
    """

    source: Trajectory
    offset: np.ndarray
    t0: float
    duration: float
    derivatives: np.ndarray | None = None
    derivative_duration: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.source, Trajectory):
            raise ValueError(f"source={self.source!r}: must implement Trajectory")
        n = len(tuple(self.source.names))
        object.__setattr__(self, "offset", _check_vector("offset", self.offset, n))
        object.__setattr__(self, "t0", _check_scalar("t0", self.t0))
        duration = _check_duration(self.duration, "fade would be a jump")
        object.__setattr__(self, "duration", duration)
        rows = np.zeros((0, n)) if self.derivatives is None else np.array(
            self.derivatives, dtype=float, ndmin=2)
        if rows.ndim != 2 or rows.shape[1] != n or rows.shape[0] > MAX_ORDER \
                or not np.all(np.isfinite(rows)):
            raise ValueError(f"derivatives={self.derivatives!r}: must be finite, at most "
                             f"{MAX_ORDER} rows (1st..4th derivative) of {n} values")
        object.__setattr__(self, "derivatives", rows)
        window = duration if self.derivative_duration is None else _check_scalar(
            "derivative_duration", self.derivative_duration)
        if not 0.0 < window <= duration:
            raise ValueError(f"derivative_duration={self.derivative_duration!r}: must be in "
                             f"(0, duration={duration}]")
        object.__setattr__(self, "derivative_duration", window)
        tables = None
        if np.any(rows):
            jets = np.zeros((MAX_ORDER + 1, n))
            jets[1:1 + len(rows)] = rows
            tables = np.array([_derivative_table(_hermite_to_rest(jets[:, j], 0.0, window))
                               for j in range(n)])
        # d^k h / dtau^k as Horner tables (n, 10, 5): evaluated at every control step.
        object.__setattr__(self, "_tables", tables)

    @property
    def names(self) -> tuple[str, ...]:  # type: ignore[override]
        """The source's channels."""
        return tuple(self.source.names)

    @property
    def t_start(self) -> float:
        """Start of the fade or of the source, whichever is earlier [s]."""
        return min(self.t0, self.source.t_start)

    @property
    def t_end(self) -> float:
        """End of the fade or of the source, whichever is later [s]."""
        return max(self.t0 + self.duration, self.source.t_end)

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        tau = (ts - self.t0) / self.duration
        fade = smoothstep_c4(tau, order)
        scale = self.duration ** np.arange(order + 1)
        # d^k/dt^k of (1 - s(tau)) = [k == 0] - s^(k)(tau) / duration^k.
        weights = -fade / scale[:, None]
        weights[0] += 1.0
        jets = self.source.evaluate_many(ts, order) + weights.T[:, :, None] * self.offset
        if self._tables is not None:
            window = self.derivative_duration
            u = (ts - self.t0) / window
            inside = (u >= 0.0) & (u < 1.0)
            powers = np.where(inside, u, 0.0)[:, None] ** np.arange(_TERMS)
            derivative = np.einsum('mj,njk->mkn', powers, self._tables[:, :, :order + 1])
            divisors = window ** np.arange(order + 1)
            jets = jets + np.where(inside[:, None, None], derivative / divisors[:, None], 0.0)
        return jets


@dataclass(frozen=True, eq=False)
class Stopped(_TrajectoryBase):
    """``source`` until ``t0``, then brought to rest C^4 over ``duration`` where it was at ``t0``.

    From ``t0`` each channel follows the degree-9 polynomial that starts with the source's jet
    at ``t0`` (value and derivatives 1..4) and arrives at rest at the source's value at ``t0``
    ``duration`` later (the segment of :class:`SetpointSchedule`), then stays there: the
    reference stays C^4 (as (4.22)-(4.23) need) and nothing of the source after ``t0`` is
    used. From rest it is the source held at ``t0``.
    """

    source: Trajectory
    t0: float
    duration: float
    _coeffs: np.ndarray = field(init=False, repr=False)
    _goal: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.source, Trajectory):
            raise ValueError(f"source={self.source!r}: must implement Trajectory")
        object.__setattr__(self, "t0", _check_scalar("t0", self.t0))
        duration = _check_duration(self.duration, "stop would be a jump of the derivatives")
        object.__setattr__(self, "duration", duration)
        jet = np.asarray(self.source.evaluate(self.t0, MAX_ORDER), dtype=float)
        object.__setattr__(self, "_goal", jet[0].copy())
        object.__setattr__(self, "_coeffs", np.array(
            [_hermite_to_rest(jet[:, c], float(jet[0, c]), duration)
             for c in range(jet.shape[1])]))

    @property
    def names(self) -> tuple[str, ...]:  # type: ignore[override]
        """The source's channels."""
        return tuple(self.source.names)

    @property
    def t_start(self) -> float:
        """The source's start [s]."""
        return self.source.t_start

    @property
    def t_end(self) -> float:
        """End of the stop [s]."""
        return self.t0 + self.duration

    def _jets(self, ts: np.ndarray, order: int) -> np.ndarray:
        out = np.zeros((len(ts), order + 1, len(self._goal)))
        out[:, 0, :] = self._goal
        before = ts < self.t0
        if np.any(before):
            out[before] = self.source.evaluate_many(ts[before], order)
        during = ~before & (ts < self.t0 + self.duration)
        if np.any(during):
            tau = (ts[during] - self.t0) / self.duration
            durations = np.full(tau.shape, self.duration)
            for c, coeffs in enumerate(self._coeffs):
                out[during, :, c] = _polynomial_jets(np.tile(coeffs, (tau.size, 1)), tau,
                                                     durations, order)
        return out


__all__ = [
    "MAX_ORDER", "SPLINE_DEGREE", "Trajectory", "Constant", "RestToRest", "Sinusoid",
    "FigureEightOnSphere", "WaypointSpline", "Stacked", "Selected", "select", "Transition",
    "SetpointSchedule", "Rebased", "Stopped", "Summed", "smoothstep_c4",
]
