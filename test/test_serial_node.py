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

"""The bridge over a real pty, driven through its lifecycle services, read by a subscriber."""

import json
import os
import termios
import time

from harness import (imu_values, open_fds, probe_and_settle, reading_line, SEED_LINE,
                     SEED_VALUES, stamp_ns, wait_until)
import pytest
from sensor_msgs.msg import Imu


NODE = 'hardware_interface'


@pytest.fixture
def active(ros, device, make_bridge):
    """Return a bridge on the pty, configured and activated through its change_state service."""
    node = make_bridge(serial__port=device.link)
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.get_state(NODE) == 'unconfigured'
    assert ros.change_state(NODE, 'configure')
    assert ros.change_state(NODE, 'activate')
    assert ros.get_state(NODE) == 'active'
    assert probe_and_settle(lambda line: device.write(line + b'\n'), sub, lambda: node.published)
    return node, sub


def test_seed_message_arrives_with_exact_values(active, device):
    node, sub = active
    written = time.time_ns()
    device.write(SEED_LINE + b'\n')
    assert sub.wait_count(1)
    received = time.time_ns()
    msg = sub.messages[0]
    assert imu_values(msg) == SEED_VALUES
    # The receive time: taken when the bridge read the line, after it was written and before the
    # subscriber had it (the same clock, CLOCK_REALTIME, in this process).
    stamp = stamp_ns(msg)
    assert written <= stamp <= received, (written, stamp, received)


def test_split_at_every_byte_position(active, device):
    node, sub = active
    line = SEED_LINE + b'\n'
    for cut in range(1, len(SEED_LINE)):
        device.write(line[:cut])
        # Let the bridge read the first part on its own, so the cut really crosses two reads.
        assert wait_until(lambda: node.hardware.framer.buffered >= cut, 2)
        device.write(line[cut:])
        assert sub.wait_count(cut), f'message cut at byte {cut} did not arrive'
    assert len(sub) == len(SEED_LINE) - 1
    assert all(m.linear_acceleration.z == 9.775 and m.angular_velocity.x == -0.024
               for m in sub.messages)


def pretty(i: int) -> bytes:
    """Return reading_line(i) as ArduinoJson's serializeJsonPretty prints it (CRLF, indent 2)."""
    return json.dumps(json.loads(reading_line(i)), indent=2).encode().replace(b'\n', b'\r\n')


def test_a_pretty_printed_stream_arrives_complete_and_exact(active, device):
    node, sub = active
    stream = b''.join(pretty(i) + b'\r\n' for i in range(1, 31))
    for at in range(0, len(stream), 7):          # the board's UART hands over a few bytes at once
        device.write(stream[at:at + 7])
    assert sub.wait_count(30)
    assert sub.values() == [float(i) for i in range(1, 31)]
    assert all((m.linear_acceleration.y, m.linear_acceleration.z, m.angular_velocity.x,
                m.angular_velocity.y, m.angular_velocity.z) == (0.5, 9.8, 0.1, 0.2, 0.3)
               for m in sub.messages)
    assert node.hardware.dropped == 0 and node.hardware.framer.bytes_discarded == 0


def test_a_run_together_stream_arrives_complete_and_exact(active, device):
    node, sub = active
    device.write(b''.join(reading_line(i) for i in range(1, 21)) + b'\n')   # no println between
    device.write(b'[' + b','.join(reading_line(i) for i in range(21, 24)) + b']'
                 + reading_line(24) + pretty(25) + b'\n')
    assert sub.wait_count(25)
    assert sub.values() == [float(i) for i in range(1, 26)]
    assert node.hardware.dropped == 0 and node.hardware.framer.bytes_discarded == 0


def test_two_messages_in_one_write_garbage_and_late_brace(active, device):
    node, sub = active
    device.write(reading_line(1) + b'\n' + reading_line(2) + b'\n')
    assert sub.wait_count(2)
    device.write(b'\x00\x13garbage: noise ]] ' + reading_line(3) + b'\n')
    assert sub.wait_count(3)
    device.write(reading_line(4)[:-1])           # the line still lacks its '}'
    assert wait_until(lambda: node.hardware.framer.buffered > 0, 2)
    device.write(b'}\n')
    assert sub.wait_count(4)
    assert sub.values() == [1.0, 2.0, 3.0, 4.0]
    assert all(m.header.frame_id == 'imu_link' for m in sub.messages)


def test_nothing_arrives_while_inactive_and_pty_released_on_cleanup(ros, active, device):
    node, sub = active
    assert ros.change_state(NODE, 'deactivate')
    assert ros.get_state(NODE) == 'inactive'
    published = node.published
    for i in range(20):
        device.write(reading_line(i) + b'\n')
    assert not wait_until(lambda: len(sub) > 0, 1.0)
    assert node.published == published
    assert ros.change_state(NODE, 'activate')
    device.write(reading_line(99) + b'\n')
    assert wait_until(lambda: 99.0 in sub.values(), 5)
    assert ros.change_state(NODE, 'deactivate')
    assert wait_until(lambda: graph(ros) == (1, 1, 1, 1), 5), graph(ros)
    assert ros.change_state(NODE, 'cleanup')
    assert ros.get_state(NODE) == 'unconfigured'
    assert wait_until(lambda: graph(ros) == (0, 0, 0, 0), 5), 'cleanup left on the graph ' \
        '(imu_data, temperature, /diagnostics publishers; imu_command subscriptions): ' + \
        str(graph(ros))
    ours = os.readlink(f'/proc/self/fd/{device._slave}')
    held = [target for target in open_fds() if target == ours]
    assert held == [ours], 'the bridge still holds the pty open after cleanup'


def graph(ros) -> tuple:
    """Return how many of the bridge's publishers and subscriptions the graph shows."""
    client = ros.client
    return (client.count_publishers('/imu_data'), client.count_publishers('/temperature'),
            client.count_publishers('/diagnostics'), client.count_subscribers('/imu_command'))


@pytest.mark.parametrize('baud, speed', [(9600, termios.B9600), (921600, termios.B921600)])
def test_baud_rate_is_applied_to_the_port(ros, device, make_bridge, baud, speed):
    make_bridge(serial__port=device.link, serial__baud_rate=baud)
    before = termios.tcgetattr(device._slave)
    assert before[4] != speed
    assert ros.change_state(NODE, 'configure')
    settings = termios.tcgetattr(device._slave)        # a tty's settings are shared by its fds
    assert (settings[4], settings[5]) == (speed, speed)
