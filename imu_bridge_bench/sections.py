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
The out-of-process figures, one transport at a time: floors first, then the bridge.

Every path ends at a process of its own: the measuring subscriber for everything that publishes
on ``imu_data``, or the bare reader itself for the transport floors. The bridge is the real node
(``python -m imu_bridge.lifecycle_node``) brought to active through ``/hardware_interface/
change_state``.
"""

from dataclasses import dataclass, field
import time
from typing import Dict, List

from . import stats
from .procs import Agent, BenchError, Bridge, Broker, Processes, RosControl
from .streams import burst, ladder, latency_window, Rig, Say

RATES = (100.0, 1000.0)


@dataclass
class Plan:
    """How long and how many: full (the default) or ``--quick``."""

    name: str
    cost_rounds: int
    cost_batch: int
    stops: int
    floor_seconds: float       # latency window of a bare floor, per rate
    window_seconds: float      # latency + CPU window of the bridge and the relays, per rate
    ladder_seconds: float      # one step of the lossless-throughput search
    refine: int
    retry: int
    burst_count: int
    cycles: int                # deactivate/activate cycles over the services
    memory_messages: int
    ladder_cap: float          # highest rate a search tries
    context: bool              # also the searches that only give context (relays, bare rclpy)
    bridge_params: Dict[str, str] = field(default_factory=dict)     # --bridge-param


FULL = Plan('full', cost_rounds=81, cost_batch=250, stops=200, floor_seconds=3.0,
            window_seconds=5.0, ladder_seconds=0.6, refine=2, retry=1, burst_count=100_000,
            cycles=40, memory_messages=1_000_000, ladder_cap=256_000,
            context=True)
QUICK = Plan('quick', cost_rounds=31, cost_batch=250, stops=40, floor_seconds=1.0,
             window_seconds=1.5, ladder_seconds=0.4, refine=1, retry=1, burst_count=20_000,
             cycles=10, memory_messages=100_000, ladder_cap=128_000, context=False)


def _latencies(rig: Rig, plan: Plan, seconds: float, cpu: bool) -> Dict:
    return {f'{rate:g}': latency_window(rig, rate, seconds, cpu) for rate in RATES}


def _ladder(rig: Rig, plan: Plan) -> Dict:
    return ladder(rig, plan.ladder_seconds, cap=plan.ladder_cap, refine=plan.refine,
                  retry=plan.retry)


def _relay_floor(plan: Plan, writer: Agent, relay: Agent, subscriber: Agent, say: Say) -> Dict:
    """Measure a minimal relay as the bridge is measured (lossless rate only with context)."""
    rig = Rig(writer, subscriber, say, cpu_pid=relay.pid, relay=relay)
    out = {'latency': _latencies(rig, plan, plan.window_seconds, cpu=True)}
    if plan.context:
        out['ladder'] = _ladder(rig, plan)
    relay.close()
    writer.close()
    return out


def _start_bridge(procs: Processes, ros: RosControl, plan: Plan, name: str, **params) -> Bridge:
    bridge = Bridge(procs, ros, name, **dict(params, **plan.bridge_params))
    deadline = time.monotonic() + 30.0
    state = ''
    while state != 'unconfigured':
        if time.monotonic() > deadline:
            raise BenchError(f'{name} did not come up ({state or "no answer"})')
        try:
            state = bridge.state()[0]
        except BenchError:
            time.sleep(0.1)
    bridge.transition('configure')
    bridge.transition('activate')
    return bridge


def cycles(bridge: Bridge, rig: Rig, count: int, say: Say) -> Dict:
    """Deactivate and activate ``count`` times while the device writes 1,000 lines/s."""
    deactivate: List[float] = []
    get_state: List[float] = []
    activate: List[float] = []
    base = rig.next_base(10 ** 12)
    rig.observer.call('arm', base=base, count=10 ** 12)
    rig.writer.call('stream', base=base, count=10 ** 12, rate=1000.0, drop=True)
    try:
        for _ in range(count):
            before = rig.observer.call('status')['count']
            deadline = time.monotonic() + 10.0
            while rig.observer.call('status')['count'] < before + 3:     # data flows
                if time.monotonic() > deadline:
                    raise BenchError('no data flowed after activate')
                time.sleep(0.005)
            deactivate.append(bridge.transition('deactivate') * 1000.0)
            get_state.append(bridge.state()[1] * 1000.0)
            activate.append(bridge.transition('activate') * 1000.0)
    finally:
        rig.writer.call('halt')
    result = {'deactivate_ms': stats.summary(deactivate), 'get_state_ms': stats.summary(get_state),
              'activate_ms': stats.summary(activate)}
    say(f'deactivate over the service: p50 {result["deactivate_ms"]["p50"]:.2f} ms, p99 '
        f'{result["deactivate_ms"]["p99"]:.2f} ms (get_state p50 '
        f'{result["get_state_ms"]["p50"]:.2f} ms)')
    return result


def memory(bridge: Bridge, rig: Rig, messages: int, say: Say) -> Dict:
    """Send ``messages`` as fast as the bridge reads them; follow its RSS."""
    warm = max(20_000, messages // 20)
    base = rig.next_base(messages)
    rig.observer.call('arm', base=base, count=messages)
    start_rss = stats.rss_bytes(bridge.pid)
    rig.writer.call('stream', base=base, count=messages, rate=0)
    samples = []
    baseline = None
    started = time.monotonic()
    while True:
        progress = rig.writer.call('progress')
        rss = stats.rss_bytes(bridge.pid)
        samples.append((round(time.monotonic() - started, 2), progress['sent'], rss))
        if baseline is None and progress['sent'] >= warm:
            baseline = rss
        if not progress['running']:
            break
        time.sleep(0.25)
    sent = rig.writer.call('wait')
    status = rig.drain(messages, 1.0)
    end_rss = stats.rss_bytes(bridge.pid)
    if baseline is None:
        baseline = start_rss
    result = {'messages': sent['sent'], 'warm_up': warm, 'rss_start': start_rss,
              'rss_after_warm_up': baseline, 'rss_end': end_rss,
              'growth_bytes': end_rss - baseline, 'growth_from_start_bytes': end_rss - start_rss,
              'rate': sent['achieved'], 'received': status['count'],
              'error': sent['fault'], 'samples': samples}
    say(f'memory: {sent["sent"]:,} messages at {sent["achieved"]:,.0f}/s, RSS '
        f'{baseline / 2**20:.1f} -> {end_rss / 2**20:.1f} MiB')
    return result


def serial(plan: Plan, procs: Processes, ros: RosControl, subscriber: Agent, say: Say) -> Dict:
    """Bare pty reading, the minimal relay, then the bridge, over a pty with no baud limit."""
    out: Dict = {}
    say('serial floor: bare pty reading (pyserial read + split, in its own process)')
    writer = Agent(procs, 'pty-writer', name='pty-writer-floor')
    reader = Agent(procs, 'pty-reader', '--path', writer.hello['path'])
    rig = Rig(writer, reader, say, probe=False)
    out['bare'] = {'latency': _latencies(rig, plan, plan.floor_seconds, cpu=False),
                   'burst': burst(rig, plan.burst_count * 2)}
    reader.close()
    writer.close()

    say('serial floor: minimal relay (pyserial, split, json.loads, fill, publish)')
    writer = Agent(procs, 'pty-writer', name='pty-writer-relay')
    relay = Agent(procs, 'serial-relay', '--path', writer.hello['path'])
    out['relay'] = _relay_floor(plan, writer, relay, subscriber, say)

    say('serial: the bridge (python -m imu_bridge.lifecycle_node)')
    writer = Agent(procs, 'pty-writer', name='pty-writer-bridge')
    bridge = _start_bridge(procs, ros, plan, 'bridge-serial',
                           **{'serial.port': writer.hello['path']})
    rig = Rig(writer, subscriber, say, cpu_pid=bridge.pid)
    out['bridge'] = {'latency': _latencies(rig, plan, plan.window_seconds, cpu=True)}
    say('serial: lossless throughput of the bridge')
    out['bridge']['ladder'] = _ladder(rig, plan)
    out['bridge']['burst'] = burst(rig, plan.burst_count)
    out['bridge']['cycles'] = cycles(bridge, rig, plan.cycles, say)
    rig.probe()
    out['bridge']['memory'] = memory(bridge, rig, plan.memory_messages, say)
    bridge.close()
    writer.close()
    return out


def rclpy_floor(plan: Plan, procs: Processes, subscriber: Agent, say: Say) -> Dict:
    """Bare rclpy publish -> subscribe between two processes (depth 10, reliable)."""
    say('floor: bare rclpy publish -> subscribe between two processes')
    talker = Agent(procs, 'ros-talker')
    rig = Rig(talker, subscriber, say)
    out = {'latency': _latencies(rig, plan, plan.floor_seconds, cpu=False)}
    if plan.context:
        out['ladder'] = _ladder(rig, plan)
    talker.close()
    return out


def mqtt(plan: Plan, procs: Processes, ros: RosControl, subscriber: Agent, say: Say) -> Dict:
    """Bare paho receiving, the minimal paho relay, then the bridge, through mosquitto."""
    out: Dict = {}
    broker = Broker(procs)
    out['broker'] = {'config': broker.config}
    for qos in (1, 0):
        topic = f'bench/bare{qos}'
        say(f'MQTT floor: bare paho receiving, QoS {qos}')
        writer = Agent(procs, 'mqtt-writer', '--port', str(broker.port), '--topic', topic,
                       '--qos', str(qos), name=f'mqtt-writer-bare{qos}')
        reader = Agent(procs, 'paho-reader', '--port', str(broker.port), '--topic', topic,
                       '--qos', str(qos), name=f'paho-reader{qos}')
        rig = Rig(writer, reader, say, probe=False)
        bare: Dict = {}
        if qos == 1:
            bare['latency'] = _latencies(rig, plan, plan.floor_seconds, cpu=False)
        bare['ladder'] = _ladder(rig, plan)
        out[f'bare_qos{qos}'] = bare
        reader.close()
        writer.close()

    say('MQTT floor: minimal relay (paho on_message, json.loads, fill, publish), QoS 1')
    topic = 'bench/relay'
    writer = Agent(procs, 'mqtt-writer', '--port', str(broker.port), '--topic', topic,
                   '--qos', '1', name='mqtt-writer-relay')
    relay = Agent(procs, 'mqtt-relay', '--port', str(broker.port), '--topic', topic,
                  '--qos', '1')
    out['relay'] = _relay_floor(plan, writer, relay, subscriber, say)

    for qos in (1, 0):
        topic = f'bench/bridge{qos}'
        say(f'MQTT: the bridge, QoS {qos}')
        writer = Agent(procs, 'mqtt-writer', '--port', str(broker.port), '--topic', topic,
                       '--qos', str(qos), name=f'mqtt-writer-bridge{qos}')
        bridge = _start_bridge(procs, ros, plan, f'bridge-mqtt{qos}', **{
            'transport': 'mqtt', 'mqtt.host': '127.0.0.1', 'mqtt.port': broker.port,
            'mqtt.topic': topic, 'mqtt.qos': qos})
        rig = Rig(writer, subscriber, say, cpu_pid=bridge.pid)
        result: Dict = {}
        if qos == 1:
            result['latency'] = _latencies(rig, plan, plan.window_seconds, cpu=True)
        result['ladder'] = _ladder(rig, plan)
        if qos == 1:
            result['cycles'] = cycles(bridge, rig, plan.cycles, say)
        out[f'bridge_qos{qos}'] = result
        bridge.close()
        writer.close()
    broker.close()
    return out
