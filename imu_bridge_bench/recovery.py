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
Recovery: how soon data flows again after a serial replug and after a broker restart.

docs/running.md says "within about 0.1 s of the replug, a restarted broker within about 2 s"; the
tests only check that data comes back at all, so the figures are measured here.

serial: the bridge (the real node, in a process of its own, active) reads a pty through a link
path. The pty is closed (unplugged), stays out for a while (a different time each round, so that
the bridge's backoff is at different steps) and a new pty appears at the same path (replugged).
The figure runs from the replug to the first message the measuring subscriber receives; the
device writes a line every 2 ms from the replug on, because the bridge drops what came before
it reopened the device (pyserial flushes the input at open).

mqtt: the bridge's mosquitto is killed and started again on the same port: at once (a restart),
or after longer than ``mqtt.reconnect_max_s`` (an outage: the bridge's backoff is at its
longest; the outages differ, so that the broker returns at different points of the retry
cycle). The figure runs from the moment the new broker listens to the first message the
subscriber receives; the device connects at once and publishes every 2 ms at QoS 0 (a message
sent before the bridge has subscribed again is lost, not queued).
"""

from pathlib import Path
import shutil
import signal
import socket
import subprocess
import time
from typing import Callable, Dict, List

from imu_bridge.simulator import PtyDevice

from . import stats, wire
from .procs import _end_group, Agent, BenchError, free_port, Processes, RosControl
from .sections import _start_bridge
from .streams import Say

ROUNDS = {'quick': 4, 'full': 12}           # serial replugs; MQTT: half restarts, half outages
UNPLUGGED_S = (0.05, 0.3, 1.0, 2.5)         # from before the first backoff step to beyond the cap
RESTART_DOWN_S = 0.2
# Longer than the default reconnect_max_s (2 s) lets the backoff grow, and spread over a whole
# 2 s retry cycle: the broker returns at different points of it (a fixed outage would always
# meet the same point, and give the same figure every round).
OUTAGE_DOWN_S = (4.0, 6.0, 4.5, 5.5, 5.0, 6.5)
SEND_EVERY_S = 0.002
GIVE_UP_S = 20.0


def _wait_for(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise BenchError(f'{what} within {timeout:g} s')
        time.sleep(0.005)


def _log_count(log: Path, text: str) -> int:
    try:
        return log.read_text(errors='replace').count(text)
    except FileNotFoundError:
        return 0


def _first_arrival(observer: Agent, base: int, send: Callable[[int], None]) -> int:
    """
    Send ``base``, ``base + 1``, ... every 2 ms until one arrives; return when it arrived.

    :return: the subscriber's receive time of the first of them, in ``time.time_ns`` terms.
    """
    observer.call('arm', base=base, count=1_000_000)
    deadline = time.monotonic() + GIVE_UP_S
    seq = base
    while time.monotonic() < deadline:
        send(seq)
        seq += 1
        status = observer.call('status')
        if status['count']:
            return status['first_ns']
        time.sleep(SEND_EVERY_S)
    raise BenchError(f'no data reached the subscriber within {GIVE_UP_S:g} s')


def _probe(observer: Agent, send: Callable[[int], None]) -> None:
    """Send probes until one arrives: data flows (and DDS has matched the subscriber)."""
    seen = observer.call('status')['probes']
    deadline = time.monotonic() + 30.0
    while observer.call('status')['probes'] == seen:
        if time.monotonic() > deadline:
            raise BenchError('no probe reached the subscriber')
        send(wire.PROBE)
        time.sleep(0.02)


def _summary(seconds: List[float]) -> Dict:
    out = stats.summary([s * 1000.0 for s in seconds])
    out['rounds_ms'] = [round(s * 1000.0, 1) for s in seconds]
    return out


def serial_replug(plan, procs: Processes, ros: RosControl, subscriber: Agent, say: Say) -> Dict:
    """Unplug and replug the bridge's pty; time the replug -> first message received."""
    link = str(procs.log_dir / 'ttyBENCH-replug')
    device = PtyDevice(link)
    current = [device]

    def send(seq: int) -> None:
        current[0].try_write(wire.line(seq) + b'\n')

    name = 'bridge-replug'
    log = procs.log_dir / f'{name}.log'
    times: List[float] = []
    bridge = None
    try:
        bridge = _start_bridge(procs, ros, plan, name, **{'serial.port': link})
        _probe(subscriber, send)
        for round_ in range(ROUNDS[plan.name]):
            lost = _log_count(log, ' lost (')
            current[0].close()                                   # unplug
            _wait_for(lambda: _log_count(log, ' lost (') > lost, 10.0,
                      'the bridge did not notice the unplug')
            time.sleep(UNPLUGGED_S[round_ % len(UNPLUGGED_S)])  # the cable stays out
            current[0] = PtyDevice(link)                         # replug
            plugged = time.time_ns()
            arrived = _first_arrival(subscriber, 10 ** 9 + round_ * 10 ** 6, send)
            times.append((arrived - plugged) / 1e9)
    finally:
        if bridge is not None:
            bridge.close()
        current[0].close()
    result = {'replug_to_data_ms': _summary(times), 'unplugged_s': list(UNPLUGGED_S)}
    say(f'serial replug -> data again: p50 {result["replug_to_data_ms"]["p50"]:.0f} ms, max '
        f'{max(times) * 1000:.0f} ms over {len(times)} replugs')
    return result


class _RestartableBroker:
    """A mosquitto of the run's own that can be killed and started again on the same port."""

    def __init__(self, procs: Processes) -> None:
        self.port = free_port()
        self._procs = procs
        self._conf = procs.log_dir / 'mosquitto-recovery.conf'
        self._conf.write_text(f'listener {self.port} 127.0.0.1\nallow_anonymous true\n'
                              'persistence false\nlog_dest stderr\nlog_type error\n'
                              'log_type warning\n')
        self.proc = None
        procs.add(self)

    def start(self) -> None:
        binary = shutil.which('mosquitto') or '/usr/sbin/mosquitto'
        with self._procs.log('mosquitto-recovery') as log:
            self.proc = subprocess.Popen([binary, '-c', str(self._conf)],
                                         stdout=subprocess.DEVNULL, stderr=log,
                                         start_new_session=True)
        _wait_for(self._listening, 10.0, 'mosquitto did not listen (see mosquitto-recovery.log)')

    def _listening(self) -> bool:
        if self.proc.poll() is not None:
            raise BenchError('mosquitto exited (see mosquitto-recovery.log)')
        with socket.socket() as sock:
            return sock.connect_ex(('127.0.0.1', self.port)) == 0

    def kill(self) -> None:
        if self.proc is not None:
            _end_group(self.proc, signal.SIGKILL, 5.0)
            self.proc = None

    def close(self) -> None:
        self.kill()

    def __repr__(self) -> str:
        return f'<mosquitto (recovery) :{self.port}>'


def mqtt_restart(plan, procs: Processes, ros: RosControl, subscriber: Agent, say: Say) -> Dict:
    """Kill the bridge's broker and start it again; time the return -> first message received."""
    topic = 'bench/recovery'
    broker = _RestartableBroker(procs)
    broker.start()
    name = 'bridge-broker-restart'
    bridge = _start_bridge(procs, ros, plan, name, **{
        'transport': 'mqtt', 'mqtt.host': '127.0.0.1', 'mqtt.port': broker.port,
        'mqtt.topic': topic, 'mqtt.qos': 1})
    log = procs.log_dir / f'{name}.log'
    device: List[wire.MqttWire] = []

    def connect() -> None:
        device.append(wire.MqttWire('127.0.0.1', broker.port, topic, 0, 'bench-recovery-device'))

    def send(seq: int) -> None:
        device[-1].write(device[-1].packet(wire.line(seq)), 2.0)

    half = ROUNDS[plan.name] // 2
    downs = [('restart', RESTART_DOWN_S)] * half + [('outage', d) for d in OUTAGE_DOWN_S[:half]]
    figures: Dict[str, List[float]] = {'restart': [], 'outage': []}
    try:
        connect()
        _probe(subscriber, send)
        for round_, (kind, down) in enumerate(downs):
            lost = _log_count(log, 'lost MQTT broker')
            broker.kill()
            device.pop().close()
            _wait_for(lambda: _log_count(log, 'lost MQTT broker') > lost, 10.0,
                      'the bridge did not notice the broker go')
            time.sleep(down)                                    # the broker stays away
            broker.start()
            back = time.time_ns()
            connect()
            arrived = _first_arrival(subscriber, 2 * 10 ** 9 + round_ * 10 ** 6, send)
            figures[kind].append((arrived - back) / 1e9)
    finally:
        for wire_ in device:
            wire_.close()
        bridge.close()
        broker.close()
        procs.discard(broker)
    result = {f'{kind}_to_data_ms': _summary(values) for kind, values in figures.items()}
    result['down_s'] = [down for _, down in downs]
    say(f'MQTT broker back -> data again: restart p50 '
        f'{result["restart_to_data_ms"]["p50"]:.0f} ms, after an outage p50 '
        f'{result["outage_to_data_ms"]["p50"]:.0f} ms (max '
        f'{max(figures["outage"]) * 1000:.0f} ms)')
    return result


def measure(plan, procs: Processes, ros: RosControl, subscriber: Agent, say: Say) -> Dict:
    """Run both halves of the section: ``{'serial': ..., 'mqtt': ...}``."""
    say('recovery: serial replug, then MQTT broker restarts (the bridge, active)')
    return {'serial': serial_replug(plan, procs, ros, subscriber, say),
            'mqtt': mqtt_restart(plan, procs, ros, subscriber, say)}


def rows(row, get) -> list:
    """Return the section's table rows, made with ``report.Row`` and ``report._get``."""
    out = []
    for key, label in (('serial', 'serial replug -> data again'),):
        for pct in ('p50', 'max'):
            out.append(row('recovery', f'{label}, {pct}', 'ms',
                           get('recovery', key, 'replug_to_data_ms', pct), None, '-',
                           'docs: about 100 ms' if pct == 'p50' else '-'))
    for kind, label in (('restart', 'MQTT broker restart -> data again'),
                        ('outage', f'MQTT broker back after {min(OUTAGE_DOWN_S):g}-'
                                   f'{max(OUTAGE_DOWN_S):g} s -> data again')):
        for pct in ('p50', 'max'):
            out.append(row('recovery', f'{label}, {pct}', 'ms',
                           get('recovery', 'mqtt', f'{kind}_to_data_ms', pct), None, '-',
                           'docs: about 2 s' if pct == 'p50' else '-'))
    return out
