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

"""
Configure fails cleanly: FAILURE, back to unconfigured, one clear line, nothing left open.

"Nothing left open" is counted around a second configure: the first one warms up, since DDS
creates some threads and shared-memory files lazily, on first use, and a count around that first
use would blame the bridge for them. No test here times the failure: the service call's own
timeout is the bound that catches a configure that hangs.
"""

import os
import socket
import stat
import subprocess
import threading

from harness import bridge_command, end_process, error_lines, free_port, open_fds
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters


NODE = 'hardware_interface'


def fails_twice(ros, capfd) -> tuple:
    """
    Configure twice, both must fail; return the second one's error lines, threads and fds.

    :return: (error lines, (threads, fds) before, (threads, fds) after).
    """
    assert not ros.change_state(NODE, 'configure')
    capfd.readouterr()
    before = threading.active_count(), len(open_fds())
    assert not ros.change_state(NODE, 'configure')
    after = threading.active_count(), len(open_fds())
    assert ros.get_state(NODE) == 'unconfigured'
    return error_lines(capfd.readouterr().err), before, after


def test_missing_serial_port(ros, make_bridge, capfd, tmp_path):
    port = str(tmp_path / 'ttyUSB9')
    make_bridge(serial__port=port)
    errors, before, after = fails_twice(ros, capfd)
    assert len(errors) == 1, errors
    assert port in errors[0] and 'no such device' in errors[0]
    assert after == before, 'a thread or file descriptor was left behind'


def test_serial_permission_denied_says_so(ros, device):
    """
    The words of docs/running.md for a device the user may not open, with the dialout hint.

    The tests run as root, which opens anything: the bridge runs here without the capabilities
    that override file permissions, and the pty allows nobody, so the kernel really refuses.
    """
    mode = stat.S_IMODE(os.stat(device.path).st_mode)
    os.chmod(device.path, 0)
    try:
        proc = subprocess.Popen(
            ['setpriv', '--bounding-set', '-dac_override,-dac_read_search', '--',
             *bridge_command('-p', f'serial.port:={device.link}')],
            env=ros.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert not ros.change_state(NODE, 'configure', timeout=30)
            assert ros.get_state(NODE) == 'unconfigured'
        finally:
            out = end_process(proc)
    finally:
        os.chmod(device.path, mode)
    assert proc.returncode == 0, out
    errors = error_lines(out)
    assert len(errors) == 1, out
    assert f'configure failed: cannot open serial port {device.link}: permission denied' \
        in errors[0] and "'dialout' group" in errors[0], errors[0]


@pytest.mark.mqtt
def test_no_broker_listening(ros, make_bridge, capfd):
    port = free_port()
    make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=port)
    errors, before, after = fails_twice(ros, capfd)
    assert len(errors) == 1, errors
    assert f'tcp://127.0.0.1:{port}' in errors[0] and 'refused' in errors[0].lower()
    assert after[0] == before[0], 'a paho thread was left behind'
    assert after[1] == before[1], 'a socket was left open'


@pytest.mark.mqtt
def test_broker_that_never_answers_times_out(ros, make_bridge, capfd):
    with socket.socket() as silent:                 # accepts TCP, never sends CONNACK
        silent.bind(('127.0.0.1', 0))
        silent.listen(4)
        port = silent.getsockname()[1]
        make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=port,
                    mqtt__connect_timeout_s=1.0)
        errors, before, after = fails_twice(ros, capfd)
    assert len(errors) == 1, errors
    assert 'did not accept the connection within 1 s' in errors[0]
    assert after[0] == before[0], 'a paho thread was left behind'
    assert after[1] == before[1], 'a socket was left open'


def test_unknown_transport_in_startup_parameters(ros, make_bridge, capfd):
    make_bridge(transport='carrier-pigeon')
    assert not ros.change_state(NODE, 'configure')
    errors = [e for e in error_lines(capfd.readouterr().err) if 'configure failed' in e]
    assert len(errors) == 1
    assert 'transport must be one of serial, mqtt' in errors[0]
    assert 'carrier-pigeon' in errors[0]


def set_parameter(ros, name, value):
    request = SetParameters.Request()
    request.parameters = [ParameterMsg(
        name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value))]
    return ros.call(SetParameters, f'{NODE}/set_parameters', request, 10).results[0]


def test_unknown_transport_at_runtime_is_refused_with_a_reason(ros, make_bridge):
    node = make_bridge()
    result = set_parameter(ros, 'transport', 'usb-stick')
    assert not result.successful
    assert 'transport must be one of serial, mqtt' in result.reason
    assert node.get_parameter('transport').value == 'serial'
    assert set_parameter(ros, 'transport', 'mqtt').successful


@pytest.mark.parametrize('fleet', [False, True], ids=['single', 'fleet'])
def test_a_topic_that_is_no_ros_name_fails_configure_and_leaves_no_publisher(
        ros, make_bridge, capfd, device, fleet):
    """
    A typo in temperature_topic or mag_topic fails configure, naming it, before anything is made.

    It used to be found by the second publisher's creation: the Imu publisher made before it
    stayed on the node; in fleet mode configure passed, and every message of a new device then
    left one more Imu publisher and one more error line.
    """
    params = {'mqtt__topic': 'esp32/+/imu', 'transport': 'mqtt', 'mqtt__port': free_port()} \
        if fleet else {'serial__port': device.path}
    node = make_bridge(temperature_topic='chip-temp', **params)
    errors, before, after = fails_twice(ros, capfd)
    assert len(errors) == 1, errors
    assert "topic 'chip-temp' is not a valid ROS name" in errors[0] or \
        "topic 'device/chip-temp' is not a valid ROS name" in errors[0], errors[0]
    topics = [pub.topic_name for pub in node.publishers]
    assert not [t for t in topics if t.endswith(('imu_data', 'temp', 'mag'))], topics
    assert after == before, 'a thread or file descriptor was left behind'
