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
The rows of the sample-time figures (issue 9), and the notes on what a run could not measure.

Stamp errors stand beside the same link stamped with ``time_source: receive`` in the same run;
batch figures beside single-sample messages (throughput) or the single-message cost floor.
"""

from typing import Dict, List, Optional

from .inproc_batch import SIZES
from .report import _at_most, _get, _ratio_at_most, Getter, Row
from .stamp import PLANS, SCENARIOS

SKEW_TOLERANCE_PPM = 5.0


def _stamp_p99(b, f, r, d) -> Optional[bool]:
    return None if b is None or r is None else b <= 1.0 and r <= 0.1


def _zero(b, f, r, d) -> Optional[bool]:
    return None if b is None else b == 0


def _exactly(count: int):
    return lambda b, f, r, d: None if b is None else b == count


def _skew_close(b, f, r, d) -> Optional[bool]:
    return None if d is None else abs(d) <= SKEW_TOLERANCE_PPM


def _batch_throughput(b, f, r, d) -> Optional[bool]:
    return None if b is None or r is None else b >= 30000 and r >= 3.0


def _stamp(scenario: str, mode: str, *keys) -> Getter:
    return _get('stamp', scenario, mode, *keys)


def rows() -> List[Row]:
    """Return the rows of the ``batch`` and ``stamp`` sections, in table order."""
    out: List[Row] = []
    floor = 'single-sample messages, same bridge and search'
    for i, size in enumerate(SIZES):
        label = 'MQTT QoS 1 lossless throughput, batches of' if not i else '  batches of'
        out.append(Row('batch', f'{label} {size}', 'sample/s',
                       _get('batch', 'mqtt', f'batch{size}', 'ladder', 'lossless_rate'),
                       _get('batch', 'mqtt', 'single', 'ladder', 'lossless_rate'), floor,
                       '>= 30,000/s and >= 3 x' if size == 10 else '-',
                       _batch_throughput if size == 10 else None))
    cost_floor = 'json.loads + publish(prebuilt), same turns'
    for i, size in enumerate(SIZES):
        label = 'per-sample cost inside a batch of' if not i else '  inside a batch of'
        out.append(Row('batch', f'{label} {size} (in process)', 'us',
                       _get('batch', 'cost', f'batch{size}', 'us'),
                       _get('batch', 'cost', 'floor', 'us'), cost_floor,
                       '<= 1.2 x floor' if size == 10 else '-',
                       _ratio_at_most(1.2) if size == 10 else None))
    out.append(Row('batch', '  one sample per message, with t (context)', 'us',
                   _get('batch', 'cost', 'single', 'us'), _get('batch', 'cost', 'floor', 'us'),
                   cost_floor))

    receive = 'time_source receive, same link'
    for scenario in SCENARIOS:
        name = scenario.name
        if scenario.reboot:
            continue
        out += [
            Row('stamp', f'{scenario.label}: |stamp - true| p50', 'ms',
                _stamp(name, 'device', 'error_ms', 'p50'),
                _stamp(name, 'receive', 'error_ms', 'p50'), receive),
            Row('stamp', '  |stamp - true| p99', 'ms',
                _stamp(name, 'device', 'error_ms', 'p99'),
                _stamp(name, 'receive', 'error_ms', 'p99'), receive,
                '<= 1 ms and <= 0.1 x', _stamp_p99),
            Row('stamp', '  |stamp - true| max', 'ms',
                _stamp(name, 'device', 'error_ms', 'max'),
                _stamp(name, 'receive', 'error_ms', 'max'), receive),
            Row('stamp', '  |stamp - true| max after the first 3 s', 'ms',
                _stamp(name, 'device', 'settled_error_ms', 'max'),
                _stamp(name, 'receive', 'settled_error_ms', 'max'), receive,
                '<= 3 ms', _at_most(3.0)),
            Row('stamp', '  dt error p99', 'ms',
                _stamp(name, 'device', 'dt_error_ms', 'p99'),
                _stamp(name, 'receive', 'dt_error_ms', 'p99'), receive,
                '<= 0.2 ms', _at_most(0.2)),
            Row('stamp', '  skew estimate at the end (/diagnostics)', 'ppm',
                _stamp(name, 'device', 'skew', 'estimate_ppm'),
                _stamp(name, 'device', 'skew', 'expected_estimate_ppm'),
                'simulated skew (positive: the board runs fast)', 'within 5 ppm', _skew_close),
            Row('stamp', '  samples lost', 'msg', _stamp(name, 'device', 'lost'),
                _stamp(name, 'receive', 'lost'), receive, '0', _zero),
        ]
    for scenario in SCENARIOS:
        if not scenario.reboot:
            continue
        name = scenario.name
        out += [
            Row('stamp', f'{scenario.label}: |stamp - true| p99', 'ms',
                _stamp(name, 'device', 'error_ms', 'p99'),
                _stamp('serial', 'receive', 'error_ms', 'p99'),
                'serial, time_source receive', '<= 1 ms and <= 0.1 x', _stamp_p99),
            Row('stamp', '  max after 3 s, outside 2 s after the reboot', 'ms',
                _stamp(name, 'device', 'settled_error_ms', 'max'),
                _stamp('serial', 'receive', 'settled_error_ms', 'max'),
                'serial, time_source receive', '<= 3 ms', _at_most(3.0)),
            Row('stamp', '  dt error p99, same samples', 'ms',
                _stamp(name, 'device', 'settled_dt_error_ms', 'p99'),
                _stamp('serial', 'receive', 'settled_dt_error_ms', 'p99'),
                'serial, time_source receive', '<= 0.2 ms', _at_most(0.2)),
            Row('stamp', '  clock resyncs (/diagnostics)', 'count',
                _stamp(name, 'device', 'resyncs'), None, '-', '1 (the reboot)', _exactly(1)),
            Row('stamp', '  samples lost (beyond those never sent)', 'msg',
                _stamp(name, 'device', 'lost'), None, '-', '0', _zero),
        ]
    return out


def notes(plan_name: str, runs: List[Dict]) -> List[str]:
    """Return the lines to print under the table: what was not measured, and why."""
    lines: List[str] = []
    seen = set()
    for run in runs:
        for section, parts in (('stamp', ('',)), ('batch', ('mqtt', 'cost'))):
            for part in parts:
                value = run.get(section, {})
                value = value.get(part, {}) if part else value
                for key, reason in (value or {}).get('not_measured', {}).items():
                    text = f'not measured: {section} {part + " " if part else ""}{key}: {reason}'
                    if text not in seen:
                        seen.add(text)
                        lines.append(text)
    if any('stamp' in run for run in runs) and plan_name != 'full':
        plan = PLANS.get(plan_name)
        if plan is not None:
            lines.append(f'note: --{plan_name} plays device-time runs of {plan.device_seconds:g} s'
                         f' (receive {plan.receive_seconds:g} s): the skew estimate is read '
                         f'after about {plan.device_seconds:g} s, not the 60 s of the target.')
    return lines
