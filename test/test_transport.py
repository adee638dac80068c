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

"""Both transports keep one contract, through a real pty and a real broker; no ROS."""

import logging
import threading

from harness import MqttPublisher, reading_line, wait_until
from imu_bridge.errors import TransportError
from imu_bridge.framer import LineFramer
from imu_bridge.mqtt_link import MqttLink, MqttSettings
from imu_bridge.serial_link import SerialLink
from imu_bridge.transport import CLOSED, OPEN, STARTED, Transport
import pytest

CONTRACT = [name for name in vars(Transport) if not name.startswith('_')] + ['reconnects']


def links(received):
    log = logging.getLogger('test_transport')
    return (lambda *message: received.append(message)), (lambda up, detail: None), log


def check_contract(link: Transport, deliver, received, command, sent, ready=None) -> None:
    """Walk one link through open, start, stop, close, sending a command on the way."""
    assert all(hasattr(link, name) for name in CONTRACT), CONTRACT
    threads = threading.active_count()
    assert link.state == CLOSED
    link.open()
    assert link.state == OPEN
    link.start()
    assert link.state == STARTED
    assert ready is None or ready()
    deliver(reading_line(1))
    assert wait_until(lambda: len(received) == 1, 5)
    assert received[0][0] == reading_line(1)
    link.send(b'ping', command)
    assert sent() == b'ping\n' if command is None else sent() == b'ping'
    link.stop()
    assert link.state == OPEN
    deliver(reading_line(2))
    assert not wait_until(lambda: len(received) > 1, 0.3), 'delivered after stop()'
    link.close()
    link.close()                                      # idempotent
    assert link.state == CLOSED
    assert wait_until(lambda: threading.active_count() <= threads, 5), 'a thread was left'
    assert link.closed_detail
    with pytest.raises(TransportError):
        link.send(b'ping', command)


def test_the_serial_link_keeps_the_contract(device):
    received = []
    on_line, on_link, log = links(received)
    link = SerialLink(device.link, 115200, LineFramer(), on_line, on_link, log)
    check_contract(link, lambda line: device.write(line + b'\n'), received, None,
                   lambda: device.read_line())
    assert link.closed_detail == f'serial port {device.link} closed'


def test_the_mqtt_link_keeps_the_contract(broker):
    received, commands = [], []
    on_payload, on_link, log = links(received)
    listener = MqttPublisher(broker.port, 'unused')
    listener.client.on_message = lambda client, userdata, msg: commands.append(msg.payload)
    listener.client.subscribe('esp32/imu/cmd', 1)
    assert broker.wait_log(r'test-esp32-\d+ 1 esp32/imu/cmd')
    esp32 = MqttPublisher(broker.port)
    link = MqttLink(MqttSettings(host='127.0.0.1', port=broker.port), on_payload, on_link, log)
    try:
        check_contract(link, esp32.send, received, 'esp32/imu/cmd',
                       lambda: wait_until(lambda: commands, 5) and commands[0],
                       lambda: broker.wait_log(r'imu_bridge-\S+ 1 esp32/imu\n'))
    finally:
        esp32.close()
        listener.close()
    assert link.closed_detail == f'disconnected from MQTT broker tcp://127.0.0.1:{broker.port}'


def test_the_serial_reader_wakes_once_per_message_and_takes_bursts_whole(device):
    """
    One wake-up takes all the tty holds: a message that arrives alone is one read, not two.

    Every read the reader makes is one call of its deliver step; a line written alone (and
    received before the next is written) must be exactly one, and a burst of many lines a few.
    """
    received, reads = [], []
    on_line, on_link, log = links(received)
    link = SerialLink(device.link, 115200, LineFramer(), on_line, on_link, log)
    deliver = link._deliver
    link._deliver = lambda data, stamp: (reads.append(data), deliver(data, stamp))
    link.open()
    link.start()
    try:
        for i in range(20):
            device.write(reading_line(i) + b'\n')
            assert wait_until(lambda: len(received) == i + 1, 5)
        assert reads == [reading_line(i) + b'\n' for i in range(20)]
        reads.clear()
        device.write(b''.join(reading_line(i) + b'\n' for i in range(20, 50)))
        assert wait_until(lambda: len(received) == 50, 5)
        assert [line for line, _ in received] == [reading_line(i) for i in range(50)]
        assert len(reads) < 10, f'{len(reads)} reads for a burst of 30 lines'
        # Stopping while the board streams: stop() returns, and nothing is delivered after it.
        streaming = threading.Event()

        def stream():                    # as fast as the reader takes it, never dropping
            i = 50
            while not streaming.is_set():
                try:
                    device.write(reading_line(i) + b'\n', timeout=0.5)
                except TimeoutError:         # nobody reads any more: stop() has returned
                    return
                i += 1

        writer = threading.Thread(target=stream)
        writer.start()
        try:
            assert wait_until(lambda: len(received) > 60, 5)
            link.stop()
            count = len(received)
            assert not wait_until(lambda: len(received) > count, 0.3), 'delivered after stop()'
        finally:
            streaming.set()
            writer.join()
        lines = [line for line, _ in received]
        assert lines == [reading_line(i) for i in range(len(lines))], 'a line lost or cut'
    finally:
        link.close()


def test_a_resumed_mqtt_session_holds_its_backlog_until_the_first_start(broker):
    """
    A session that is not clean keeps its subscription at the broker when the bridge dies.

    The next link gets the queued messages as soon as it connects (configure), before it
    reads: they are held, and handed on first, in order, at the first start, not dropped.
    """
    settings = MqttSettings(host='127.0.0.1', port=broker.port, client_id='resumed',
                            clean_session=False)
    received = []
    on_payload, on_link, log = links(received)
    first = MqttLink(settings, on_payload, on_link, log)
    first.open()
    first.start()
    assert broker.wait_log(r'resumed 1 esp32/imu')
    first._drop_client()                     # dies: no UNSUBSCRIBE, no DISCONNECT
    assert broker.wait_log(r'Client resumed .*(closed its connection|disconnected)')
    board = MqttPublisher(broker.port)
    try:
        for i in range(30):
            board.send(reading_line(i))
    finally:
        board.close()
    second = MqttLink(settings, on_payload, on_link, log)
    try:
        second.open()
        assert wait_until(lambda: len(second._backlog or ()) == 30, 5)
        assert received == []                # not reading yet
        second.start()
        assert [payload for payload, *_ in received] == [reading_line(i) for i in range(30)]
    finally:
        second.close()
