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

docs/running.md says "within about 0.1 s of the replug, a restarted broker within about 2 s";
the tests only check that data comes back at all, so the figures are measured here.

serial: the pty under the bridge's link path is closed (unplugged), stays out for a while (a
different time each round, so that the bridge's backoff is at different steps) and a new pty
appears at the same path. The figure runs from the replug to the first message the measuring
subscriber receives; the device writes a line every 2 ms from the replug on, because the bridge
drops what came before it reopened the device (pyserial flushes the input at open).

mqtt: the bridge's mosquitto is killed and started again on the same port: at once (a restart),
or after longer than ``mqtt.reconnect_max_s`` (an outage; the outages differ, so that the broker
returns at different points of the retry cycle). The figure runs from the moment the new broker
listens to the first message received; the device publishes every 2 ms at QoS 0 (a message sent
before the bridge has subscribed again is lost, not queued).
"""

import time
from typing import Callable, Dict, List

from imu_bridge.simulator import PtyDevice
from imu_bridge_testing.mosquitto import Mosquitto
from imu_bridge_testing.processes import wait_until

from . import stats, wire
from .procs import Agent, Bench, BenchError
from .report import row

UNPLUGGED_S = (0.05, 0.3, 1.0, 2.5)         # from before the first backoff step to beyond the cap
RESTART_DOWN_S = 0.2
# Longer than the default reconnect_max_s (2 s) lets the backoff grow, and spread over a whole
# 2 s retry cycle (a fixed outage would always meet the same point of it).
OUTAGE_DOWN_S = (4.0, 6.0, 4.5, 5.5, 5.0, 6.5)
SEND_EVERY_S = 0.002
GIVE_UP_S = 20.0


def _wait_for(predicate: Callable[[], object], timeout: float, what: str,
              interval: float = 0.005) -> None:
    if not wait_until(predicate, timeout, interval):
        raise BenchError(f'{what} within {timeout:g} s')


def _log_count(bridge, text: str) -> int:
    try:
        return bridge.log_path.read_text(errors='replace').count(text)
    except FileNotFoundError:
        return 0


def _first_arrival(observer: Agent, base: int, send: Callable[[int], None]) -> int:
    """Send ``base``, ``base + 1``, ... every 2 ms until one arrives; return its receive time."""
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

    def arrived() -> bool:
        send(wire.PROBE)
        return observer.call('status')['probes'] > seen
    _wait_for(arrived, 30.0, 'no probe reached the subscriber', 0.02)


def _summary(seconds: List[float]) -> Dict:
    return dict(stats.summary([s * 1000.0 for s in seconds]),
                rounds_ms=[round(s * 1000.0, 1) for s in seconds])


def serial_replug(bench: Bench) -> Dict:
    """Unplug and replug the bridge's pty; time the replug -> first message received."""
    link = str(bench.procs.log_dir / 'ttyBENCH-replug')
    current = [PtyDevice(link)]

    def send(seq: int) -> None:
        current[0].try_write(wire.line(seq) + b'\n')

    times: List[float] = []
    try:
        bridge = bench.bridge('bridge-replug', **{'serial.port': link})
        _probe(bench.subscriber, send)
        for round_ in range(bench.plan.recovery_rounds):
            lost = _log_count(bridge, ' lost (')
            current[0].close()                                   # unplug
            _wait_for(lambda: _log_count(bridge, ' lost (') > lost, 10.0,
                      'the bridge did not notice the unplug')
            time.sleep(UNPLUGGED_S[round_ % len(UNPLUGGED_S)])  # the cable stays out
            current[0] = PtyDevice(link)                         # replug
            plugged = time.time_ns()
            arrived = _first_arrival(bench.subscriber, 10 ** 9 + round_ * 10 ** 6, send)
            times.append((arrived - plugged) / 1e9)
    finally:
        current[0].close()
    bench.say(f'serial replug -> data again: p50 {stats.percentile(times, 50) * 1000:.0f} ms, '
              f'max {max(times) * 1000:.0f} ms over {len(times)} replugs')
    return {'replug_to_data_ms': _summary(times), 'unplugged_s': list(UNPLUGGED_S)}


def mqtt_restart(bench: Bench) -> Dict:
    """Kill the bridge's broker and start it again; time the return -> first message received."""
    topic = 'bench/recovery'
    broker = bench.procs.add(Mosquitto(bench.procs.log_dir, log_types=('error', 'warning'),
                                       nodelay=False).start())
    bridge = bench.bridge('bridge-broker-restart', **{
        'transport': 'mqtt', 'mqtt.host': '127.0.0.1', 'mqtt.port': broker.port,
        'mqtt.topic': topic, 'mqtt.qos': 1})
    device: List[wire.MqttWire] = []

    def connect() -> None:
        device.append(wire.MqttWire('127.0.0.1', broker.port, topic, 0, 'bench-recovery-device'))

    def send(seq: int) -> None:
        device[-1].write(device[-1].packet(wire.line(seq)), 2.0)

    half = bench.plan.recovery_rounds // 2
    downs = [('restart', RESTART_DOWN_S)] * half + [('outage', d) for d in OUTAGE_DOWN_S[:half]]
    figures: Dict[str, List[float]] = {'restart': [], 'outage': []}
    try:
        connect()
        _probe(bench.subscriber, send)
        for round_, (kind, down) in enumerate(downs):
            lost = _log_count(bridge, 'lost MQTT broker')
            broker.stop()
            device.pop().close()
            _wait_for(lambda: _log_count(bridge, 'lost MQTT broker') > lost, 10.0,
                      'the bridge did not notice the broker go')
            time.sleep(down)                                    # the broker stays away
            broker.start()
            back = time.time_ns()
            connect()
            arrived = _first_arrival(bench.subscriber, 2 * 10 ** 9 + round_ * 10 ** 6, send)
            figures[kind].append((arrived - back) / 1e9)
    finally:
        for each in device:
            each.close()
    result = {f'{kind}_to_data_ms': _summary(values) for kind, values in figures.items()}
    result['down_s'] = [down for _, down in downs]
    bench.say(f'MQTT broker back -> data again: restart p50 '
              f'{result["restart_to_data_ms"]["p50"]:.0f} ms, after an outage p50 '
              f'{result["outage_to_data_ms"]["p50"]:.0f} ms')
    return result


def section(bench: Bench) -> Dict:
    """Time serial replugs, then MQTT broker restarts and outages, through active bridges."""
    bench.say('recovery: serial replug, then MQTT broker restarts (the bridge, active)')
    out = {'serial': bench.part('recovery: serial', lambda: serial_replug(bench)),
           'mqtt': bench.part('recovery: mqtt', lambda: mqtt_restart(bench))}
    outage = f'broker back after {min(OUTAGE_DOWN_S):g}-{max(OUTAGE_DOWN_S):g} s'
    out['rows'] = [
        row(f'{label} -> data again, {pct}', 'ms', ((out[part] or {}).get(key) or {}).get(pct),
            target=target if pct == 'p50' else '')
        for part, key, label, target in (
            ('serial', 'replug_to_data_ms', 'serial replug', 'docs: about 100 ms'),
            ('mqtt', 'restart_to_data_ms', 'MQTT broker restart', 'docs: about 2 s'),
            ('mqtt', 'outage_to_data_ms', f'MQTT {outage}', 'docs: about 2 s'))
        for pct in ('p50', 'max')]
    return out
