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
``python -m imu_bridge_bench [--quick] [--repeat N] [--json FILE]``: run, print, save.

One repetition measures every floor and every bridge figure; ``--repeat N`` runs N of them and
reports medians. Progress goes to stderr, the table to stdout. Everything a repetition starts
(agents, bridges, mosquitto) is ended in a ``finally``, also on Ctrl-C and SIGTERM.
"""

import argparse
import dataclasses
import json
import os
from pathlib import Path
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from typing import Dict, List

from . import batch, fleet, inproc, recovery, report, report_time, sections, stamp
from .procs import Agent, BenchError, Processes, REPO, RosControl

SECTIONS = ('cost', 'stop', 'serial', 'rclpy', 'mqtt', 'recovery', 'batch', 'stamp', 'fleet')


def _say(text: str) -> None:
    print(f'bench {time.strftime("%H:%M:%S")}: {text}', file=sys.stderr, flush=True)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def run_once(plan: sections.Plan, only: List[str], log_dir: Path) -> Dict:
    """Measure one repetition; return the raw results."""
    results: Dict = {'errors': {}}
    procs = Processes(log_dir)
    try:
        ros = procs.add(RosControl())
        # A best-effort bridge (--bridge-param qos.reliability:=best_effort) matches only a
        # best-effort subscriber. The floors publish reliably: they match either, and deliver to
        # a best-effort one without acknowledgements, as the bridge then does.
        subscriber = Agent(procs, 'ros-subscriber', '--reliability',
                           plan.bridge_params.get('qos.reliability', 'reliable'))
        steps = {
            'cost': lambda: inproc.cost_per_message(ros, plan.cost_rounds, plan.cost_batch, _say,
                                                    plan.bridge_params),
            'stop': lambda: inproc.stop_read(procs, plan.stops, _say),
            'rclpy': lambda: sections.rclpy_floor(plan, procs, subscriber, _say),
            'serial': lambda: sections.serial(plan, procs, ros, subscriber, _say),
            'mqtt': lambda: sections.mqtt(plan, procs, ros, subscriber, _say),
            'recovery': lambda: recovery.measure(plan, procs, ros, subscriber, _say),
            # Issue 9; a run they cannot do is listed in errors, and the others go on.
            'batch': lambda: batch.section(plan, procs, ros, subscriber, _say,
                                           results['errors']),
            'stamp': lambda: stamp.section(plan, procs, ros, subscriber, _say,
                                           results['errors']),
            # Issue 11: boards into one fleet bridge, and into one bridge each.
            'fleet': lambda: fleet.section(plan, procs, ros, _say),
        }
        for name in SECTIONS:
            if name not in only:
                continue
            mark = procs.mark()
            try:
                results['stop_read' if name == 'stop' else name] = steps[name]()
            except BenchError as exc:
                # One broken step (a bridge that does not come up, no broker) leaves the rest
                # of the table; what it started is ended before the next step.
                _say(f'{name}: FAILED: {exc}')
                results['errors'][name] = str(exc)
                procs.close(mark)
    finally:
        procs.close()
    report.add_floor_sums(results)
    return results


def _strip(value):
    """Drop the raw latency samples (they are summarised) from what goes to JSON."""
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k != 'samples_ms'}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def _machine() -> Dict:
    def git(*args: str) -> str:
        try:
            return subprocess.run(['git', *args], cwd=REPO, capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ''
    try:
        import paho.mqtt
        paho = paho.mqtt.__version__
    except ImportError:
        paho = ''
    return {'host': platform.node(), 'cpus': os.cpu_count(), 'python': platform.python_version(),
            'paho_mqtt': paho, 'rmw': os.environ.get('RMW_IMPLEMENTATION', 'default'),
            'ros_domain_id': os.environ.get('ROS_DOMAIN_ID', ''),
            'isolation': os.environ.get('IMU_BRIDGE_NETNS', 'none (not run by make bench)'),
            'commit': git('rev-parse', '--short', 'HEAD'),
            'imu_bridge_modified': bool(git('status', '--porcelain', '--', 'imu_bridge'))}


def main(argv=None) -> int:
    """Run the benchmark; return 0 when every step ran (a missed target is not an error)."""
    parser = argparse.ArgumentParser(
        prog='python -m imu_bridge_bench',
        description='The bridge beside its floors: cost per message, lossless throughput, '
                    'end-to-end latency, CPU, stop latency and memory (issue 5); batches and '
                    'stamp accuracy against the true sample times (issue 9).')
    parser.add_argument('--quick', action='store_true',
                        help='short windows (a few minutes); memory over 100,000 messages; '
                             'device-time runs of 15 s, not 65')
    parser.add_argument('--repeat', type=int, default=1, metavar='N',
                        help='repeat everything N times and report medians')
    parser.add_argument('--json', metavar='FILE', help='also write the results as JSON')
    parser.add_argument('--only', default=','.join(SECTIONS),
                        help=f'comma-separated sections to run ({",".join(SECTIONS)})')
    parser.add_argument('--bridge-param', action='append', default=[], metavar='NAME:=VALUE',
                        help='a parameter for every bridge it starts (repeatable), e.g. '
                             'publish_temperature:=false')
    parser.add_argument('--keep-logs', action='store_true',
                        help='keep the directory with the logs of every process')
    args = parser.parse_args(argv)
    only = [name.strip() for name in args.only.split(',') if name.strip()]
    unknown = set(only) - set(SECTIONS)
    if unknown or args.repeat < 1:
        parser.error(f'unknown section(s) {", ".join(sorted(unknown))}' if unknown
                     else '--repeat must be at least 1')
    params = {}
    for text in args.bridge_param:
        name, sep, value = text.partition(':=')
        if not sep or not name:
            parser.error(f'--bridge-param {text!r}: expected NAME:=VALUE')
        params[name] = value
    plan = dataclasses.replace(sections.QUICK if args.quick else sections.FULL,
                               bridge_params=params)
    signal.signal(signal.SIGTERM, _interrupt)
    log_dir = Path(tempfile.mkdtemp(prefix='imu-bench-'))
    started = time.monotonic()
    load_before = os.getloadavg()
    runs: List[Dict] = []
    ok = False
    try:
        for rep in range(args.repeat):
            _say(f'repetition {rep + 1} of {args.repeat} ({plan.name} plan; logs in {log_dir})')
            runs.append(run_once(plan, only, log_dir))
        ok = True
    except KeyboardInterrupt:
        _say('interrupted; every process it started has been ended')
        return 130
    except BenchError as exc:
        _say(f'cannot run: {exc}')
        return 1
    finally:
        failed = any(run['errors'] for run in runs)
        if ok and not failed and not args.keep_logs:
            shutil.rmtree(log_dir, ignore_errors=True)
        else:
            _say(f'logs kept in {log_dir}')
    elapsed = time.monotonic() - started
    table = report.aggregate(runs, report_time.rows())
    machine = _machine()
    extra = ''.join(f' {k}:={v}' for k, v in params.items())
    print(f'imu_bridge benchmark: {plan.name} plan, {args.repeat} repetition(s), '
          f'{elapsed:.0f} s; {machine["cpus"]} CPUs, load average '
          f'{load_before[0]:.2f} before, {os.getloadavg()[0]:.2f} after; commit '
          f'{machine["commit"]}{" + local changes" if machine["imu_bridge_modified"] else ""}'
          f'{"; bridge parameters:" + extra if extra else ""}')
    print(report.format_table(table))
    print('ratio = bridge / floor (median of the per-repetition ratios); delta = bridge - floor;'
          ' floors are measured in the same run.')
    for rep, run in enumerate(runs, 1):
        for name, error in run['errors'].items():
            print(f'FAILED in repetition {rep}: {name}: {error}')
    for text in report_time.notes(plan.name, runs):
        print(text)
    if plan.memory_messages < 1_000_000 and 'serial' in only:
        print(f'note: --quick measures memory over {plan.memory_messages:,} messages, not the '
              '1,000,000 of the target.')
    if args.json:
        document = {'plan': vars(plan), 'repeat': args.repeat, 'sections': only,
                    'date': time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
                    'seconds': elapsed, 'load_average_before': load_before,
                    'load_average_after': os.getloadavg(), 'machine': machine,
                    'table': table, 'runs': _strip(runs)}
        Path(args.json).write_text(json.dumps(document, indent=1, default=str) + '\n')
        print(f'results written to {args.json}')
    return 1 if any(run['errors'] for run in runs) else 0
