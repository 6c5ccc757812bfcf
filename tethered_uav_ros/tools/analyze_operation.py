"""The whole operation's landing figures from a SITL bag (ground truth, after the flight).

usage: ``python -m tethered_uav_ros.tools.analyze_operation BAG [--json FILE]``

Reads the simulator's truth (``sim/truth/tether_state``, ``sim/truth/vehicle_odom``,
``sim/truth/contact``), ``platform/odom``, ``mavlink/armed``, ``operation/landed`` and
``mission/phase`` of a ``scripts/run_sim.sh deck|slope30|slope50`` flight and prints the
issue's landing figures (``docs/operation.md``):

- **touchdown normal speed**: the largest rate of the centre of mass towards the surface over
  the 0.5 s before the first contact after the flight (the truth's height above the surface
  ``l cos(delta) sin(phi)``, finite differences at the simulator's publish rate);
- **tilt at touchdown**: the angle between the body's ``z_R`` and the surface normal ``z_C``;
- **slide**: the largest in-plane displacement of the centre of mass in ``F_C`` from 0.1 s
  after the touchdown to the end of the bag;
- **minimum link force** from the tension-up (``mission/phase`` ``tension_up``) to the disarm;
- **at the disarm**: the centre of mass's height above the surface, the truth's contact, and
  whether ``operation/landed`` was reported before it.

The figures are truth: the controller detects contact and the landed state from its own
estimate (never from these topics).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tethered_uav_ros.tools.analyze_bag import TopicData, find_topic, read_bag

#: Height above the standing height that counts as flown [m] (the flight point is ~1.7 m up).
FLOWN_M = 0.5
#: Before the first contact: the window of the touchdown speed [s].
TOUCHDOWN_WINDOW_S = 0.5


@dataclass(frozen=True)
class OperationFigures:
    """The landing figures of one flight (module docstring); NaN where not measured."""

    flown: bool
    touchdown_speed_m_s: float
    tilt_at_touchdown_deg: float
    slide_m: float
    min_link_force_n: float
    disarmed: bool
    landed_before_disarm: bool
    contact_at_disarm: bool
    height_at_disarm_m: float


def _quat_z(quat_wxyz: np.ndarray) -> np.ndarray:
    """The third column of the rotation of each quaternion ``(w, x, y, z)``."""
    w, x, y, z = (quat_wxyz[:, i] for i in range(4))
    return np.column_stack((2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)))


def _at(topic: TopicData, key: str, t_s: np.ndarray) -> np.ndarray:
    """The latest sample of ``key`` at or before each of ``t_s``."""
    times, values = topic.times_s(), topic.values(key)
    index = np.clip(np.searchsorted(times, t_s, side='right') - 1, 0, len(times) - 1)
    return values[index]


def figures(topics: dict) -> OperationFigures:
    """The figures of the bag's topics (``read_bag``)."""
    truth = find_topic(topics, 'sim/truth/tether_state')
    contact = find_topic(topics, 'sim/truth/contact')
    armed = find_topic(topics, 'mavlink/armed')
    if truth is None or contact is None or armed is None:
        raise ValueError('the bag lacks sim/truth/tether_state, sim/truth/contact or '
                         'mavlink/armed (a run_sim.sh flight with contact.enabled records them)')
    t = truth.times_s()
    q = np.column_stack([truth.values(f'position.{n}')
                         for n in ('link_length', 'elevation', 'azimuth')])
    force = truth.values('effort.link_length')
    height = q[:, 0] * np.cos(q[:, 2]) * np.sin(q[:, 1])
    point_xy = np.column_stack((q[:, 0] * np.cos(q[:, 2]) * np.cos(q[:, 1]),
                                -q[:, 0] * np.sin(q[:, 2])))
    armed_t, armed_v = armed.times_s(), armed.values('data')
    falls = np.flatnonzero((armed_v[:-1] == 1.0) & (armed_v[1:] == 0.0))
    disarm_t = float(armed_t[falls[-1] + 1]) if falls.size else math.inf
    nan = math.nan
    contact_t, contact_v = contact.times_s(), contact.values('data')
    standing = float(np.median(height[: max(1, len(height) // 20)]))
    flown_at = np.flatnonzero(height > standing + FLOWN_M)
    speed = tilt = slide = nan
    if flown_at.size:
        after = (contact_t > t[flown_at[-1]]) & (contact_v == 1.0)
        if np.any(after):
            touchdown = float(contact_t[after][0])
            rate = np.gradient(height, t)
            window = (t > touchdown - TOUCHDOWN_WINDOW_S) & (t <= touchdown + 0.04)
            speed = float(np.max(-rate[window]))
            odom, deck = find_topic(topics, 'sim/truth/vehicle_odom'), find_topic(
                topics, 'platform/odom')
            if odom is not None and deck is not None:
                z_r = _quat_z(_at(odom, 'quat_wxyz', np.array([touchdown])))[0]
                z_c = _quat_z(_at(deck, 'quat_wxyz', np.array([touchdown])))[0]
                tilt = math.degrees(math.acos(float(np.clip(z_r @ z_c, -1.0, 1.0))))
            settled = np.flatnonzero(t >= touchdown + 0.1)
            if settled.size:
                moved = point_xy[settled] - point_xy[settled[0]]
                slide = float(np.max(np.linalg.norm(moved, axis=1)))
    phase = find_topic(topics, 'mission/phase')
    tension_from = t[0]
    if phase is not None:
        starts = [s for s, row in zip(phase.times_s(), phase.rows)
                  if row.get('text') == 'tension_up']
        tension_from = starts[0] if starts else tension_from
    span = (t >= tension_from) & (t <= min(disarm_t, t[-1]))
    landed = find_topic(topics, 'operation/landed')
    landed_before = bool(landed is not None and np.any(
        (landed.values('data') == 1.0) & (landed.times_s() <= disarm_t)))
    disarmed = math.isfinite(disarm_t)
    return OperationFigures(
        flown=bool(flown_at.size), touchdown_speed_m_s=speed, tilt_at_touchdown_deg=tilt,
        slide_m=slide, min_link_force_n=float(np.min(force[span])) if np.any(span) else nan,
        disarmed=disarmed, landed_before_disarm=landed_before,
        contact_at_disarm=bool(disarmed and _at(contact, 'data', np.array([disarm_t]))[0]),
        height_at_disarm_m=float(np.interp(disarm_t, t, height)) if disarmed else nan)


def main(argv: list[str] | None = None) -> int:
    """Print the figures of a bag (exit 1 when it holds no flown operation)."""
    parser = argparse.ArgumentParser(prog='analyze_operation',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('bag', type=Path, help='the bag directory of a run_sim.sh flight')
    parser.add_argument('--json', type=Path, default=None, help='also write them as JSON')
    args = parser.parse_args(argv)
    try:
        result = figures(read_bag(args.bag, progress_style='off'))
    except (ValueError, OSError) as exc:
        print(f'analyze_operation: {exc}', file=sys.stderr)
        return 1
    for name, value in asdict(result).items():
        print(f'{name}: {value:.4g}' if isinstance(value, float) else f'{name}: {value}')
    if args.json is not None:
        args.json.write_text(json.dumps(asdict(result)) + '\n')
    return 0 if result.flown else 1


if __name__ == '__main__':
    sys.exit(main())
