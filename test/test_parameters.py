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

"""Parameters explain themselves, refuse bad values with a reason, and match their document."""

from pathlib import Path
import signal
import subprocess

from harness import bridge_command, end_process, probe_until_received, reading_line, REPO
from imu_bridge.parameters import markdown_table, PARAMETERS
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType
from rcl_interfaces.srv import DescribeParameters, SetParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

NODE = 'hardware_interface'


def describe(ros, names):
    request = DescribeParameters.Request(names=names)
    return ros.call(DescribeParameters, f'{NODE}/describe_parameters', request,
                    10).descriptors


def set_remote(ros, name, value):
    msg = ParameterMsg(name=name, value=Parameter(name, value=value).get_parameter_value())
    request = SetParameters.Request(parameters=[msg])
    return ros.call(SetParameters, f'{NODE}/set_parameters', request, 10).results[0]


def test_every_parameter_is_described(ros, make_bridge):
    make_bridge()
    names = [spec.name for spec in PARAMETERS]
    descriptors = {d.name: d for d in describe(ros, names)}
    assert set(descriptors) == set(names)
    for name, d in descriptors.items():
        assert d.description, f'{name} has no description'
        assert d.type != ParameterType.PARAMETER_NOT_SET
    ranges = {name: (d.integer_range[0].from_value, d.integer_range[0].to_value)
              for name, d in descriptors.items() if d.integer_range}
    assert ranges['mqtt.port'] == (1, 65535)
    assert ranges['mqtt.qos'] == (0, 2)
    assert ranges['serial.baud_rate'][0] > 0
    assert 'One of: serial, mqtt' in descriptors['transport'].description


@pytest.mark.parametrize('name, value, reason', [
    ('mqtt.port', 70000, 'mqtt.port'),
    ('mqtt.qos', 3, 'mqtt.qos'),
    ('serial.baud_rate', 0, 'serial.baud_rate'),
    ('accel_units', 'furlongs', 'accel_units must be one of m/s^2, g'),
    ('axes', ['x', 'y'], 'axes needs 3 entries'),
    ('linear_acceleration_stddev', [0.1, -0.1, 0.1], 'must not be negative'),
    ('mqtt.port', 'eighty', 'type'),
    # vectors and non-finite values
    ('axes', ['x', 'x', 'z'], 'exactly once'),
    ('axes', ['x', 'y', 'w'], 'is not one of'),
    ('axes', ['x', '--y', 'z'], 'is not one of'),
    ('axes', ['x', 'y', 'z', 'x'], 'axes needs 3 entries'),
    ('linear_acceleration_covariance', [0.0] * 8, 'needs 9 values'),
    ('angular_velocity_covariance', [0.0] * 10, 'needs 9 values'),
    ('linear_acceleration_stddev', [0.1, 0.1], 'need 3 values'),
    ('angular_velocity_stddev', [0.1] * 4, 'need 3 values'),
    ('linear_acceleration_covariance', [float('nan')] + [0.0] * 8, 'must be finite'),
    ('angular_velocity_covariance', [0.0] * 4 + [float('inf')] + [0.0] * 4, 'must be finite'),
    ('angular_velocity_stddev', [0.1, float('-inf'), 0.1], 'must be finite'),
    ('linear_acceleration_covariance', [-0.1] + [0.0] * 8, 'must not be negative'),
    ('diagnostics.stale_timeout_s', float('nan'), 'diagnostics.stale_timeout_s'),
    ('temperature_rate_hz', float('inf'), 'temperature_rate_hz'),
])
def test_bad_runtime_values_are_refused_with_a_reason(ros, make_bridge, name, value, reason):
    node = make_bridge()
    before = node.get_parameter(name).value
    result = set_remote(ros, name, value)
    assert not result.successful
    assert reason in result.reason, result.reason
    assert node.get_parameter(name).value == before


def _bad_values_from_the_table():
    """Yield (name, value) for every choice, integer range and float range in PARAMETERS."""
    for spec in PARAMETERS:
        if spec.choices:
            yield spec.name, 'not-a-choice'
        for low, high in filter(None, [spec.int_range, spec.float_range]):
            step = 1 if spec.int_range else max(abs(low), abs(high), 1.0) * 1e-3
            yield spec.name, low - step
            yield spec.name, high + step


@pytest.mark.parametrize('name, value', list(_bad_values_from_the_table()))
def test_every_choice_and_range_is_enforced(ros, make_bridge, name, value):
    """Each limit the table declares refuses a value just outside it, naming the parameter."""
    node = make_bridge()
    before = node.get_parameter(name).value
    result = set_remote(ros, name, value)
    assert not result.successful, f'{name} = {value!r} was accepted'
    assert name in result.reason or 'range' in result.reason, result.reason
    assert node.get_parameter(name).value == before


def test_changes_refused_while_configured(ros, device, make_bridge):
    make_bridge(serial__port=device.link)
    assert ros.change_state(NODE, 'configure')
    result = set_remote(ros, 'serial.baud_rate', 9600)
    assert not result.successful and 'run cleanup first' in result.reason
    assert ros.change_state(NODE, 'cleanup')
    assert set_remote(ros, 'serial.baud_rate', 9600).successful


def test_bad_yaml_value_fails_configure_naming_it(ros, tmp_path):
    params = tmp_path / 'bad.yaml'
    params.write_text('/**:\n  ros__parameters:\n    transport: mqtt\n'
                      '    mqtt:\n      port: 70000\n')
    proc = subprocess.Popen(bridge_command('--params-file', str(params)), env=ros.env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # A node that has just started in another process: its first answers can be lost, which
        # made this test flaky; the harness makes sure the server can answer before it asks.
        assert not ros.change_state(NODE, 'configure', timeout=30)
        assert ros.get_state(NODE) == 'unconfigured'
    finally:
        out = end_process(proc, signal.SIGTERM)
    assert proc.returncode == 0, out
    failed = [line for line in out.splitlines() if 'configure failed' in line]
    assert len(failed) == 1 and 'mqtt.port' in failed[0], out


@pytest.mark.parametrize('name', ['parameters', 'writer-parameters'])
def test_the_parameter_tables_are_generated_from_the_declarations(name):
    from imu_bridge.writer_config import WRITER_PARAMETERS
    readme = (REPO / 'docs' / 'parameters.md').read_text()
    begin, end = f'<!-- {name}:begin -->\n', f'<!-- {name}:end -->'
    table = readme[readme.index(begin) + len(begin):readme.index(end)]
    declared = PARAMETERS if name == 'parameters' else WRITER_PARAMETERS
    assert table == markdown_table(declared), \
        'run: .venv/bin/python scripts/update_parameters_doc.py'


def test_config_files_use_declared_names_and_wildcard_node():
    import yaml
    from imu_bridge.writer_config import WRITER_PARAMETERS
    for path in sorted(Path(REPO, 'config').glob('*.yaml')):
        data = yaml.safe_load(path.read_text())
        assert list(data) == ['/**'], f'{path.name} must key its parameters with /**:'

        def flatten(tree, prefix=''):
            for key, value in tree.items():
                if isinstance(value, dict):
                    yield from flatten(value, f'{prefix}{key}.')
                else:
                    yield f'{prefix}{key}'
        names = set(flatten(data['/**']['ros__parameters']))
        table = WRITER_PARAMETERS if path.name.startswith('db_writer') else PARAMETERS
        assert names <= {spec.name for spec in table}, (path.name, names)


@pytest.mark.parametrize('axes', ['[+y, -x, +z]', "['y', '-x', 'z']"])
def test_yaml_forms_users_write_start_and_apply(ros, device, tmp_path, axes):
    """
    A board turned 90 degrees, and MQTT 5 written as a number, from a real parameter file.

    ROS's YAML reads a bare ``y`` as a boolean (``[y, -x, z]`` does not even start the node),
    so the docs write axes signed, which needs no quotes; quoted names work as well.
    """
    params = tmp_path / 'board.yaml'
    params.write_text('/**:\n  ros__parameters:\n    transport: serial\n'
                      f'    serial:\n      port: {device.link}\n'
                      f'    axes: {axes}\n    mqtt:\n      protocol: 5\n')
    sub = ros.subscribe(Imu, 'imu_data')
    proc = subprocess.Popen(bridge_command('--params-file', str(params)), env=ros.env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert ros.change_state(NODE, 'configure', timeout=30)
        assert ros.change_state(NODE, 'activate')
        assert probe_until_received(lambda: device.write(reading_line(7) + b'\n'), sub)
    finally:
        out = end_process(proc, signal.SIGTERM)
    assert proc.returncode == 0, out
    accel = sub.messages[0].linear_acceleration
    assert (accel.x, accel.y, accel.z) == (0.5, -7.0, 9.8), out
