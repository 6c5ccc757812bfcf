"""Faults injected into short SITL flights, with asserted outcomes and a table.

See ``tethered_uav_ros/tools/fault_injection.py`` (``--list`` names the faults). Example:
``python benchmarks/fault_injection.py --only kill9_controller stop1.5_estimator``.
"""

import sys

from tethered_uav_ros.tools.fault_injection import main

if __name__ == '__main__':
    sys.exit(main())
