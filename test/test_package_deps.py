"""package.xml declares every runtime dependency of the package, and nothing it does not use.

The imports of every module of ``tethered_uav_ros/`` (read with ``ast``, so nothing is
executed) are mapped to rosdep keys: a ROS package is its own key, a Python distribution has
the key rosdep knows it by. A new import without a key here fails, naming it, and so does a
key missing from ``package.xml`` (``rosdep install`` would not install it on a vehicle) or an
``exec_depend`` that no module imports any more.
"""

import ast
from pathlib import Path
import sys
import xml.etree.ElementTree as ElementTree

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = REPO_ROOT / 'tethered_uav_ros'

#: Top-level import -> rosdep key (rosdistro's base.yaml / python.yaml names).
PYTHON_KEYS = {
    'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'serial': 'python3-serial',
    'pymavlink': 'python3-pymavlink-pip', 'casadi': 'casadi-pip',
    'rosbags': 'python3-rosbags-pip', 'matplotlib': 'python3-matplotlib',
    # matplotlib's 3D axes (the replay): part of the matplotlib distribution.
    'mpl_toolkits': 'python3-matplotlib',
    'yaml': 'python3-yaml',
    # The replay's GIF fallback (Pillow, also a matplotlib dependency).
    'PIL': 'python3-pil',
    # rosdep has no key for the imageio-ffmpeg wheel (neither a system package nor a -pip
    # key); viz/replay.py imports it only to find its ffmpeg executable and otherwise runs
    # the ffmpeg on the PATH, which the base key 'ffmpeg' installs on a ROS machine.
    'imageio_ffmpeg': 'ffmpeg',
    'dask': 'python3-dask',
}
#: ROS 2 packages imported by the package (their name is their rosdep key).
ROS_PACKAGES = {'rclpy', 'rcl_interfaces', 'builtin_interfaces', 'ament_index_python',
                'std_msgs', 'std_srvs', 'sensor_msgs', 'geometry_msgs', 'nav_msgs',
                'trajectory_msgs', 'diagnostic_msgs', 'visualization_msgs'}


def package_imports() -> dict[str, set[str]]:
    """Top-level modules imported by the package (absolute imports) -> the files doing so."""
    found: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split('.')[0]
                if top not in sys.stdlib_module_names and top != 'tethered_uav_ros':
                    found.setdefault(top, set()).add(str(path.relative_to(REPO_ROOT)))
    return found


def exec_depends() -> set[str]:
    root = ElementTree.parse(REPO_ROOT / 'package.xml').getroot()
    return {element.text.strip() for element in root.iter('exec_depend')}


def test_every_import_has_a_rosdep_key_in_package_xml():
    imports = package_imports()
    unknown = {name: sorted(files) for name, files in imports.items()
               if name not in PYTHON_KEYS and name not in ROS_PACKAGES}
    assert not unknown, (f'imports without a rosdep key (add one to PYTHON_KEYS or '
                         f'ROS_PACKAGES, and to package.xml): {unknown}')
    needed = {PYTHON_KEYS.get(name, name): sorted(files) for name, files in imports.items()}
    missing = {key: files for key, files in needed.items() if key not in exec_depends()}
    assert not missing, f'package.xml lacks <exec_depend> for {missing}'


def test_package_xml_declares_nothing_the_package_does_not_import():
    used = {PYTHON_KEYS.get(name, name) for name in package_imports()}
    assert exec_depends() <= used, f'unused <exec_depend>: {sorted(exec_depends() - used)}'
