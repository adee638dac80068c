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
The chaos section: the whole chain under faults (imu_bridge_testing.chaos), five ways.

The durable profile (device time with its state file, transient_local publishers) through the
bridge killed 3 times and restarted once (SIGTERM), the writer killed 3 times, the broker and
PostgreSQL restarted once each (SQLite when no PostgreSQL is installed); then the same chain
with receive-time stamps, and with volatile publishers, through the bridge and writer kills
only: what each part of the profile buys; and the broker SIGKILLed twice, with mosquitto's
default autosave (every 30 minutes) and with one every second. The floor of a chaos run
is the board's own record: every sample it handed to the broker, each stored once, at the
time it was sampled. Its processes run in a ROS domain of their own, so that the bench's
subscriber on ``imu_data`` hears none of it.
"""

import os
from pathlib import Path
import shutil
import tempfile
from typing import Dict

from imu_bridge_testing import chaos
from imu_bridge_testing.postgres import find_program, PostgresServer

from .procs import Bench
from .report import row

FULL_EVENTS = (chaos.BRIDGE_EVENT, chaos.WRITER_EVENT, chaos.BROKER_EVENT, chaos.BRIDGE_EVENT,
               chaos.POSTGRES_EVENT, chaos.RESTART_EVENT, chaos.WRITER_EVENT, chaos.BRIDGE_EVENT,
               chaos.WRITER_EVENT)
SHORT_EVENTS = (chaos.BRIDGE_EVENT, chaos.WRITER_EVENT, chaos.BRIDGE_EVENT, chaos.WRITER_EVENT)
BROKER_KILLS = (chaos.BROKER_KILL_EVENT, chaos.BROKER_KILL_EVENT)
SAVE_EVERY_SECOND = 'autosave_interval 1\n'
VARIANTS = (
    ('durable profile', {}, FULL_EVENTS),
    ('receive-time stamps', {'time_source': 'receive', 'state_file': False}, SHORT_EVENTS),
    ('volatile publishers', {'durability': 'volatile'}, SHORT_EVENTS),
    ('broker SIGKILLed, default autosave', {}, BROKER_KILLS),
    ('broker SIGKILLed, autosave every second', {'broker_conf': SAVE_EVERY_SECOND}, BROKER_KILLS),
)


def section(bench: Bench) -> Dict:
    """Run the three variants; report sent, stored, duplicated, lost and replayed stamps."""
    gap_s = 20.0 if bench.plan.name == 'full' else 3.0
    domain = (int(os.environ.get('ROS_DOMAIN_ID') or 0) + 37) % 101 or 1
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    server = PostgresServer().init() if find_program('initdb') and find_program('pg_ctl') \
        else None
    out: Dict = {'database': 'PostgreSQL' if server else 'SQLite', 'runs': {}}
    try:
        for k, (name, plan_args, events) in enumerate(VARIANTS):
            work = Path(tempfile.mkdtemp(prefix='imu-bench-chaos-'))
            if server is not None:
                server.psql(f'CREATE DATABASE chaos{k} OWNER imu')
                url = f'postgresql://imu@127.0.0.1:{server.port}/chaos{k}'
                rows = (lambda db: lambda sql: server.rows(sql, db))(f'chaos{k}')
            else:
                events = tuple(e for e in events if e != chaos.POSTGRES_EVENT)
                url, rows = f'sqlite://{work}/imu.sqlite3', chaos.sqlite_rows(work / 'imu.sqlite3')
            bench.say(f'chaos: {name}: {", ".join(events)}, {gap_s:g} s apart')
            result = bench.part(f'chaos {name}', lambda: {'result': chaos.run(
                env, work, url, rows, chaos.Plan(events, gap_s=gap_s, **plan_args),
                postgres=server, log=bench.say)})
            if result is not None:
                out['runs'][name] = result['result']
                bench.say(f'chaos: {name}: {result["result"].summary()}')
            shutil.rmtree(work, ignore_errors=True)
    finally:
        if server is not None:
            server.remove()
    work = Path(tempfile.mkdtemp(prefix='imu-bench-chaos-serial-'))
    bench.say('chaos: serial (no broker): the bridge killed twice, 2.5 s down')
    serial = bench.part('chaos serial', lambda: {'result': chaos.run_serial(
        env, work, kills=2, gap_s=gap_s)})
    if serial is not None:
        out['serial'] = serial['result']
        bench.say(f'chaos: serial: {serial["result"].summary()}')
    shutil.rmtree(work, ignore_errors=True)
    out['rows'] = _rows(out)
    return out


def _rows(out: Dict):
    rows = []
    for name, _, _ in VARIANTS:
        r = out['runs'].get(name)
        get = (lambda key: None) if r is None else (lambda key: getattr(r, key))
        durable = name == 'durable profile'
        sent = get('sent')
        limits = {'exactly': 0} if durable else {}
        rows += [
            row(f'chaos, {name}: samples the board handed to the broker', 'samples', sent,
                floor_used=f"the board's record ({out['database']})"),
            row(f'chaos, {name}: samples stored', 'samples', get('stored'), sent,
                "the board's record"),
            row(f'chaos, {name}: samples stored twice or more', 'samples', get('duplicated'),
                **limits),
            row(f'chaos, {name}: samples lost', 'samples', get('lost'), **limits),
            row(f'chaos, {name}: replayed stamps |stamp - true| p99', 'ms',
                None if r is None else r.error_ms(0.99),
                **({'most': 2.0} if durable else {})),
            row(f'chaos, {name}: replayed stamps |stamp - true| max', 'ms',
                None if r is None else r.error_ms(1.0),
                **({'most': 2.0} if durable else {})),
        ]
    serial = out.get('serial')
    down_s = None if serial is None else serial.down_s
    rows += [
        row('chaos, serial (no broker), bridge killed twice: samples lost', 'samples',
            None if serial is None else serial.lost, floor_used="the board's record"),
        row('chaos, serial: samples lost per second the bridge was away', 'samples/s',
            None if serial is None or not down_s else serial.lost / down_s,
            floor_used='100 Hz: every sample sent while no bridge read'),
    ]
    return rows
