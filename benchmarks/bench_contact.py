"""Cost of the landing gear's contact in the plant step (sim/contact.py), at the 2 ms RK4 step.

Prints the median wall time of ``CartesianPlant.step`` over 5 repetitions of 500 steps for the
plant without contact, with the vehicle standing on four feet on a 30 deg slope, and with the
contact model present but the vehicle 1 m above the surface, and the ratios to the bare step
measured in the same run (timings on a shared machine are noisy; the ratios are the figure).

    .venv/bin/python benchmarks/bench_contact.py
"""

from __future__ import annotations

import math
import time

import numpy as np

from tethered_uav_ros.core.frames import rot_y
from tethered_uav_ros.core.model import Inputs
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.sim.contact import ContactParams, resting_pose
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig, PlantState
from tethered_uav_ros.sim.platform_motion import StaticPlatform

STEPS, REPETITIONS = 500, 5


def main() -> None:
    """Run the three cases interleaved and print medians and ratios."""
    params = load_system_params(config_path('cable'))
    platform = StaticPlatform(rotation_wc=rot_y(math.radians(30.0)))
    contact = ContactParams()
    position, velocity, rotation, omega = resting_pose(params, contact, platform.state(0.0),
                                                       (1.0, 0.0))
    length = float(np.linalg.norm(position))
    standing = PlantState(0.0, position, velocity, rotation, omega, length, 0.0)
    flying = PlantState(0.0, position + platform.rotation_wc[:, 2], velocity, rotation, omega,
                        length, 0.0)
    idle = Inputs(0.0, np.zeros(3), 0.0)
    cases = (('no contact model', None, standing), ('standing on 4 feet', contact, standing),
             ('contact model, 1 m up', contact, flying))
    times: dict = {name: [] for name, _, _ in cases}
    for _ in range(REPETITIONS):
        for name, gear, initial in cases:
            plant = CartesianPlant(params, platform,
                                   PlantConfig(dt_s=2e-3, link_model='compliant'), initial, gear)
            start = time.perf_counter()
            for _ in range(STEPS):
                plant.step(idle)
            times[name].append((time.perf_counter() - start) / STEPS)
    base = float(np.median(times['no contact model']))
    for name, values in times.items():
        median = float(np.median(values))
        print(f'{name:24s} {median * 1e6:7.1f} us/step  x{median / base:.2f}')


if __name__ == '__main__':
    main()
