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
The bridge survives its broker: a real mosquitto is killed and started again on the same port.

Data must flow again, to a real subscription on ``imu_data``, once the broker is back; how soon
(docs/running.md's "about 2 s") is measured by make bench (the recovery section), so a test only
fails when nothing comes for :data:`HANG_S`: a hang, not a slow machine. The node stays active all
along, says once that the broker is gone, and resubscribes by itself (subscribe on connect).
"""

import json
import re
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from harness import (BridgeProcess, mqtt_params, MqttPublisher, probe_until_received,
                     reading_line, REPO, stamp_ns, wait_until)
import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import Imu


NODE = 'hardware_interface'
HANG_S = 15.0                   # several longest backoffs (2 s) of paho, on a loaded machine


def warnings(text: str):
    return [line for line in text.splitlines() if line.startswith('[WARN]')]


def data_flows_again(port: int, sub, sequence: int, timeout: float = HANG_S) -> bool:
    """
    Connect a device to the broker on ``port`` and send until the subscriber gets a message.

    Probes go out every 20 ms at QoS 0: one the bridge is not subscribed for yet is simply lost.
    """
    sub.clear()
    esp32 = MqttPublisher(port, qos=0)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            esp32.send(reading_line(sequence), wait=False)
            if wait_until(lambda: len(sub) > 0, 0.02, 0.002):
                return True
    finally:
        esp32.close()
    return False


def flowing(broker, sub) -> None:
    """Assert that data goes through now (probes until one arrives: DDS discovery)."""
    esp32 = MqttPublisher(broker.port)
    try:
        assert probe_until_received(lambda: esp32.send(reading_line(-1)), sub)
    finally:
        esp32.close()


def test_broker_restart_while_active(ros, broker, make_bridge, capfd):
    """A quick restart (``systemctl restart mosquitto``), three times, with default backoff."""
    node = make_bridge(**mqtt_params(broker.port))
    sub = ros.subscribe(Imu, 'imu_data')
    threads = threading.active_count()
    assert ros.change_state(NODE, 'configure')
    assert ros.change_state(NODE, 'activate')
    flowing(broker, sub)
    capfd.readouterr()

    for round_ in range(3):
        broker.stop()
        assert wait_until(lambda: not node.hardware.link_up, 5), 'the loss went unnoticed'
        broker.start()
        assert data_flows_again(broker.port, sub, round_), f'round {round_}: no data again'
        assert ros.get_state(NODE) == 'active'
        assert node.hardware.link_up

    lost = warnings(capfd.readouterr().err)
    assert len(lost) == 3, lost                      # one line per outage, none per retry
    assert all(f'lost MQTT broker tcp://127.0.0.1:{broker.port}' in line for line in lost)
    log = broker.log()
    connects = re.findall(r'New client connected .* as bridge-under-test ', log)
    assert len(connects) == 4, 'one connection per broker run, no more'
    subscribes = re.findall(r'bridge-under-test 1 esp32/imu', log)
    assert len(subscribes) == 4, 'the bridge must subscribe again on every connect'
    assert ros.change_state(NODE, 'deactivate')
    assert ros.change_state(NODE, 'cleanup')
    assert wait_until(lambda: threading.active_count() == threads, 5), 'a thread was left behind'


def test_long_broker_outage_while_active(ros, broker, make_bridge, capfd):
    """
    The broker stays away long enough for the backoff to reach its longest wait.

    ``mqtt.reconnect_max_s`` is 2 s here: after a long outage the worst case is one whole longest
    wait before data flows again. The outages differ in length so that the broker returns at
    different points of the bridge's retry cycle.
    """
    node = make_bridge(**mqtt_params(broker.port, mqtt__reconnect_min_s=0.25,
                                     mqtt__reconnect_max_s=2.0))
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure')
    assert ros.change_state(NODE, 'activate')
    flowing(broker, sub)
    capfd.readouterr()

    outages = (4.0, 4.6, 5.2)
    for round_, outage in enumerate(outages):
        broker.stop()
        assert wait_until(lambda: not node.hardware.link_up, 5), 'the loss went unnoticed'
        # Retries after 0.25, 0.5, 1 and 2 s, then every 2 s: all refused while it is away.
        assert not wait_until(lambda: node.hardware.link_up, outage), 'up without a broker?'
        assert ros.get_state(NODE) == 'active'
        broker.start()
        assert data_flows_again(broker.port, sub, round_), f'round {round_}: no data again'

    lost = warnings(capfd.readouterr().err)
    assert len(lost) == len(outages), lost         # one line per outage, none per retry
    assert all('lost MQTT broker' in line and 'reconnecting' in line for line in lost)
    assert ros.get_state(NODE) == 'active'


def test_broker_down_when_activate_happens(ros, broker, make_bridge, capfd):
    """Configure connects; the broker goes away; activate still succeeds and data flows later."""
    node = make_bridge(**mqtt_params(broker.port))
    sub = ros.subscribe(Imu, 'imu_data')
    threads = threading.active_count()
    assert ros.change_state(NODE, 'configure')
    broker.stop()
    assert wait_until(lambda: not node.hardware.link_up, 5)

    assert ros.change_state(NODE, 'activate'), 'activate must not need the broker'
    assert ros.get_state(NODE) == 'active'
    assert not wait_until(lambda: node.hardware.link_up, 2.0)

    broker.start()
    assert data_flows_again(broker.port, sub, 1)
    assert broker.wait_log(r'bridge-under-test 1 esp32/imu')     # resubscribed, QoS 1
    assert ros.get_state(NODE) == 'active'

    lost = warnings(capfd.readouterr().err)
    assert len(lost) == 1, lost
    assert ros.change_state(NODE, 'deactivate')
    assert ros.change_state(NODE, 'cleanup')
    assert wait_until(lambda: threading.active_count() == threads, 5), 'a thread was left behind'


def test_cleanup_and_shutdown_while_the_broker_is_away(ros, broker, make_bridge):
    """Releasing a link that is busy reconnecting is prompt and leaves no thread behind."""
    make_bridge(**mqtt_params(broker.port))
    threads = threading.active_count()
    assert ros.change_state(NODE, 'configure')
    assert ros.change_state(NODE, 'activate')
    broker.stop()
    assert ros.change_state(NODE, 'deactivate')
    assert ros.change_state(NODE, 'cleanup', timeout=HANG_S)
    assert wait_until(lambda: threading.active_count() == threads, 5), 'a thread was left behind'
    assert ros.get_state(NODE) == 'unconfigured'

    broker.start()
    assert ros.change_state(NODE, 'configure')
    broker.stop()
    assert ros.change_state(NODE, 'shutdown')
    assert wait_until(lambda: threading.active_count() == threads, 5), 'a thread was left behind'


def test_a_killed_bridge_resumes_its_session_and_misses_nothing(ros, broker, tmp_path):
    """
    The durable profile (config/mqtt_durable.yaml): SIGKILL the bridge during a 100 Hz stream.

    Its session (fixed client id, clean_session false, QoS 1) lives on in the broker, which
    queues the board's messages; the next bridge resumes it and publishes the backlog, which a
    transient_local subscription takes even though it matches the new publisher late. Every
    sample arrives; a message in flight at the kill (not acknowledged) may arrive twice.
    """
    args = ['--params-file', str(REPO / 'config' / 'mqtt_durable.yaml'),
            '-p', 'mqtt.host:=127.0.0.1', '-p', f'mqtt.port:={broker.port}',
            '-p', 'mqtt.client_id:=durable-bridge', '-p', 'autostart:=true',
            '-p', f'device_time.state_file:={tmp_path / "clocks.json"}']
    sub = ros.subscribe(Imu, 'imu_data', QoSProfile(
        depth=10000, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    bridges = [BridgeProcess(ros.env, *args)]
    board = MqttPublisher(broker.port, qos=1)
    sending = threading.Event()
    sent = []
    feeder = None

    def stream():
        i = 0
        while not sending.is_set():
            board.send(reading_line(i), wait=False)
            sent.append(i)
            i += 1
            time.sleep(0.01)
    try:
        assert probe_until_received(lambda: board.send(reading_line(-1)), sub, 30), \
            bridges[0].output
        feeder = threading.Thread(target=stream)
        feeder.start()
        time.sleep(2.0)
        bridges[0].kill()                                # SIGKILL: no goodbye to the broker
        time.sleep(2.0)                                  # about 200 samples queued meanwhile
        bridges.append(BridgeProcess(ros.env, *args))
        assert wait_until(lambda: len(sub) > len(sent) - 10, 30), bridges[-1].output
        time.sleep(1.0)
        sending.set()
        feeder.join()
        expected = set(sent)
        assert wait_until(lambda: expected <= set(sub.values()), 20), \
            sorted(expected - set(sub.values()))[:20]
        got = [v for v in sub.values() if v >= 0]
        assert len(got) - len(set(got)) <= 25, 'more redelivered than paho keeps in flight'
    finally:
        sending.set()
        if feeder is not None:
            feeder.join()
        board.close()
        for bridge in bridges:
            bridge.end()


def test_a_bridge_that_waits_for_its_subscriber_takes_nothing_before_it_is_heard(
        ros, broker, tmp_path):
    """
    qos.wait_for_subscriber (the durable profile): activate reads once imu_data is heard.

    Until then the kept session's messages are held unacknowledged or stay queued at the
    broker, so a bridge SIGKILLed before the writer matched it (DDS discovery takes seconds)
    has taken nothing: the next bridge publishes all of it once a subscriber comes.
    """
    args = ['--params-file', str(REPO / 'config' / 'mqtt_durable.yaml'),
            '-p', 'mqtt.host:=127.0.0.1', '-p', f'mqtt.port:={broker.port}',
            '-p', 'mqtt.client_id:=waiting-bridge', '-p', 'autostart:=true',
            '-p', f'device_time.state_file:={tmp_path / "clocks.json"}']
    waiting = 'reading once a subscriber is matched (qos.wait_for_subscriber)'
    bridges = [BridgeProcess(ros.env, *args)]
    board = MqttPublisher(broker.port, qos=1)
    try:
        assert wait_until(lambda: waiting in bridges[0].output, 30), bridges[0].output
        assert broker.wait_log(r'waiting-bridge 1 esp32/imu'), 'a kept session subscribes'
        for i in range(30):
            board.send(reading_line(i))
        assert broker.wait_log(r'Sending PUBLISH to waiting-bridge')
        assert not broker.wait_log(r'PUBACK from waiting-bridge', 0.5), bridges[0].output
        bridges[0].kill()
        bridges.append(BridgeProcess(ros.env, *args))
        assert wait_until(lambda: waiting in bridges[1].output, 30), bridges[1].output
        diagnostics = ros.subscribe(DiagnosticArray, '/diagnostics')
        assert wait_until(lambda: any(
            'waiting for a subscriber' in status.message
            for array in diagnostics.messages for status in array.status), 10), 'diagnostics'
        sub = ros.subscribe(Imu, 'imu_data', QoSProfile(
            depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        assert wait_until(lambda: len(sub) >= 30, 30), (sub.values(), bridges[1].output)
        assert sub.values() == [float(i) for i in range(30)]
        # Said once start() returned, which hands the held messages on first: they may be here
        # before the line is (as in one CI run).
        assert wait_until(lambda: 'a subscriber on /imu_data: reading' in bridges[1].output,
                          10), bridges[1].output
    finally:
        board.close()
        for bridge in bridges:
            bridge.end()


def kept_seconds(path) -> float:
    """Return how many seconds of its epoch the clock in the state file at ``path`` holds."""
    try:
        devices = json.loads(path.read_text())['devices']
    except (OSError, ValueError, KeyError):
        return 0.0
    return max((entry['clock']['h_last'] for entry in devices.values()), default=0.0)


@pytest.mark.parametrize('kept', [True, False], ids=['state_file', 'no_state_file'])
def test_a_restarted_bridge_stamps_the_replayed_backlog_with_its_true_time(
        ros, broker, tmp_path, kept):
    """
    Stamp what the broker replays after a SIGKILL as the board sampled it, given the state.

    The durable profile with device time: SIGKILL the bridge, let the broker queue 3 s of a
    100 Hz board, start a new bridge. With ``device_time.state_file`` it continues the clock
    mapping, and the backlog it replays is stamped within 2 ms of when the board sampled it;
    without one its mapping starts at the oldest queued message's arrival, seconds late.
    """
    state_file = tmp_path / 'clocks.json'
    args = ['--params-file', str(REPO / 'config' / 'mqtt_durable.yaml'),
            '-p', 'mqtt.host:=127.0.0.1', '-p', f'mqtt.port:={broker.port}',
            '-p', 'mqtt.client_id:=durable-clock', '-p', 'autostart:=true',
            '-p', 'time_source:=device',
            '-p', 'device_time.state_file:=' + (str(state_file) if kept else "''")]
    sub = ros.subscribe(Imu, 'imu_data', QoSProfile(
        depth=10000, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    bridges = [BridgeProcess(ros.env, *args)]
    board = MqttPublisher(broker.port, qos=1)
    boot_ns = time.monotonic_ns() - 7_000_000_000       # the board has been up for 7 s
    sending = threading.Event()
    true_ns = {}

    def stream():
        i = 0
        while not sending.is_set():
            true_ns[i] = time.time_ns()                  # sampled now, by the board's clock:
            t_us = (time.monotonic_ns() - boot_ns) // 1000
            board.send(b'{"accel":{"x":%d,"y":0,"z":9.81},"gyro":{"x":0,"y":0,"z":0},'
                       b'"t":%d}' % (i, t_us), wait=False)
            i += 1
            time.sleep(0.01)
    feeder = threading.Thread(target=stream)
    try:
        feeder.start()
        assert wait_until(lambda: len(sub) > 0, 30), bridges[0].output
        time.sleep(2.0)                                  # a stream of a few seconds
        if kept:                                         # ... whose clock is in the file
            assert wait_until(lambda: kept_seconds(state_file) >= 2.0, 20), bridges[0].output
        bridges[0].kill()
        killed_ns = time.time_ns()
        time.sleep(3.0)
        bridges.append(BridgeProcess(ros.env, *args))
        assert wait_until(lambda: len(sub) and true_ns[int(
            sub.messages[-1].linear_acceleration.x)] > time.time_ns() - 10 ** 9, 30), \
            bridges[-1].output
        sending.set()
        feeder.join()
        restarted = '\n'.join(bridges[-1].lines)
        assert ('continued the device clock of mqtt tcp://127.0.0.1' in restarted) == kept, \
            restarted
        errors_ms = {}
        for m in sub.messages:
            i = int(m.linear_acceleration.x)
            if killed_ns <= true_ns[i] <= killed_ns + 2.5e9:         # queued while down
                errors_ms[i] = (stamp_ns(m) - true_ns[i]) * 1e-6
        assert len(errors_ms) > 150, 'the broker should have queued ~300 samples'
        worst = max(errors_ms.values(), key=abs)
        if kept:
            assert abs(worst) < 2.0, f'a replayed stamp off by {worst:.3f} ms:\n{restarted}'
        else:
            assert worst > 1000.0, f'without the state, stamps of the backlog are late: {worst}'
    finally:
        sending.set()
        if feeder.is_alive():
            feeder.join()
        board.close()
        for bridge in bridges:
            bridge.end()
