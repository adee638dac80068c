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
The table: each figure beside its floor, the ratio, the floor used and the target of issue 5.

Rows are read out of the raw results of every repetition; with ``--repeat N`` a row shows the
median of the figure, the median of the floor and the median of the per-repetition ratios (each
ratio pairs a figure with the floor measured in the same repetition).
"""

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence

from . import stats
from .fleet import rows as fleet_rows
from .recovery import rows as recovery_rows

Getter = Callable[[Dict], Optional[float]]
Check = Callable[[Optional[float], Optional[float], Optional[float], Optional[float]],
                 Optional[bool]]


def _get(*keys) -> Getter:
    def get(results: Dict) -> Optional[float]:
        value = results
        for key in keys:
            if not isinstance(value, dict) or key not in value:
                return None
            value = value[key]
        return value
    return get


def _scaled(getter: Getter, factor: float) -> Getter:
    def get(results: Dict) -> Optional[float]:
        value = getter(results)
        return None if value is None else value * factor
    return get


@dataclass
class Row:
    """One line of the table."""

    section: str
    label: str
    unit: str
    figure: Getter
    floor: Optional[Getter] = None
    floor_label: str = '-'
    target: str = '-'
    check: Optional[Check] = None


def _ratio_at_most(limit: float) -> Check:
    return lambda b, f, r, d: None if r is None else r <= limit


def _at_most(limit: float) -> Check:
    return lambda b, f, r, d: None if b is None else b <= limit


def _delta_at_most(limit: float) -> Check:
    return lambda b, f, r, d: None if d is None else d <= limit


def _throughput(least: float) -> Check:
    return lambda b, f, r, d: None if b is None or r is None else b >= least and r >= 0.5


PIECES = ('json.loads', 'parse_reading', 'ImuMessageBuilder.fill', 'LineFramer.feed (1 line)',
          'lifecycle publish', 'temperature publish', 'plain publish', 'time.time_ns')


def rows() -> List[Row]:
    """Return every row, in table order."""
    out = [
        Row('cost', 'cost per message: parse + build + publish', 'us',
            _get('cost', 'main', 'bridge', 'us'), _get('cost', 'main', 'floor', 'us'),
            'json.loads + publish(prebuilt), same process', '<= 1.5 x floor',
            _ratio_at_most(1.5)),
        Row('cost', '  same, fastest round of each (least disturbed)', 'us',
            _get('cost', 'main', 'bridge', 'best_us'), _get('cost', 'main', 'floor', 'best_us'),
            'same floor, fastest round'),
        Row('cost', 'cost per read of 1 line: framer + the above', 'us',
            _get('cost', 'main', 'bridge_read', 'us'), _get('cost', 'main', 'floor_read', 'us'),
            'split + json.loads + publish(prebuilt)'),
        Row('cost', 'cost per message, still board: gyro bias correction + tracking on', 'us',
            _get('cost', 'main', 'bias_on', 'us'), _get('cost', 'main', 'bias_off', 'us'),
            'same lines, bias and tracking off', '<= 1.1 x off', _ratio_at_most(1.1)),
    ]
    out += [Row('cost', f'  piece: {name}', 'us', _get('cost', 'pieces', name, 'us'))
            for name in PIECES]
    out += [
        Row('throughput', 'serial (pty) lossless throughput', 'msg/s',
            _get('serial', 'bridge', 'ladder', 'lossless_rate'),
            _get('serial', 'bare', 'burst', 'delivered_rate'),
            'bare pty reading (pyserial + split), burst', '>= 20,000/s and >= 0.5 x',
            _throughput(20000)),
        Row('throughput', '  serial, vs the minimal relay', 'msg/s',
            _get('serial', 'bridge', 'ladder', 'lossless_rate'),
            _get('serial', 'relay', 'ladder', 'lossless_rate'),
            'minimal relay (pyserial), same search'),
        Row('throughput', '  serial unpaced burst, delivered', 'msg/s',
            _get('serial', 'bridge', 'burst', 'delivered_rate'),
            _get('serial', 'bare', 'burst', 'delivered_rate'),
            'bare pty reading, burst'),
        Row('throughput', '  serial unpaced burst, lost', 'msg',
            _get('serial', 'bridge', 'burst', 'lost')),
        Row('throughput', 'MQTT QoS 1 lossless throughput', 'msg/s',
            _get('mqtt', 'bridge_qos1', 'ladder', 'lossless_rate'),
            _get('mqtt', 'bare_qos1', 'ladder', 'lossless_rate'),
            'bare paho receiving, QoS 1, same search', '>= 10,000/s and >= 0.5 x',
            _throughput(10000)),
        Row('throughput', '  MQTT QoS 1, vs the minimal relay', 'msg/s',
            _get('mqtt', 'bridge_qos1', 'ladder', 'lossless_rate'),
            _get('mqtt', 'relay', 'ladder', 'lossless_rate'),
            'minimal paho relay, QoS 1, same search'),
        Row('throughput', 'MQTT QoS 0 lossless throughput', 'msg/s',
            _get('mqtt', 'bridge_qos0', 'ladder', 'lossless_rate'),
            _get('mqtt', 'bare_qos0', 'ladder', 'lossless_rate'),
            'bare paho receiving, QoS 0, same search'),
        Row('throughput', '  context: bare rclpy talker -> subscriber', 'msg/s',
            _get('rclpy', 'ladder', 'lossless_rate'), None,
            '(Python publish() of an Imu object, same search)'),
    ]
    for transport, name, relay in (('serial', 'serial', 'minimal relay (pyserial)'),
                                   ('mqtt', 'MQTT QoS 1', 'minimal paho relay')):
        bare = 'bare pty' if transport == 'serial' else 'bare paho'
        for rate in ('100', '1000'):
            hz = '1 kHz' if rate == '1000' else '100 Hz'
            for pct in ('p50', 'p99'):
                figure = _get(transport, 'bridge', 'latency', rate, 'latency_ms', pct)
                if transport == 'mqtt':
                    figure = _get('mqtt', 'bridge_qos1', 'latency', rate, 'latency_ms', pct)
                target, check = '-', None
                if rate == '1000' and pct == 'p50':
                    target, check = '<= floor + 0.2 ms', _delta_at_most(0.2)
                elif rate == '1000' and pct == 'p99':
                    target, check = '<= 2 ms', _at_most(2.0)
                out.append(Row('latency', f'{name} latency {hz} {pct}', 'ms', figure,
                               _get(transport, 'relay', 'latency', rate, 'latency_ms', pct),
                               relay, target, check))
                out.append(Row('latency', f'  same, vs {bare} + bare rclpy', 'ms', figure,
                               _get('floor_sums', transport, rate, pct),
                               f'{bare} (+) bare rclpy, 2 processes', target, check))
        key = 'bridge' if transport == 'serial' else 'bridge_qos1'
        out.append(Row('latency', f'  {name} 1 kHz p50: device -> read stamp', 'ms',
                       _get(transport, key, 'latency', '1000', 'to_read_ms', 'p50'),
                       _get(transport, 'relay', 'latency', '1000', 'to_read_ms', 'p50'),
                       relay))
        out.append(Row('latency', f'  {name} 1 kHz p50: read stamp -> subscriber', 'ms',
                       _get(transport, key, 'latency', '1000', 'read_to_subscriber_ms', 'p50'),
                       _get(transport, 'relay', 'latency', '1000', 'read_to_subscriber_ms',
                            'p50'), relay))
    for rate in ('100', '1000'):
        hz = '1 kHz' if rate == '1000' else '100 Hz'
        for transport, name, key, relay in (
                ('serial', 'serial', 'bridge', 'minimal relay (pyserial)'),
                ('mqtt', 'MQTT QoS 1', 'bridge_qos1', 'minimal paho relay')):
            out.append(Row('cpu', f'CPU {name} {hz}', '% core',
                           _scaled(_get(transport, key, 'latency', rate, 'cpu_share'), 100),
                           _scaled(_get(transport, 'relay', 'latency', rate, 'cpu_share'), 100),
                           f'{relay}, same rate', '<= 1.2 x floor', _ratio_at_most(1.2)))
    out += [
        Row('stop', 'stop_read() in process, p50', 'ms', _get('stop_read', 'ms', 'p50')),
        Row('stop', 'stop_read() in process, p99', 'ms', _get('stop_read', 'ms', 'p99'),
            None, '-', '<= 50 ms', _at_most(50.0)),
    ]
    for transport, name, key in (('serial', 'serial', 'bridge'), ('mqtt', 'MQTT', 'bridge_qos1')):
        for pct in ('p50', 'p99'):
            out.append(Row('stop', f'deactivate service call, {name}, {pct}', 'ms',
                           _get(transport, key, 'cycles', 'deactivate_ms', pct),
                           _get(transport, key, 'cycles', 'get_state_ms', pct),
                           'get_state call, same bridge',
                           '<= 50 ms' if pct == 'p99' else '-',
                           _at_most(50.0) if pct == 'p99' else None))
    out += [
        Row('memory', 'RSS growth of the bridge (serial)', 'MB',
            _scaled(_get('serial', 'bridge', 'memory', 'growth_bytes'), 1e-6), None,
            '-', '<= 5 MB over 1 M messages', _at_most(5.0)),
        Row('memory', '  messages sent in that run', 'msg',
            _get('serial', 'bridge', 'memory', 'messages')),
    ]
    out += recovery_rows(Row, _get)
    out += fleet_rows(Row, _get)
    return out


def add_floor_sums(results: Dict) -> None:
    """Add the latency floor "bare wire + bare rclpy" (a sampled sum) to one repetition."""
    sums: Dict = {}
    for transport, wire_key in (('serial', ('serial', 'bare')), ('mqtt', ('mqtt', 'bare_qos1'))):
        sums[transport] = {}
        for rate in ('100', '1000'):
            first = _get(*wire_key, 'latency', rate, 'samples_ms')(results) or []
            second = _get('rclpy', 'latency', rate, 'samples_ms')(results) or []
            both = stats.sum_of(first, second)
            sums[transport][rate] = {'p50': stats.percentile(both, 50),
                                     'p99': stats.percentile(both, 99)}
    results['floor_sums'] = sums


def aggregate(runs: List[Dict], extra: Sequence[Row] = ()) -> List[Dict]:
    """Return one dict per row (``rows()``, then ``extra``): medians, ratio, delta, verdict."""
    table = []
    for row in rows() + list(extra):
        figures = [row.figure(run) for run in runs]
        floors = [row.floor(run) if row.floor else None for run in runs]
        ratios = [b / f if b is not None and f else None for b, f in zip(figures, floors)]
        deltas = [b - f if b is not None and f is not None else None
                  for b, f in zip(figures, floors)]
        figure, floor = stats.median(figures), stats.median(floors)
        ratio, delta = stats.median(ratios), stats.median(deltas)
        verdict = row.check(figure, floor, ratio, delta) if row.check else None
        table.append({'section': row.section, 'figure': row.label, 'unit': row.unit,
                      'value': figure, 'floor': floor, 'ratio': ratio, 'delta': delta,
                      'floor_used': row.floor_label, 'target': row.target,
                      'met': verdict, 'per_run': figures, 'per_run_floor': floors})
    return table


def _number(value: Optional[float], unit: str) -> str:
    if value is None:
        return '-'
    if unit in ('msg/s', 'msg', 'sample/s', 'count'):
        return f'{value:,.0f}'
    if abs(value) >= 100:
        return f'{value:.0f}'
    if abs(value) >= 10:
        return f'{value:.1f}'
    return f'{value:.2f}' if unit != 'ms' else f'{value:.3f}'


def format_table(table: List[Dict]) -> str:
    """Return the table as fixed-width text; rows of steps that did not run are left out."""
    table = [entry for entry in table
             if any(v is not None for v in entry['per_run'] + entry['per_run_floor'])]
    head = ('figure', 'unit', 'bridge', 'floor', 'ratio', 'delta', 'target', 'met',
            'floor used')
    lines = []
    for entry in table:
        unit = entry['unit']
        met = {True: 'yes', False: 'NO', None: ''}[entry['met']]
        lines.append((entry['figure'], unit, _number(entry['value'], unit),
                      _number(entry['floor'], unit),
                      '-' if entry['ratio'] is None else f'{entry["ratio"]:.2f}',
                      '-' if entry['delta'] is None or unit not in ('ms', 'us', 'ppm')
                      else f'{entry["delta"]:+.3f}',
                      entry['target'], met, entry['floor_used']))
    widths = [max(len(str(x[i])) for x in lines + [head]) for i in range(len(head))]
    out = []
    section = None
    for entry, cells in zip([None] + table, [head] + lines):
        if entry is not None and entry['section'] != section:
            section = entry['section']
            out.append(f'-- {section} ' + '-' * (sum(widths) + 2 * len(widths) - 4 - len(section)))
        text = '  '.join(str(c).ljust(w) if i in (0, 1, 6, 7, 8) else str(c).rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths)))
        out.append(text.rstrip())
    return '\n'.join(out)
