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

"""Autostart, commands back to the device, and two bridges side by side."""

from harness import (BridgeProcess, MqttPublisher, probe_until_received, reading_line, REPO,
                     wait_until)
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Imu
from std_msgs.msg import String

NODE = 'hardware_interface'


def test_autostart_comes_up_active_and_stays_manageable(ros, device):
    sub = ros.subscribe(Imu, 'imu_data')
    bridge = BridgeProcess(ros.env, '-p', 'autostart:=true', '-p', f'serial.port:={device.link}')
    try:
        assert wait_until(lambda: _state(ros) == 'active', 20)
        assert probe_until_received(lambda: device.write(reading_line(1) + b'\n'), sub)
        assert ros.change_state(NODE, 'deactivate')
        assert ros.get_state(NODE) == 'inactive'
        assert ros.change_state(NODE, 'activate')
    finally:
        code = bridge.end()
    assert code == 0, bridge.output


def _state(ros):
    try:
        return ros.get_state(NODE, timeout=2)
    except TimeoutError:
        return None


def send_command(ros, text, topic='imu_command'):
    pub = ros.client.create_publisher(String, topic, QoSProfile(depth=10))
    assert wait_until(lambda: pub.get_subscription_count() > 0, 10)
    pub.publish(String(data=text))
    return pub


def test_command_reaches_the_serial_device(ros, device, make_bridge):
    make_bridge(serial__port=device.link)
    assert ros.change_state(NODE, 'configure')
    send_command(ros, 'RATE 200')
    assert device.read_line() == b'RATE 200\n'
    send_command(ros, 'CALIBRATE\n')
    assert device.read_line() == b'CALIBRATE\n'


def test_command_topic_is_a_parameter(ros, device, make_bridge):
    make_bridge(serial__port=device.link, command_topic='left/imu_command')
    assert ros.change_state(NODE, 'configure')
    send_command(ros, 'PING', topic='left/imu_command')
    assert device.read_line() == b'PING\n'
    assert ros.client.count_subscribers('/imu_command') == 0


def test_command_reaches_the_mqtt_command_topic(ros, broker, make_bridge):
    make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=broker.port,
                mqtt__command_topic='esp32/imu/cmd')
    assert ros.change_state(NODE, 'configure')
    listener = MqttPublisher(broker.port, topic='esp32/imu/cmd')
    got = []
    listener.client.on_message = lambda client, userdata, msg: got.append(msg.payload)
    listener.client.subscribe('esp32/imu/cmd', 1)
    assert broker.wait_log(r'test-esp32-\d+ 1 esp32/imu/cmd')
    try:
        send_command(ros, 'RATE 200')
        assert wait_until(lambda: got == [b'RATE 200'], 5), got
    finally:
        listener.close()


def test_two_bridges_renamed_and_namespaced_do_not_cross_talk(ros, device, broker):
    serial_yaml = str(REPO / 'config' / 'serial.yaml')
    mqtt_yaml = str(REPO / 'config' / 'mqtt.yaml')
    left_sub = ros.subscribe(Imu, '/left/imu_data')
    right_sub = ros.subscribe(Imu, '/right/imu_data')
    left = BridgeProcess(ros.env, '-r', '__node:=left', '-r', '__ns:=/left',
                         '--params-file', serial_yaml, '-p', f'serial.port:={device.link}')
    right = BridgeProcess(ros.env, '-r', '__node:=right', '-r', '__ns:=/right',
                          '--params-file', mqtt_yaml, '-p', 'mqtt.host:=127.0.0.1',
                          '-p', f'mqtt.port:={broker.port}')
    esp32 = MqttPublisher(broker.port)
    try:
        for name in ('/left/left', '/right/right'):
            assert ros.change_state(name, 'configure', timeout=30)
            assert ros.change_state(name, 'activate')
        assert probe_until_received(lambda: device.write(reading_line(1) + b'\n'), left_sub)
        assert probe_until_received(lambda: esp32.send(reading_line(2)), right_sub)
        left_sub.clear()
        right_sub.clear()
        for i in range(10):
            device.write(reading_line(100 + i) + b'\n')
            esp32.send(reading_line(200 + i))
        assert wait_until(lambda: len(left_sub) >= 10 and len(right_sub) >= 10, 10)
        assert set(left_sub.values()) == {100.0 + i for i in range(10)}
        assert set(right_sub.values()) == {200.0 + i for i in range(10)}
        assert broker.log().count('New client connected') == 2     # right + the esp32
        assert 'already connected, closing old connection' not in broker.log()
    finally:
        # Both are stopped whatever happened; their exit codes are checked only after that, and
        # only when the test body passed, so that the first error is the one reported.
        esp32.close()
        codes = left.end(), right.end()
    assert codes == (0, 0), f'left:\n{left.output}\nright:\n{right.output}'
