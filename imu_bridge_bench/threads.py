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
The threads section: where the bridge's process spends its CPU, beside the minimal relay's.

Beside both, the floor (``serial-floor``, ``mqtt-floor``): a process that does only what cannot
be avoided, one wake-up per read of whatever arrived (one ``select`` and one ``read`` on
serial; paho's own on MQTT) and one publish of prebuilt ``Imu`` bytes per message, with no
parsing. Where the bridge cannot reach the relay target, this floor says why, measured.

At 100 Hz and 1 kHz, over serial and MQTT, each thread's CPU time (``schedstat``, in
nanoseconds) and its context switches (each voluntary one is a wake-up) are read from /proc
before and after a window. The bridge names its threads for the system (``imu-serial``,
``imu-mqtt``, ``imu-executor``); DDS names its own (``dds.*``); the process's first thread is
``main``. The relay's Python threads have no such names: its reader thread shows as ``other``.
Garbage-collector pauses cannot be seen from outside the process and are not measured here.
"""

import os
from typing import Dict, List

from .procs import Agent, Bench
from .report import row
from .streams import Rig

RATES = (100.0, 1000.0)
GROUPS = ('reader', 'executor', 'DDS', 'main', 'other')
TARGETS = {100.0: 0.8, 1000.0: 0.6}         # issue targets: process CPU vs the minimal relay
FLOOR_TARGET = 1.1                          # and vs the floor


def _group(pid: int, tid: int, comm: str) -> str:
    if tid == pid:
        return 'main'
    if comm in ('imu-serial', 'imu-mqtt'):
        return 'reader'
    if comm == 'imu-executor':
        return 'executor'
    return 'DDS' if comm.startswith('dds.') else 'other'


def snapshot(pid: int) -> Dict[int, tuple]:
    """Return thread id -> (group, CPU ns, voluntary switches, involuntary switches)."""
    out = {}
    for name in os.listdir(f'/proc/{pid}/task'):
        base = f'/proc/{pid}/task/{name}'
        try:
            with open(f'{base}/comm') as f:
                comm = f.read().strip()
            with open(f'{base}/schedstat') as f:
                cpu_ns = int(f.read().split()[0])
            with open(f'{base}/status') as f:
                fields = dict(line.split(':', 1) for line in f if ':' in line)
        except (OSError, ValueError, IndexError):
            continue                    # a thread that ended meanwhile
        out[int(name)] = (_group(pid, int(name), comm), cpu_ns,
                          int(fields['voluntary_ctxt_switches']),
                          int(fields['nonvoluntary_ctxt_switches']))
    return out


def breakdown(before: Dict, after: Dict, seconds: float, messages: int) -> Dict:
    """Return each group's share of a core and wake-ups per message over the window."""
    share = dict.fromkeys(GROUPS, 0.0)
    wakeups = dict.fromkeys(GROUPS, 0.0)
    for tid, (group, cpu, vol, _) in after.items():
        old = before.get(tid, (group, 0, 0, 0))
        share[group] += (cpu - old[1]) / 1e9 / seconds
        wakeups[group] += (vol - old[2]) / max(1, messages)
    return {'share': share, 'total': sum(share.values()), 'wakeups_per_msg': wakeups}


def _measure(bench: Bench, rig: Rig, pid: int, seconds: float) -> Dict:
    out = {}
    for rate in RATES:
        rig.trial(rate, int(rate * 0.3), settle=0.3)             # warm up
        count = int(rate * seconds)
        before = snapshot(pid)
        trial = rig.trial(rate, count, settle=0.3)
        after = snapshot(pid)
        wall = count / rate
        result = breakdown(before, after, wall + 0.3, count)
        result['lost'] = trial['lost']
        out[str(int(rate))] = result
        bench.say(f'  {rig.writer.name} at {rate:g}/s: ' + ', '.join(
            f'{group} {100 * result["share"][group]:.1f} %' for group in GROUPS) +
            f' = {100 * result["total"]:.1f} % of a core; wake-ups/message ' + ', '.join(
            f'{group} {result["wakeups_per_msg"][group]:.2f}' for group in GROUPS
            if result['wakeups_per_msg'][group] >= 0.01))
    return out


def section(bench: Bench) -> Dict:
    """Measure the bridge and the minimal relay over serial, then over MQTT."""
    procs, say = bench.procs, bench.say
    seconds = max(3.0, 2 * bench.plan.window_seconds)
    out: Dict = {}
    broker = procs.broker()
    for link in ('serial', 'mqtt'):
        for who in ('relay', 'floor', 'bridge'):
            say(f'threads: {link} {who}')
            mark = procs.mark()
            topic = f'bench/threads-{who}'
            writer = Agent(procs, 'pty-writer', name=f'threads-{link}-{who}') \
                if link == 'serial' else \
                Agent(procs, 'mqtt-writer', '--port', str(broker.port), '--topic', topic,
                      '--qos', '1', name=f'threads-{link}-{who}')
            source = ['--path', writer.hello['path']] if link == 'serial' else \
                ['--port', str(broker.port), '--topic', topic, '--qos', '1']
            if who in ('relay', 'floor'):
                relay = Agent(procs, f'{link}-{who}', *source, name=f'threads-{link}-{who}')
                rig, pid = Rig(writer, bench.subscriber, say, relay=relay), relay.pid
            else:
                params = {'serial.port': writer.hello['path']} if link == 'serial' else {
                    'transport': 'mqtt', 'mqtt.host': '127.0.0.1', 'mqtt.port': broker.port,
                    'mqtt.topic': topic, 'mqtt.qos': 1}
                bridge = bench.bridge(f'threads-{link}', **params)
                rig, pid = Rig(writer, bench.subscriber, say), bridge.pid
            out.setdefault(link, {})[who] = bench.part(
                f'threads {link} {who}', lambda: _measure(bench, rig, pid, seconds))
            procs.close(mark)
    broker.close()
    out['rows'] = _rows(out)
    return out


def _rows(out: Dict) -> List[Dict]:
    rows = []
    for link in ('serial', 'mqtt'):
        for rate in RATES:
            key, hz = str(int(rate)), '1 kHz' if rate == 1000 else '100 Hz'
            bridge = ((out.get(link) or {}).get('bridge') or {}).get(key) or {}
            relay = ((out.get(link) or {}).get('relay') or {}).get(key) or {}
            floor = ((out.get(link) or {}).get('floor') or {}).get(key) or {}
            rows.append(row(f'{link} {hz}: process CPU', '% of a core', bridge.get('total'),
                            relay.get('total'), 'minimal relay, same stream', scale=100.0,
                            ratio_most=TARGETS[rate]))
            rows.append(row(f'{link} {hz}: process CPU against the floor', '% of a core',
                            bridge.get('total'), floor.get('total'),
                            'one wake-up per read + publish(prebuilt bytes)', scale=100.0,
                            ratio_most=FLOOR_TARGET))
            for group in GROUPS:
                rows.append(row(f'{link} {hz}: thread {group}', '% of a core',
                                (bridge.get('share') or {}).get(group),
                                (relay.get('share') or {}).get(group), 'minimal relay',
                                scale=100.0))
            rows.append(row(f'{link} {hz}: wake-ups per message, all threads', 'wake-ups',
                            sum((bridge.get('wakeups_per_msg') or {}).values()) or None,
                            sum((relay.get('wakeups_per_msg') or {}).values()) or None,
                            'minimal relay'))
            rows.append(row(f'{link} {hz}: wake-ups per message, the floor', 'wake-ups',
                            sum((floor.get('wakeups_per_msg') or {}).values()) or None))
    return rows
