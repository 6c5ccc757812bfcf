"""The flight's geometry as plain data: what the markers and the 3D replay draw (no ROS).

A :class:`FlightState` is one instant of the truth or of the estimate in the world frame
(ENU): the anchor ``O_C`` and the platform attitude ``R_C``, the vehicle position ``p_R`` and
attitude ``R_R``, the link force ``f_L`` (positive = tension), the thrust ``f_R`` along
``z_R`` and the controller's reference outputs. :func:`build_scene` turns it into a
:class:`Scene`: the points, directions, colours and text that ``nodes/markers.py`` converts
to a ``visualization_msgs/MarkerArray`` and ``viz/replay.py`` draws with matplotlib, so both
show the same thing (``docs/visualization.md``):

- the platform surface: a square of side ``deck_size_m`` in the plane through the anchor with
  normal ``z_C`` (the deck, or the slope), edges along ``x_C`` and ``y_C``;
- the link: the segment from the anchor to the vehicle, of length ``|p_R - O_C|`` (the link
  length ``l`` of (4.1): ``p_R = O_C + l R_C d(phi, delta)``), coloured by
  :func:`classify_link_force`;
- the vehicle's body axes ``x_R``, ``y_R``, ``z_R`` (columns of ``R_R``) from ``p_R``, and the
  thrust vector ``f_R z_R`` scaled by ``thrust_scale_m_per_n``;
- the reference point ``O_C + l_d R_C d(phi_d, delta_d)`` of the reference outputs (the
  current link length when the reference has none, azimuth 0 for planar references);
- a text with ``f_L`` and its status.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping

import numpy as np

from tethered_uav_ros.core.frames import link_direction
from tethered_uav_ros.core.model import vehicle_position_w
from tethered_uav_ros.core.params import LinkParams
from tethered_uav_ros.core.specs import check_fields, param

if TYPE_CHECKING:
    from tethered_uav_ros.core.model import TetherState
    from tethered_uav_ros.core.platform import PlatformState
    from tethered_uav_ros.sim.hil import HilTruth

#: Link-force statuses, in the order of the documentation's colour table.
TENSION = 'tension'
NEAR_MINIMUM = 'near_minimum'
COMPRESSION = 'compression'
SLACK = 'slack'
OVERLOAD = 'overload'
FAULT = 'fault'
LINK_STATUSES = (TENSION, NEAR_MINIMUM, COMPRESSION, SLACK, OVERLOAD, FAULT)
#: RGBA in [0, 1]: tension green, near the minimum amber, compression blue, slack, overload or
#: fault red (one red: each of them needs the operator's attention now).
STATUS_COLOURS: Mapping[str, tuple[float, float, float, float]] = {
    TENSION: (0.13, 0.70, 0.25, 1.0),
    NEAR_MINIMUM: (1.0, 0.66, 0.0, 1.0),
    COMPRESSION: (0.16, 0.40, 0.95, 1.0),
    SLACK: (0.90, 0.10, 0.10, 1.0),
    OVERLOAD: (0.90, 0.10, 0.10, 1.0),
    FAULT: (0.90, 0.10, 0.10, 1.0),
}
STATUS_TEXT = {TENSION: 'tension', NEAR_MINIMUM: 'near the minimum', COMPRESSION: 'compression',
               SLACK: 'slack', OVERLOAD: 'over the maximum', FAULT: 'fault'}
#: Body axes x, y, z: red, green, blue (the rviz and Foxglove convention for axes).
AXIS_COLOURS = ((0.85, 0.15, 0.15, 1.0), (0.15, 0.75, 0.15, 1.0), (0.15, 0.25, 0.90, 1.0))
THRUST_COLOUR = (0.80, 0.20, 0.80, 1.0)
REFERENCE_COLOUR = (0.05, 0.05, 0.05, 0.9)
DECK_COLOUR = (0.55, 0.55, 0.60, 0.45)
ANCHOR_COLOUR = (0.20, 0.20, 0.20, 1.0)
#: The rotor disc: dark grey for the truth, light blue for the estimate (both can be shown).
VEHICLE_COLOURS = {'truth': (0.25, 0.25, 0.28, 0.55), 'estimate': (0.45, 0.65, 0.95, 0.55)}


@dataclass(frozen=True)
class VizSettings:
    """Sizes [m], scales and the thresholds of the link-force colours (markers and replay).

    Each field carries its spec (``core/specs.py``): the markers declare them as the
    ``markers.*`` parameters of their node (:class:`MarkerSettings`), the replay reads them
    from the ``sim`` block of the bag's params file, and the same specs validate an instance
    built without ROS.
    """

    deck_size_m: float = param(1.5, description='side of the platform square drawn through '
                               'the anchor', unit='m', min=0.05, max=100.0, tunable=True)
    deck_thickness_m: float = param(0.02, description='thickness of the deck (its top face '
                                    'holds the anchor)', unit='m', above=0.0, max=1.0,
                                    tunable=True)
    body_axis_length_m: float = param(0.3, description='length of each body-axis arrow',
                                      unit='m', above=0.0, max=10.0, tunable=True)
    vehicle_diameter_m: float = param(0.45, description='diameter of the rotor disc drawn at '
                                      'p_R (a 450 mm frame)', unit='m', above=0.0, max=10.0,
                                      tunable=True)
    thrust_scale_m_per_n: float = param(
        0.04, description='thrust arrow length per newton (0.04: the 14.7 N hover of 1.5 kg '
        'is 0.59 m, twice the body axes, which it would hide otherwise)', unit='m/N',
        above=0.0, max=1.0, tunable=True)
    near_minimum_margin_n: float = param(
        1.0, description='the link turns amber within this margin of its force bound nearest '
        'to zero (force_min of a cable, force_max of a strut; |f_L| below it for a bar)',
        unit='N', min=1e-3, max=1e3, tunable=True)
    slack_threshold_n: float = param(0.05, description='|f_L| at or below this is slack for a '
                                     'cable or strut (drawn red)', unit='N', above=0.0,
                                     max=1e3, tunable=True)

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class MarkerSettings(VizSettings):
    """The ``markers.*`` parameters of a node's marker topic: the drawing and its rate."""

    rate_hz: float = param(10.0, description='rate of the marker topic, on the stamps of the '
                           "node's own output stream (0 = off)", unit='Hz', min=0.0, max=50.0,
                           tunable=True)


def classify_link_force(force_n: float, link: LinkParams, settings: VizSettings = VizSettings(),
                        fault: str | None = None) -> str:
    """The status of ``f_L`` [N] on ``link`` (one of :data:`LINK_STATUSES`).

    ``fault`` (a reason) or a non-finite force: ``fault``. Beyond the bound that limits the
    load (``force_max`` in tension, ``force_min`` in compression; only for a link that can
    carry that sign): ``overload``. A cable (tension only) is ``slack`` at
    ``f_L <= slack_threshold`` (a negative value: the cable would have to push), ``near_minimum``
    below ``force_min + margin``, else ``tension``; a strut mirrors it (``slack`` at
    ``f_L >= -slack_threshold``, ``near_minimum`` above ``force_max - margin``, else
    ``compression``). A bar carries both signs and cannot go slack: ``near_minimum`` for
    ``|f_L| < margin`` (about to change sign), else ``tension`` or ``compression``.
    """
    if fault is not None or not math.isfinite(force_n):
        return FAULT
    margin, slack = settings.near_minimum_margin_n, settings.slack_threshold_n
    if link.link_type == 'cable':
        if force_n <= slack:
            return SLACK
        if force_n > link.force_max_n:
            return OVERLOAD
        return NEAR_MINIMUM if force_n < link.force_min_n + margin else TENSION
    if link.link_type == 'strut':
        if force_n >= -slack:
            return SLACK
        if force_n < link.force_min_n:
            return OVERLOAD
        return NEAR_MINIMUM if force_n > link.force_max_n - margin else COMPRESSION
    if force_n > link.force_max_n or force_n < link.force_min_n:
        return OVERLOAD
    if abs(force_n) < margin:
        return NEAR_MINIMUM
    return TENSION if force_n > 0.0 else COMPRESSION


def _vector3(owner: str, name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f'{owner}.{name}={value!r}: must be 3 finite values')
    return array


def _rotation(owner: str, name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (3, 3) or not np.all(np.isfinite(array)):
        raise ValueError(f'{owner}.{name}: must be a finite 3x3 rotation matrix')
    return array


@dataclass(frozen=True, eq=False)
class FlightState:
    """One instant of the truth or of the estimate, in the world frame (ENU).

    Attributes:
        t_s: time [s] (the stamp of the data).
        anchor_w: ``O_C`` [m], where the link leaves the platform.
        rotation_wc: ``R_C`` (``F_C`` -> world).
        vehicle_w: ``p_R`` [m].
        rotation_wr: ``R_R`` (body FLU -> world).
        link_force_n: ``f_L`` [N], positive = tension (NaN: unknown, drawn as a fault).
        thrust_n: ``f_R`` [N] along ``z_R``, or None when unknown (no thrust arrow).
        reference: the controller's reference outputs by name (``link_length``,
            ``elevation``, ``azimuth`` [m, rad]), or None.
        fault: why the data stopped being valid (the simulator's fault), or None.
    """

    t_s: float
    anchor_w: np.ndarray
    rotation_wc: np.ndarray
    vehicle_w: np.ndarray
    rotation_wr: np.ndarray
    link_force_n: float
    thrust_n: float | None = None
    reference: Mapping[str, float] | None = None
    fault: str | None = None

    def __post_init__(self) -> None:
        owner = 'FlightState'
        if not math.isfinite(self.t_s):
            raise ValueError(f'{owner}.t_s={self.t_s!r}: must be finite')
        for name in ('anchor_w', 'vehicle_w'):
            object.__setattr__(self, name, _vector3(owner, name, getattr(self, name)))
        for name in ('rotation_wc', 'rotation_wr'):
            object.__setattr__(self, name, _rotation(owner, name, getattr(self, name)))
        object.__setattr__(self, 'link_force_n', float(self.link_force_n))
        if self.thrust_n is not None:
            thrust = float(self.thrust_n)
            object.__setattr__(self, 'thrust_n', thrust if math.isfinite(thrust) else None)


@dataclass(frozen=True, eq=False)
class Scene:
    """What to draw at one instant (module docstring); world frame, metres.

    Attributes:
        t_s: time [s].
        anchor_w: ``O_C``.
        rotation_wc: ``R_C`` (orientation of the deck).
        deck_corners_w: (4, 3) corners of the platform square, counter-clockwise about
            ``z_C``; their plane holds the anchor.
        deck_normal_w: ``z_C``.
        vehicle_w: ``p_R``.
        rotation_wr: ``R_R``.
        link_length_m: ``|p_R - O_C|``.
        axis_tips_w: (3, 3) rows: ``p_R + L x_R``, ``p_R + L y_R``, ``p_R + L z_R``.
        thrust_tip_w: ``p_R + s f_R z_R``, or None without a thrust.
        reference_w: the reference point, or None.
        link_force_n: ``f_L`` [N].
        status: :func:`classify_link_force`'s result.
        colour: RGBA of the status.
        label: ``f_L = 5.02 N (tension)``.
    """

    t_s: float
    anchor_w: np.ndarray
    rotation_wc: np.ndarray
    deck_corners_w: np.ndarray
    deck_normal_w: np.ndarray
    vehicle_w: np.ndarray
    rotation_wr: np.ndarray
    link_length_m: float
    axis_tips_w: np.ndarray
    thrust_tip_w: np.ndarray | None
    reference_w: np.ndarray | None
    link_force_n: float
    status: str
    colour: tuple[float, float, float, float]
    label: str


def reference_position_w(anchor_w: np.ndarray, rotation_wc: np.ndarray,
                         reference: Mapping[str, float], length_m: float) -> np.ndarray | None:
    """``O_C + l_d R_C d(phi_d, delta_d)`` (4.1) of reference outputs, or None without angles.

    ``l_d`` is the reference's ``link_length`` or ``length_m`` (fixed links, whose reference
    has no length); ``delta_d`` is 0 when absent (planar references).
    """
    elevation = reference.get('elevation')
    if elevation is None or not math.isfinite(elevation):
        return None
    azimuth = reference.get('azimuth', 0.0)
    length = reference.get('link_length', length_m)
    if not (math.isfinite(azimuth) and math.isfinite(length)):
        return None
    return np.asarray(anchor_w, dtype=float) + length * (
        np.asarray(rotation_wc, dtype=float) @ link_direction(elevation, azimuth))


def deck_corners(anchor_w: np.ndarray, rotation_wc: np.ndarray, size_m: float) -> np.ndarray:
    """(4, 3) corners of the square of side ``size_m`` centred on the anchor in its deck plane."""
    half = 0.5 * size_m
    local = np.array([[half, half, 0.0], [-half, half, 0.0], [-half, -half, 0.0],
                      [half, -half, 0.0]])
    return np.asarray(anchor_w, dtype=float) + local @ np.asarray(rotation_wc, dtype=float).T


def link_label(force_n: float, status: str) -> str:
    """The text of the link force: ``f_L = 5.02 N (tension)``."""
    value = 'n/a' if not math.isfinite(force_n) else f'{force_n:.2f} N'
    return f'f_L = {value} ({STATUS_TEXT[status]})'


def build_scene(state: FlightState, link: LinkParams,
                settings: VizSettings = VizSettings()) -> Scene:
    """The :class:`Scene` of ``state`` (module docstring)."""
    offset = state.vehicle_w - state.anchor_w
    length = float(np.linalg.norm(offset))
    axes = state.rotation_wr.T * settings.body_axis_length_m + state.vehicle_w
    thrust_tip = None
    if state.thrust_n is not None:
        thrust_tip = state.vehicle_w + (settings.thrust_scale_m_per_n * state.thrust_n
                                        * state.rotation_wr[:, 2])
    reference = None
    if state.reference is not None:
        reference = reference_position_w(state.anchor_w, state.rotation_wc, state.reference,
                                         length)
    status = classify_link_force(state.link_force_n, link, settings, state.fault)
    return Scene(
        t_s=state.t_s, anchor_w=state.anchor_w, rotation_wc=state.rotation_wc,
        deck_corners_w=deck_corners(state.anchor_w, state.rotation_wc, settings.deck_size_m),
        deck_normal_w=state.rotation_wc[:, 2].copy(), vehicle_w=state.vehicle_w,
        rotation_wr=state.rotation_wr, link_length_m=length, axis_tips_w=axes,
        thrust_tip_w=thrust_tip, reference_w=reference, link_force_n=state.link_force_n,
        status=status, colour=STATUS_COLOURS[status],
        label=link_label(state.link_force_n, status))


def flight_state_from_truth(truth: 'HilTruth',
                            reference: Mapping[str, float] | None = None) -> FlightState:
    """The simulator's ground truth as a :class:`FlightState` (applied thrust, true ``f_L``)."""
    return FlightState(
        t_s=truth.t_s, anchor_w=truth.platform.position_w,
        rotation_wc=truth.platform.rotation_wc, vehicle_w=truth.plant.position_w,
        rotation_wr=truth.plant.rotation_wr, link_force_n=truth.link_force_n,
        thrust_n=truth.thrust_n, reference=reference, fault=truth.fault)


def flight_state_from_estimate(t_s: float, state: 'TetherState', platform: 'PlatformState',
                               link_force_n: float, thrust_n: float | None = None,
                               reference: Mapping[str, float] | None = None) -> FlightState:
    """An estimate (``q``, ``R_R``, ``f_L``) on a platform as a :class:`FlightState`.

    ``p_R = p_C + l R_C d`` (4.1), as ``vehicle/odom`` publishes it.
    """
    return FlightState(
        t_s=t_s, anchor_w=platform.position_w, rotation_wc=platform.rotation_wc,
        vehicle_w=vehicle_position_w(state.q, platform), rotation_wr=state.rotation_wr,
        link_force_n=link_force_n, thrust_n=thrust_n, reference=reference)


class RateGate:
    """Decides which stamps of a faster stream to forward at ``rate_hz`` (on average).

    A stamp is due when it reaches the next slot of a grid of period ``1 / rate_hz``; the
    grid advances by one period per forwarded stamp, so a 25 Hz stream forwarded at 10 Hz
    gives exactly 10 Hz over time (spacings of 80 and 120 ms), and restarts at the stamp
    when it falls a whole period behind (a pause does not cause a burst). A rate of 0
    forwards nothing.
    """

    def __init__(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz >= 0.0):
            raise ValueError(f'RateGate rate_hz={rate_hz!r}: must be a finite number >= 0')
        self.period_s = 1.0 / rate_hz if rate_hz > 0.0 else math.inf
        self._next_s = -math.inf

    def due(self, t_s: float) -> bool:
        """Whether ``t_s`` [s] is forwarded (and if so, the grid moves on)."""
        if not math.isfinite(self.period_s) or t_s < self._next_s:
            return False
        if t_s >= self._next_s + self.period_s:
            self._next_s = t_s + self.period_s
        else:
            self._next_s += self.period_s
        return True
