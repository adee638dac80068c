# Copyright 2026 imu_bridge developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""colcon builds the package the way a ROS user does, and the installed executable starts."""

import ast
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys

from harness import REPO
import pytest

pytestmark = pytest.mark.packaging
IGNORE = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', '*.egg-info',
                                '__pycache__', '.pytest_cache', '.hypothesis')


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    """Build this repository with colcon in a fresh workspace; return the install prefix."""
    ws = tmp_path_factory.mktemp('ws')
    shutil.copytree(REPO, ws / 'src' / 'imu_bridge', ignore=IGNORE)
    result = colcon(ws, 'build')
    assert result.returncode == 0, result.stdout + result.stderr
    return ws / 'install'


def colcon(ws, *args, timeout=300):
    command = [str(Path(sys.executable).with_name('colcon')), *args]
    return subprocess.run(command, cwd=ws, capture_output=True, text=True, timeout=timeout)


def test_install_layout(workspace):
    prefix = workspace / 'imu_bridge'
    executable = prefix / 'lib' / 'imu_bridge' / 'lifecycle_node'
    assert executable.is_file() and os.access(executable, os.X_OK)
    assert (prefix / 'lib' / 'imu_bridge' / 'fake_esp32').is_file()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' /
            'imu_bridge').is_file()
    assert (prefix / 'share' / 'imu_bridge' / 'package.xml').is_file()
    for name in ('serial.yaml', 'mqtt.yaml'):
        assert (prefix / 'share' / 'imu_bridge' / 'config' / name).is_file()
    for name in ('imu_bridge.launch.py', 'two_imus.launch.py'):     # ros2 launch imu_bridge NAME
        assert (prefix / 'share' / 'imu_bridge' / 'launch' / name).is_file()


def run_installed(workspace, env, *ros_args):
    """Start the installed executable as `ros2 run` would, from a sourced workspace."""
    venv = Path(sys.executable).parents[1]
    env = dict(env)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(filter(None, [str(venv),
                                                             env.get('AMENT_PREFIX_PATH')]))
    args = ' '.join(f"'{a}'" for a in ros_args)
    script = (f'source {workspace}/setup.bash && '
              f'exec {workspace}/imu_bridge/lib/imu_bridge/lifecycle_node --ros-args {args}')
    return subprocess.Popen(['bash', '-c', script], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def test_installed_executable_starts_unconfigured(workspace, ros):
    config = workspace / 'imu_bridge' / 'share' / 'imu_bridge' / 'config' / 'serial.yaml'
    proc = run_installed(workspace, ros.env, '--params-file', str(config))
    try:
        assert ros.get_state('hardware_interface', timeout=20) == 'unconfigured'
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out


def test_package_xml_parses_and_names_every_import():
    from catkin_pkg.package import parse_package
    package = parse_package(str(REPO / 'package.xml'))
    assert package.name == 'imu_bridge' and package.package_format == 3
    assert package.get_build_type() == 'ament_python'
    declared = {d.name for d in package.exec_depends}
    rosdep_key = {'serial': 'python3-serial', 'paho': 'python3-paho-mqtt'}
    imported = set()
    for path in (REPO / 'imu_bridge').glob('*.py'):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {alias.name.split('.')[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                imported.add(node.module.split('.')[0])
    third_party = {name for name in imported if name not in sys.stdlib_module_names}
    needed = {rosdep_key.get(name, name) for name in third_party}
    assert needed <= declared, f'package.xml lacks exec_depend for {needed - declared}'
    assert {'ament_flake8', 'ament_pep257', 'python3-pytest'} <= \
        {d.name for d in package.test_depends}


def test_colcon_test_runs_the_suite(workspace):
    ws = workspace.parent
    # The suite itself, minus this module (it would build and test itself again, endlessly).
    result = colcon(ws, 'test', '--packages-select', 'imu_bridge', '--event-handlers',
                    'console_cohesion-', '--pytest-args', '-m', 'not packaging and not slow',
                    timeout=900)
    assert result.returncode == 0, result.stdout + result.stderr
    summary = colcon(ws, 'test-result', '--all', '--verbose')
    assert summary.returncode == 0, summary.stdout + summary.stderr
    totals = summary.stdout.strip().splitlines()[-1]
    assert ' 0 errors, 0 failures' in totals, summary.stdout
    assert int(totals.split()[1]) > 50, totals        # "Summary: N tests, ..."
