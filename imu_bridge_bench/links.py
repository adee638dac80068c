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
The sections of one link each (serial, MQTT) and the bare rclpy floor, out of process.

Every path ends at a process of its own: the measuring subscriber for everything that publishes
on ``imu_data``, or the bare reader itself for the transport floors. Each link is measured
three ways, in the same run: the bare transport, a minimal relay (read, ``json.loads``, fill,
publish) and the real node (``python -m imu_bridge.lifecycle_node``, made active through its
lifecycle services).
"""

import time
from typing import Dict, List, Optional

from . import stats
from .procs import Agent, Bench, BenchError
from .report import row
from .streams import burst, ladder, latency_window, Rig

RATES = {'100': '100 Hz', '1000': '1 kHz'}


def _latencies(rig: Rig, seconds: float, cpu: bool) -> Dict:
    return {rate: latency_window(rig, float(rate), seconds, cpu) for rate in RATES}


def _ladder(bench: Bench, rig: Rig) -> Dict:
    plan = bench.plan
    return ladder(rig, plan.ladder_seconds, cap=plan.ladder_cap, refine=plan.refine,
                  retry=plan.retry)


def _get(value, *keys):
    for key in keys:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def _relay_floor(bench: Bench, writer: Agent, relay: Agent) -> Dict:
    """Measure a minimal relay as the bridge is measured (lossless rate only with context)."""
    rig = Rig(writer, bench.subscriber, bench.say, cpu_pid=relay.pid, relay=relay)
    out = {'latency': _latencies(rig, bench.plan.window_seconds, cpu=True)}
    if bench.plan.context:
        out['ladder'] = _ladder(bench, rig)
    relay.close()
    writer.close()
    return out


def cycles(bench: Bench, bridge, rig: Rig) -> Dict:
    """Deactivate and activate over the services while the device writes 1,000 lines/s."""
    times: Dict[str, List[float]] = {'deactivate': [], 'get_state': [], 'activate': []}
    base = rig.next_base(10 ** 12)
    rig.observer.call('arm', base=base, count=10 ** 12)
    rig.writer.call('stream', base=base, count=10 ** 12, rate=1000.0, drop=True)
    try:
        for _ in range(bench.plan.cycles):
            before = rig.observer.call('status')['count']
            deadline = time.monotonic() + 10.0
            while rig.observer.call('status')['count'] < before + 3:     # data flows
                if time.monotonic() > deadline:
                    raise BenchError('no data flowed after activate')
                time.sleep(0.005)
            times['deactivate'].append(bench.transition(bridge, 'deactivate') * 1000.0)
            bench.ros.get_state(bridge.node)
            times['get_state'].append(bench.ros.last_call_s * 1000.0)
            times['activate'].append(bench.transition(bridge, 'activate') * 1000.0)
    finally:
        rig.writer.call('halt')
    result = {f'{k}_ms': stats.summary(v) for k, v in times.items()}
    bench.say(f'deactivate over the service: p50 {result["deactivate_ms"]["p50"]:.2f} ms, p99 '
              f'{result["deactivate_ms"]["p99"]:.2f} ms (get_state p50 '
              f'{result["get_state_ms"]["p50"]:.2f} ms)')
    return result


def memory(bench: Bench, bridge, rig: Rig) -> Dict:
    """Send ``memory_messages`` as fast as the bridge reads them; follow its RSS."""
    messages = bench.plan.memory_messages
    warm = max(20_000, messages // 20)
    base = rig.next_base(messages)
    rig.observer.call('arm', base=base, count=messages)
    start_rss = stats.rss_bytes(bridge.pid)
    baseline = None
    rig.writer.call('stream', base=base, count=messages, rate=0)
    while True:
        progress = rig.writer.call('progress')
        rss = stats.rss_bytes(bridge.pid)
        if baseline is None and progress['sent'] >= warm:
            baseline = rss
        if not progress['running']:
            break
        time.sleep(0.25)
    sent = rig.writer.call('wait')
    status = rig.drain(messages, 1.0)
    end_rss = stats.rss_bytes(bridge.pid)
    baseline = start_rss if baseline is None else baseline
    bench.say(f'memory: {sent["sent"]:,} messages at {sent["achieved"]:,.0f}/s, RSS '
              f'{baseline / 2**20:.1f} -> {end_rss / 2**20:.1f} MiB')
    return {'messages': sent['sent'], 'warm_up': warm, 'rss_start': start_rss,
            'rss_after_warm_up': baseline, 'rss_end': end_rss,
            'growth_bytes': end_rss - baseline, 'rate': sent['achieved'],
            'received': status['count'], 'error': sent['fault']}


def _floor_sum(bench: Bench, wire: Dict, rate: str) -> Dict[str, Optional[float]]:
    """Return p50 and p99 of "bare wire + bare rclpy" (a sampled sum of two floors)."""
    both = stats.sum_of(_get(wire, 'latency', rate, 'samples_ms') or [],
                        _get(bench.results, 'rclpy', 'latency', rate, 'samples_ms') or [])
    return {pct: stats.percentile(both, float(pct[1:])) for pct in ('p50', 'p99')}


def _link_rows(bench: Bench, bridge: Dict, relay: Dict, bare: Dict, wire: str) -> List[Dict]:
    """Return the latency, CPU and deactivate rows that serial and MQTT share."""
    out = []
    for rate, hz in RATES.items():
        sums = _floor_sum(bench, bare, rate)
        for pct in ('p50', 'p99'):
            figure = _get(bridge, 'latency', rate, 'latency_ms', pct)
            limit = ({'delta_most': 0.2} if pct == 'p50' else {'most': 2.0}) \
                if rate == '1000' else {}
            out += [row(f'latency {hz} {pct}', 'ms', figure,
                        _get(relay, 'latency', rate, 'latency_ms', pct), 'minimal relay',
                        **limit),
                    row(f'latency {hz} {pct}, vs the bare floors', 'ms', figure, sums[pct],
                        f'{wire} (+) bare rclpy, 2 processes', **limit)]
    for key, label in (('to_read_ms', 'device -> read stamp'),
                       ('read_to_subscriber_ms', 'read stamp -> subscriber')):
        out.append(row(f'latency 1 kHz p50: {label}', 'ms',
                       _get(bridge, 'latency', '1000', key, 'p50'),
                       _get(relay, 'latency', '1000', key, 'p50'), 'minimal relay'))
    for rate, hz in RATES.items():
        out.append(row(f'CPU at {hz}', '% core', _get(bridge, 'latency', rate, 'cpu_share'),
                       _get(relay, 'latency', rate, 'cpu_share'), 'minimal relay, same rate',
                       scale=100.0, ratio_most=1.2))
    for pct in ('p50', 'p99'):
        out.append(row(f'deactivate service call, {pct}', 'ms',
                       _get(bridge, 'cycles', 'deactivate_ms', pct),
                       _get(bridge, 'cycles', 'get_state_ms', pct),
                       'get_state call, same bridge', **({'most': 50.0} if pct == 'p99' else {})))
    return out


def rclpy(bench: Bench) -> Dict:
    """Bare rclpy publish -> subscribe between two processes (depth 10, reliable)."""
    bench.say('floor: bare rclpy publish -> subscribe between two processes')
    talker = Agent(bench.procs, 'ros-talker')
    rig = Rig(talker, bench.subscriber, bench.say)
    out = {'latency': _latencies(rig, bench.plan.floor_seconds, cpu=False)}
    if bench.plan.context:
        out['ladder'] = _ladder(bench, rig)
    out['rows'] = [row('context: bare rclpy talker -> subscriber, lossless', 'msg/s',
                       _get(out, 'ladder', 'lossless_rate'),
                       floor_used='(Python publish() of an Imu object, same search)')]
    talker.close()
    return out


def serial(bench: Bench) -> Dict:
    """Bare pty reading, the minimal relay, then the bridge, over a pty with no baud limit."""
    plan, procs, say = bench.plan, bench.procs, bench.say
    say('serial floor: bare pty reading (pyserial read + split, in its own process)')
    writer = Agent(procs, 'pty-writer', name='pty-writer-floor')
    reader = Agent(procs, 'pty-reader', '--path', writer.hello['path'])
    rig = Rig(writer, reader, say, probe=False)
    bare = {'latency': _latencies(rig, plan.floor_seconds, cpu=False),
            'burst': burst(rig, plan.burst_count * 2)}
    reader.close()
    writer.close()

    say('serial floor: minimal relay (pyserial, split, json.loads, fill, publish)')
    writer = Agent(procs, 'pty-writer', name='pty-writer-relay')
    relay = _relay_floor(bench, writer,
                         Agent(procs, 'serial-relay', '--path', writer.hello['path']))

    say('serial: the bridge (python -m imu_bridge.lifecycle_node)')
    writer = Agent(procs, 'pty-writer', name='pty-writer-bridge')
    bridge = bench.bridge('bridge-serial', **{'serial.port': writer.hello['path']})
    rig = Rig(writer, bench.subscriber, say, cpu_pid=bridge.pid)
    out: Dict = {'latency': _latencies(rig, plan.window_seconds, cpu=True)}
    say('serial: lossless throughput of the bridge')
    out['ladder'] = _ladder(bench, rig)
    out['burst'] = burst(rig, plan.burst_count)
    out['cycles'] = cycles(bench, bridge, rig)
    rig.probe()
    out['memory'] = memory(bench, bridge, rig)
    bridge.close()
    writer.close()
    lossless = _get(out, 'ladder', 'lossless_rate')
    rows = [row('lossless throughput', 'msg/s', lossless, _get(bare, 'burst', 'delivered_rate'),
                'bare pty reading (pyserial + split), burst', least=20000, ratio_least=0.5),
            row('lossless throughput, vs the minimal relay', 'msg/s', lossless,
                _get(relay, 'ladder', 'lossless_rate'), 'minimal relay, same search'),
            row('unpaced burst, delivered', 'msg/s', _get(out, 'burst', 'delivered_rate'),
                _get(bare, 'burst', 'delivered_rate'), 'bare pty reading, burst'),
            row('unpaced burst, lost', 'msg', _get(out, 'burst', 'lost'))]
    rows += _link_rows(bench, out, relay, bare, 'bare pty')
    rows += [row('RSS growth of the bridge', 'MB', _get(out, 'memory', 'growth_bytes'),
                 scale=1e-6, target='<= 5 MB over 1 M messages', most=5.0),
             row('messages sent in that run', 'msg', _get(out, 'memory', 'messages'))]
    notes = [] if plan.memory_messages >= 1_000_000 else [
        f'note: --quick measures memory over {plan.memory_messages:,} messages, not the '
        '1,000,000 of the target.']
    return {'bare': bare, 'relay': relay, 'bridge': out, 'rows': rows, 'notes': notes}


def mqtt(bench: Bench) -> Dict:
    """Bare paho receiving, the minimal paho relay, then the bridge, through mosquitto."""
    plan, procs, say = bench.plan, bench.procs, bench.say
    broker = procs.broker()
    out: Dict = {'broker': {'config': broker.config}}

    def writer(topic: str, qos: int, name: str) -> Agent:
        return Agent(procs, 'mqtt-writer', '--port', str(broker.port), '--topic', topic,
                     '--qos', str(qos), name=name)

    for qos in (1, 0):
        say(f'MQTT floor: bare paho receiving, QoS {qos}')
        device = writer(f'bench/bare{qos}', qos, f'mqtt-writer-bare{qos}')
        reader = Agent(procs, 'paho-reader', '--port', str(broker.port), '--topic',
                       f'bench/bare{qos}', '--qos', str(qos), name=f'paho-reader{qos}')
        rig = Rig(device, reader, say, probe=False)
        bare: Dict = {}
        if qos == 1:
            bare['latency'] = _latencies(rig, plan.floor_seconds, cpu=False)
        bare['ladder'] = _ladder(bench, rig)
        out[f'bare_qos{qos}'] = bare
        reader.close()
        device.close()

    say('MQTT floor: minimal relay (paho on_message, json.loads, fill, publish), QoS 1')
    out['relay'] = _relay_floor(bench, writer('bench/relay', 1, 'mqtt-writer-relay'),
                                Agent(procs, 'mqtt-relay', '--port', str(broker.port),
                                      '--topic', 'bench/relay', '--qos', '1'))
    for qos in (1, 0):
        topic = f'bench/bridge{qos}'
        say(f'MQTT: the bridge, QoS {qos}')
        device = writer(topic, qos, f'mqtt-writer-bridge{qos}')
        bridge = bench.bridge(f'bridge-mqtt{qos}', **{
            'transport': 'mqtt', 'mqtt.host': '127.0.0.1', 'mqtt.port': broker.port,
            'mqtt.topic': topic, 'mqtt.qos': qos})
        rig = Rig(device, bench.subscriber, say, cpu_pid=bridge.pid)
        result: Dict = {}
        if qos == 1:
            result['latency'] = _latencies(rig, plan.window_seconds, cpu=True)
        result['ladder'] = _ladder(bench, rig)
        if qos == 1:
            result['cycles'] = cycles(bench, bridge, rig)
        out[f'bridge_qos{qos}'] = result
        bridge.close()
        device.close()
    broker.close()
    lossless = _get(out, 'bridge_qos1', 'ladder', 'lossless_rate')
    out['rows'] = [
        row('QoS 1 lossless throughput', 'msg/s', lossless,
            _get(out, 'bare_qos1', 'ladder', 'lossless_rate'),
            'bare paho receiving, QoS 1, same search', least=10000, ratio_least=0.5),
        row('QoS 1 lossless throughput, vs the minimal relay', 'msg/s', lossless,
            _get(out, 'relay', 'ladder', 'lossless_rate'), 'minimal paho relay, same search'),
        row('QoS 0 lossless throughput', 'msg/s',
            _get(out, 'bridge_qos0', 'ladder', 'lossless_rate'),
            _get(out, 'bare_qos0', 'ladder', 'lossless_rate'),
            'bare paho receiving, QoS 0, same search'),
    ] + _link_rows(bench, out['bridge_qos1'], out['relay'], out['bare_qos1'], 'bare paho')
    return out
