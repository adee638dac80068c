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
Nothing lost from board to database, whichever process dies (imu_bridge_testing.chaos).

Real processes throughout: mosquitto with persistence, the bridge on the durable profile with
device time and its state file, the writer on its durable profile, SQLite (here) or
PostgreSQL (the long run, ``IMU_BRIDGE_CHAOS_MINUTES``, and ``make bench``'s chaos row). The
board's own record is the truth: each sample it published stored exactly once, and the ones
held while the bridge was down (by the broker) or the broker was (by the board) stamped within
2 ms of when they were sampled. paho 1.6 sends a fresh sample or two ahead of its backlog after
a reconnect: that backlog arrives after later samples and keeps its time (late arrivals).
"""

import os

from imu_bridge_testing.chaos import BRIDGE_EVENT, BROKER_EVENT, Plan, POSTGRES_EVENT, \
    RESTART_EVENT, run, sqlite_rows, WRITER_EVENT
import pytest


def check(result):
    assert result.sent > 1000, result.summary()
    assert (result.lost, result.duplicated) == (0, 0), result.summary()
    bridge_down = [e for _, e in result.events if e in (BRIDGE_EVENT, RESTART_EVENT)]
    assert result.replayed > 100 * len(bridge_down), \
        result.summary()
    assert result.error_ms(1.0) < 2.0, result.summary()


@pytest.mark.mqtt          # paho 1.6 and 2.x acknowledge and resume differently: both runs
def test_every_sample_stored_once_through_kills_of_each_part(tmp_path, capsys):
    """Bridge x3, writer x3, broker x1, a planned restart, one at a time, 2.5 s down: SQLite."""
    db = tmp_path / 'imu.sqlite3'
    events = [BRIDGE_EVENT, WRITER_EVENT, BROKER_EVENT, BRIDGE_EVENT, WRITER_EVENT,
              RESTART_EVENT, BRIDGE_EVENT, WRITER_EVENT]
    result = run(os.environ, tmp_path, f'sqlite://{db}', sqlite_rows(db),
                 Plan(events, gap_s=3.0, down_s=2.5))
    with capsys.disabled():
        print(f'\nchaos (SQLite): {result.summary()}')
    check(result)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get('IMU_BRIDGE_CHAOS_MINUTES'),
                    reason='the long run: set IMU_BRIDGE_CHAOS_MINUTES (e.g. 5)')
def test_minutes_of_faults_with_postgresql(tmp_path, postgres, capsys):
    """Several minutes, PostgreSQL; the broker and the server restarted once each."""
    minutes = float(os.environ['IMU_BRIDGE_CHAOS_MINUTES'])
    postgres.psql('CREATE DATABASE chaos OWNER imu')
    url = f'postgresql://imu@127.0.0.1:{postgres.port}/chaos'
    events = [BRIDGE_EVENT, WRITER_EVENT, BROKER_EVENT, BRIDGE_EVENT, POSTGRES_EVENT,
              RESTART_EVENT, WRITER_EVENT, BRIDGE_EVENT, WRITER_EVENT]
    gap_s = max(3.0, minutes * 60.0 / (len(events) + 1) - 5.0)
    result = run(os.environ, tmp_path, url, lambda sql: postgres.rows(sql, 'chaos'),
                 Plan(events, gap_s=gap_s, down_s=3.0), postgres=postgres)
    with capsys.disabled():
        print(f'\nchaos (PostgreSQL): {result.summary()}')
    check(result)
