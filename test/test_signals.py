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
SIGINT and SIGTERM end the running executable: exit code 0, device closed, broker disconnected.

systemd and container runtimes stop with SIGTERM, and SIGTERM has been seen to leave an rclpy
process stuck in ``rcl_wait`` about one start in 35: so SIGTERM is sent to many starts, in every
lifecycle state, over both transports, at varied moments.
"""

import os
import pty
import random
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from typing import List, Optional

from harness import BridgeProcess, MqttPublisher, probe_until_received, reading_line, wait_until
import pytest
from sensor_msgs.msg import Imu


SERIAL_SIGTERM_STARTS = 30     # with the MQTT ones, more than the 1 in 35 that hung rclpy
MQTT_SIGTERM_STARTS = 10       # run again under paho-mqtt 1.6, so fewer
EXIT_TIMEOUT_S = 20.0


class Pty:
    """
    A pty whose slave the test lets go once the bridge has opened it.

    Then the master side sees a hang-up only when the bridge's process has closed the device too,
    which is how the test knows that nobody holds it any more.
    """

    def __init__(self, link: str) -> None:
        self.master, slave = pty.openpty()
        tty.setraw(slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(slave)
        self._slave: Optional[int] = slave
        self.link = link
        tmp = f'{link}.tmp'
        os.symlink(self.path, tmp)
        os.replace(tmp, link)

    def write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except BlockingIOError:
            pass                        # nobody reads: lost, as on a UART

    def let_go(self) -> None:
        """Close the test's own slave descriptor."""
        slave, self._slave = self._slave, None
        if slave is not None:
            os.close(slave)

    def hung_up(self) -> bool:
        """Return whether no one holds the slave side open (after :meth:`let_go`)."""
        poller = select.poll()
        poller.register(self.master, select.POLLIN)
        return any(event & select.POLLHUP for _, event in poller.poll(0))

    def close(self) -> None:
        self.let_go()
        os.close(self.master)
        if os.path.islink(self.link):
            os.unlink(self.link)


@pytest.fixture
def processes():
    """Start bridge processes; every one of them is ended when the test ends."""
    started: List[BridgeProcess] = []

    def start(env: dict, name: str, *params: str) -> BridgeProcess:
        args = ['-r', f'__node:={name}']
        for param in params:
            args += ['-p', param]
        process = BridgeProcess(env, *args)
        started.append(process)
        return process

    yield start
    for process in started:
        process.kill()


def wait_for_state(ros, name: str, timeout: float = 30.0) -> str:
    """
    Return the state of a node that is just starting, asking again until it answers.

    A service that has only just appeared can miss the first request's response (DDS matches
    the response path a moment later), and get_state is safe to repeat.
    """
    deadline = time.monotonic() + timeout
    while True:
        try:
            return ros.get_state(name, timeout=min(5.0, max(deadline - time.monotonic(), 0.1)))
        except TimeoutError:
            if time.monotonic() > deadline:
                raise


def released_lines(output: str, transport: str) -> List[str]:
    """Return the log lines that say the device or broker was released."""
    word = 'serial port' if transport == 'serial' else 'disconnected from MQTT broker'
    return [line for line in output.splitlines()
            if 'stopping: releasing the device' in line or (word in line and
                                                            ('closed' in line or
                                                             'disconnected' in line))]


def run_once(ros, start, sub, transport: str, state: str, signum: int, name: str, link=None,
             broker=None, delay: float = 0.0) -> dict:
    """
    Start the executable, bring it to ``state``, send ``signum`` and check how it ends.

    :return: what happened, for the caller's report; assertions fail at once otherwise.
    """
    if transport == 'serial':
        device = Pty(link)
        params = [f'serial.port:={link}']
    else:
        device = None
        params = ['transport:=mqtt', 'mqtt.host:=127.0.0.1', f'mqtt.port:={broker.port}',
                  f'mqtt.client_id:={name}']
    esp32 = MqttPublisher(broker.port, qos=0) if transport == 'mqtt' else None
    feeding = threading.Event()
    feeder: Optional[threading.Thread] = None
    try:
        bridge = start(ros.env, name, *params)
        assert wait_for_state(ros, name) == 'unconfigured', bridge.output
        if state in ('inactive', 'active'):
            assert ros.change_state(name, 'configure'), bridge.output
            if device is not None:
                assert bridge.holds(device.path)
                device.let_go()
                assert not device.hung_up()
        if state == 'active':
            assert ros.change_state(name, 'activate'), bridge.output
            send = (lambda: device.write(reading_line(-1) + b'\n')) if device is not None \
                else (lambda: esp32.send(reading_line(-1), wait=False))
            sub.clear()
            assert probe_until_received(send, sub), f'no data from {name}'
            feeder = threading.Thread(target=feed, args=(send, feeding), name='test-feeder',
                                      daemon=True)
            feeder.start()
        if delay:
            time.sleep(delay)               # vary the moment the signal comes
        began = time.monotonic()
        code = bridge.stop(signum, EXIT_TIMEOUT_S)
        took = time.monotonic() - began
        if code is None:
            stacks = bridge.stacks()
            bridge.kill()
            return {'hung': True, 'name': name, 'stacks': stacks, 'output': bridge.output}
        assert code == 0, f'{name} exited {code} on {signal.Signals(signum).name}:\n' \
                          f'{bridge.output}'
        released = released_lines(bridge.output, transport)
        assert any('stopping: releasing the device' in line for line in released), bridge.output
        if state != 'unconfigured':
            assert len(released) == 2, f'device or broker not released:\n{bridge.output}'
            if device is not None:
                assert wait_until(device.hung_up, 5), 'the pty is still held after the exit'
            else:
                assert broker.wait_log(rf'Client {name} disconnected\.'), broker.log()[-2000:]
                assert f'Client {name} closed its connection' not in broker.log()
        assert 'Traceback' not in bridge.output, bridge.output
        return {'hung': False, 'name': name, 'took': took}
    finally:
        feeding.set()
        if feeder is not None:
            feeder.join()
        if esp32 is not None:
            esp32.close()
        if device is not None:
            device.close()


def feed(send, stop: threading.Event) -> None:
    """Keep data flowing at about 200 Hz until ``stop``."""
    while not stop.wait(0.005):
        send()


@pytest.mark.slow
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
@pytest.mark.parametrize('state', ['unconfigured', 'inactive', 'active'])
def test_signal_ends_serial_bridge(ros, processes, tmp_path, signum, state):
    sub = ros.subscribe(Imu, 'imu_data')
    result = run_once(ros, processes, sub, 'serial', state, signum, 'sig_serial',
                      link=str(tmp_path / 'ttyIMU'))
    assert not result['hung'], f'hung on {signal.Signals(signum).name}:\n{result["stacks"]}' \
                               f'\n{result["output"]}'


@pytest.mark.slow
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
@pytest.mark.parametrize('state', ['inactive', 'active'])
def test_signal_ends_mqtt_bridge(ros, processes, broker, signum, state):
    sub = ros.subscribe(Imu, 'imu_data')
    result = run_once(ros, processes, sub, 'mqtt', state, signum, 'sig_mqtt', broker=broker)
    assert not result['hung'], f'hung on {signal.Signals(signum).name}:\n{result["stacks"]}' \
                               f'\n{result["output"]}'


def many_sigterms(ros, start, capfd, transport: str, starts: int, **where) -> None:
    """
    SIGTERM to ``starts`` starts of the executable, cycling through the states.

    Each one is sent after a different short delay, so that the signal meets the process in
    different places (waiting in ``rcl_wait``, serving a service call, publishing).
    """
    sub = ros.subscribe(Imu, 'imu_data')
    rng = random.Random(35)
    states = ('unconfigured', 'inactive', 'active')
    results = []
    began = time.monotonic()
    for number in range(starts):
        link = str(where['tmp_path'] / f'tty{number}') if transport == 'serial' else None
        results.append(run_once(ros, start, sub, transport, states[number % len(states)],
                                signal.SIGTERM, f'sigterm_{transport}_{number}', link=link,
                                broker=where.get('broker'), delay=rng.uniform(0.0, 0.3)))
    hung = [r for r in results if r['hung']]
    took = [r['took'] for r in results if not r['hung']]
    with capfd.disabled():
        print(f'\nSIGTERM, {transport}: {len(results)} starts in '
              f'{time.monotonic() - began:.0f} s, {len(hung)} hung; exit '
              f'{min(took) * 1000:.0f} to {max(took) * 1000:.0f} ms after the signal')
    assert not hung, '\n\n'.join(f'{r["name"]}:\n{r["stacks"]}\n{r["output"]}' for r in hung)


@pytest.mark.slow
def test_sigterm_many_starts_serial(ros, processes, tmp_path, capfd):
    many_sigterms(ros, processes, capfd, 'serial', SERIAL_SIGTERM_STARTS, tmp_path=tmp_path)


@pytest.mark.slow
def test_sigterm_many_starts_mqtt(ros, processes, broker, capfd):
    many_sigterms(ros, processes, capfd, 'mqtt', MQTT_SIGTERM_STARTS, broker=broker)


CRASHING_NODE = """
import sys
from rclpy.node import Node
from imu_bridge.process import run_node


class Crashing(Node):
    def __init__(self):
        super().__init__('crashing')
        self.create_timer(0.05, self.tick)

    def tick(self):
        raise RuntimeError('tick went wrong')

    def destroy_node(self):
        print('destroyed', flush=True)
        super().destroy_node()


sys.exit(run_node(Crashing))
"""


def test_callback_that_raises_ends_the_process_with_a_failure_status():
    """
    A callback that raises ends the executor: the process says so and exits non-zero.

    systemd's ``Restart=on-failure`` restarts only a process that failed: a crashed executor
    that exited 0 would leave a dead bridge or writer down for good.
    """
    proc = subprocess.run([sys.executable, '-c', CRASHING_NODE], capture_output=True, text=True,
                          timeout=EXIT_TIMEOUT_S, env=dict(os.environ, PYTHONUNBUFFERED='1'))
    output = proc.stdout + proc.stderr
    assert proc.returncode == 1, output
    errors = [line for line in output.splitlines() if '[ERROR]' in line]
    assert len(errors) == 1, output
    assert 'RuntimeError: tick went wrong' in errors[0], output
    assert 'exit status 1' in errors[0], output
    assert '[INFO]' not in output, output            # not the normal stopping line
    assert 'destroyed' in proc.stdout, output        # released as after a signal
