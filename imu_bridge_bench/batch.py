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
Batches (issue 9): what many samples per message buy, in process and over MQTT QoS 1.

In process (:func:`imu_bridge_bench.inproc.batch_cost`): the cost of one sample inside a batch
of 10 and of 50, beside the single-message cost floor. Over MQTT QoS 1, through one real bridge:
the lossless rate in samples/s of batches, beside single-sample messages measured with the same
device (``mqtt-batch-writer``: every sample carries its device time ``t``) and the same search.
"""

import time
from typing import Dict, Optional

from .diagnostics import DiagnosticsWatch
from .inproc import batch_cost, SIZES
from .procs import Agent, Bench
from .report import row
from .streams import ladder, Rig

COUNTERS = ('messages received', 'messages published', 'messages dropped')


def _counters(diag: DiagnosticsWatch, after_ns: int, timeout: float = 3.0) -> Dict[str, int]:
    """Return the bridge's counters from the first status heard at or after ``after_ns``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for at, values in diag.heard():
            if at >= after_ns:
                try:
                    return {k: int(values[k]) for k in COUNTERS}
                except (KeyError, ValueError):
                    return {}
        time.sleep(0.05)
    return {}


def _where_lost(before: Dict[str, int], after: Dict[str, int], sent: int, received: int,
                late: int) -> Dict[str, Optional[int]]:
    """
    Split the samples a search counted as lost by where they went.

    ``late`` arrived after their trial had ended: a backlog, not a loss. ``published`` minus
    what arrived was lost in DDS; ``sent`` minus ``published``, before or inside the bridge.
    """
    def delta(key: str) -> Optional[int]:
        return after[key] - before[key] if key in after and key in before else None
    published = delta('messages published')
    return {'sent': sent, 'payloads_received': delta('messages received'),
            'published': published, 'received': received, 'late': late,
            'dropped': delta('messages dropped'),
            'lost_in_dds': None if published is None else published - received - late,
            'lost_before_publish': None if published is None else sent - published}


def mqtt_throughput(bench: Bench) -> Dict:
    """Search the lossless rate of single samples, then of each batch size, on one bridge."""
    out: Dict = {}
    diag = bench.procs.add(DiagnosticsWatch(bench.ros))
    broker = bench.procs.broker()
    writer = Agent(bench.procs, 'mqtt-batch-writer', '--port', str(broker.port), '--topic',
                   'bench/batch', '--qos', '1')
    bridge = bench.bridge('bridge-batch', **{
        'transport': 'mqtt', 'mqtt.host': '127.0.0.1', 'mqtt.port': broker.port,
        'mqtt.topic': 'bench/batch', 'mqtt.qos': 1})
    rig = Rig(writer, bench.subscriber, bench.say, cpu_pid=bridge.pid)
    plan = bench.plan
    for size in (1,) + SIZES:
        key = 'single' if size == 1 else f'batch{size}'
        writer.call('set_batch', batch=size)
        bench.say(f'batches over MQTT QoS 1: {size} sample(s) per payload, lossless search '
                  '(rates in samples/s)')
        before = _counters(diag, time.time_ns())
        others = bench.subscriber.call('status')['others']
        found = bench.part(f'batch: mqtt {key}', lambda: ladder(
            rig, plan.ladder_seconds, cap=plan.ladder_cap, refine=plan.refine, retry=plan.retry))
        if found is None:
            continue
        trials = found['trials']
        out[key] = {'ladder': found, 'losses': _where_lost(
            before, _counters(diag, time.time_ns()), sum(t['sent'] for t in trials),
            sum(t['received'] for t in trials),
            bench.subscriber.call('status')['others'] - others)}
        bench.say(f'batches over MQTT, {key}: lossless {found["lossless_rate"] or 0:,.0f} '
                  f'samples/s; where the search lost samples: {out[key]["losses"]}')
    return out


def section(bench: Bench) -> Dict:
    """Measure both parts; a part that fails is listed in the errors and the other still runs."""
    bench.say('batches in process: per-sample cost inside a batch vs the single-message floor')
    cost = bench.part('batch: cost', lambda: batch_cost(bench)) or {}
    mqtt = bench.part('batch: mqtt', lambda: mqtt_throughput(bench)) or {}

    def get(part: Dict, key: str, *keys):
        value = part.get(key) or {}
        for inner in keys:
            value = (value or {}).get(inner)
        return value
    single = get(mqtt, 'single', 'ladder', 'lossless_rate')
    floor = get(cost, 'floor', 'us')
    rows = [row(f'MQTT QoS 1 lossless throughput, batches of {size}', 'sample/s',
                get(mqtt, f'batch{size}', 'ladder', 'lossless_rate'), single,
                'single-sample messages, same bridge and search',
                **({'least': 30000, 'ratio_least': 3.0} if size == 10 else {}))
            for size in SIZES]
    rows += [row(f'per-sample cost inside a batch of {size} (in process)', 'us',
                 get(cost, f'batch{size}', 'us'), floor,
                 'json.loads + publish(prebuilt), same turns',
                 **({'ratio_most': 1.2} if size == 10 else {}))
             for size in SIZES]
    rows.append(row('one sample per message, with t (context)', 'us', get(cost, 'single', 'us'),
                    floor, 'json.loads + publish(prebuilt), same turns'))
    return {'cost': cost, 'mqtt': mqtt, 'rows': rows}
