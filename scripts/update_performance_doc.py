#!/usr/bin/env python3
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
Write the dated table of docs/performance.md from a bench JSON (``make bench --json FILE``).

``scripts/update_performance_doc.py FILE`` keeps what the table needs of FILE (its plan, date,
machine, load and rows) in docs/performance.json and rewrites the table from it; with no FILE it
rewrites the table from docs/performance.json. A test checks that the two agree.
"""

import json
from pathlib import Path
import re
import sys

DOCS = Path(__file__).resolve().parents[1] / 'docs'
BEGIN, END = '<!-- performance:begin -->\n', '<!-- performance:end -->'
KEPT = ('plan', 'repeat', 'date', 'seconds', 'load_average_before', 'load_average_after',
        'machine', 'table')


def _number(value) -> str:
    if value is None:
        return '-'
    if isinstance(value, str):
        return value
    if abs(value) >= 1000:
        return f'{value:,.0f}'
    return f'{value:.3g}' if abs(value) < 10 else f'{value:.1f}'


def table(bench: dict) -> str:
    """Return the markdown of one bench run: when, where, and one row per figure."""
    m = bench['machine']
    plan = bench['plan']['name']
    head = (f'`make bench{" BENCH_ARGS=--quick" if plan == "quick" else ""}`, '
            f'{bench["repeat"]} repetition(s), {bench["date"]}, commit {m["commit"]}, '
            f'{m["cpus"]} CPUs, Python {m["python"]}, paho-mqtt {m["paho_mqtt"]}; load average '
            f'{bench["load_average_before"][0]:.2f} before, {bench["load_average_after"][0]:.2f} '
            f'after. Ratio: bridge / floor, the floor measured in the same run.\n\n')
    rows = ['| section | figure | unit | bridge | floor | ratio | target | met |',
            '|---|---|---|---|---|---|---|---|']
    for row in bench['table']:
        met = {True: 'yes', False: 'NO', None: ''}[row.get('met')]
        rows.append(f'| {row["section"]} | {row["figure"].strip()} ({row["floor_used"]}) | '
                    f'{row["unit"]} | {_number(row["value"])} | {_number(row.get("floor"))} | '
                    f'{_number(row.get("ratio"))} | {row.get("target") or "-"} | {met} |'
                    .replace(' (-)', ''))
    return head + '\n'.join(rows) + '\n'


def main(argv) -> int:
    kept = DOCS / 'performance.json'
    if argv:
        bench = json.loads(Path(argv[0]).read_text())
        missing = [key for key in KEPT if key not in bench]
        if missing:
            print(f'{argv[0]} lacks {", ".join(missing)}: a bench JSON from make bench --json',
                  file=sys.stderr)
            return 1
        kept.write_text(json.dumps({key: bench[key] for key in KEPT}, indent=1) + '\n')
    bench = json.loads(kept.read_text())
    doc = DOCS / 'performance.md'
    text = doc.read_text()
    new = re.sub(re.escape(BEGIN) + '.*?' + re.escape(END), BEGIN + table(bench) + END, text,
                 flags=re.S)
    doc.write_text(new)
    print('docs/performance.md table', 'updated' if new != text else 'already current')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
