"""3D replay of a flight bag: a video of truth and estimate side by side, and key-frame PNGs.

Called by ``tools/analyze_bag.py`` (``--no-replay`` skips it) on the topics it has read. Each
frame draws, for the truth (``sim/truth/*``) and for the estimate (``vehicle/odom``,
``tether/state``) in two 3D panels, the scene of :mod:`tethered_uav_ros.viz.scene` (what the
``sim/truth/markers`` and ``tether/markers`` topics show in rviz and Foxglove): the platform
square through the anchor (``platform/odom``), the link coloured by the link-force status, the
body axes, the thrust vector (applied thrust ``sim/truth/wrench`` for the truth,
``controller/compensator`` for the estimate), the reference point (``controller/reference``),
and the last :data:`TRAIL_S` of the vehicle's and the anchor's paths. The view follows the
anchor horizontally (the platform's heave, roll and pitch stay visible against fixed heights;
its travel shows in the trails and the sliding grid). The corner shows the time since the
bag's first sample and the phase.

Phase and key frames: a ``std_msgs/Bool`` contact topic (``--contact-topic``, default
:data:`DEFAULT_CONTACT_TOPIC`: true while the vehicle touches the platform) gives take-off
(contact ends) and touchdown (contact starts); a ``std_msgs/String`` phase topic
(``--phase-topic``, default :data:`DEFAULT_PHASE_TOPIC`) names the phase in the corner and,
without a contact topic, gives take-off and touchdown by the phases' names.
Without them the phase is the autopilot's (``mavlink/armed``, ``mavlink/mode``) and the key
frames fall back to the arming (the simulator releases the held vehicle after the rotors' spin
up), the peak link load, and the disarm (else the last controller reference, else the end of
the bag): :func:`find_key_frames`.

The video is MP4 (H.264) through an ffmpeg executable: the one in the ``imageio-ffmpeg``
wheel, else ``ffmpeg`` on the PATH; without one (or when it fails) an animated GIF (Pillow, a
Matplotlib dependency) at half size and at most :data:`GIF_MAX_FRAMES` frames, and as the last
resort a PNG strip of :data:`STRIP_FRAMES` frames. Frames are rendered at ``fps`` per second of
bag time (10 by default); a bag longer than ``max_frames / fps`` plays faster (the corner says
by how much), so the render time is bounded.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from tethered_uav_ros.core.frames import rotation_from_quaternion_xyzw
from tethered_uav_ros.core.params import LinkParams
from tethered_uav_ros.tools.analyze_bag import (TopicData, find_topic, interpolate_onto,
                                                interpolate_quaternions)
from tethered_uav_ros.tools.progress import Progress
from tethered_uav_ros.viz.scene import (ANCHOR_COLOUR, AXIS_COLOURS, DECK_COLOUR,
                                        REFERENCE_COLOUR, STATUS_COLOURS, THRUST_COLOUR,
                                        VEHICLE_COLOURS, FlightState, Scene, VizSettings,
                                        build_scene)

DEFAULT_PHASE_TOPIC = 'mission/phase'
DEFAULT_CONTACT_TOPIC = 'sim/truth/contact'
#: Relative topic names of the replay's inputs.
TOPICS = {
    'platform': 'platform/odom',
    'truth_odom': 'sim/truth/vehicle_odom',
    'truth_tether': 'sim/truth/tether_state',
    'truth_wrench': 'sim/truth/wrench',
    'odom': 'vehicle/odom',
    'tether': 'tether/state',
    'compensator': 'controller/compensator',
    'reference': 'controller/reference',
    'armed': 'mavlink/armed',
    'mode': 'mavlink/mode',
}
SIDES = ('truth', 'estimate')
SIDE_TITLES = {'truth': 'truth (simulator)', 'estimate': 'estimate (estimator)'}
VIDEO_FORMATS = ('auto', 'mp4', 'gif', 'strip')
DEFAULT_FPS = 10.0
DEFAULT_MAX_FRAMES = 600
#: Seconds of path drawn behind the vehicle and the anchor.
TRAIL_S = 4.0
#: A reference older than this is not drawn [s] (the controller stopped publishing it).
REFERENCE_HOLD_S = 0.5
GIF_MAX_FRAMES = 150
STRIP_FRAMES = 8
#: Figure size [in] and resolution [dpi] of the video and key frames: 1280 x 720 pixels.
FIGURE_SIZE_IN = (12.8, 7.2)
DPI = 100
#: Bottom band of the frame that holds the legend.
LEGEND_HEIGHT_FRACTION = 0.1
#: Ticks per 3D axis: fewer labels to draw per frame (text is most of the render time).
TICKS_PER_AXIS = 4
_TAKE_OFF = re.compile(r'take.?off|lift.?off', re.IGNORECASE)
_TOUCHDOWN = re.compile(r'touch.?down|landed', re.IGNORECASE)
_LANDING = re.compile(r'land', re.IGNORECASE)


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Series:
    """Samples sorted by time: ``t_s`` (n,) [s] and ``values`` (n, ...) (finite rows only)."""

    t_s: np.ndarray
    values: np.ndarray

    @classmethod
    def of(cls, t_s: np.ndarray, values: np.ndarray) -> 'Series | None':
        """The finite rows of ``values(t_s)`` in time order, or None with fewer than one."""
        values = np.asarray(values, dtype=float)
        flat = values.reshape(len(values), -1)
        ok = np.all(np.isfinite(flat), axis=1) & np.isfinite(t_s)
        if not np.any(ok):
            return None
        order = np.argsort(t_s[ok], kind='stable')
        return cls(np.asarray(t_s[ok])[order], values[ok][order])

    def linear(self, times: np.ndarray) -> np.ndarray:
        """Linear interpolation at ``times``, NaN outside the span.

        A lone sample holds for :data:`REFERENCE_HOLD_S` around its time.
        """
        if len(self.t_s) == 1:
            out = np.full((len(times),) + self.values.shape[1:], np.nan)
            out[np.abs(times - self.t_s[0]) <= REFERENCE_HOLD_S] = self.values[0]
            return out
        columns = self.values.reshape(len(self.values), -1)
        out = np.column_stack([interpolate_onto(times, self.t_s, columns[:, k])
                               for k in range(columns.shape[1])])
        return out.reshape((len(times),) + self.values.shape[1:])

    def held(self, times: np.ndarray, max_age_s: float = math.inf) -> np.ndarray:
        """The last sample at or before each time (NaN before the first or when too old)."""
        index = np.searchsorted(self.t_s, times, side='right') - 1
        out = np.full((len(times),) + self.values.shape[1:], np.nan)
        ok = index >= 0
        ok[ok] &= (times[ok] - self.t_s[index[ok]]) <= max_age_s
        out[ok] = self.values[index[ok]]
        return out


@dataclass(frozen=True)
class Timeline:
    """Text values that hold until the next one (phase, mode): ``t_s`` and ``values``."""

    t_s: np.ndarray
    values: tuple[str, ...]

    def at(self, t_s: float) -> str | None:
        """The value in force at ``t_s`` (None before the first)."""
        index = int(np.searchsorted(self.t_s, t_s, side='right')) - 1
        return self.values[index] if index >= 0 else None

    def changes(self) -> list[tuple[float, str]]:
        """Each time the value differs from the one before, and the new value (first included)."""
        result: list[tuple[float, str]] = []
        for t, value in zip(self.t_s, self.values):
            if not result or result[-1][1] != value:
                result.append((float(t), value))
        return result


@dataclass(frozen=True)
class SideData:
    """One panel's inputs: vehicle position, attitude (wxyz), ``f_L``, thrust (optional)."""

    position: Series
    quat_wxyz: Series
    link_force: Series | None
    thrust: Series | None


@dataclass
class ReplayData:
    """What the replay draws, from a bag's topics (:func:`load_replay_data`).

    Times [s] are relative to ``t0_s`` (absolute: the bag's first sample).
    """

    sides: dict[str, SideData]
    platform_position: Series | None
    platform_quat_wxyz: Series | None
    reference: Series | None
    armed: Series | None
    mode: Timeline | None
    phase: Timeline | None
    contact: Series | None
    t0_s: float
    start_s: float
    end_s: float
    notes: list[str] = field(default_factory=list)


def _sample_ns(data: TopicData) -> np.ndarray:
    """Header stamps [ns] (bag times for samples without a stamp), as integers."""
    return np.array([s if s > 0 else b for s, b in zip(data.stamp_ns, data.bag_ns)],
                    dtype=np.int64)


def _times(data: TopicData, t0_ns: int) -> np.ndarray:
    """Seconds since ``t0_ns``, from integer nanoseconds.

    Absolute float seconds near 1.7e9 resolve only 2.4e-7 s; relative ones keep 1e-15.
    """
    return (_sample_ns(data) - t0_ns) * 1e-9


def _odometry_series(data: TopicData | None,
                     t0_ns: int) -> tuple[Series | None, Series | None]:
    if data is None or not data.has('position'):
        return None, None
    t = _times(data, t0_ns)
    return Series.of(t, data.values('position')), Series.of(t, data.values('quat_wxyz'))


def _joint(data: TopicData | None, key: str, t0_ns: int) -> Series | None:
    if data is None or not data.has(key):
        return None
    return Series.of(_times(data, t0_ns), data.values(key))


def _texts(data: TopicData | None, t0_ns: int) -> Timeline | None:
    if data is None or not data.has('text'):
        return None
    pairs = sorted((t, row['text']) for t, row in zip(_times(data, t0_ns), data.rows)
                   if 'text' in row)
    return Timeline(np.array([t for t, _ in pairs]), tuple(v for _, v in pairs))


def load_replay_data(topics: Mapping[str, TopicData],
                     phase_topic: str = DEFAULT_PHASE_TOPIC,
                     contact_topic: str = DEFAULT_CONTACT_TOPIC) -> ReplayData | None:
    """The replay's inputs, or None when the bag has no vehicle pose at all.

    Times are seconds since the bag's first sample (:attr:`ReplayData.t0_s`, absolute).
    """
    found = {key: find_topic(topics, name) for key, name in TOPICS.items()}
    all_starts = [int(np.min(_sample_ns(d))) for d in topics.values() if d.rows]
    t0 = min(all_starts) if all_starts else 0
    notes: list[str] = []
    sides: dict[str, SideData] = {}
    for side, odom_key, tether_key in (('truth', 'truth_odom', 'truth_tether'),
                                       ('estimate', 'odom', 'tether')):
        position, quat = _odometry_series(found[odom_key], t0)
        if position is None or quat is None:
            notes.append(f'replay: no {SIDE_TITLES[side]} panel, bag lacks '
                         f'{TOPICS[odom_key]}')
            continue
        if side == 'truth':
            wrench = found['truth_wrench']
            thrust = None
            if wrench is not None and wrench.has('force'):
                thrust = Series.of(_times(wrench, t0), wrench.values('force')[:, 2])
        else:
            thrust = _joint(found['compensator'], 'position.thrust', t0)
        sides[side] = SideData(position, quat,
                               _joint(found[tether_key], 'effort.link_length', t0), thrust)
    if not sides:
        return None
    platform_position, platform_quat = _odometry_series(found['platform'], t0)
    if platform_position is None:
        notes.append('replay: bag lacks platform/odom; the platform is drawn at rest at the '
                     'origin')
    reference = None
    ref = found['reference']
    if ref is not None and ref.has('position.elevation'):
        columns = [ref.values(f'position.{name}') if ref.has(f'position.{name}')
                   else np.full(len(ref.rows), np.nan)
                   for name in ('link_length', 'elevation', 'azimuth')]
        t = _times(ref, t0)
        stacked = np.column_stack(columns)
        keep = np.isfinite(stacked[:, 1])
        if np.any(keep):
            order = np.argsort(t[keep], kind='stable')
            reference = Series(t[keep][order], stacked[keep][order])
    armed = _joint(found['armed'], 'data', t0)
    phase = _texts(find_topic(topics, phase_topic), t0)
    contact = _joint(find_topic(topics, contact_topic), 'data', t0)
    spans = [(s.position.t_s[0], s.position.t_s[-1]) for s in sides.values()]
    start = min(a for a, _ in spans)
    end = max(b for _, b in spans)
    if platform_position is not None:
        start = max(start, platform_position.t_s[0])
        end = min(end, platform_position.t_s[-1])
    return ReplayData(sides=sides, platform_position=platform_position,
                      platform_quat_wxyz=platform_quat, reference=reference, armed=armed,
                      mode=_texts(found['mode'], t0), phase=phase, contact=contact,
                      t0_s=t0 * 1e-9,
                      start_s=float(start), end_s=float(max(end, start)), notes=notes)


# --------------------------------------------------------------------------------------------
# Key frames
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class KeyFrame:
    """A moment worth a still: ``name`` (file name part), time [s], caption, how it was found."""

    name: str
    t_s: float
    title: str
    source: str


def _transitions(series: Series, rising: bool) -> np.ndarray:
    """Times where a 0/1 series rises (``rising``) or falls."""
    on = series.values.reshape(-1) > 0.5
    if rising:
        edges = np.flatnonzero(~on[:-1] & on[1:]) + 1
    else:
        edges = np.flatnonzero(on[:-1] & ~on[1:]) + 1
    return series.t_s[edges]


def _load_series(data: ReplayData) -> tuple[str, Series] | None:
    for side in SIDES:
        if side in data.sides and data.sides[side].link_force is not None:
            return side, data.sides[side].link_force
    return None


def _contact_events(contact: Series) -> tuple[KeyFrame | None, KeyFrame | None]:
    lift = _transitions(contact, rising=False)
    if not lift.size:
        return None, None
    take_off = KeyFrame('take_off', float(lift[0]), 'take-off (contact ends)', 'contact topic')
    land = _transitions(contact, rising=True)
    land = land[land > lift[0]]
    if not land.size:
        return take_off, None
    return take_off, KeyFrame('touchdown', float(land[0]), 'touchdown (contact starts)',
                              'contact topic')


def _phase_events(phase: Timeline) -> tuple[KeyFrame | None, KeyFrame | None]:
    changes = phase.changes()
    take_off = next(((t, v) for t, v in changes if _TAKE_OFF.search(v)), None)
    if take_off is None:
        return None, None
    later = [(t, v) for t, v in changes if t > take_off[0]]
    # The touchdown itself (touchdown, landed) rather than the start of a landing phase.
    touchdown = next(((t, v) for t, v in later if _TOUCHDOWN.search(v)),
                     next(((t, v) for t, v in later if _LANDING.search(v)), None))
    start = KeyFrame('take_off', take_off[0], f'take-off ({take_off[1]})', 'phase topic')
    if touchdown is None:
        return start, None
    return start, KeyFrame('touchdown', touchdown[0], f'touchdown ({touchdown[1]})',
                           'phase topic')


def find_key_frames(data: ReplayData, link: LinkParams) -> list[KeyFrame]:
    """Take-off (or release), peak link load, touchdown (or disarm, or the end), in order.

    Take-off and touchdown come from the contact topic (contact ends; then starts again),
    else from the phase topic (the first phase naming a take-off; the first later one naming
    a touchdown or ``landed``, else a landing). Without them: the first arming
    (``mavlink/armed`` rising, where the simulator releases the vehicle after spin-up), else
    the first ``controller/reference``, else the start; and the last disarm after it, else
    the last ``controller/reference`` (the mission disengages before it disarms), else the end
    of the data. The peak load is the largest tension (a link that can pull), the
    largest compression (a strut), of the truth's ``f_L`` (else the estimate's) between them.
    """
    start: KeyFrame | None = None
    stop: KeyFrame | None = None
    if data.contact is not None and len(data.contact.t_s) >= 2:
        start, stop = _contact_events(data.contact)
    if start is None and data.phase is not None:
        start, stop = _phase_events(data.phase)
    armed_at = disarmed_at = np.array([])
    if data.armed is not None and len(data.armed.t_s):
        on = data.armed.values.reshape(-1) > 0.5
        armed_at = _transitions(data.armed, rising=True)
        if on[0]:
            armed_at = np.concatenate([data.armed.t_s[:1], armed_at])
        disarmed_at = _transitions(data.armed, rising=False)
    if start is None:
        if armed_at.size:
            start = KeyFrame('release', float(armed_at[0]), 'arming and release',
                             'mavlink/armed')
        elif data.reference is not None:
            start = KeyFrame('release', float(data.reference.t_s[0]),
                             'first controller reference', 'controller/reference')
        else:
            start = KeyFrame('start', data.start_s, 'start of the data', 'bag span')
    if stop is None:
        later = disarmed_at[disarmed_at > start.t_s]
        if later.size:
            stop = KeyFrame('end', float(later[-1]), 'disarm (end of the flight)',
                            'mavlink/armed')
        elif data.reference is not None and data.reference.t_s[-1] > start.t_s:
            stop = KeyFrame('end', float(data.reference.t_s[-1]), 'last controller reference '
                            '(end of the flight)', 'controller/reference')
        else:
            stop = KeyFrame('end', data.end_s, 'end of the data', 'bag span')
    frames = [start]
    load = _load_series(data)
    if load is not None:
        side, series = load
        inside = (series.t_s >= start.t_s) & (series.t_s <= stop.t_s)
        if np.any(inside):
            values = series.values.reshape(-1)[inside]
            if link.can_pull and link.can_push:
                index, what = int(np.argmax(np.abs(values))), 'peak |f_L|'
            elif link.can_pull:
                index, what = int(np.argmax(values)), 'peak tension'
            else:
                index, what = int(np.argmin(values)), 'peak compression'
            t_peak = float(series.t_s[inside][index])
            frames.append(KeyFrame('peak_load', t_peak,
                                   f'{what} {values[index]:.2f} N ({side})',
                                   f'{side} link force'))
    frames.append(stop)
    return sorted(frames, key=lambda k: k.t_s)


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------

@dataclass
class Frame:
    """One instant to draw: scenes per side (None where that side has no data), trails."""

    t_s: float
    scenes: dict[str, Scene | None]
    trails: dict[str, np.ndarray]
    anchor_trail: np.ndarray
    phase: str


def frame_times(data: ReplayData, fps: float, max_frames: int) -> tuple[np.ndarray, float]:
    """Frame times [s] over the data span and the playback speed (1 = real time)."""
    span = max(data.end_s - data.start_s, 0.0)
    count = int(math.floor(span * fps)) + 1
    speed = 1.0
    if count > max_frames:
        speed = (count - 1) / (max_frames - 1)
        count = max_frames
    return data.start_s + np.arange(count) * speed / fps, speed


def phase_label(data: ReplayData, t_s: float) -> str:
    """The phase at ``t_s``: the phase topic's, else armed/disarmed and the autopilot mode."""
    parts = []
    if data.phase is not None and data.phase.at(t_s) is not None:
        parts.append(data.phase.at(t_s))
    else:
        armed = None
        if data.armed is not None:
            value = data.armed.held(np.array([t_s]))[0]
            armed = None if not np.all(np.isfinite(value)) else bool(value.reshape(-1)[0] > 0.5)
        mode = data.mode.at(t_s) if data.mode is not None else None
        if armed is None:
            parts.append(mode or 'unknown')
        else:
            was_armed = data.armed.t_s[0] <= t_s and np.any(
                data.armed.values.reshape(-1)[data.armed.t_s <= t_s] > 0.5)
            state = 'armed' if armed else ('disarmed' if was_armed else 'held, disarmed')
            parts.append(f'{state}, {mode}' if mode else state)
    if data.contact is not None:
        value = data.contact.held(np.array([t_s]))[0]
        if np.all(np.isfinite(value)):
            parts.append('in contact' if value.reshape(-1)[0] > 0.5 else 'airborne')
    return '; '.join(parts)


def sample_frames(data: ReplayData, times: np.ndarray, link: LinkParams,
                  settings: VizSettings = VizSettings()) -> list[Frame]:
    """The frames at ``times`` (vectorised interpolation, then one scene per side and frame)."""
    n = len(times)
    if data.platform_position is not None:
        anchor = data.platform_position.linear(times)
        quat = interpolate_quaternions(times, data.platform_quat_wxyz.t_s,
                                       data.platform_quat_wxyz.values)
    else:
        anchor = np.zeros((n, 3))
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    reference = (data.reference.held(times, REFERENCE_HOLD_S) if data.reference is not None
                 else np.full((n, 3), np.nan))
    per_side = {}
    for side, side_data in data.sides.items():
        position = side_data.position.linear(times)
        attitude = interpolate_quaternions(times, side_data.quat_wxyz.t_s,
                                           side_data.quat_wxyz.values)
        force = (side_data.link_force.linear(times).reshape(-1) if side_data.link_force
                 is not None else np.full(n, np.nan))
        thrust = (side_data.thrust.held(times, REFERENCE_HOLD_S).reshape(-1)
                  if side_data.thrust is not None else np.full(n, np.nan))
        per_side[side] = (position, attitude, force, thrust)
    frames = []
    for i, t in enumerate(times):
        platform_ok = np.all(np.isfinite(anchor[i])) and np.all(np.isfinite(quat[i]))
        rotation_wc = _rotation(quat[i]) if platform_ok else None
        ref = None
        if np.isfinite(reference[i, 1]):
            ref = {name: float(v) for name, v in zip(('link_length', 'elevation', 'azimuth'),
                                                     reference[i]) if math.isfinite(v)}
        scenes: dict[str, Scene | None] = {}
        trails = {}
        for side, (position, attitude, force, thrust) in per_side.items():
            ok = platform_ok and np.all(np.isfinite(position[i])) and np.all(
                np.isfinite(attitude[i]))
            scenes[side] = None if not ok else build_scene(FlightState(
                t_s=float(t), anchor_w=anchor[i], rotation_wc=rotation_wc,
                vehicle_w=position[i], rotation_wr=_rotation(attitude[i]),
                link_force_n=force[i], thrust_n=None if not math.isfinite(thrust[i])
                else thrust[i], reference=ref), link, settings)
            recent = (times >= t - TRAIL_S) & (times <= t)
            trail = position[recent]
            trails[side] = trail[np.all(np.isfinite(trail), axis=1)]
        recent = (times >= t - TRAIL_S) & (times <= t)
        anchor_trail = anchor[recent]
        frames.append(Frame(float(t), scenes, trails,
                            anchor_trail[np.all(np.isfinite(anchor_trail), axis=1)],
                            phase_label(data, float(t))))
    return frames


def _rotation(q_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = q_wxyz
    return rotation_from_quaternion_xyzw(np.array([x, y, z, w]))


# --------------------------------------------------------------------------------------------
# Drawing
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ViewBox:
    """The panels' fixed view in anchor-following coordinates [m].

    Horizontal coordinates are relative to the anchor's current position (the view follows
    the platform's travel), heights are the world's (heave and tilt stay visible).

    Attributes:
        centre_xy: centre of the view relative to the anchor.
        half_m: half-width of the horizontal square.
        z_range: world heights shown.
    """

    centre_xy: np.ndarray
    half_m: float
    z_range: tuple[float, float]

    def inside(self, points_rel: np.ndarray) -> np.ndarray:
        """Which anchor-relative points lie in the view (trails are cut to it)."""
        d = np.abs(points_rel[:, :2] - self.centre_xy)
        return (np.max(d, axis=1) <= self.half_m) & (points_rel[:, 2] >= self.z_range[0]) & (
            points_rel[:, 2] <= self.z_range[1])


def view_box(frames: Sequence[Frame]) -> ViewBox:
    """One view that holds every vehicle, body axis, thrust, reference and deck of ``frames``."""
    offsets, heights = [], []
    for frame in frames:
        for scene in frame.scenes.values():
            if scene is None:
                continue
            points = [scene.vehicle_w, *scene.axis_tips_w, *scene.deck_corners_w]
            if scene.reference_w is not None:
                points.append(scene.reference_w)
            if scene.thrust_tip_w is not None:
                points.append(scene.thrust_tip_w)
            for point in points:
                offsets.append(point[:2] - scene.anchor_w[:2])
                heights.append(point[2])
    if not offsets:
        return ViewBox(np.zeros(2), 1.0, (-1.0, 1.0))
    offsets_array = np.array(offsets)
    low, high = offsets_array.min(axis=0), offsets_array.max(axis=0)
    half = float(max(high - low) / 2.0 + 0.2)
    z_low, z_high = float(min(heights)) - 0.1, float(max(heights)) + 0.1
    return ViewBox((low + high) / 2.0, half, (z_low, max(z_high, z_low + 0.5)))


def _disc(scene: Scene, diameter_m: float, segments: int = 24) -> np.ndarray:
    """(segments, 3) outline of the rotor disc in the body x-y plane at ``p_R``."""
    angles = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    local = 0.5 * diameter_m * np.column_stack([np.cos(angles), np.sin(angles),
                                                np.zeros(segments)])
    return scene.vehicle_w + local @ scene.rotation_wr.T


class ReplayFigure:
    """The Matplotlib figure of the replay: one 3D panel per side and a map of the track.

    The axes, panes, ticks and the map's track are static: they are drawn once into a
    background, and each frame restores it and draws only the moving artists (blitting),
    about ten times faster than redrawing the figure.
    """

    def __init__(self, sides: Sequence[str], box: ViewBox, track_w: np.ndarray, title: str,
                 settings: VizSettings = VizSettings()) -> None:
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch
        from matplotlib.ticker import MaxNLocator
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        self.plt = plt
        self.box = box
        self.settings = settings
        self.fig = plt.figure(figsize=FIGURE_SIZE_IN, dpi=DPI)
        self.fig.subplots_adjust(left=0.0, right=1.0, bottom=LEGEND_HEIGHT_FRACTION, top=0.86,
                                 wspace=0.0)
        self.corner = self.fig.text(0.012, 0.985, '', ha='left', va='top', fontsize=15,
                                    family='monospace')
        self.fig.text(0.988, 0.985, title, ha='right', va='top', fontsize=11, color='0.3')
        self.panels = {}
        self.dynamic: list[tuple[Any, Any]] = [(self.fig, self.corner)]
        for index, side in enumerate(sides, start=1):
            ax = self.fig.add_subplot(1, len(sides), index, projection='3d')
            # A figure text, not ax.set_title: a 3D title is re-laid out at every draw.
            self.fig.text((index - 0.5) / len(sides), 0.865, SIDE_TITLES[side], ha='center',
                          va='bottom', fontsize=13)
            ax.set_xlabel('east of the anchor [m]')
            ax.set_ylabel('north of the anchor [m]')
            ax.set_zlabel('up [m]')
            ax.view_init(elev=18.0, azim=-60.0)
            for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
                axis.set_major_locator(MaxNLocator(TICKS_PER_AXIS))
            height = box.z_range[1] - box.z_range[0]
            ax.set_box_aspect((2 * box.half_m, 2 * box.half_m, height))
            ax.set_xlim(box.centre_xy[0] - box.half_m, box.centre_xy[0] + box.half_m)
            ax.set_ylim(box.centre_xy[1] - box.half_m, box.centre_xy[1] + box.half_m)
            ax.set_zlim(*box.z_range)
            deck = Poly3DCollection([np.zeros((4, 3))], facecolor=DECK_COLOUR[:3],
                                    alpha=DECK_COLOUR[3], edgecolor='0.35', axlim_clip=True)
            disc = Poly3DCollection([np.zeros((3, 3))], facecolor=VEHICLE_COLOURS[side][:3],
                                    alpha=VEHICLE_COLOURS[side][3], edgecolor='0.25',
                                    axlim_clip=True)
            ax.add_collection3d(deck)
            ax.add_collection3d(disc)
            # Clipped to the view (points outside it hidden): only frames after the flight
            # (a free fall after the disarm) leave it.
            clip = {'axlim_clip': True}
            artists = {
                'deck': deck,
                'anchor_trail': ax.plot([], [], [], color='0.55', lw=1.0, ls=':', **clip)[0],
                'trail': ax.plot([], [], [], color='0.45', lw=1.0, **clip)[0],
                'link': ax.plot([], [], [], lw=3.0, **clip)[0],
                'anchor': ax.plot([], [], [], 'o', color=ANCHOR_COLOUR[:3], ms=6, **clip)[0],
                'disc': disc,
                'thrust': ax.plot([], [], [], color=THRUST_COLOUR[:3], lw=6.0, alpha=0.45,
                                  solid_capstyle='butt', **clip)[0],
                'axes': [ax.plot([], [], [], color=c[:3], lw=2.0, **clip)[0]
                         for c in AXIS_COLOURS],
                'reference': ax.plot([], [], [], 'x', color=REFERENCE_COLOUR[:3], ms=10,
                                     mew=2.5, **clip)[0],
                # Outer corners (left panel left, right panel right): the map sits between.
                'label': ax.text2D(0.03 if index == 1 else 0.97, 0.97, '',
                                   transform=ax.transAxes, fontsize=14, weight='bold',
                                   va='top', ha='left' if index == 1 else 'right'),
            }
            self.panels[side] = (ax, artists)
            for key in ('deck', 'anchor_trail', 'trail', 'link', 'anchor', 'disc', 'thrust'):
                self.dynamic.append((ax, artists[key]))
            self.dynamic += [(ax, line) for line in artists['axes']]
            self.dynamic += [(ax, artists['reference']), (ax, artists['label'])]
        self.map_ax = self.fig.add_axes((0.465, 0.69, 0.085, 0.16))
        self.map_ax.set_title('platform track', fontsize=9)
        self.map_ax.tick_params(labelsize=7)
        if len(track_w):
            self.map_ax.plot(track_w[:, 0], track_w[:, 1], color='0.6', lw=1.0)
        self.map_ax.set_aspect('equal', adjustable='datalim')
        self.map_dot = self.map_ax.plot([], [], 'o', color=ANCHOR_COLOUR[:3], ms=5)[0]
        self.dynamic.append((self.map_ax, self.map_dot))
        handles = [Line2D([], [], color=STATUS_COLOURS[s][:3], lw=3.0, label=text)
                   for s, text in (('tension', 'link: tension'),
                                   ('near_minimum', 'near the minimum'),
                                   ('compression', 'compression'),
                                   ('slack', 'slack / fault'))]
        handles += [Line2D([], [], color=c[:3], lw=2.0, label=f'body {a}')
                    for c, a in zip(AXIS_COLOURS, 'xyz')]
        handles += [Line2D([], [], color=THRUST_COLOUR[:3], lw=6.0, alpha=0.45,
                           label='thrust'),
                    Line2D([], [], ls='', marker='x', color=REFERENCE_COLOUR[:3], ms=9,
                           mew=2.5, label='reference'),
                    Patch(facecolor=DECK_COLOUR[:3], alpha=DECK_COLOUR[3], label='platform'),
                    Line2D([], [], color='0.45', lw=1.0, label='vehicle path'),
                    Line2D([], [], color='0.55', lw=1.0, ls=':', label='anchor path')]
        self.legend = _legend_strip(handles, self.fig.canvas.get_width_height()[0],
                                    int(round(LEGEND_HEIGHT_FRACTION * FIGURE_SIZE_IN[1] * DPI)))
        self._background = None

    def _shift(self, frame: Frame) -> np.ndarray:
        """The anchor's horizontal position: subtracted from world points to draw them."""
        for scene in frame.scenes.values():
            if scene is not None:
                return np.array([scene.anchor_w[0], scene.anchor_w[1], 0.0])
        if len(frame.anchor_trail):
            return np.array([frame.anchor_trail[-1, 0], frame.anchor_trail[-1, 1], 0.0])
        return np.zeros(3)

    def _trail(self, points_w: np.ndarray, shift: np.ndarray) -> np.ndarray:
        """The newest stretch of a trail that stays in the view (anchor-relative)."""
        rel = points_w - shift
        if not len(rel):
            return rel
        outside = np.flatnonzero(~self.box.inside(rel))
        return rel[outside[-1] + 1:] if outside.size else rel

    def draw(self, frame: Frame, speed: float, caption: str = '') -> None:
        """Update every moving artist to ``frame``."""
        text = f't = {frame.t_s:7.2f} s   {frame.phase}'
        if speed > 1.0 + 1e-9:
            text += f'   (x{speed:.2g} speed)'
        self.corner.set_text(text + (f'\n{caption}' if caption else ''))
        shift = self._shift(frame)
        self.map_dot.set_data([shift[0]], [shift[1]])
        for side, (_, artists) in self.panels.items():
            scene = frame.scenes.get(side)
            _set_line(artists['anchor_trail'], self._trail(frame.anchor_trail, shift))
            _set_line(artists['trail'], self._trail(frame.trails.get(side, _EMPTY), shift))
            if scene is None:
                for key in ('link', 'anchor', 'thrust', 'reference'):
                    _set_line(artists[key], _EMPTY)
                for line in artists['axes']:
                    _set_line(line, _EMPTY)
                artists['deck'].set_verts([np.zeros((4, 3))])
                artists['disc'].set_verts([np.zeros((3, 3))])
                artists['label'].set_text('no data')
                artists['label'].set_color('0.4')
                continue
            vehicle, anchor = scene.vehicle_w - shift, scene.anchor_w - shift
            artists['deck'].set_verts([scene.deck_corners_w - shift])
            artists['disc'].set_verts([_disc(scene, self.settings.vehicle_diameter_m) - shift])
            _set_line(artists['link'], np.array([anchor, vehicle]))
            artists['link'].set_color(scene.colour[:3])
            _set_line(artists['anchor'], anchor[None, :])
            for line, tip in zip(artists['axes'], scene.axis_tips_w):
                _set_line(line, np.array([vehicle, tip - shift]))
            _set_line(artists['thrust'], _EMPTY if scene.thrust_tip_w is None
                      else np.array([vehicle, scene.thrust_tip_w - shift]))
            _set_line(artists['reference'], _EMPTY if scene.reference_w is None
                      else (scene.reference_w - shift)[None, :])
            artists['label'].set_text(f'{scene.label}\nlink length {scene.link_length_m:.3f} m')
            artists['label'].set_color(scene.colour[:3])

    def rgb(self) -> np.ndarray:
        """The current frame as an (h, w, 3) uint8 array (the legend pasted at the bottom)."""
        canvas = self.fig.canvas
        if self._background is None:
            for _, artist in self.dynamic:
                artist.set_visible(False)
            canvas.draw()
            self._background = canvas.copy_from_bbox(self.fig.bbox)
            for _, artist in self.dynamic:
                artist.set_visible(True)
        canvas.restore_region(self._background)
        renderer = canvas.get_renderer()
        for owner, artist in self.dynamic:
            if hasattr(artist, 'do_3d_projection'):
                artist.do_3d_projection()
            if owner is self.fig:
                artist.draw(renderer)
            else:
                owner.draw_artist(artist)
        image = np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
        height = self.legend.shape[0]
        image[-height:] = self.legend
        return image

    def save_png(self, path: Path) -> None:
        """The current frame as a PNG."""
        self.plt.imsave(path, self.rgb())

    def close(self) -> None:
        """Release the figure."""
        self.plt.close(self.fig)


_EMPTY = np.zeros((0, 3))


def _legend_strip(handles: Sequence[Any], width: int, height: int) -> np.ndarray:
    """The legend rendered once as an (height, width, 3) image.

    Drawn into every frame by pasting: a legend redrawn by Matplotlib costs about a quarter
    of a frame's render time.
    """
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(width / DPI, height / DPI), dpi=DPI)
    fig.legend(handles=handles, loc='center', ncol=6, fontsize=11, frameon=False)
    fig.canvas.draw()
    strip = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    plt.close(fig)
    return strip[:height, :width]


def _set_line(line: Any, points: np.ndarray) -> None:
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    line.set_data_3d(points[:, 0], points[:, 1], points[:, 2])


# --------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------

def find_ffmpeg() -> str | None:
    """An ffmpeg executable that runs: ``imageio-ffmpeg``'s, else ``ffmpeg`` on the PATH."""
    candidates = []
    try:
        import imageio_ffmpeg
        candidates.append(imageio_ffmpeg.get_ffmpeg_exe())
    except (ImportError, RuntimeError):
        pass
    system = shutil.which('ffmpeg')
    if system is not None:
        candidates.append(system)
    for exe in candidates:
        try:
            if subprocess.run([exe, '-hide_banner', '-version'], capture_output=True,
                              timeout=30).returncode == 0:
                return exe
        except (OSError, subprocess.SubprocessError):
            continue
    return None


class Mp4Writer:
    """Frames piped as raw RGB to ffmpeg: H.264 (``libx264``, else ``mpeg4``), yuv420p."""

    suffix = '.mp4'

    def __init__(self, exe: str, path: Path, size: tuple[int, int], fps: float) -> None:
        encoders = subprocess.run([exe, '-hide_banner', '-encoders'], capture_output=True,
                                  text=True, timeout=30).stdout
        codec = ['-c:v', 'libx264', '-preset', 'veryfast', '-crf', '23'] \
            if ' libx264 ' in encoders else ['-c:v', 'mpeg4', '-q:v', '4']
        width, height = size
        self.path = path
        self._process = subprocess.Popen(
            [exe, '-y', '-loglevel', 'error', '-f', 'rawvideo', '-pix_fmt', 'rgb24',
             '-s', f'{width}x{height}', '-r', f'{fps:g}', '-i', '-', '-an', *codec,
             '-pix_fmt', 'yuv420p', '-movflags', '+faststart', str(path)],
            stdin=subprocess.PIPE, stderr=subprocess.PIPE)

    def add(self, rgb: np.ndarray) -> None:
        """Append one frame."""
        self._process.stdin.write(np.ascontiguousarray(rgb).tobytes())

    def close(self) -> None:
        """Finish the file; raises RuntimeError with ffmpeg's message when it failed."""
        self._process.stdin.close()
        error = self._process.stderr.read().decode(errors='replace')
        if self._process.wait() != 0 or not self.path.is_file():
            raise RuntimeError(f'ffmpeg failed: {error.strip()[-500:]}')


class GifWriter:
    """An animated GIF at half size, every ``step``-th frame (Pillow)."""

    suffix = '.gif'

    def __init__(self, path: Path, fps: float, step: int) -> None:
        self.path, self.step = path, max(1, step)
        self.duration_ms = int(round(1000.0 * self.step / fps))
        self._images: list[Any] = []
        self._count = 0

    def add(self, rgb: np.ndarray) -> None:
        """Keep the frame if it is one of every ``step``."""
        from PIL import Image
        if self._count % self.step == 0:
            image = Image.fromarray(rgb).reduce(2)
            self._images.append(image.quantize(colors=128, method=Image.Quantize.MEDIANCUT))
        self._count += 1

    def close(self) -> None:
        """Write the GIF (looping)."""
        first, *rest = self._images
        first.save(self.path, save_all=True, append_images=rest, duration=self.duration_ms,
                   loop=0, optimize=False)


class StripWriter:
    """A PNG of :data:`STRIP_FRAMES` evenly spaced frames at half size, two a row."""

    suffix = '.png'

    def __init__(self, path: Path, total: int) -> None:
        self.path = path
        self._wanted = set(np.linspace(0, max(total - 1, 0), STRIP_FRAMES).round().astype(int))
        self._tiles: list[np.ndarray] = []
        self._count = 0

    def add(self, rgb: np.ndarray) -> None:
        """Keep the frame if it is one of the strip's."""
        if self._count in self._wanted:
            self._tiles.append(rgb[::2, ::2])
        self._count += 1

    def close(self) -> None:
        """Tile the kept frames and write the PNG."""
        import matplotlib.pyplot as plt
        columns = 2
        height, width, _ = self._tiles[0].shape
        rows = math.ceil(len(self._tiles) / columns)
        sheet = np.full((rows * height, columns * width, 3), 255, dtype=np.uint8)
        for index, tile in enumerate(self._tiles):
            r, c = divmod(index, columns)
            sheet[r * height:(r + 1) * height, c * width:(c + 1) * width] = tile
        plt.imsave(self.path, sheet)


# --------------------------------------------------------------------------------------------
# The replay
# --------------------------------------------------------------------------------------------

@dataclass
class ReplayResult:
    """What :func:`render_replay` wrote (file names relative to the report folder).

    ``t0_s``: the bag's first sample [s, absolute]; every other time is relative to it.
    """

    video: str | None = None
    video_format: str | None = None
    key_frames: list[tuple[str, KeyFrame]] = field(default_factory=list)
    frames: int = 0
    fps: float = DEFAULT_FPS
    speed: float = 1.0
    render_s: float = 0.0
    t0_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready description (the report's ``replay`` section).

        Key-frame times are seconds since ``t0_s``, the bag's first sample.
        """
        return {'video': self.video, 'format': self.video_format, 'frames': self.frames,
                'fps': self.fps, 'speed': self.speed, 'render_s': self.render_s,
                't0_s': self.t0_s,
                'key_frames': [{'file': name, 'name': k.name, 't_s': k.t_s, 'title': k.title,
                                'source': k.source} for name, k in self.key_frames],
                'notes': self.notes}


@dataclass(frozen=True)
class ReplayOptions:
    """Options of :func:`render_replay` (``analyze_bag``'s ``--replay-*`` flags).

    Attributes:
        enabled: render at all (``--no-replay`` clears it).
        video_format: ``auto`` (MP4, else GIF, else PNG strip), or where that chain starts.
        fps: frames per second of bag time (and of the video).
        max_frames: at most this many frames; a longer bag plays faster.
        phase_topic, contact_topic: the optional phase and contact topics (module docstring).
    """

    enabled: bool = True
    video_format: str = 'auto'
    fps: float = DEFAULT_FPS
    max_frames: int = DEFAULT_MAX_FRAMES
    phase_topic: str = DEFAULT_PHASE_TOPIC
    contact_topic: str = DEFAULT_CONTACT_TOPIC

    def __post_init__(self) -> None:
        if self.video_format not in VIDEO_FORMATS:
            raise ValueError(f'replay video_format={self.video_format!r}: must be one of '
                             f'{VIDEO_FORMATS}')
        if not (math.isfinite(self.fps) and 0.0 < self.fps <= 60.0):
            raise ValueError(f'replay fps={self.fps!r}: must be in (0, 60]')
        if isinstance(self.max_frames, bool) or not isinstance(self.max_frames, int) \
                or self.max_frames < 2:
            raise ValueError(f'replay max_frames={self.max_frames!r}: must be an int >= 2')

    def writer_order(self) -> list[str]:
        """The formats to try, in order."""
        order = ['mp4', 'gif', 'strip']
        return order if self.video_format == 'auto' else order[order.index(self.video_format):]


def render_replay(topics: Mapping[str, TopicData], out_dir: Path, link: LinkParams,
                  options: ReplayOptions = ReplayOptions(), *, title: str = '',
                  progress_style: str = 'auto',
                  settings: VizSettings = VizSettings()) -> ReplayResult:
    """Render the replay of ``topics`` into ``out_dir``: ``replay.*`` and ``keyframe_*.png``.

    The video format chain of ``options`` is tried in order, each fallback noted in the
    result's notes.
    """
    fps = options.fps
    order = options.writer_order()
    result = ReplayResult(fps=fps)
    data = load_replay_data(topics, options.phase_topic, options.contact_topic)
    if data is None:
        result.notes.append('replay: skipped, bag has no vehicle pose (sim/truth/vehicle_odom '
                            'or vehicle/odom)')
        return result
    result.notes.extend(data.notes)
    result.t0_s = data.t0_s
    started = time.perf_counter()
    times, speed = frame_times(data, fps, options.max_frames)
    result.speed = speed
    keys = find_key_frames(data, link)
    frames = sample_frames(data, times, link, settings)
    # Each key frame is sampled with the video's frames before it, for its trails.
    key_frames = [sample_frames(data, np.append(times[(times >= k.t_s - TRAIL_S)
                                                      & (times < k.t_s)], k.t_s),
                                link, settings)[-1] for k in keys]
    sides = [side for side in SIDES if side in data.sides]
    track = (data.platform_position.values if data.platform_position is not None
             else np.zeros((1, 3)))
    # The view spans the flight up to the last key frame (touchdown or disarm): after a
    # disarm the simulated vehicle falls freely, and metres of fall would shrink the flight
    # to a corner of every panel. Later frames are clipped to the view.
    flown = [frame for frame in frames if not keys or frame.t_s <= keys[-1].t_s]
    figure = ReplayFigure(sides, view_box(flown + key_frames), track, title, settings)
    try:
        for index, (key, frame) in enumerate(zip(keys, key_frames), start=1):
            name = f'keyframe_{index}_{key.name}.png'
            figure.draw(frame, 1.0, caption=key.title)
            figure.save_png(out_dir / name)
            result.key_frames.append((name, key))
        result.video, result.video_format = _write_video(figure, frames, data, speed, fps,
                                                         out_dir, order, result.notes,
                                                         progress_style)
    finally:
        figure.close()
    result.frames = len(frames)
    result.render_s = time.perf_counter() - started
    return result


def _write_video(figure: ReplayFigure, frames: Sequence[Frame], data: ReplayData, speed: float,
                 fps: float, out_dir: Path, order: Sequence[str], notes: list[str],
                 progress_style: str) -> tuple[str | None, str | None]:
    """Try the writers of ``order`` until one succeeds; ``(file name, format)``."""
    for kind in order:
        if kind == 'mp4':
            exe = find_ffmpeg()
            if exe is None:
                notes.append('replay: no ffmpeg (install imageio-ffmpeg, or ffmpeg on the '
                             'PATH); falling back to a GIF')
                continue
            width, height = figure.fig.canvas.get_width_height()
            writer: Any = Mp4Writer(exe, out_dir / 'replay.mp4', (width, height), fps)
        elif kind == 'gif':
            writer = GifWriter(out_dir / 'replay.gif', fps,
                               math.ceil(len(frames) / GIF_MAX_FRAMES))
        else:
            writer = StripWriter(out_dir / 'replay_strip.png', len(frames))
        try:
            with Progress(len(frames), f'replay ({kind})', unit='frames',
                          style=progress_style) as progress:
                for frame in frames:
                    figure.draw(frame, speed)
                    writer.add(figure.rgb())
                    progress.advance()
            writer.close()
        except (OSError, RuntimeError, ValueError) as exc:
            notes.append(f'replay: the {kind} writer failed ({exc}); trying the next format')
            continue
        return writer.path.name, kind
    return None, None
