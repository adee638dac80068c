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
Fleet (issue 11): many boards through one mosquitto into one fleet bridge, or into one each.

The broker runs with ``max_queued_messages 10000`` (see :data:`BROKER_EXTRA`). The boards are
``fake_esp32 --devices N`` (one MQTT client and one crystal each, 100 Hz, QoS 1),
in a process of their own, which writes every send to a truth file. A bridge's published count
per device is read from its ``/diagnostics`` (``<node>: <device>`` in fleet mode, ``<node>: IMU
link`` for a single bridge) and compared with the samples the boards sent: lossless or not. CPU
is the bridges' CPU time over the boards' run, as a share of one core; RSS is read at its end.

Runs: 50 boards into one fleet bridge; then 20 boards into a fresh fleet bridge, and the same 20
into 20 single-device bridges (``mqtt.topic`` = one board's topic each), one after the other in
the same run, so that they do not share the CPU.
"""

from collections import Counter
import json
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
from typing import Dict, List

from . import stats
from .procs import _end_group, BenchError, Broker, Processes, REPO, RosControl, start_bridge
from .streams import Say

RATE_HZ = 100.0
SECONDS = {'quick': 8.0, 'full': 20.0}
# One fleet bridge is one subscriber that gets every board's messages: mosquitto's default queue
# of 1000 QoS 1 messages per client is 0.2 s of 50 boards at 100 Hz, and a bridge that a loaded
# machine deschedules for longer loses what overflows ("Outgoing messages are being dropped",
# a notice). docs/fleet.md asks for a larger queue for a fleet bridge; the bench uses that setting.
BROKER_EXTRA = 'max_queued_messages 10000\nlog_type notice\n'


class _Node:
    """A bridge process started active (autostart), with a node name of its own."""

    def __init__(self, procs: Processes, name: str, port: int, topic: str,
                 params: Dict[str, str]) -> None:
        args = ['-r', f'__node:={name}', '-p', 'transport:=mqtt', '-p', 'mqtt.host:=127.0.0.1',
                '-p', f'mqtt.port:={port}', '-p', f'mqtt.topic:={topic}',
                '-p', 'autostart:=true']
        for key, value in params.items():
            args += ['-p', f'{key}:={value}']
        self.proc = start_bridge(procs, name, args)
        procs.add(self)
        self.name = name
        self.pid = self.proc.pid

    def close(self) -> None:
        _end_group(self.proc, signal.SIGINT, 10.0)

    def __repr__(self) -> str:
        return f'<bridge {self.name} pid {self.pid}>'


class _Diagnostics:
    """The latest status of every name on /diagnostics, as key-value dicts."""

    def __init__(self, ros: RosControl) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        self.latest: Dict[str, Dict[str, str]] = {}
        self._lock = threading.Lock()
        self._sub = ros.node.create_subscription(DiagnosticArray, '/diagnostics',
                                                 self._on, 1000)
        self._ros = ros

    def _on(self, array) -> None:
        with self._lock:
            for status in array.status:
                self.latest[status.name] = {kv.key: kv.value for kv in status.values}

    def get(self, name: str) -> Dict[str, str]:
        with self._lock:
            return dict(self.latest.get(name, {}))

    def close(self) -> None:
        self._ros.node.destroy_subscription(self._sub)


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise BenchError(f'{what} within {timeout:g} s')
        time.sleep(0.05)


def _play(procs: Processes, port: int, devices: int, seconds: float, truth: Path) -> None:
    with procs.log(f'boards-{devices}') as log:
        proc = subprocess.Popen(
            [sys.executable, '-m', 'imu_bridge.simulator', '--mqtt', f'127.0.0.1:{port}',
             '--devices', str(devices), '--rate', f'{RATE_HZ:g}', '--seconds', f'{seconds:g}',
             '--qos', '1', '--truth', str(truth)],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
            start_new_session=True)
    try:
        proc.wait(timeout=seconds + 60)
    except subprocess.TimeoutExpired:
        raise BenchError(f'{devices} simulated boards did not finish') from None
    finally:
        _end_group(proc, signal.SIGINT, 5.0)
    if proc.returncode != 0:
        raise BenchError(f'the simulated boards exited with {proc.returncode}')


def _sent(truth: Path) -> Counter:
    sent: Counter = Counter()
    with open(truth, encoding='utf-8') as stream:
        for line in stream:
            record = json.loads(line)
            sent[record['device']] += len(record['samples'])
    return sent


def _run(procs: Processes, ros: RosControl, diag: _Diagnostics, port: int, devices: int,
         seconds: float, fleet: bool, tag: str, params: Dict[str, str], say: Say) -> Dict:
    ids = [f'imu{i:02d}' for i in range(1, devices + 1)]
    mark = procs.mark()
    try:
        if fleet:
            name = f'fleet_{tag}'
            bridges = [_Node(procs, name, port, 'esp32/+/imu', params)]
            status = {d: f'{name}: {d}' for d in ids}
            ready = [f'{name}: IMU link']
        else:
            bridges = [_Node(procs, f'single_{tag}_{d}', port, f'esp32/{d}/imu', params)
                       for d in ids]
            status = {d: f'single_{tag}_{d}: IMU link' for d in ids}
            ready = list(status.values())
        _wait(lambda: all(diag.get(n).get('lifecycle state') == 'active' for n in ready),
              120, f'{len(bridges)} bridge(s) active')
        cpu_before = sum(stats.cpu_seconds(b.pid) for b in bridges)
        start = time.monotonic()
        truth = procs.log_dir / f'truth-{tag}.jsonl'
        say(f'fleet: {devices} boards at {RATE_HZ:g} Hz for {seconds:g} s into '
            f'{"one fleet bridge" if fleet else f"{devices} single bridges"}')
        _play(procs, port, devices, seconds, truth)
        wall = time.monotonic() - start
        cpu = sum(stats.cpu_seconds(b.pid) for b in bridges) - cpu_before
        rss = sum(stats.rss_bytes(b.pid) for b in bridges)
        sent = _sent(truth)

        def published() -> Dict[str, int]:
            return {d: int(diag.get(status[d]).get('messages published', 0)) for d in ids}
        try:
            _wait(lambda: all(published()[d] >= sent[d] for d in ids), 5.0, 'all published')
        except BenchError:
            pass                                    # lossy: reported as such
        got = published()
        samples = sum(sent.values())
        lost = sum(max(sent[d] - got[d], 0) for d in ids)
        share = cpu / wall
        return {'boards': devices, 'bridges': len(bridges), 'sent': samples, 'lost': lost,
                'lossless': lost == 0, 'seconds': wall, 'cpu_share': share,
                'rss_bytes': rss, 'samples_per_s': samples / wall,
                'cpu_per_1k_samples_per_s': share / (samples / wall / 1000.0)
                if samples else None}
    finally:
        procs.close(mark)


def section(plan, procs: Processes, ros: RosControl, say: Say) -> Dict:
    """Run the fleet section; return its raw results."""
    seconds = SECONDS.get(plan.name, SECONDS['full'])
    params = dict(plan.bridge_params)
    mark = procs.mark()
    broker = Broker(procs, BROKER_EXTRA)
    diag = _Diagnostics(ros)
    try:
        out = {'fleet50': _run(procs, ros, diag, broker.port, 50, seconds, True, 'f50',
                               params, say),
               'fleet20': _run(procs, ros, diag, broker.port, 20, seconds, True, 'f20',
                               params, say),
               'single20': _run(procs, ros, diag, broker.port, 20, seconds, False, 's20',
                                params, say)}
    finally:
        diag.close()
        procs.close(mark)                   # the broker too: it is this section's
    f, s = out['fleet20'], out['single20']
    out['rss_ratio'] = f['rss_bytes'] / s['rss_bytes']
    out['cpu_ratio'] = f['cpu_share'] / s['cpu_share'] if s['cpu_share'] else None
    return out


def rows(row, get) -> List:
    """Return the section's table rows, made with ``report.Row`` and ``report._get``."""
    def scaled(getter, factor):
        return lambda results: None if getter(results) is None else getter(results) * factor

    def lost_zero(b, f, r, d):
        return None if b is None else b == 0

    def at_most(limit):
        return lambda b, f, r, d: None if b is None else b <= limit

    out = [row('fleet', '50 boards x 100 Hz -> 1 fleet bridge: samples lost', 'msg',
               get('fleet', 'fleet50', 'lost'), None, '-', 'lossless', lost_zero),
           row('fleet', '  samples sent', 'msg', get('fleet', 'fleet50', 'sent')),
           row('fleet', '  CPU, share of one core', '%',
               scaled(get('fleet', 'fleet50', 'cpu_share'), 100.0)),
           row('fleet', '  RSS', 'MB', scaled(get('fleet', 'fleet50', 'rss_bytes'), 1e-6)),
           row('fleet', '  CPU per 1,000 samples/s', '%',
               scaled(get('fleet', 'fleet50', 'cpu_per_1k_samples_per_s'), 100.0))]
    for key, label in (('fleet20', '20 boards -> 1 fleet bridge'),
                       ('single20', '20 boards -> 20 single bridges')):
        out += [row('fleet', f'{label}: samples lost', 'msg', get('fleet', key, 'lost')),
                row('fleet', '  CPU, share of one core', '%',
                    scaled(get('fleet', key, 'cpu_share'), 100.0)),
                row('fleet', '  RSS (sum)', 'MB', scaled(get('fleet', key, 'rss_bytes'), 1e-6))]
    out += [row('fleet', '20 boards: fleet RSS / 20 singles RSS', 'x',
                get('fleet', 'rss_ratio'), None, '-', '<= 0.1', at_most(0.1)),
            row('fleet', '20 boards: fleet CPU / 20 singles CPU', 'x',
                get('fleet', 'cpu_ratio'), None, '-', '<= 0.5', at_most(0.5))]
    return out
