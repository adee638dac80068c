"""colcon builds the package the way a ROS user does, and the installed executable starts."""

import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys

from harness import REPO
import pytest

IGNORE = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', '*.egg-info',
                                '__pycache__', '.pytest_cache', '.hypothesis')


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    """Build this repository with colcon in a fresh workspace; return the install prefix."""
    ws = tmp_path_factory.mktemp('ws')
    shutil.copytree(REPO, ws / 'src' / 'imu_bridge', ignore=IGNORE)
    colcon = Path(sys.executable).with_name('colcon')
    result = subprocess.run([str(colcon), 'build', '--event-handlers', 'console_cohesion-'],
                            cwd=ws, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return ws / 'install'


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
