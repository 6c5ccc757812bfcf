"""The package builds with colcon as a ROS ament_python package and its executables start.

This is the check that `ros2 run tethered_uav_ros <exe>` would work on a ROS install (no
`ros2` CLI is available here): `ros2 run` finds the ament index marker of the package on
AMENT_PREFIX_PATH and then an executable file named <exe> under <prefix>/lib/<package>/.
A pip install puts console scripts into bin/ instead, so only a colcon build proves it.

The expected executables are the CONSOLE_SCRIPTS list in setup.py, so every entry added
there is checked without changing this file.

The node executables (the entries whose module is in tethered_uav_ros.nodes) are also run
from the install tree together, as `ros2 run` would start them: the installed
lib/tethered_uav_ros/<name> in a shell that sourced install/setup.bash, with the installed
share/tethered_uav_ros/config/cable.yaml as params file and free ports. Each must publish on
/diagnostics, stay up and exit 0 on SIGINT.
"""

import ast
from collections.abc import Iterator
from configparser import ConfigParser
from dataclasses import dataclass
import os
from pathlib import Path
import shutil
import subprocess
import sys
import time

import pytest

from ros_testing import (STARTUP_TIMEOUT_S, CommandProcess, DiagnosticsProbe, port_overrides,
                         wait_until)

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = 'tethered_uav_ros'
COLCON = Path(sys.executable).parent / 'colcon'

# Top-level entries of the work tree that are not part of the package source: the venv,
# colcon's own output of an in-tree build, and run results.
TOP_LEVEL_EXCLUDES = frozenset(
    {'.venv', '.git', 'build', 'install', 'log', 'results', '.pytest_cache'})

# colcon on 2 cores takes ~10 s here; the margin covers a loaded machine.
COLCON_TIMEOUT_S = 300.0
# An executable's --help imports its module (and possibly rclpy, numpy, CasADi).
HELP_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class ConsoleScript:
    """One 'name = module:function' entry of setup.py's CONSOLE_SCRIPTS."""

    name: str
    module: str
    function: str


def _read_console_scripts() -> list[ConsoleScript]:
    """Parse CONSOLE_SCRIPTS from setup.py without running it."""
    tree = ast.parse((REPO_ROOT / 'setup.py').read_text(encoding='utf-8'))
    for statement in tree.body:
        if isinstance(statement, ast.Assign) and any(
                isinstance(target, ast.Name) and target.id == 'CONSOLE_SCRIPTS'
                for target in statement.targets):
            entries = ast.literal_eval(statement.value)
            break
    else:
        raise AssertionError('setup.py defines no module-level CONSOLE_SCRIPTS list')
    scripts = []
    for entry in entries:
        name, _, target = (part.strip() for part in entry.partition('='))
        module, _, function = target.partition(':')
        if not (name and module and function):
            raise AssertionError(
                f"setup.py CONSOLE_SCRIPTS entry {entry!r} is not 'name = module:function'")
        scripts.append(ConsoleScript(name, module, function))
    return scripts


CONSOLE_SCRIPTS = _read_console_scripts()


def _module_source(module: str) -> Path | None:
    """Return the source file of a dotted module name inside the repository, if any."""
    base = REPO_ROOT.joinpath(*module.split('.'))
    for candidate in (base.with_suffix('.py'), base / '__init__.py'):
        if candidate.is_file():
            return candidate
    return None


def _defines_function(source: Path, function: str) -> bool:
    """Tell whether `source` binds `function` at module level (def, assignment or import)."""
    tree = ast.parse(source.read_text(encoding='utf-8'))
    for statement in tree.body:
        if isinstance(statement, (ast.FunctionDef, ast.AsyncFunctionDef)):
            names = {statement.name}
        elif isinstance(statement, ast.Assign):
            names = {t.id for t in statement.targets if isinstance(t, ast.Name)}
        elif isinstance(statement, (ast.Import, ast.ImportFrom)):
            names = {alias.asname or alias.name for alias in statement.names}
        else:
            continue
        if function in names:
            return True
    return False


def test_setup_py_declares_console_scripts():
    names = [script.name for script in CONSOLE_SCRIPTS]
    assert names, 'setup.py CONSOLE_SCRIPTS is empty'
    assert len(names) == len(set(names)), f'duplicate console script names: {names}'


@pytest.mark.parametrize('script', CONSOLE_SCRIPTS, ids=lambda script: script.name)
def test_console_script_target_exists(script: ConsoleScript):
    source = _module_source(script.module)
    assert source is not None, (
        f'setup.py console script {script.name!r} points at module {script.module!r}, '
        f'which does not exist in {REPO_ROOT} (add the module or remove the entry)')
    assert _defines_function(source, script.function), (
        f'setup.py console script {script.name!r} points at {script.module}:'
        f'{script.function}, but {source} defines no {script.function!r}')


def _copy_ignore(directory: str, names: list[str]) -> set[str]:
    """Skip non-source entries at the top level and build artefacts at any depth."""
    ignored = {n for n in names if n == '__pycache__' or n.endswith('.egg-info')}
    if Path(directory) == REPO_ROOT:
        ignored |= TOP_LEVEL_EXCLUDES.intersection(names)
    return ignored


@dataclass(frozen=True)
class ColconWorkspace:
    """A colcon workspace holding a copy of the repository, after `colcon build`."""

    root: Path
    env: dict[str, str]
    list_output: str
    build: subprocess.CompletedProcess

    @property
    def prefix(self) -> Path:
        """Install prefix of the package (colcon's default isolated layout)."""
        return self.root / 'install' / PACKAGE


def _colcon_env(base_env: dict[str, str], workspace: Path) -> dict[str, str]:
    """Return `base_env` without other workspaces' paths and with colcon's home in `workspace`.

    Chained prefixes or a user's colcon defaults would make the result depend on the
    machine instead of on this repository.
    """
    env = {k: v for k, v in base_env.items()
           if k not in {'AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'CMAKE_PREFIX_PATH',
                        'PYTHONPATH', 'COLCON_DEFAULTS_FILE'}}
    env['COLCON_HOME'] = str(workspace / 'colcon_home')
    env['COLCON_LOG_PATH'] = str(workspace / 'log')
    return env


@pytest.fixture(scope='module')
def workspace(tmp_path_factory: pytest.TempPathFactory,
              ros_domain_id: int) -> Iterator[ColconWorkspace]:
    """Copy the repository into <tmp>/src and run `colcon list` and `colcon build` once."""
    assert COLCON.is_file(), f'colcon not found at {COLCON} (run scripts/setup_venv.sh)'
    root = tmp_path_factory.mktemp('colcon_ws')
    shutil.copytree(REPO_ROOT, root / 'src' / PACKAGE, ignore=_copy_ignore, symlinks=True)
    base_env = dict(os.environ)
    base_env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    base_env['ROS_DOMAIN_ID'] = str(ros_domain_id)
    env = _colcon_env(base_env, root)
    listing = subprocess.run(
        [str(COLCON), 'list', '--base-paths', 'src'], cwd=root, env=env,
        capture_output=True, text=True, timeout=COLCON_TIMEOUT_S)
    assert listing.returncode == 0, f'colcon list failed:\n{listing.stdout}\n{listing.stderr}'
    build = subprocess.run(
        [str(COLCON), 'build', '--base-paths', 'src', '--event-handlers', 'console_direct+'],
        cwd=root, env=env, capture_output=True, text=True, timeout=COLCON_TIMEOUT_S)
    yield ColconWorkspace(root=root, env=env, list_output=listing.stdout, build=build)


def _bash_in_install_tree(ws: ColconWorkspace, command: list[str],
                          timeout_s: float) -> subprocess.CompletedProcess:
    """Run `command` in bash after sourcing the workspace's install/setup.bash."""
    return subprocess.run(
        _in_install_tree_shell(command), cwd=ws.root, env=ws.env,
        capture_output=True, text=True, timeout=timeout_s)


def _in_install_tree_shell(command: list[str]) -> list[str]:
    """Wrap `command` in bash that sources install/setup.bash (run in the workspace root).

    `exec` replaces the shell by the command, so a signal sent to the process reaches it.
    """
    return ['bash', '-c', 'source install/setup.bash && exec "$@"', 'bash', *command]


def test_colcon_identifies_ros_ament_python(workspace: ColconWorkspace):
    # Without colcon-ros, or when catkin_pkg cannot parse package.xml, colcon silently
    # treats the package as plain Python and installs no ament hooks.
    line = next((ln for ln in workspace.list_output.splitlines() if ln.startswith(PACKAGE)), '')
    assert line.split() == [PACKAGE, f'src/{PACKAGE}', '(ros.ament_python)'], (
        f'colcon list output:\n{workspace.list_output}')


def test_colcon_build_succeeds(workspace: ColconWorkspace):
    assert workspace.build.returncode == 0, (
        f'colcon build failed:\n{workspace.build.stdout}\n{workspace.build.stderr}')


def test_install_tree_has_ament_index_and_data_files(workspace: ColconWorkspace):
    share = workspace.prefix / 'share'
    expected = [
        share / 'ament_index' / 'resource_index' / 'packages' / PACKAGE,
        share / PACKAGE / 'package.xml',
    ]
    for pattern, subdir in (('config/*.yaml', 'config'), ('scripts/*.sh', 'scripts'),
                            ('docs/*.md', 'docs')):
        expected += [share / PACKAGE / subdir / f.name for f in REPO_ROOT.glob(pattern)]
    missing = [str(p.relative_to(workspace.root)) for p in expected if not p.is_file()]
    assert not missing, f'missing from the install tree: {missing}'


def _installed_entry_points(prefix: Path) -> set[str]:
    """Return the console_scripts names recorded in the installed package metadata."""
    files = list(prefix.glob('lib/python*/site-packages/*.egg-info/entry_points.txt'))
    files += prefix.glob('lib/python*/site-packages/*.dist-info/entry_points.txt')
    assert len(files) == 1, f'expected one installed entry_points.txt, found {files}'
    parser = ConfigParser()
    parser.read(files[0], encoding='utf-8')
    return set(parser['console_scripts']) if parser.has_section('console_scripts') else set()


def test_every_console_script_is_an_executable_in_lib(workspace: ColconWorkspace):
    assert _installed_entry_points(workspace.prefix) == {s.name for s in CONSOLE_SCRIPTS}
    lib_dir = workspace.prefix / 'lib' / PACKAGE
    for script in CONSOLE_SCRIPTS:
        path = lib_dir / script.name
        assert path.is_file(), f'{path} not installed (setup.cfg [install] install_scripts?)'
        assert os.access(path, os.X_OK), f'{path} is not executable'


def test_install_tree_is_found_through_the_ament_index(workspace: ColconWorkspace):
    # What `ros2 run` does first: look the package up on AMENT_PREFIX_PATH. The import
    # must come from the install tree, not from the repository's editable install.
    probe = ('import ament_index_python.packages as p, tethered_uav_ros as t; '
             'print(p.get_package_prefix("tethered_uav_ros")); print(t.__file__)')
    result = _bash_in_install_tree(workspace, [sys.executable, '-c', probe], HELP_TIMEOUT_S)
    assert result.returncode == 0, result.stderr
    prefix, module_file = result.stdout.split()
    assert Path(prefix) == workspace.prefix
    assert Path(module_file).is_relative_to(workspace.prefix), module_file


@pytest.mark.parametrize('script', CONSOLE_SCRIPTS, ids=lambda script: script.name)
def test_console_script_starts_from_install_tree(workspace: ColconWorkspace,
                                                 script: ConsoleScript):
    path = workspace.prefix / 'lib' / PACKAGE / script.name
    assert path.is_file(), f'{path} not installed; see test_colcon_build_succeeds'
    result = _bash_in_install_tree(workspace, [str(path), '--help'], HELP_TIMEOUT_S)
    assert result.returncode == 0, (
        f'{script.name} --help exited {result.returncode}:\n{result.stdout}\n{result.stderr}')


# --------------------------------------------------------------------------------------------
# Node executables started from the install tree with a params file
# --------------------------------------------------------------------------------------------

NODE_SCRIPTS = [s for s in CONSOLE_SCRIPTS if s.module.startswith(f'{PACKAGE}.nodes.')]
#: The nodes the requirement names; NODE_SCRIPTS must hold them all, so that the selection
#: by module cannot silently shrink (a node moved out of tethered_uav_ros.nodes).
REQUIRED_NODES = frozenset({'winch_driver', 'gimbal_driver', 'imu_ingest', 'estimator',
                            'controller', 'recorder', 'mavlink_bridge', 'sim'})
PARAMS_FILE = 'cable.yaml'
NAMESPACE = '/installed'
#: After the last node's first /diagnostics every node must still run this long later: two
#: diagnostics periods (1 s), in which the drivers have read the emulators' lines and the
#: controller has had estimates, so a node failing on its first input data is caught.
STAY_UP_S = 2.0
LOG_TAIL_CHARS = 2000


@dataclass(frozen=True)
class InstalledNodeRun:
    """What one installed node executable did while the node set ran together."""

    name: str
    log_path: Path
    #: Exit code if the process ended before SIGINT, else None.
    code_before_sigint: int | None
    seen_on_diagnostics: bool
    #: Exit code after SIGINT (-9: it ignored SIGINT and was killed).
    code_after_sigint: int
    log_tail: str

    def describe(self) -> str:
        """Name the executable and show the tail of its log, for assertion messages."""
        return (f'install/{PACKAGE}/lib/{PACKAGE}/{self.name} (log {self.log_path}), log tail:\n'
                f'{self.log_tail}')


@dataclass(frozen=True)
class InstalledStack:
    """The runs of every node executable, and the bag folder given to the recorder."""

    runs: dict[str, InstalledNodeRun]
    bag_path: Path


def _node_overrides(name: str, ports: dict[str, list[str]], bag_path: Path) -> list[str]:
    """`-p name:=value` arguments of one node: free ports, and what the recorder records.

    The recorder has no block in the config files: it needs a new bag folder and a topic
    with its type (imu_ingest's output, so the stack feeds it).
    """
    recorder = [f'bag_path:={bag_path}', "topics:=['imu/data']",
                "types:=['sensor_msgs/msg/Imu']"]
    values = recorder if name == 'recorder' else ports.get(name, [])
    return [arg for value in values for arg in ('-p', value)]


@pytest.fixture(scope='module')
def installed_stack(workspace: ColconWorkspace, ros_domain_id: int,
                    tmp_path_factory: pytest.TempPathFactory) -> InstalledStack:
    """Start every node executable of the install tree together; stop them with SIGINT.

    They run together because the drivers read from the simulator's emulators and the
    bridge from its PX4 link. The wait ends when every node has published on /diagnostics
    or exited, so each node's result is its own even when another one fails.
    """
    lib_dir = workspace.prefix / 'lib' / PACKAGE
    params_file = workspace.prefix / 'share' / PACKAGE / 'config' / PARAMS_FILE
    # Every params file is stacked on the shared values of base.yaml, installed beside it.
    base_file = params_file.with_name('base.yaml')
    missing = [str(p) for p in [base_file, params_file,
                                *(lib_dir / s.name for s in NODE_SCRIPTS)]
               if not p.is_file()]
    assert not missing, f'not installed: {missing}; see test_colcon_build_succeeds'
    log_dir = tmp_path_factory.mktemp('installed_nodes')
    bag_path = log_dir / 'bag'
    env = dict(workspace.env)
    env.update({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                'ROS_DOMAIN_ID': str(ros_domain_id), 'PYTHONUNBUFFERED': '1'})
    ports = port_overrides()
    probe = DiagnosticsProbe()
    processes: dict[str, CommandProcess] = {}
    codes_after: dict[str, int] = {}
    try:
        for script in NODE_SCRIPTS:
            command = [str(lib_dir / script.name), '--ros-args', '--params-file',
                       str(base_file), '--params-file', str(params_file),
                       '-r', f'__ns:={NAMESPACE}',
                       *_node_overrides(script.name, ports, bag_path)]
            processes[script.name] = CommandProcess(
                script.name, _in_install_tree_shell(command), env, log_dir, workspace.root)
        wait_until(lambda: all(probe.seen(name) or p.process.poll() is not None
                               for name, p in processes.items()), STARTUP_TIMEOUT_S)
        time.sleep(STAY_UP_S)
        codes_before = {name: p.process.poll() for name, p in processes.items()}
        seen = {name: probe.seen(name) for name in processes}
    finally:
        for name, process in processes.items():
            codes_after[name] = process.stop()
        probe.close()
    runs = {name: InstalledNodeRun(name=name, log_path=p.stderr_path,
                                   code_before_sigint=codes_before[name],
                                   seen_on_diagnostics=seen[name],
                                   code_after_sigint=codes_after[name],
                                   log_tail=p.output()[-LOG_TAIL_CHARS:])
            for name, p in processes.items()}
    return InstalledStack(runs=runs, bag_path=bag_path)


def test_node_scripts_include_every_required_node():
    missing = REQUIRED_NODES - {script.name for script in NODE_SCRIPTS}
    assert not missing, (
        f'setup.py CONSOLE_SCRIPTS has no {PACKAGE}.nodes entry for {sorted(missing)}')


@pytest.mark.parametrize('script', NODE_SCRIPTS, ids=lambda script: script.name)
def test_node_starts_from_install_tree_with_params_file(installed_stack: InstalledStack,
                                                        script: ConsoleScript):
    run = installed_stack.runs[script.name]
    assert run.code_before_sigint is None, (
        f'exited with code {run.code_before_sigint} before SIGINT: {run.describe()}')
    assert run.seen_on_diagnostics, (
        f'published nothing on /diagnostics within {STARTUP_TIMEOUT_S} s: {run.describe()}')
    assert run.code_after_sigint == 0, (
        f'exit code {run.code_after_sigint} after SIGINT (0 expected): {run.describe()}')


def test_installed_recorder_finalises_its_bag(installed_stack: InstalledStack):
    # rosbags writes metadata.yaml only when the writer is closed, i.e. on the SIGINT path.
    run = installed_stack.runs['recorder']
    assert (installed_stack.bag_path / 'metadata.yaml').is_file(), (
        f'no finalised bag at {installed_stack.bag_path}: {run.describe()}')
