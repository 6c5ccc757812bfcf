"""The mission's safety judgement without ROS: landed, alive, ready to re-enter OFFBOARD.

``tools/mission.py`` feeds these classes from its topics and passes the time in, so every
rule here is tested without a stack (``test/test_flight_safety.py``):

- :class:`LandedDetector`: the landed condition. The only state in which the mission
  disarms. From the estimate (height of the vehicle above the anchor ``O_C`` and its speed
  relative to the platform, from ``tether/state``), the commanded collective thrust
  (``cmd/body_rate_thrust``) and, when a source exists, contact evidence (a
  ``std_msgs/Bool``, true while the vehicle touches the platform), all fresh and all holding
  without a break for ``confirm_s``:

  ``h = l cos(delta) sin(phi) <= max_height_m`` (the height of ``p_R - O_C`` along the
  platform's ``z_C``, (4.1)), ``|q'|_C = sqrt(l'^2 + (l cos(delta) phi')^2 + (l delta')^2)
  <= max_speed_mps``, ``thrust <= max_thrust_fraction m g`` (a vehicle that flies needs
  about ``m g`` plus the link's pull, so a low thrust with the vehicle at rest means that
  something else carries it), and ``contact`` true if ``require_contact`` (false evidence
  always vetoes). Anything unknown or stale counts as *not landed*: in doubt the motors stay
  on.
- :class:`NodeWatch`: every process the launcher started is still alive (its PID from the
  launcher's ``pids`` file, not a zombie, still running the node's module or, for the
  composed process, the composition runner; a composed process's nodes are named with it).
- :class:`Liveness`: live evidence that the flight is being flown: counters of the nodes'
  ``/diagnostics`` that must keep growing (commands reaching the bridge, setpoints sent to
  the autopilot, estimates published, autopilot messages received), instead of latched
  values such as ``mavlink/armed`` that stay ``true`` after the stack is dead.
- :class:`ReentryGate`: after the autopilot's failsafe has left OFFBOARD, the mission asks
  for OFFBOARD again only after a fresh setpoint stream and a healthy estimate (and a
  controller that tracks) held together for ``settle_s`` (PX4 wants the stream for > 1 s
  before the switch, like the first entry).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Mapping, Sequence

from tethered_uav_ros.core.specs import check_fields, param


@dataclass(frozen=True)
class LandedConfig:
    """Thresholds of the landed condition (module docstring)."""

    max_height_m: float = param(0.15, description='height of the vehicle above the anchor '
                                'O_C, along z_C, up to which it may be landed', unit='m',
                                min=0.0, max=10.0)
    max_speed_mps: float = param(0.1, description='speed relative to the platform up to which '
                                 'the vehicle is at rest', unit='m/s', min=0.0, max=5.0)
    max_thrust_fraction: float = param(0.3, description='commanded thrust, as a fraction of '
                                       'the weight m g, up to which something else carries '
                                       'the vehicle', unit='1', min=0.0, max=1.0)
    confirm_s: float = param(1.0, description='the condition holds this long without a break',
                             unit='s', min=0.0, max=30.0)
    max_age_s: float = param(0.5, description='evidence older than this counts as unknown',
                             unit='s', above=0.0, max=10.0)
    require_contact: bool = param(False, description='landed needs contact evidence (true) in '
                                  'addition to the estimate and the thrust', unit='bool')

    def __post_init__(self) -> None:
        check_fields(self)


def height_and_speed(q: Sequence[float], q_dot: Sequence[float]) -> tuple[float, float]:
    """Height [m] of ``p_R - O_C`` along ``z_C`` and speed [m/s] relative to ``F_C``.

    ``q = (l, phi, delta)``, ``q' = (l', phi', delta')``; the position is ``l d`` with ``d``
    of (4.1), so ``h = l cos(delta) sin(phi)`` and ``|d/dt (l d)|^2 = l'^2 + (l cos(delta)
    phi')^2 + (l delta')^2`` (``d``, ``d_phi``, ``d_delta`` are orthogonal).
    """
    length, elevation, azimuth = (float(v) for v in q[:3])
    rate, elevation_rate, azimuth_rate = (float(v) for v in q_dot[:3])
    height = length * math.cos(azimuth) * math.sin(elevation)
    speed = math.sqrt(rate ** 2 + (length * math.cos(azimuth) * elevation_rate) ** 2
                      + (length * azimuth_rate) ** 2)
    return height, speed


class LandedDetector:
    """The landed condition of the module docstring; time is passed in (``now_s``)."""

    def __init__(self, config: LandedConfig, mass_kg: float, gravity_mps2: float) -> None:
        if not (math.isfinite(mass_kg) and mass_kg > 0 and math.isfinite(gravity_mps2)
                and gravity_mps2 > 0):
            raise ValueError(f'mass_kg={mass_kg!r}, gravity_mps2={gravity_mps2!r}: must be '
                             'finite and > 0')
        self.config = config
        self.weight_n = mass_kg * gravity_mps2
        self._estimate: tuple[float, float, float] | None = None  # (t, height, speed)
        self._thrust: tuple[float, float] | None = None
        self._contact: tuple[float, bool] | None = None
        self._since_s: float | None = None
        self.reason = 'no evidence yet'

    def observe_estimate(self, now_s: float, q: Sequence[float], q_dot: Sequence[float]) -> None:
        """A ``tether/state`` sample: ``q = (l, phi, delta)`` [m, rad], ``q'``."""
        height, speed = height_and_speed(q, q_dot)
        if math.isfinite(height) and math.isfinite(speed):
            self._estimate = (now_s, height, speed)

    def observe_thrust(self, now_s: float, thrust_n: float) -> None:
        """A commanded collective thrust [N]."""
        if math.isfinite(thrust_n):
            self._thrust = (now_s, float(thrust_n))

    def observe_contact(self, now_s: float, contact: bool) -> None:
        """Contact evidence: true while the vehicle touches the platform."""
        self._contact = (now_s, bool(contact))

    def _fresh(self, sample: tuple | None, now_s: float) -> bool:
        return sample is not None and now_s - sample[0] <= self.config.max_age_s

    def _condition(self, now_s: float) -> str:
        """'' when every part of the condition holds now, else why not."""
        c = self.config
        if not self._fresh(self._estimate, now_s):
            return 'no fresh estimate'
        _, height, speed = self._estimate
        if height > c.max_height_m:
            return f'height {height:.2f} m > {c.max_height_m} m'
        if speed > c.max_speed_mps:
            return f'speed {speed:.2f} m/s > {c.max_speed_mps} m/s'
        contact = self._contact if self._fresh(self._contact, now_s) else None
        if contact is not None and not contact[1]:
            return 'contact evidence says airborne'
        if not self._fresh(self._thrust, now_s):
            return 'no fresh thrust command'
        thrust = self._thrust[1]
        if thrust > c.max_thrust_fraction * self.weight_n:
            return (f'thrust {thrust:.1f} N > {c.max_thrust_fraction:g} m g = '
                    f'{c.max_thrust_fraction * self.weight_n:.1f} N')
        if c.require_contact and contact is None:
            return 'no contact evidence (require_contact)'
        return ''

    @property
    def evidence_against(self) -> bool:
        """The last :meth:`landed` was refused by fresh evidence (not by missing evidence)."""
        return self.reason.split(' ')[0] in ('height', 'speed', 'thrust', 'contact')

    def landed(self, now_s: float) -> bool:
        """Whether the vehicle is landed now; :attr:`reason` says why not (or since when)."""
        why_not = self._condition(now_s)
        if why_not:
            self._since_s = None
            self.reason = why_not
            return False
        if self._since_s is None:
            self._since_s = now_s
        held = now_s - self._since_s
        if held < self.config.confirm_s:
            self.reason = f'condition held {held:.1f} of {self.config.confirm_s} s'
            return False
        self.reason = f'landed (condition held {held:.1f} s)'
        return True

    def height_m(self) -> float:
        """The last estimated height [m] (NaN before any)."""
        return math.nan if self._estimate is None else self._estimate[1]


# --- node processes -----------------------------------------------------------------------


def read_pid_file(path: Path) -> dict[str, tuple[int, tuple[str, ...]]]:
    """``name -> (pid, nodes)`` from a launcher's ``pids`` file (the last line of a name wins).

    A line is ``NAME PID`` for a process that runs the node ``NAME``, or ``NAME PID NODE...``
    for one that runs several (``composed 4242 imu_ingest estimator controller``, written by
    ``scripts/launch_stack.sh``); ``nodes`` is ``(NAME,)`` for the first kind.
    """
    processes: dict[str, tuple[int, tuple[str, ...]]] = {}
    try:
        text = Path(path).read_text()
    except OSError:
        return processes
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1].isdigit():
            processes[parts[0]] = (int(parts[1]), tuple(parts[2:]) or (parts[0],))
    return processes


def read_pids(path: Path) -> dict[str, int]:
    """``name -> pid`` of every process of a launcher's ``pids`` file (:func:`read_pid_file`)."""
    return {name: pid for name, (pid, _) in read_pid_file(path).items()}


def process_of(node: str, processes: Mapping[str, tuple[int, tuple[str, ...]]]) -> str | None:
    """The name of the process of :func:`read_pid_file` that runs ``node`` (None: none)."""
    return next((name for name, (_, nodes) in processes.items() if node in nodes), None)


def process_alive(pid: int, module_hint: str = '', proc: Path = Path('/proc')) -> bool:
    """``pid`` runs (not a zombie, not gone) and, if given, its command line names the hint.

    The hint (``nodes.controller``) guards against a PID that the kernel reused. A process
    whose command line is its parent's has been forked and not yet run its program (the
    launcher writes ``$!`` of its subshell, which then execs the node): it is starting, so
    alive. Without that, on a machine at load 20 the mission saw the launcher's command
    line under a node's PID 1.1 s after the start and failed the flight with "node
    controller ... died" before any node had run (fault table, kill9_gimbal_driver).
    """
    try:
        stat = (proc / str(pid) / 'stat').read_text()
        cmdline = (proc / str(pid) / 'cmdline').read_bytes()
    except OSError:
        return False
    # The state follows the parenthesised command name, which may itself hold spaces.
    fields = stat[stat.rfind(')') + 2:].split()
    if not fields or fields[0] in ('Z', 'X', 'x'):
        return False
    if not module_hint or module_hint in cmdline.replace(b'\0', b' ').decode(errors='replace'):
        return True
    try:
        return cmdline == (proc / fields[1] / 'cmdline').read_bytes()
    except (OSError, IndexError):
        return False


#: The launcher's name of the process that runs composed nodes (``scripts/launch_stack.sh
#: --compose``) and the module its command line names (not ``nodes.composed``).
COMPOSED_PROCESS = 'composed'
COMPOSED_MODULE = 'ros.composition'


class NodeWatch:
    """The processes of a launcher's ``pids`` file, checked against ``/proc``.

    A process counts as dead once it has been gone for longer than ``grace_s`` (0: at once);
    a launcher that restarts nodes writes the new PID to the file, which ends the grace. The
    composed process runs several nodes: :meth:`runs_dead_node` and :meth:`describe` name
    them, so a mission that asks whether the controller lives asks its process.
    """

    def __init__(self, pid_file: Path, grace_s: float = 0.0, proc: Path = Path('/proc'),
                 module_format: str = 'nodes.{name}') -> None:
        if not (math.isfinite(grace_s) and grace_s >= 0):
            raise ValueError(f'grace_s={grace_s!r}: must be finite and >= 0')
        self.pid_file = Path(pid_file)
        self.grace_s = grace_s
        self._proc = proc
        self._format = module_format
        self._gone_since: dict[str, float] = {}
        self.pids: dict[str, int] = {}
        #: Process name -> the nodes it runs (``(name,)`` for a node's own process).
        self.nodes: dict[str, tuple[str, ...]] = {}

    def dead(self, now_s: float) -> list[tuple[str, int]]:
        """``(process name, pid)`` of every process dead for longer than the grace."""
        processes = read_pid_file(self.pid_file)
        self.pids = {name: pid for name, (pid, _) in processes.items()}
        self.nodes = {name: nodes for name, (_, nodes) in processes.items()}
        dead = []
        for name, pid in self.pids.items():
            hint = COMPOSED_MODULE if name == COMPOSED_PROCESS else self._format.format(name=name)
            if process_alive(pid, hint, self._proc):
                self._gone_since.pop(name, None)
                continue
            since = self._gone_since.setdefault(name, now_s)
            if now_s - since >= self.grace_s:
                dead.append((name, pid))
        return dead

    def runs_dead_node(self, node: str, now_s: float) -> bool:
        """The process that runs ``node`` (its own or the composed one) is dead."""
        return any(node in self.nodes.get(name, (name,)) for name, _ in self.dead(now_s))

    def describe(self, name: str, pid: int) -> str:
        """``controller (pid 12)``, or ``composed [imu_ingest estimator controller] (pid 12)``."""
        nodes = self.nodes.get(name, (name,))
        inside = '' if nodes == (name,) else f' [{" ".join(nodes)}]'
        return f'{name}{inside} (pid {pid})'


# --- live evidence from /diagnostics --------------------------------------------------------

#: Evidence name -> (node, diagnostics task, counter that grows while it is alive).
EVIDENCE: Mapping[str, tuple[str, str, str]] = {
    'commands': ('mavlink_bridge', 'command', 'commands_received'),
    'setpoints': ('mavlink_bridge', 'command', 'setpoints_sent'),
    'estimates': ('estimator', 'estimate', 'published'),
    'autopilot': ('mavlink_bridge', 'link', 'rx_messages'),
}

#: What each stale evidence means, for the operator.
EVIDENCE_MEANING: Mapping[str, str] = {
    'commands': 'no controller command reached the bridge',
    'setpoints': 'the bridge sent no setpoint to the autopilot',
    'estimates': 'the estimator published no estimate',
    'autopilot': 'no MAVLink message from the autopilot',
}


@dataclass
class _Counter:
    value: float = math.nan
    grew_s: float = math.nan


class DiagnosticsView:
    """The latest ``/diagnostics`` status of each node and task, with its receive time."""

    def __init__(self) -> None:
        self.statuses: dict[tuple[str, str], tuple[float, int, str, dict[str, str]]] = {}
        self._counters: dict[str, _Counter] = {name: _Counter() for name in EVIDENCE}

    def observe(self, now_s: float, name: str, level: int, message: str,
                values: Mapping[str, str]) -> None:
        """One ``DiagnosticStatus`` (``name`` is ``'<node>: <task>'``)."""
        node, _, task = name.partition(': ')
        node = node.rsplit('/', 1)[-1]
        self.statuses[(node, task)] = (now_s, int(level), message, dict(values))
        for evidence, (e_node, e_task, key) in EVIDENCE.items():
            if (node, task) != (e_node, e_task):
                continue
            try:
                value = float(values[key])
            except (KeyError, ValueError):
                continue
            counter = self._counters[evidence]
            if not value <= counter.value:  # grew (or first value)
                counter.grew_s = now_s
            counter.value = value

    def status(self, node: str, task: str, now_s: float,
               max_age_s: float) -> tuple[int, str, dict[str, str]] | None:
        """``(level, message, values)`` of a status received within ``max_age_s``."""
        entry = self.statuses.get((node, task))
        if entry is None or now_s - entry[0] > max_age_s:
            return None
        return entry[1], entry[2], entry[3]

    def grew_s(self, evidence: str) -> float:
        """When the evidence's counter last grew (NaN: never)."""
        return self._counters[evidence].grew_s


class Liveness:
    """Judges the flight from evidence that keeps arriving (module docstring).

    ``start(now_s)`` begins the judgement (the arming); an evidence whose counter has not grown
    for ``timeout_s`` since then is stale. ``required`` names the evidence judged.
    """

    def __init__(self, view: DiagnosticsView, timeout_s: float,
                 required: Sequence[str] = tuple(EVIDENCE)) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f'timeout_s={timeout_s!r}: must be finite and > 0')
        unknown = sorted(set(required) - set(EVIDENCE))
        if unknown:
            raise ValueError(f'required={list(required)!r}: unknown evidence {unknown} '
                             f'(known: {sorted(EVIDENCE)})')
        self.view = view
        self.timeout_s = timeout_s
        self.required = tuple(required)
        self._start_s: float | None = None

    def start(self, now_s: float) -> None:
        """Judge from now on."""
        self._start_s = now_s

    def stale(self, now_s: float) -> list[tuple[str, float]]:
        """``(evidence, age_s)`` of every required evidence that stopped growing."""
        if self._start_s is None:
            return []
        stale = []
        for evidence in self.required:
            grew = self.view.grew_s(evidence)
            last = max(grew, self._start_s) if math.isfinite(grew) else self._start_s
            if now_s - last > self.timeout_s:
                stale.append((evidence, now_s - last))
        return stale


#: The outputs whose tracking error shows a vehicle that left its reference [m, rad, rad].
POSITION_OUTPUTS = ('link_length', 'elevation', 'azimuth')


def diverged(error: Mapping[str, float], bound: float) -> str:
    """Why the controller's tracking error says the flight diverged, or ``''``.

    ``error``: the latest ``controller/error`` (output name -> reference minus estimate).
    A position error of ``link_length`` [m], ``elevation`` or ``azimuth`` [rad] above
    ``bound`` is a vehicle that left its reference (a fall, a law resumed far from its plan):
    measured in SITL, such flights went on to 6 m of length error and below the anchor while
    every node stayed alive and every counter kept growing. NaN is the controller's "no error
    of this output" (the operation's phases on the feet track no flat output) and is skipped.
    """
    far = [(name, abs(float(error[name]))) for name in POSITION_OUTPUTS if name in error]
    far = [(name, value) for name, value in far if value > bound]
    if not far:
        return ''
    return ('the vehicle left its reference: '
            + ', '.join(f'|error {name}| = {value:.3g}' for name, value in far)
            + f' > max_tracking_error {bound:g}')


def describe_stale(stale: Sequence[tuple[str, float]]) -> str:
    """One line for the operator: what stopped and for how long."""
    return '; '.join(f'{EVIDENCE_MEANING[name]} for {age:.1f} s' for name, age in stale)


# --- re-entering OFFBOARD ---------------------------------------------------------------------


@dataclass(frozen=True)
class ReentryConfig:
    """When the mission may ask for OFFBOARD again after the autopilot's failsafe left it."""

    settle_s: float = param(1.5, description='a fresh setpoint stream and a healthy estimate '
                            'hold together this long before OFFBOARD is requested (> 1 s: PX4 '
                            'wants the stream first)', unit='s', above=1.0, max=30.0)
    timeout_s: float = param(20.0, description='after leaving OFFBOARD, give up re-entering '
                             'after this long (the autopilot keeps its failsafe hold)', unit='s',
                             above=0.0, max=600.0)
    attempts: int = param(3, description='OFFBOARD requests per loss', unit='1', min=1, max=20)
    status_max_age_s: float = param(2.5, description='a /diagnostics status older than this '
                                    'counts as missing', unit='s', above=0.0, max=30.0)
    max_offset: float = param(0.5, description='OFFBOARD is requested with the estimate '
                              "within this of the mission's hold point in link_length [m], "
                              'elevation and azimuth [rad], or farther when the controller '
                              'reports a feasible replan from the estimate (resume_replan): '
                              'a law resumed far from its plan without one diverged in SITL '
                              "(a deck that moved on under the autopilot's hold); else the "
                              'autopilot keeps its failsafe', unit='m or rad', above=0.0,
                              max=10.0)

    track_timeout_s: float = param(3.0, description='in OFFBOARD, a controller in its safe '
                                   'hold (no feasible replan at the resume, no estimate) longer '
                                   'than this fails the flight: the autopilot takes the hold '
                                   'commands, which do not hold a position', unit='s',
                                   above=0.0, max=60.0)

    def __post_init__(self) -> None:
        check_fields(self)


def controller_holding(view: DiagnosticsView, now_s: float, max_age_s: float) -> str:
    """The controller's safe hold and its reason while it holds instead of tracking, else ''.

    From its ``control`` status (``mode`` ``safe_hold``: the autopilot takes its commands,
    but it has no estimate or no feasible replan to resume with); '' when it tracks, in its
    failsafe hold (the autopilot is not taking the commands: the re-entry's business) or
    when the status is missing (the liveness judges a silent controller).
    """
    control = view.status('controller', 'control', now_s, max_age_s)
    if control is None or control[2].get('mode') != 'safe_hold':
        return ''
    return f"controller {control[2]['mode']}: {control[2].get('reason', control[1])}"


def stream_fresh(view: DiagnosticsView, now_s: float, max_age_s: float) -> str:
    """'' when the bridge streams fresh controller setpoints now, else why not."""
    status = view.status('mavlink_bridge', 'command', now_s, max_age_s)
    if status is None:
        return 'no recent bridge diagnostics'
    state = status[2].get('command_state', '')
    if state != 'fresh':
        return f'bridge command {state or "unknown"}'
    grew = view.grew_s('setpoints')
    if not (math.isfinite(grew) and now_s - grew <= max_age_s):
        return 'setpoints are not being sent'
    return ''


def estimate_healthy(view: DiagnosticsView, health_quality: str | None, now_s: float,
                     max_age_s: float) -> str:
    """'' when the estimate is healthy and the controller tracks on it (or would, in OFFBOARD).

    ``health_quality`` is the latest ``estimator/health`` quality (None when that topic has
    not published: then the estimator's ``/diagnostics`` decide: level OK, publishing).
    """
    grew = view.grew_s('estimates')
    if not (math.isfinite(grew) and now_s - grew <= max_age_s):
        return 'no estimates being published'
    if health_quality is not None:
        if health_quality != 'nominal':
            return f'estimate {health_quality}'
    else:
        status = view.status('estimator', 'estimate', now_s, max_age_s)
        if status is None:
            return 'no recent estimator diagnostics'
        quality = status[2].get('quality')
        if quality is not None and quality != 'nominal':
            return f'estimate {quality}'
        if status[0] != 0 or status[2].get('publishing', 'True') != 'True':
            return f'estimator: {status[1]}'
    control = view.status('controller', 'control', now_s, max_age_s)
    if control is None:
        return 'no recent controller diagnostics'
    values = control[2]
    if 'mode' in values:
        # The controller's failsafe hold waits for OFFBOARD itself when nothing else is wrong
        # (``waiting_for_offboard``): the re-entry is what it needs to track again.
        waits = values['mode'] == 'failsafe_hold' and values.get('waiting_for_offboard') == 'True'
        if values['mode'] != 'tracking' and not waits:
            return f"controller {values['mode']}"
    elif (values.get('engaged') != 'True'
          or values.get('status') not in ('tracking', 'saturated')):
        return f"controller {values.get('status', 'unknown')}"
    return ''


def near_plan(q: Sequence[float] | None, q_plan: Sequence[float], max_offset: float) -> str:
    """Why the estimate ``q`` (l [m], phi, delta [rad]) is too far from ``q_plan``, or ``''``.

    The re-entry's third condition (:class:`ReentryConfig` ``max_offset``): measured in the
    fault table, flights whose OFFBOARD came back 2-8 s after a bridge or link stall, with the
    moving deck gone on under the autopilot's position hold, resumed from l 3.07 m and phi
    2.52 rad against the plan's 2.0 m and 0.8 rad and fell.
    """
    if q is None:
        return 'no estimate (tether/state) yet'
    offsets = [abs(float(a) - float(b)) for a, b in zip(q, q_plan)]
    if all(offset <= max_offset for offset in offsets):
        return ''
    shown = ', '.join(f'{float(v):.3g}' for v in q)
    planned = ', '.join(f'{float(v):.3g}' for v in q_plan)
    return (f'the estimate (l, phi, delta) = ({shown}) is {max(offsets):.3g} from the hold '
            f'point ({planned}), more than reentry.max_offset {max_offset:g}')


def replan_feasible(view: DiagnosticsView, now_s: float, max_age_s: float) -> str:
    """'' when the controller reports a feasible replan for its resume now, else why not.

    The controller's ``control`` status carries ``resume_replan`` while its hold waits for
    OFFBOARD: ``feasible`` when the replan from the current estimate (values and rates of the
    outputs) back to the plan passes the feasibility check
    (``ControlSupervisor.resume_replan``), else the check's reason.
    """
    control = view.status('controller', 'control', now_s, max_age_s)
    if control is None:
        return 'no recent controller diagnostics'
    replan = control[2].get('resume_replan')
    if replan is None:
        return 'the controller reports no resume replan'
    return '' if replan == 'feasible' else f'controller: {replan}'


def reachable(q: Sequence[float] | None, q_plan: Sequence[float], max_offset: float,
              why_no_replan: str) -> str:
    """The re-entry's third condition: '' when the plan is reachable from the estimate ``q``.

    Near the plan (:func:`near_plan`), or far from it with a feasible replan of the
    controller's resume (``why_no_replan`` empty, :func:`replan_feasible`): the resume then
    flies a reference from the state the vehicle is in back to the plan, instead of a law
    starting with the whole offset as its error. Else both reasons.
    """
    far = near_plan(q, q_plan, max_offset)
    if not far or not why_no_replan:
        return ''
    return f'{far}, and {why_no_replan}'


class ReentryGate:
    """Decides when to request OFFBOARD again after a loss (module docstring)."""

    def __init__(self, config: ReentryConfig) -> None:
        self.config = config
        self.lost_s: float | None = None
        self.requests = 0
        self._ready_since: float | None = None
        self.reason = ''

    def lost(self, now_s: float) -> None:
        """The autopilot left OFFBOARD (while armed) at ``now_s``."""
        if self.lost_s is None:
            self.lost_s, self.requests, self._ready_since = now_s, 0, None

    def recovered(self) -> None:
        """The autopilot is in OFFBOARD again."""
        self.lost_s, self._ready_since = None, None

    def expired(self, now_s: float) -> bool:
        """The loss has lasted beyond ``timeout_s`` or every request was used."""
        return self.lost_s is not None and (now_s - self.lost_s > self.config.timeout_s
                                            or self.requests >= self.config.attempts)

    def ready(self, now_s: float, why_not_stream: str, why_not_estimate: str) -> bool:
        """Whether to request OFFBOARD now (both conditions held for ``settle_s``)."""
        why_not = why_not_stream or why_not_estimate
        if why_not:
            self._ready_since = None
            self.reason = why_not
            return False
        if self._ready_since is None:
            self._ready_since = now_s
        if now_s - self._ready_since < self.config.settle_s:
            self.reason = (f'stream and estimate healthy for {now_s - self._ready_since:.1f} of '
                           f'{self.config.settle_s} s')
            return False
        self.reason = 'stream and estimate healthy'
        return True

    def requested(self, now_s: float) -> None:
        """An OFFBOARD request was sent; the next needs the conditions to settle again."""
        self.requests += 1
        self._ready_since = None
