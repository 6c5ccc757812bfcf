"""Disturbances of the simulated vehicle: wind, gusts and a thrust-model error.

What the controllers and observers do not know about the real vehicle, in the simulator:

- a constant wind force ``F_wind`` [N] in ``F_W`` on the vehicle's centre of mass;
- gusts: a seeded sum of sinusoids per world axis with random phases and frequencies spread
  log-uniformly over a band (``GustModel``): smooth, bounded, reproducible, with the RMS it
  is configured for (``sum A_k^2 / 2 = rms^2`` per axis);
- a thrust-model error: the rotors produce ``thrust_scale`` times the commanded thrust
  (a wrong thrust curve, a battery sagging, air density).

:class:`PlantDisturbance` applies them to a :class:`~tethered_uav_ros.sim.plant.
CartesianPlant` (``set_external_force``) and to the inputs the plant integrates; the runner
(:func:`~tethered_uav_ros.tools.closed_loop.run_closed_loop`, ``plant_disturbance=``) feeds
the estimators the commanded, unscaled inputs, as a vehicle's would be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tethered_uav_ros.core.model import Inputs
from tethered_uav_ros.sim.actuators import trusted_inputs


def _check(owner: str, name: str, value, ok: bool, rule: str) -> None:
    if not ok:
        raise ValueError(f'{owner}.{name}={value!r}: {rule}')


@dataclass(frozen=True)
class GustModel:
    """Gusts: per world axis ``sum_k A sin(2 pi f_k t + phi_k)`` (module docstring).

    Attributes:
        rms_n: RMS of the gust force per axis [N] (``(x, y, z)``; a scalar for all three).
        band_hz: ``(low, high)`` frequency band of the components [Hz].
        components: sinusoids per axis.
        seed: of the ``numpy.random.default_rng`` drawing frequencies and phases.
    """

    rms_n: tuple = (0.5, 0.5, 0.25)
    band_hz: tuple = (0.1, 2.0)
    components: int = 8
    seed: int = 0
    _table: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        owner = 'GustModel'
        rms = np.broadcast_to(np.asarray(self.rms_n, dtype=float), (3,))
        _check(owner, 'rms_n', self.rms_n, bool(np.all(np.isfinite(rms)) and np.all(rms >= 0)),
               'must be finite and >= 0 N (scalar or 3 values)')
        low, high = (float(v) for v in self.band_hz)
        _check(owner, 'band_hz', self.band_hz, math.isfinite(low) and math.isfinite(high)
               and 0.0 < low < high, 'must be (low, high) with 0 < low < high Hz')
        _check(owner, 'components', self.components, isinstance(self.components, int)
               and self.components >= 1, 'must be an integer >= 1')
        rng = np.random.default_rng(self.seed)
        frequencies = np.exp(rng.uniform(math.log(low), math.log(high),
                                         (3, self.components)))
        phases = rng.uniform(0.0, 2.0 * math.pi, (3, self.components))
        # Equal amplitudes A with components * A^2 / 2 = rms^2.
        amplitudes = rms[:, None] * math.sqrt(2.0 / self.components) * np.ones_like(phases)
        object.__setattr__(self, 'rms_n', tuple(float(v) for v in rms))
        object.__setattr__(self, 'band_hz', (low, high))
        object.__setattr__(self, '_table', (2.0 * math.pi * frequencies, phases, amplitudes))

    def force_w(self, t_s: float) -> np.ndarray:
        """The gust force [N] in ``F_W`` at ``t_s``."""
        omega, phase, amplitude = self._table
        return np.sum(amplitude * np.sin(omega * float(t_s) + phase), axis=1)


@dataclass(frozen=True)
class PlantDisturbance:
    """Wind, gusts and a thrust-model error applied to the plant (module docstring).

    Attributes:
        wind_force_w_n: constant force [N] in ``F_W``.
        gusts: a :class:`GustModel` or ``None``.
        thrust_scale: produced / commanded thrust (> 0; 1 = exact thrust model).
    """

    wind_force_w_n: tuple = (0.0, 0.0, 0.0)
    gusts: GustModel | None = None
    thrust_scale: float = 1.0

    def __post_init__(self) -> None:
        owner = 'PlantDisturbance'
        wind = np.asarray(self.wind_force_w_n, dtype=float).reshape(-1)
        _check(owner, 'wind_force_w_n', self.wind_force_w_n,
               wind.shape == (3,) and bool(np.all(np.isfinite(wind))), 'must be 3 finite N')
        _check(owner, 'thrust_scale', self.thrust_scale,
               isinstance(self.thrust_scale, (int, float)) and math.isfinite(self.thrust_scale)
               and self.thrust_scale > 0.0, 'must be finite and > 0')
        object.__setattr__(self, 'wind_force_w_n', tuple(float(v) for v in wind))
        object.__setattr__(self, 'thrust_scale', float(self.thrust_scale))

    def force_w(self, t_s: float) -> np.ndarray:
        """The external force [N] in ``F_W`` at ``t_s`` (wind plus gusts)."""
        force = np.array(self.wind_force_w_n)
        if self.gusts is not None:
            force = force + self.gusts.force_w(t_s)
        return force

    def scaled(self, source):
        """``source`` (``Inputs`` or ``t -> Inputs``) with the thrust the rotors produce."""
        scale = self.thrust_scale
        if scale == 1.0:
            return source

        def scale_inputs(inputs: Inputs) -> Inputs:
            return trusted_inputs(inputs.thrust_n * scale, inputs.torque_flu_nm,
                                  inputs.winch_force_n)

        if callable(source):
            return lambda t: scale_inputs(source(t))
        return scale_inputs(source)
