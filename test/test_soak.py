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
Endless cycling: 200 configure/activate/deactivate/cleanup rounds per transport, and shutdown.

Data flows in every active period and a real subscriber must see it; afterwards the process holds
as many threads and file descriptors as before, and the broker has no client of ours left; each
MQTT session ends with a DISCONNECT, even when cleanup follows deactivate at once. Shutdown works
from each primary state and releases the device.
"""

import gc
import os
import re
import threading
import time
from typing import Tuple

from harness import open_fds, probe_until_received, reading_line, wait_until
import pytest
from sensor_msgs.msg import Imu
from test_load import MqttStream, quiet, SerialStream


NODE = 'hardware_interface'
ROUNDS = 200
SOAK_RATE = 500             # messages per second while the soak cycles
CLIENT_ID = 'bridge-soak'
GOODBYE_ROUNDS = 100


def resources() -> Tuple[int, int]:
    """Return this process's thread and file-descriptor counts, as the kernel sees them."""
    return len(os.listdir('/proc/self/task')), len(os.listdir('/proc/self/fd'))


def settled_resources() -> Tuple[int, int]:
    """
    Return :func:`resources` once garbage is collected and the counts hold still.

    An earlier test's ROS context (a DDS participant: threads, sockets, shared memory) lives on
    until the collector frees it; counted in the baseline, it would vanish during the soak.
    """
    gc.collect()
    last, since = resources(), time.monotonic()
    deadline = since + 10
    while time.monotonic() < deadline and time.monotonic() - since < 0.5:
        time.sleep(0.05)
        now = resources()
        if now != last:
            last, since = now, time.monotonic()
    return last


def bridge_threads() -> list:
    """Return the names of the bridge's reader threads (serial, or paho's for our client id)."""
    return [t.name for t in threading.enumerate()
            if t.name.startswith('imu-serial') or CLIENT_ID in t.name or 'imu_bridge-' in t.name]


def seen_since(sub, seq: int) -> bool:
    """Return whether the subscriber got a message the device sent at or after ``seq``."""
    return any(value >= seq for value in sub.values())


def one_round(ros, sub, stream, label: str) -> None:
    """Configure, activate, see fresh data, deactivate, clean up."""
    assert ros.change_state(NODE, 'configure'), f'{label}: configure'
    assert ros.change_state(NODE, 'activate'), f'{label}: activate'
    assert ros.get_state(NODE) == 'active'
    mark = stream.sent
    assert wait_until(lambda: seen_since(sub, mark), 10), f'{label}: no data while active'
    assert ros.change_state(NODE, 'deactivate'), f'{label}: deactivate'
    assert ros.change_state(NODE, 'cleanup'), f'{label}: cleanup'
    sub.clear()


def soak(ros, node, sub, stream, label: str) -> dict:
    """
    Cycle the node :data:`ROUNDS` times; in each active period wait for fresh data.

    The baseline is taken after one warm-up round: DDS creates some threads and shared-memory
    files lazily, when a publisher first matches or a service is first called, and they would
    otherwise count as the soak's leak.

    :return: figures for the report.
    """
    one_round(ros, sub, stream, f'{label} warm-up round')
    before = settled_resources()
    began = time.monotonic()
    slowest = (0.0, 0)
    for round_ in range(1, ROUNDS + 1):
        started = time.monotonic()
        one_round(ros, sub, stream, f'{label} round {round_}')
        slowest = max(slowest, (time.monotonic() - started, round_))
    duration = time.monotonic() - began
    assert ros.get_state(NODE) == 'unconfigured'
    assert node.hardware is None
    # Joined threads and closed sockets may take the kernel a moment to forget.
    gc.collect()
    assert wait_until(lambda: resources() == before, 10), \
        f'{label}: threads/fds before {before}, after {resources()}: {sorted(open_fds())}'
    assert not bridge_threads(), bridge_threads()
    return {'label': label, 'duration': duration, 'before': before, 'after': resources(),
            'slowest': slowest, 'published': node.published}


def report(capfd, figures: dict) -> None:
    with capfd.disabled():
        print(f'\n{figures["label"]} soak: {ROUNDS} rounds in {figures["duration"]:.1f} s '
              f'({figures["duration"] / ROUNDS * 1000:.0f} ms a round, slowest '
              f'{figures["slowest"][0] * 1000:.0f} ms in round {figures["slowest"][1]}); '
              f'{figures["published"]} published; threads/fds before {figures["before"]}, '
              f'after {figures["after"]}' +
              (f'; broker saw the connections end: {figures["ends"]}' if 'ends' in figures
               else ''))


@pytest.mark.slow
def test_serial_soak(ros, device, make_bridge, capfd):
    node = make_bridge(serial__port=device.link)
    sub = ros.subscribe(Imu, 'imu_data')
    stream = SerialStream(device, SOAK_RATE).start()
    try:
        figures = soak(ros, node, sub, stream, 'serial')
    finally:
        stream.stop()
    assert stream.error is None, repr(stream.error)
    held = [target for target in open_fds() if target == device.path]
    assert len(held) == 1, 'the bridge still holds the pty after the soak'
    report(capfd, figures)


@pytest.mark.slow
def test_mqtt_soak(ros, broker, make_bridge, capfd):
    node = make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=broker.port,
                       mqtt__client_id=CLIENT_ID)
    sub = ros.subscribe(Imu, 'imu_data')
    stream = MqttStream(broker.port, SOAK_RATE).start()
    try:
        figures = soak(ros, node, sub, stream, 'mqtt')
        # Every connection of ours (the warm-up round's too) has ended at the broker, and none
        # is left open.
        assert wait_until(lambda: sum(endings(broker.log()).values()) >= ROUNDS + 1, 10), \
            endings(broker.log())
        ends = endings(broker.log())
        assert len(connections(broker.log())) == sum(ends.values()) == ROUNDS + 1, ends
        assert established_to(broker.port) == 1, 'only the test stream should be connected'
    finally:
        stream.stop()
    assert stream.error is None, repr(stream.error)
    figures['ends'] = ends
    report(capfd, figures)


def connections(log: str, client_id: str = CLIENT_ID) -> list:
    return re.findall(rf'New client connected from \S+ as {client_id} ', log)


def endings(log: str, client_id: str = CLIENT_ID) -> dict:
    """
    Return how the connections of ``client_id`` ended, by mosquitto's log.

    ``disconnected`` is the clean end (a DISCONNECT packet); ``disconnected: <error>`` and
    ``closed its connection`` mean the socket went away first.
    """
    ends = re.findall(rf'Client {client_id} (disconnected[.:][^\n]*|closed its connection|'
                      rf'has exceeded timeout)', log)
    return {end: ends.count(end) for end in sorted(set(ends))}


@pytest.mark.slow
def test_mqtt_cleanup_right_after_deactivate_says_goodbye(ros, broker, make_bridge):
    """
    Cleanup at once after deactivate still ends the session with a DISCONNECT.

    Messages the broker sent before our UNSUBSCRIBE are still unread when cleanup closes the
    socket; closing a socket with unread data sends a TCP reset, and the broker may then see the
    connection die before it reads our DISCONNECT (an unclean end: it would publish a will).
    """
    node = make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=broker.port,
                       mqtt__client_id=CLIENT_ID)
    stream = MqttStream(broker.port, 1000).start()
    try:
        for round_ in range(1, GOODBYE_ROUNDS + 1):
            assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
            published = node.published
            assert wait_until(lambda: node.published > published, 10), f'round {round_}'
            assert ros.change_state(NODE, 'deactivate') and ros.change_state(NODE, 'cleanup')
    finally:
        stream.stop()
    assert wait_until(lambda: sum(endings(broker.log()).values()) >= GOODBYE_ROUNDS, 10)
    ends = endings(broker.log())
    assert ends == {'disconnected.': GOODBYE_ROUNDS}, ends


def established_to(port: int) -> int:
    """Return how many TCP connections to 127.0.0.1:``port`` are established in this netns."""
    count = 0
    with open('/proc/net/tcp') as table:
        next(table)
        for row in table:
            fields = row.split()
            remote_port = int(fields[2].split(':')[1], 16)
            if remote_port == port and fields[3] == '01':
                count += 1
    return count


def test_serial_lines_from_while_inactive_are_not_published_on_activate(ros, device,
                                                                        make_bridge):
    """
    Lines that waited in the pty while the node was inactive are dropped at activate.

    Published then, they would carry the time of activation, not of their measurement; and the
    ``published`` counter must count only what really went out.
    """
    node = make_bridge(serial__port=device.link)
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert probe_until_received(lambda: device.write(reading_line(-1) + b'\n'), sub)
    for round_ in range(1, 6):
        assert ros.change_state(NODE, 'deactivate')
        assert quiet(sub)                   # what was published before has come in
        sub.clear()
        published = node.published
        device.write(b''.join(reading_line(1000 * round_ + i) + b'\n' for i in range(5)))
        assert ros.change_state(NODE, 'activate')
        fresh = 1000 * round_ + 999
        assert probe_until_received(lambda: device.write(reading_line(fresh) + b'\n'), sub)
        assert wait_until(lambda: node.published - published == len(sub), 5), \
            f'published {node.published - published}, received {len(sub)}'
        assert set(sub.values()) == {float(fresh)}, sub.values()


# -- shutdown from each primary state -------------------------------------------------------

def go_to(ros, state: str) -> None:
    path = {'unconfigured': [], 'inactive': ['configure'], 'active': ['configure', 'activate']}
    for label in path[state]:
        assert ros.change_state(NODE, label)
    assert ros.get_state(NODE) == state


def assert_stays_finalized(ros) -> None:
    """Check that finalized is final: no transition, not even a second shutdown, leaves it."""
    assert not ros.change_state(NODE, 'configure'), 'finalized must be final'
    assert not ros.change_state(NODE, 'shutdown'), 'finalized has no shutdown of its own'
    assert ros.get_state(NODE) == 'finalized'


@pytest.mark.parametrize('state', ['unconfigured', 'inactive', 'active'])
def test_serial_shutdown_from(state, ros, device, make_bridge):
    node = make_bridge(serial__port=device.link)
    sub = ros.subscribe(Imu, 'imu_data')
    go_to(ros, state)
    if state == 'active':
        assert probe_until_received(lambda: device.write(reading_line(-1) + b'\n'), sub)
    stream = SerialStream(device, SOAK_RATE).start()
    try:
        if state != 'unconfigured':
            assert len([t for t in open_fds() if t == device.path]) == 2   # test + bridge
        assert ros.change_state(NODE, 'shutdown')
        assert ros.get_state(NODE) == 'finalized'
        published = node.published
        assert node.hardware is None
        assert [t for t in open_fds() if t == device.path] == [device.path], \
            'the bridge still holds the pty after shutdown'
        assert not bridge_threads(), bridge_threads()
        count = len(sub)
        assert not wait_until(lambda: node.published != published or len(sub) != count, 0.5)
    finally:
        stream.stop()
    assert_stays_finalized(ros)


@pytest.mark.parametrize('state', ['unconfigured', 'inactive', 'active'])
def test_mqtt_shutdown_from(state, ros, broker, make_bridge):
    node = make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=broker.port,
                       mqtt__client_id=CLIENT_ID)
    sub = ros.subscribe(Imu, 'imu_data')
    go_to(ros, state)
    stream = MqttStream(broker.port, SOAK_RATE).start()
    try:
        if state == 'active':
            assert wait_until(lambda: len(sub) > 0, 10)
        assert ros.change_state(NODE, 'shutdown')
        assert ros.get_state(NODE) == 'finalized'
        assert node.hardware is None
        if state != 'unconfigured':
            assert broker.wait_log(rf'Client {CLIENT_ID} disconnected\.')
        assert not re.search(rf'Client {CLIENT_ID} closed its connection', broker.log())
        assert established_to(broker.port) == 1, 'only the test stream should be connected'
        assert not bridge_threads(), bridge_threads()
        published, count = node.published, len(sub)
        assert not wait_until(lambda: node.published != published or len(sub) != count, 0.5)
    finally:
        stream.stop()
    assert_stays_finalized(ros)
