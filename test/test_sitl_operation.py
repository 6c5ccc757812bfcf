"""End-to-end software-in-the-loop: the whole operation on the ship deck (issue 12).

One flight of ``scripts/run_sim.sh deck`` as a user runs it: the vehicle starts at rest on the
rolling, heaving deck (``initial.on_platform``, ``contact.enabled``), the whole node set and
the bridge in separate processes, the mission in its operation mode (engage, OFFBOARD, arm on
the deck, ``operation/take_off``, the tethered flight, ``operation/land``, disarm when the
controller reports ``operation/landed``, which it derives from the estimate, the IMU and the
applied inputs). The assertions read the mission's result and the bag
(:mod:`tethered_uav_ros.tools.analyze_operation`): the phases in order, the landed state
reported before the disarm, and from the simulator's ground truth that the vehicle stood on
the deck at the disarm and touched down within the issue's 0.3 m/s. The tilt and the slide
are printed by that tool, not asserted here (docs/operation.md gives the measured spread).

Free ports (``--ports free``) and the session's ROS domain keep it out of the way of a stack
running beside the suite.
"""

import json
from pathlib import Path
import subprocess

import pytest

from conftest import ros_subprocess_env
from tethered_uav_ros.control.operation import OperationConfig, Phase
from tethered_uav_ros.tools.analyze_bag import read_bag
from tethered_uav_ros.tools.analyze_operation import figures

REPO_ROOT = Path(__file__).resolve().parents[1]
RUN_SIM = REPO_ROOT / 'scripts' / 'run_sim.sh'
# Start-up (~8 s), the operation (~50 s: 8 s of deck history before the lift-off window,
# ~6 s of take-off, the flight hold, ~20 s of landing with the touchdown window), the stop
# and the analysis: ~90 s on the 2-core machine; the bound only turns a hang into a failure.
RUN_TIMEOUT_S = 300.0
#: The phases of a nominal operation, in order (the deck's: no abort, no skipped phase).
PHASES = tuple(p.value for p in (Phase.GROUNDED, Phase.TENSION_UP, Phase.THRUST_RAMP,
                                 Phase.CLIMB, Phase.FLIGHT, Phase.APPROACH, Phase.WAIT_WINDOW,
                                 Phase.DESCENT, Phase.RAMP_DOWN, Phase.LANDED))
#: The issue's touchdown target [m/s] (normal velocity, truth).
TOUCHDOWN_SPEED_MAX_M_S = 0.3
# The centre of mass above the deck while standing: the landing gear's 8 cm
# (OperationConfig.standing_height) less the feet's 0.2 mm static deflection; 2 cm covers
# the estimate-free truth of a vehicle tilted by the deck's 3 deg (0.15 m feet: 8 mm).
STANDING_TOLERANCE_M = 0.02


@pytest.fixture(scope='module')
def deck_flight(tmp_path_factory, ros_domain_id):
    run_dir = tmp_path_factory.mktemp('sitl_deck')
    proc = subprocess.run(
        ['bash', str(RUN_SIM), 'deck', '--run-dir', str(run_dir), '--ports', 'free',
         '--replay-fps', '2'],
        cwd=REPO_ROOT, env=ros_subprocess_env(ros_domain_id), capture_output=True, text=True,
        timeout=RUN_TIMEOUT_S)
    return proc, run_dir


def _explain(proc, run_dir: Path) -> str:
    tails = []
    for log in sorted((run_dir / 'logs').glob('*.log')) if (run_dir / 'logs').is_dir() else ():
        lines = log.read_text(errors='replace').splitlines()
        tails.append(f'--- {log.name}\n' + '\n'.join(lines[-10:]))
    return (f'run_sim.sh exit {proc.returncode}\nstdout:\n{proc.stdout[-4000:]}\n'
            f'stderr:\n{proc.stderr[-2000:]}\n' + '\n'.join(tails))


def test_the_whole_operation_on_the_deck_ends_landed_and_disarmed(deck_flight):
    proc, run_dir = deck_flight
    assert proc.returncode == 0, _explain(proc, run_dir)
    result = json.loads((run_dir / 'mission.json').read_text())
    assert result['status'] == 0 and result['vehicle'] == 'landed and disarmed', result
    seen = [phase for i, phase in enumerate(result['operation_phases'])
            if i == 0 or phase != result['operation_phases'][i - 1]]
    assert tuple(seen) == PHASES, (seen, _explain(proc, run_dir))


def test_the_disarm_follows_the_landed_state_with_the_vehicle_on_the_deck(deck_flight):
    proc, run_dir = deck_flight
    assert proc.returncode == 0, _explain(proc, run_dir)
    result = figures(read_bag(run_dir / 'bag', progress_style='off'))
    assert result.flown and result.disarmed, result
    # operation/landed (the controller's, from the estimate) came first; the truth then had
    # the vehicle standing on the deck.
    assert result.landed_before_disarm and result.contact_at_disarm, result
    standing = OperationConfig().standing_height_m
    assert abs(result.height_at_disarm_m - standing) < STANDING_TOLERANCE_M, result
    assert 0.0 < result.touchdown_speed_m_s <= TOUCHDOWN_SPEED_MAX_M_S, result
