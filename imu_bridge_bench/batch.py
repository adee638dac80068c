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

* In process (:mod:`imu_bridge_bench.inproc_batch`): the cost of one sample inside a batch of 10
  and of 50, beside the single-message cost floor, taken in turn.
* Over MQTT QoS 1, through one real bridge: the lossless rate in samples/s with batches of 10
  and of 50, beside the rate of single-sample messages measured in the same run, with the same
  device (``mqtt-batch-writer``: every sample carries its device time ``t``) and the same
  search as the other throughput figures.

A bridge that refuses batches (not wired yet) is not measured for them; the section says so
and measures the rest.
"""

import time
from typing import Dict, Optional

from .inproc_batch import batch_cost, SIZES
from .procs import Agent, BenchError, Broker, Processes, RosControl
from .sections import _start_bridge, Plan
from .stamp import DiagnosticsWatch
from .streams import ladder, Rig, Say


def section(plan: Plan, procs: Processes, ros: RosControl, subscriber: Agent, say: Say,
            errors: Dict[str, str]) -> Dict:
    """Measure both parts; a part that fails is listed in ``errors`` and the other still runs."""
    out: Dict = {}
    say('batches in process: per-sample cost inside a batch vs the single-message floor')
    try:
        out['cost'] = batch_cost(ros, plan.cost_rounds, 2 * plan.cost_batch, say,
                                 plan.bridge_params)
    except BenchError as exc:
        say(f'batches in process: FAILED: {exc}')
        errors['batch: cost'] = str(exc)
    mark = procs.mark()
    try:
        out['mqtt'] = mqtt_throughput(plan, procs, ros, subscriber, say, errors)
    except BenchError as exc:
        say(f'batches over MQTT: FAILED: {exc}')
        errors['batch: mqtt'] = str(exc)
    finally:
        procs.close(mark)
    return out


def mqtt_throughput(plan: Plan, procs: Processes, ros: RosControl, subscriber: Agent, say: Say,
                    errors: Dict[str, str]) -> Dict:
    """Search the lossless rate of single samples, then of each batch size, on one bridge."""
    out: Dict = {'not_measured': {}}
    diag = procs.add(DiagnosticsWatch(ros))
    broker = Broker(procs)
    topic = 'bench/batch'
    writer = Agent(procs, 'mqtt-batch-writer', '--port', str(broker.port), '--topic', topic,
                   '--qos', '1')
    bridge = _start_bridge(procs, ros, plan, 'bridge-batch', **{
        'transport': 'mqtt', 'mqtt.host': '127.0.0.1', 'mqtt.port': broker.port,
        'mqtt.topic': topic, 'mqtt.qos': 1})
    rig = Rig(writer, subscriber, say, cpu_pid=bridge.pid)
    for size in (1,) + SIZES:
        key = 'single' if size == 1 else f'batch{size}'
        writer.call('set_batch', batch=size)
        if size > 1:
            reason = _refused(rig, diag, size)
            if reason:
                out['not_measured'][key] = reason
                say(f'batches over MQTT, {size} per payload: not measured: {reason}')
                continue
        say(f'batches over MQTT QoS 1: {size} sample(s) per payload, lossless search '
            '(rates in samples/s)')
        before = _counters(diag, time.time_ns())
        others = subscriber.call('status')['others']
        try:
            out[key] = {'ladder': ladder(rig, plan.ladder_seconds, cap=plan.ladder_cap,
                                         refine=plan.refine, retry=plan.retry)}
        except BenchError as exc:
            say(f'batches over MQTT, {key}: FAILED: {exc}')
            errors[f'batch: mqtt {key}'] = str(exc)
            continue
        trials = out[key]['ladder']['trials']
        where = _where_lost(before, _counters(diag, time.time_ns()),
                            sum(t['sent'] for t in trials), sum(t['received'] for t in trials),
                            subscriber.call('status')['others'] - others)
        out[key]['losses'] = where
        rate = out[key]['ladder']['lossless_rate']
        say(f'batches over MQTT, {key}: lossless {rate or 0:,.0f} samples/s; over the whole '
            f'search {where["sent"]:,} samples sent, {where["published"] or 0:,} published by '
            f'the bridge, {where["received"]:,} received in their trial and {where["late"]:,} '
            'after it')
    return out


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

    ``late`` arrived after their trial had ended (counted by the subscriber as others): a
    backlog, not a loss. ``published`` (the bridge's Imu messages) minus what arrived was lost
    in DDS; ``sent`` minus ``published``, before or inside the bridge (or still queued when the
    bridge's counters were read).
    """
    def delta(key: str) -> Optional[int]:
        return after[key] - before[key] if key in after and key in before else None
    published = delta('messages published')
    return {'sent': sent, 'payloads_received': delta('messages received'),
            'published': published, 'received': received, 'late': late,
            'dropped': delta('messages dropped'),
            'lost_in_dds': None if published is None else published - received - late,
            'lost_before_publish': None if published is None else sent - published}


def _refused(rig: Rig, diag: DiagnosticsWatch, size: int) -> Optional[str]:
    """Send 20 batches slowly; return why none arrived (the bridge's parse errors), or None."""
    diag.clear()
    result = rig.trial(1000.0, 20 * size, settle=0.5)
    if result['received']:
        return None
    deadline = time.monotonic() + 2.5            # diagnostics come once a second
    refused: Dict[str, str] = {}
    while time.monotonic() < deadline and not refused:
        for _, values in diag.heard():
            refused = {k: v for k, v in values.items()
                       if k.startswith('parse errors') and v != '0'}
        time.sleep(0.1)
    text = ', '.join(f'{k} {v}' for k, v in refused.items()) or 'no parse errors reported'
    if any('not_object' in k for k in refused):
        text += ': batches are not wired into the node yet'
    return f'none of {result["sent"]} samples in batches of {size} arrived ({text})'
