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

"""The bridge against a real mosquitto: connect, subscribe, stop, resume, disconnect."""

from harness import MqttPublisher, probe_until_received, reading_line, SEED_LINE, wait_until
from sensor_msgs.msg import Imu


NODE = 'hardware_interface'


def mqtt_params(broker, **extra):
    params = {'transport': 'mqtt', 'mqtt__host': '127.0.0.1', 'mqtt__port': broker.port,
              'mqtt__client_id': 'bridge-under-test'}
    params.update(extra)
    return params


def test_defaults_are_the_seeds(make_bridge):
    node = make_bridge()
    p = node.get_parameter
    assert p('transport').value == 'serial'
    assert (p('mqtt.host').value, p('mqtt.port').value) == ('localhost', 1883)
    assert (p('mqtt.topic').value, p('mqtt.qos').value) == ('esp32/imu', 1)
    assert (p('mqtt.keepalive').value, p('mqtt.clean_session').value) == (20, True)
    assert p('mqtt.client_id').value == ''
    assert p('frame_id').value == 'imu_link'


def test_configure_connects_activate_subscribes_cleanup_disconnects(ros, broker, make_bridge):
    node = make_bridge(**mqtt_params(broker))
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure')
    assert broker.wait_log(r'New client connected .* as bridge-under-test .*c1, k20')
    esp32 = MqttPublisher(broker.port, qos=1)
    try:
        esp32.send(SEED_LINE)
        assert not wait_until(lambda: len(sub) > 0, 0.5), 'published while inactive'

        assert ros.change_state(NODE, 'activate')
        assert broker.wait_log(r'bridge-under-test 1 esp32/imu')      # SUBSCRIBE, QoS 1
        assert probe_until_received(lambda: esp32.send(reading_line(-1)), sub)
        sub.clear()
        esp32.send(SEED_LINE)
        assert sub.wait_count(1)
        msg = sub.messages[0]
        assert msg.header.frame_id == 'imu_link'
        assert (msg.linear_acceleration.x, msg.linear_acceleration.y,
                msg.linear_acceleration.z) == (0.037, -1.164, 9.775)
        assert (msg.angular_velocity.x, msg.angular_velocity.y,
                msg.angular_velocity.z) == (-0.024, -0.014, -0.001)
        for i in range(50):
            esp32.send(reading_line(i))
        assert wait_until(lambda: len(sub) >= 51, 5)
        assert sub.values()[1:] == [float(i) for i in range(50)]

        assert ros.change_state(NODE, 'deactivate')
        assert broker.wait_log(r'Received UNSUBSCRIBE from bridge-under-test')
        sub.clear()
        for i in range(20):
            esp32.send(reading_line(i))
        assert not wait_until(lambda: len(sub) > 0, 1.0), 'published after deactivate'
        assert node.hardware.link_up, 'deactivate must keep the connection'

        assert ros.change_state(NODE, 'activate')
        assert probe_until_received(lambda: esp32.send(reading_line(7)), sub)
        assert 7.0 in sub.values()

        assert ros.change_state(NODE, 'deactivate')
        assert ros.change_state(NODE, 'cleanup')
        assert broker.wait_log(r'Client bridge-under-test disconnected\.')
        assert ros.get_state(NODE) == 'unconfigured'
    finally:
        esp32.close()


def test_unique_client_ids_by_default(ros, broker, make_bridge):
    first = make_bridge('left', **mqtt_params(broker, mqtt__client_id=''))
    second = make_bridge('right', **mqtt_params(broker, mqtt__client_id=''))
    assert ros.change_state('left', 'configure')
    assert ros.change_state('right', 'configure')
    ids = first.hardware.client_id, second.hardware.client_id
    assert ids[0] != ids[1]
    assert all(broker.wait_log(rf'New client connected .* as {i} ') for i in ids)
    assert first.hardware.link_up and second.hardware.link_up
