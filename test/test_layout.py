"""The README's layout table is true, and the layering it states holds.

- its rows are exactly the subpackages of ``tethered_uav_ros/``, and every ``*.py`` a row
  names exists in that folder;
- every node executable (``nodes/<name>.py`` in ``CONSOLE_SCRIPTS``) has its core in exactly
  one row of the "ROS-free core" column;
- no node imports another node (``nodes/conversions.py`` is shared message code, not a node);
- nothing outside ``nodes/``, ``ros/`` and the mission client imports rclpy.
"""

import ast
from pathlib import Path
import re

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = REPO_ROOT / 'tethered_uav_ros'
#: Modules outside nodes/ and ros/ that talk to a running stack through rclpy.
RCLPY_CLIENTS = {'tools/mission.py'}


def layout_rows() -> dict[str, tuple[str, str]]:
    """Folder -> (contents, core column) of the README's layout table."""
    text = (REPO_ROOT / 'README.md').read_text()
    table = text[text.index('## Layout'):].split('\n\n')[2]
    rows = {}
    for line in table.splitlines()[2:]:
        folder, contents, cores = (cell.strip() for cell in line.strip('|').split('|'))
        rows[folder.strip('`/')] = (contents, cores)
    return rows


def node_executables() -> set[str]:
    setup = (REPO_ROOT / 'setup.py').read_text()
    return set(re.findall(r"'\w+ = tethered_uav_ros\.nodes\.(\w+):main'", setup))


def imports_of(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_layout_rows_are_the_folders_and_name_existing_files():
    rows = layout_rows()
    folders = {p.name for p in PACKAGE.iterdir() if (p / '__init__.py').is_file()}
    assert set(rows) == folders
    for folder, (contents, cores) in rows.items():
        for name in re.findall(r'`(\w+\.py)`', contents + cores):
            assert (PACKAGE / folder / name).is_file(), f'{folder}/{name} is in the README'


def test_every_node_has_its_core_in_one_row():
    listed = {}
    for folder, (_, cores) in layout_rows().items():
        for node in re.findall(r'`(\w+)`', cores):
            listed.setdefault(node, []).append(folder)
    assert node_executables() == set(listed), listed
    assert all(len(folders) == 1 for folders in listed.values()), listed


def test_no_node_imports_another_node():
    nodes = node_executables()
    for name in nodes:
        imported = {module.split('.')[2] for module in imports_of(PACKAGE / 'nodes' / f'{name}.py')
                    if module.startswith('tethered_uav_ros.nodes.')}
        assert not imported & nodes, f'nodes/{name}.py imports nodes {imported & nodes}'


def test_rclpy_stays_in_nodes_ros_and_the_mission_client():
    for path in PACKAGE.rglob('*.py'):
        relative = path.relative_to(PACKAGE).as_posix()
        if relative.split('/')[0] in ('nodes', 'ros') or relative in RCLPY_CLIENTS:
            continue
        ros = {m for m in imports_of(path) if m.split('.')[0] in ('rclpy', 'rcl_interfaces')}
        assert not ros, f'{relative} imports {ros}'
