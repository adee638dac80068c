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
The lifecycle's failure paths: a failed activate stays inactive, a failed deactivate is an error.

Nothing in a healthy set-up makes the reader fail to start or to stop, so the fault is put into the
link (a thread that cannot be started, a stop that raises), everything else is real: the pty, the
broker, the lifecycle services, a subscriber. The contract (DESIGN.md, docs/running.md): activate
that fails returns FAILURE and the node stays ``inactive`` with nothing published; an exception in
a transition is an error, and ``on_error`` releases everything and returns to ``unconfigured``.
"""

import threading

from harness import (error_lines, MqttPublisher, open_fds, probe_until_received, reading_line,
                     wait_until)
from imu_bridge.errors import TransportError
from imu_bridge.mqtt_link import MqttLink
from imu_bridge.serial_link import SerialLink
from sensor_msgs.msg import Imu


NODE = 'hardware_interface'


def bridge_threads() -> list:
    return [t.name for t in threading.enumerate()
            if t.name.startswith('imu-serial') or 'bridge-under-test' in t.name]


def test_serial_activate_that_fails_stays_inactive(ros, device, make_bridge, capfd,
                                                   monkeypatch):
    node = make_bridge(serial__port=device.link)
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure')

    def cannot_start(self):
        raise RuntimeError("can't start new thread")
    monkeypatch.setattr(SerialLink, 'start', cannot_start)
    capfd.readouterr()
    assert not ros.change_state(NODE, 'activate')
    assert ros.get_state(NODE) == 'inactive'
    errors = error_lines(capfd.readouterr().err)
    assert len(errors) == 1 and 'activate failed' in errors[0] and "can't start" in errors[0], \
        errors
    assert not node._imu_pub.is_activated, 'the publisher was left active'
    for i in range(5):
        device.write(reading_line(i) + b'\n')
    assert not wait_until(lambda: len(sub) > 0 or node.published > 0, 1.0), 'published'

    monkeypatch.undo()                                 # the fault is gone: activate works
    assert ros.change_state(NODE, 'activate')
    assert probe_until_received(lambda: device.write(reading_line(9) + b'\n'), sub)
    assert set(sub.values()) == {9.0}, 'a line from while activate had failed was published'


def test_mqtt_activate_that_fails_stays_inactive(ros, broker, make_bridge, capfd, monkeypatch):
    make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=broker.port,
                mqtt__client_id='bridge-under-test')
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure')

    def refused(self):
        raise TransportError('the broker refused the subscription')
    monkeypatch.setattr(MqttLink, 'subscribe', refused)
    capfd.readouterr()
    assert not ros.change_state(NODE, 'activate')
    assert ros.get_state(NODE) == 'inactive'
    errors = error_lines(capfd.readouterr().err)
    assert len(errors) == 1 and 'activate failed' in errors[0], errors
    assert 'Received SUBSCRIBE from bridge-under-test' not in broker.log()

    monkeypatch.undo()
    assert ros.change_state(NODE, 'activate')
    assert broker.wait_log(r'Received SUBSCRIBE from bridge-under-test')
    esp32 = MqttPublisher(broker.port)
    try:
        assert probe_until_received(lambda: esp32.send(reading_line(3)), sub)
    finally:
        esp32.close()


def test_deactivate_that_fails_is_an_error_that_releases_everything(
        ros, device, make_bridge, capfd, monkeypatch):
    """
    A reader that cannot be stopped leaves the node in no state it could claim.

    So deactivate is an error: ``on_error`` releases the device, the publishers and the reader,
    and the node is ``unconfigured``, from where it can be configured again.
    """
    node = make_bridge(serial__port=device.link)
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert probe_until_received(lambda: device.write(reading_line(1) + b'\n'), sub)
    stop = SerialLink.stop
    failures = []

    def fails_once(self):
        if not failures:
            failures.append(True)
            raise RuntimeError('the reader did not stop')
        stop(self)
    monkeypatch.setattr(SerialLink, 'stop', fails_once)
    capfd.readouterr()
    assert not ros.change_state(NODE, 'deactivate')
    assert ros.get_state(NODE) == 'unconfigured'
    errors = error_lines(capfd.readouterr().err)
    assert any('deactivate failed' in line and 'did not stop' in line for line in errors), errors
    assert any('releasing the device' in line for line in errors), errors
    assert node.hardware is None and node._imu_pub is None
    assert [t for t in open_fds() if t == device.path] == [device.path], 'the pty is still held'
    assert not bridge_threads(), bridge_threads()
    assert wait_until(lambda: ros.client.count_publishers('/imu_data') == 0, 5)
    published = node.published
    device.write(reading_line(2) + b'\n')
    assert not wait_until(lambda: node.published != published, 0.5)

    monkeypatch.undo()
    sub.clear()
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert probe_until_received(lambda: device.write(reading_line(3) + b'\n'), sub)
