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

"""The bench's pure parts, in plain numbers: its verdicts, table, stamp errors, wire, inserts."""

import json
import sqlite3

from hypothesis import given, strategies as st
from imu_bridge_bench import links, report
from imu_bridge_bench.agents import BatchInserts
from imu_bridge_bench.devices import _varint, line, PROBE, seq_of
from imu_bridge_bench.stamp import stamp_errors
import pytest


def _values(value=None, ratio=None, delta=None):
    return {'value': value, 'floor': None, 'ratio': ratio, 'delta': delta,
            'abs_delta': None if delta is None else abs(delta)}


def test_a_target_is_met_only_when_every_limit_holds():
    assert report.met({'most': 5.0}, _values(value=5.0)) is True
    assert report.met({'most': 5.0, 'ratio_most': 1.2}, _values(value=4.0, ratio=1.3)) is False
    assert report.met({'least': 30000, 'ratio_least': 0.8}, _values(30000, 0.8)) is True
    assert report.met({'within': 5.0}, _values(delta=-5.5)) is False
    # A quantity not measured is no verdict, not a pass.
    assert report.met({'most': 5.0, 'ratio_most': 1.2}, _values(value=4.0)) is None
    assert report.met({}, _values(value=4.0)) is None


def test_a_row_scales_its_figure_and_floor_and_says_its_target():
    entry = report.row('CPU', '% of a core', 0.25, 0.5, 'relay', scale=100.0, ratio_most=0.8)
    assert (entry['value'], entry['floor'], entry['target']) == (25.0, 50.0, '<= 0.8 x floor')
    assert report.row('x', 'ms', None)['value'] is None
    with pytest.raises(ValueError):
        report.row('x', 'ms', 1.0, fastest=2.0)


def test_the_ratio_pairs_each_figure_with_the_floor_of_its_own_repetition():
    runs = [{'cost': {'rows': [report.row('cost', 'us', bridge, floor, ratio_most=1.5)]}}
            for bridge, floor in ((10.0, 5.0), (30.0, 10.0), (12.0, 12.0))]
    [entry] = report.aggregate(runs + [{'errors': {}}])
    # The median of the ratios 2, 3 and 1, not the ratio of the medians (12 / 10).
    assert entry['ratio'] == 2.0
    assert (entry['value'], entry['floor'], entry['met']) == (12.0, 10.0, False)
    assert entry['per_run'] == [10.0, 30.0, 12.0, None]
    header, section, text = report.format_table([entry]).splitlines()
    # delta: the median of the per-repetition deltas 5, 20 and 0.
    assert text.split()[:6] == ['cost', 'us', '12.0', '10.0', '2.00', '+5.000']
    assert text.split()[-2:] == ['NO', '-']                 # met, floor used


def test_dig_finds_what_was_measured_and_none_for_what_was_not():
    result = {'serial': {'ladder': {'lossless_rate': 16000.0, 'capped': False}}, 'mqtt': None}
    assert report.dig(result, 'serial', 'ladder', 'lossless_rate') == 16000.0
    assert report.dig(result, 'serial', 'ladder', 'capped') is False
    assert report.dig(result, 'mqtt', 'ladder') is None            # the part failed
    assert report.dig(result, 'serial', 'burst', 'lost') is None    # not measured
    assert report.dig(result, 'serial', 'ladder', 'lossless_rate', 'p50') is None


def test_notes_are_said_once():
    runs = [{'errors': {'serial': 'no pty'}, 'serial': {'notes': ['a', 'b']},
             'stamp': {'notes': ['a']}}] * 2
    assert report.notes(runs) == ['a', 'b']


def test_stamp_errors_count_what_was_lost_twice_and_how_far_each_stamp_is():
    seqs = list(range(10))
    true_ns = [1_000_000_000 + i * 5_000_000 for i in seqs]
    got = [(s, t + (2_000_000 if s == 7 else 500_000)) for s, t in zip(seqs, true_ns) if s != 3]
    got.append((5, true_ns[5] + 9_000_000))     # seq 5 again, later: the first one counts
    out = stamp_errors(seqs, true_ns, [s for s, _ in got], [t for _, t in got],
                       start_ns=true_ns[0], settle_s=0.0)
    assert (out['sent'], out['received'], out['lost'], out['duplicates']) == (10, 9, 1, 1)
    assert out['error_ms']['max'] == pytest.approx(2.0)
    assert out['error_ms']['p50'] == pytest.approx(0.5)
    # dt pairs only neighbours both received: 6 -> 7 and 7 -> 8 are each 1.5 ms off.
    assert out['dt_error_ms']['max'] == pytest.approx(1.5)
    assert out['dt_error_ms']['n'] == 7
    assert out['stamps_not_increasing'] == 0


def test_samples_inside_the_settling_time_or_after_a_reboot_are_not_settled():
    seqs = list(range(10))
    true_ns = [i * 1_000_000_000 for i in seqs]             # one a second
    stamps = [t + (9_000_000 if s in (0, 6) else 100_000) for s, t in zip(seqs, true_ns)]
    out = stamp_errors(seqs, true_ns, seqs, stamps, start_ns=0, reboots_ns=[5_500_000_000],
                       settle_s=1.0, guard_s=2.0)
    assert out['error_ms']['max'] == pytest.approx(9.0)
    assert out['settled_error_ms']['max'] == pytest.approx(0.1)   # 0 settling, 6 rebooted
    assert out['settled_error_ms']['n'] == 7          # 1-5, 8, 9: 6 and 7 within 2 s of it


@given(st.integers(min_value=PROBE, max_value=10 ** 15))
def test_a_device_line_carries_its_sequence_number(seq):
    text = line(seq)
    assert seq_of(text) == seq
    assert json.loads(text)['accel']['x'] == seq


@given(st.integers(min_value=0, max_value=268_435_455))
def test_the_mqtt_remaining_length_is_its_variable_byte_integer(length):
    data = _varint(length)
    value = sum((byte & 0x7F) << (7 * i) for i, byte in enumerate(data))
    assert value == length
    assert len(data) == 1 + (length > 127) + (length > 16383) + (length > 2_097_151)
    assert all(byte & 0x80 for byte in data[:-1]) and not data[-1] & 0x80


def _imu_rows(count: int) -> list:
    return [('/imu_data', 1_000 + i, 'imu_link', 0.5 * i, -1.25, 9.81, 1e-3 * i, -2e-3, 3e-3,
             None, None, None, None, 2_000 + i) for i in range(count)]


def test_the_minimal_writer_inserts_each_row_exactly_into_sqlite(tmp_path):
    # The database floor of the bench (db-floor and the bare rate) stores what it is given: a
    # floor that dropped or mangled rows would flatter the ratio it sits in.
    rows, path = _imu_rows(7), tmp_path / 'floor.db'
    insert = BatchInserts(str(path))
    insert(rows[:3])
    insert(rows[3:])
    with pytest.raises(sqlite3.IntegrityError):
        insert(rows[-1:])        # a failed batch is rolled back: the next one still goes in
    insert([rows[-1][:1] + (0,) + rows[-1][2:]])
    insert.close()
    db = sqlite3.connect(path)
    try:
        assert db.execute('SELECT * FROM imu WHERE stamp_ns > 0 ORDER BY stamp_ns').fetchall() \
            == rows
        assert db.execute('SELECT count(*) FROM imu WHERE stamp_ns = 0').fetchone() == (1,)
        assert db.execute('PRAGMA journal_mode').fetchone() == ('wal',)
    finally:
        db.close()


def test_the_minimal_writer_copies_each_row_exactly_into_postgresql(postgres):
    rows = _imu_rows(5)
    insert = BatchInserts(postgres.url, 'floor')
    try:
        insert(rows[:2])
        insert(rows[2:])
        assert postgres.rows('SELECT * FROM floor ORDER BY stamp_ns') == rows
    finally:
        insert.close(drop=True)
    assert postgres.rows("SELECT count(*) FROM pg_tables WHERE tablename = 'floor'") == [(0,)]


def test_perf_counts_are_read_per_thread_and_grouped_per_message():
    text = ('# started on Fri Dec 25 05:56:02 2026\n\n'
            '     0.100159296,imu-mqtt-2101,6000,,raw_syscalls:sys_enter,100000000,100.00,,\n'
            '     0.100159296,dds.ev.0-2102,2400,,raw_syscalls:sys_enter,100000000,100.00,,\n'
            '     0.100159296,a,b-2104,7,,raw_syscalls:sys_enter,100000000,100.00,,\n'
            '     0.100159296,python3-2100,<not counted>,,raw_syscalls:sys_enter,0,100.00,,\n'
            '     0.147443472,imu-mqtt-2101,4240,,raw_syscalls:sys_enter,47000000,100.00,,\n')
    calls = links.syscall_counts(text)          # summed over the intervals; a ',' in a name
    assert calls == {2101: 10240, 2102: 2400, 2104: 7}
    del calls[2104]
    before = {2100: ('main', 0, 0), 2101: ('reader', 1_000_000, 10),
              2102: ('DDS', 0, 0)}
    after = {2100: ('main', 0, 0), 2101: ('reader', 101_000_000, 1010),
             2102: ('DDS', 20_000_000, 2000), 2103: ('other', 5_000_000, 5)}
    out = links._breakdown(before, after, 1.0, 1000, calls)
    assert out['share'] == pytest.approx({'reader': 0.1, 'executor': 0.0, 'DDS': 0.02,
                                          'main': 0.0, 'other': 0.005})
    assert out['total'] == pytest.approx(0.125)
    assert out['wakeups_per_msg']['reader'] == pytest.approx(1.0)
    assert out['wakeups_per_msg']['DDS'] == pytest.approx(2.0)
    assert out['syscalls_per_msg'] == pytest.approx({'reader': 10.24, 'executor': 0.0,
                                                     'DDS': 2.4, 'main': 0.0, 'other': 0.0})
    assert links._breakdown(before, after, 1.0, 1000, None)['syscalls_per_msg'] is None


def test_a_perf_that_cannot_count_gives_no_count_and_no_process(tmp_path, monkeypatch):
    """No perf, or one that writes nothing (no tracefs for this user): '-', not a crash."""
    monkeypatch.setenv('PATH', str(tmp_path))
    assert links.SyscallCount(1, tmp_path / 'perf.txt').stop() is None        # no perf at all
    fake = tmp_path / 'perf'
    fake.write_text('#!/bin/sh\nexit 1\n')                                 # perf that fails
    fake.chmod(0o755)
    calls = links.SyscallCount(1, tmp_path / 'perf.txt')
    assert calls.proc is None and calls.stop() is None
