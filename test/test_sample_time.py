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
Sample time through the node: device clocks, wraps, reboots and batches, on a pty and on MQTT.

A simulated board (``imu_bridge.simulator``) knows the true time of every sample it sends and
numbers its samples in ``accel.x``, so each published ``Imu`` is matched to its sample. Precision
is the benchmark's business; these tests check what cannot depend on the machine's load: the
source of the stamps (receive stamps show the link's bunching in ``dt``, device stamps do not),
strictly increasing stamps, no sample lost to a wrap, a reboot or a batch, and the counters.
"""

import itertools
import json
import statistics
import time

from harness import probe_until_received, quiet, stamp_ns, wait_until
from imu_bridge.simulator import Board, Crystal, MqttDevice, Player, Schedule
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

NODE = 'hardware_interface'


def start(ros, make_bridge, **params):
    node = make_bridge(**params)
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    return node, sub


def play(schedule: Schedule, device, sub, timeout: float = 30.0) -> Player:
    """Play ``schedule``; return once the last sample the board sent has arrived."""
    player = Player(schedule, device)
    player.start()
    try:
        assert player.join(timeout), 'the simulated board did not finish'
        assert player.error is None, player.error
        last = max(player.truth())
        assert wait_until(lambda: len(sub) and sub.messages[-1].linear_acceleration.x == last,
                          10), f'sample {last} did not arrive'
    finally:
        player.stop()
    return player


def probe(device, sub, t0: int = 900_000) -> None:
    """Wait for DDS discovery with timed lines (seq -1), then forget them."""
    times = itertools.count(t0, 1000)
    assert probe_until_received(
        lambda: device.write(b'{"accel":{"x":-1},"t":%d}\n' % next(times)), sub)
    assert wait_until(lambda: quiet(sub, 0.3), 5)           # the last probe has landed
    sub.clear()


def matched(player: Player, sub):
    """
    Return ``(seq, stamp_ns, true_ns)`` of every message, after checking that none was lost.

    The first messages may precede DDS discovery; from the first received on, every sample the
    board sent must arrive, in order.
    """
    truth = player.truth()
    seqs = [int(m.linear_acceleration.x) for m in sub.messages]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), 'a sample was lost or reordered'
    assert seqs[-1] == max(truth), 'the last samples did not arrive'
    return [(seq, stamp_ns(m), truth[seq]) for seq, m in zip(seqs, sub.messages)]


def dt_errors_ms(rows, skip_s: float = 1.0):
    """Return |stamp difference - true difference| of consecutive samples, after ``skip_s``."""
    begin = rows[0][2] + skip_s * 1e9
    return [abs((b[1] - a[1]) - (b[2] - a[2])) / 1e6
            for a, b in zip(rows, rows[1:]) if a[2] >= begin]


def p90(values):
    return statistics.quantiles(values, n=10)[-1]


def assert_increasing(rows):
    stamps = [r[1] for r in rows]
    assert all(b > a for a, b in zip(stamps, stamps[1:])), 'stamps must strictly increase'


def board(skew_ppm: float = 0.0, **crystal) -> Board:
    return Board(Crystal(skew_ppm=skew_ppm, **crystal), seq=True)


# -- serial ---------------------------------------------------------------------------------------
def test_device_time_removes_the_bunching_of_a_usb_latency_timer(ros, device, make_bridge):
    node, sub = start(ros, make_bridge, serial__port=device.link, time_source='device')
    schedule = Schedule(board(skew_ppm=400.0), 200.0, seconds=5.0, bunch_ms=16.0)
    rows = matched(play(schedule, device, sub), sub)
    assert_increasing(rows)
    errors = dt_errors_ms(rows)
    # Receive stamps would be 0 or 16 ms apart for samples 5 ms apart (see the next test).
    assert p90(errors) < 1.0, f'dt error p90 {p90(errors):.3f} ms'
    stamper = node._stream.stamper
    assert stamper.resyncs == 0 and stamper.backwards == 0
    # Over 5 s of a 16 ms latency timer the estimate is coarse (the bench reads it after 60 s):
    # here only that it exists and has the sign of a fast clock.
    assert stamper.skew_ppm is not None and 0.0 < stamper.skew_ppm < 1000.0, \
        f'skew estimate {stamper.skew_ppm} ppm for a 400 ppm fast clock'


def test_receive_source_ignores_device_time(ros, device, make_bridge):
    node, sub = start(ros, make_bridge, serial__port=device.link, time_source='receive')
    player = play(Schedule(board(skew_ppm=400.0), 200.0, seconds=2.0, bunch_ms=16.0),
                  device, sub)
    rows = matched(player, sub)
    assert_increasing(rows)
    written = {s.seq: sent.written_ns for sent in player.record for s in sent.send.samples}
    # A receive stamp comes after the write that carried the sample, never before it.
    assert all(stamp >= written[seq] for seq, stamp, _ in rows)
    assert statistics.median(dt_errors_ms(rows, skip_s=0.0)) > 2.0, 'bunching not visible'
    assert node._stream.stamper.offset_s is None


def test_a_counter_that_wraps_mid_run_loses_nothing(ros, device, make_bridge):
    # A 20-bit microsecond counter wraps every 1.05 s: three wraps in this run.
    node, sub = start(ros, make_bridge, serial__port=device.link, time_source='device',
                      device_time__wrap_bits=20, device_time__max_jump_s=0.25)
    rows = matched(play(Schedule(board(skew_ppm=-200.0, wrap_bits=20, offset_s=0.9), 200.0,
                                 seconds=3.5),
                        device, sub), sub)
    assert_increasing(rows)
    assert p90(dt_errors_ms(rows)) < 1.0
    stamper = node._stream.stamper
    assert (stamper.resyncs, stamper.backwards, stamper.no_time) == (0, 0, 0)


def test_a_reboot_resyncs_once_and_stamps_keep_increasing(ros, device, make_bridge):
    node, sub = start(ros, make_bridge, serial__port=device.link, time_source='device')
    schedule = Schedule(board(skew_ppm=100.0, offset_s=50.0), 200.0, seconds=4.5,
                        reboot_after_s=2.0, reboot_silence_s=0.5)
    player = play(schedule, device, sub)
    rows = matched(player, sub)                 # the board's seq goes on across its reboot
    assert_increasing(rows)
    stamper = node._stream.stamper
    assert stamper.resyncs == 1, stamper.last_resync_reason
    assert 'reboot' in stamper.last_resync_reason
    restart_ns = schedule.board.crystal.reboots[0]          # the counter starts again
    after = [r for r in rows if r[2] > restart_ns + 0.5e9]
    assert len(after) > 100 and p90(dt_errors_ms(after, skip_s=0.0)) < 1.0


def test_serial_batches_become_one_message_per_sample(ros, device, make_bridge):
    node, sub = start(ros, make_bridge, serial__port=device.link)      # time_source auto
    schedule = Schedule(board(skew_ppm=80.0), 200.0, seconds=3.0, batch=10)
    rows = matched(play(schedule, device, sub), sub)
    assert_increasing(rows)
    # Ten samples share one receive time; their stamps still follow their device times.
    assert p90(dt_errors_ms(rows)) < 1.0
    assert node.hardware.counters.batch_samples >= len(rows)


def test_bad_samples_inside_a_batch_and_an_oversized_batch(ros, device, make_bridge, capfd):
    node, sub = start(ros, make_bridge, serial__port=device.link, max_batch_samples=5,
                      qos__depth=2)
    probe(device, sub)
    counters = node.hardware.counters
    good = b'{"accel":{"x":%d},"t":%d}'
    device.write(b'[' + b','.join([good % (1, 1001000), b'{"accel":{"x":"bad"},"t":1002000}',
                                   good % (3, 1003000), b'{"accel":{},"t":-1}',
                                   good % (5, 1005000)])
                 + b']\n')
    assert wait_until(lambda: len(sub) == 3, 10)
    assert [m.linear_acceleration.x for m in sub.messages] == [1.0, 3.0, 5.0]
    assert (counters.parse_errors['wrong_type'], counters.parse_errors['bad_time']) == (1, 1)
    device.write(b'[' + b','.join([good % (i, 1_010_000 + i) for i in range(6)]) + b']\n')
    device.write(b'{"samples":[' + good % (7, 1_020_000) + b']}\n')
    assert wait_until(lambda: len(sub) == 4, 10)
    assert sub.messages[-1].linear_acceleration.x == 7.0
    assert counters.parse_errors['batch_too_large'] == 1
    # Batches of three samples, more than qos.depth 2: one warning, not one per batch.
    published = node.published
    for k in range(2):
        device.write(b'[' + b','.join([good % (8 + i, 1_030_000 + 10 * k + i)
                                       for i in range(3)]) + b']\n')
    assert wait_until(lambda: node.published == published + 6, 10)
    warned = capfd.readouterr().err.count('more than qos.depth 2')
    assert warned == 1, f'{warned} warnings about batches larger than qos.depth'


# -- time sources and backward time ---------------------------------------------------------------
def test_device_source_drops_samples_without_time_and_auto_keeps_them(ros, device, make_bridge):
    node, sub = start(ros, make_bridge, serial__port=device.link, time_source='device')
    probe(device, sub)
    stamper = node._stream.stamper
    published = node.published
    for i in range(5):
        device.write(b'{"accel":{"x":%d}}\n' % i)
    device.write(b'{"accel":{"x":99},"t":1000000}\n')
    assert wait_until(lambda: len(sub) == 1, 10)
    assert sub.values() == [99.0]
    assert stamper.no_time == 5 and node.published == published + 1
    assert ros.change_state(NODE, 'deactivate') and ros.change_state(NODE, 'cleanup')
    assert node.set_parameters([Parameter('time_source', value='auto')])[0].successful
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    stamper = node._stream.stamper
    assert stamper.source == 'auto'
    sub.clear()
    published = node.published
    for i in range(5):
        device.write(b'{"accel":{"x":%d}}\n' % i)
        device.write(b'{"accel":{"x":%d},"t":%d}\n' % (100 + i, 1_000_000 + 10_000 * i))
    assert wait_until(lambda: node.published == published + 10, 10)
    assert stamper.no_time == 0
    assert wait_until(lambda: len(sub) == 10, 10)
    assert_increasing([(0, stamp_ns(m), 0) for m in sub.messages])


def test_time_going_backwards_is_dropped_and_counted(ros, device, make_bridge):
    node, sub = start(ros, make_bridge, serial__port=device.link, time_source='device')
    probe(device, sub)
    stamper = node._stream.stamper
    line = b'{"accel":{"x":%d},"t":%d}\n'
    for seq, t in ((1, 1_000_000), (2, 1_010_000), (3, 1_005_000), (4, 1_010_000),
                   (5, 1_020_000)):
        device.write(line % (seq, t))
    assert wait_until(lambda: len(sub) == 3, 10)
    assert sub.values() == [1.0, 2.0, 5.0]
    assert stamper.backwards == 2 and stamper.resyncs == 0


# -- MQTT -----------------------------------------------------------------------------------------
@pytest.mark.parametrize('form', ['array', 'object'])
def test_mqtt_batches_with_random_delay(ros, broker, make_bridge, form):
    node, sub = start(ros, make_bridge, transport='mqtt', mqtt__host='127.0.0.1',
                      mqtt__port=broker.port)
    esp32 = MqttDevice('127.0.0.1', broker.port, 'esp32/imu', 1)
    try:
        assert esp32.wait_connected()
        schedule = Schedule(board(skew_ppm=-80.0), 500.0, seconds=3.0, batch=10,
                            batch_form=form, delay_ms=30.0)
        rows = matched(play(schedule, esp32, sub), sub)
    finally:
        esp32.close()
    assert_increasing(rows)
    assert p90(dt_errors_ms(rows)) < 1.0
    assert node._stream.stamper.resyncs == 0


@pytest.mark.mqtt
def test_a_backlog_sent_behind_a_fresher_sample_keeps_its_time(ros, broker, make_bridge, capfd):
    """
    A board's client that sends a fresh sample ahead of its backlog (paho 1.6 may, reconnected).

    100 Hz; a second of samples held, then one fresh sample, the held ones, on live. Before,
    the backlog's fall of a second to times never sent was rule 1's reboot: stamped anew, up to
    the hold off. Now each keeps its own time, published after a later one.
    """
    node, sub = start(ros, make_bridge, transport='mqtt', mqtt__host='127.0.0.1',
                      mqtt__port=broker.port, time_source='device')
    esp32 = MqttDevice('127.0.0.1', broker.port, 'esp32/imu', 1)
    boot_ns = time.monotonic_ns() - 5_000_000_000
    truth = {}

    def sample(seq: int) -> bytes:
        truth[seq] = time.time_ns()
        return b'{"accel":{"x":%d},"t":%d}' % (seq, (time.monotonic_ns() - boot_ns) // 1000)
    try:
        assert esp32.wait_connected()
        assert probe_until_received(lambda: esp32.try_write(sample(-1)), sub)
        assert wait_until(lambda: quiet(sub, 0.3), 5)
        sub.clear()
        held = []
        due = time.monotonic()
        for seq in range(400):
            payload = sample(seq)
            if 200 <= seq < 300:
                held.append(payload)
            else:
                assert esp32.try_write(payload)
            if seq == 300:
                for payload in held:
                    assert esp32.try_write(payload)
            due += 0.01
            time.sleep(max(0.0, due - time.monotonic()))
        assert wait_until(lambda: len(sub) >= 400, 10)
    finally:
        esp32.close()
    seqs = [int(m.linear_acceleration.x) for m in sub.messages]
    assert seqs == list(range(200)) + [300] + list(range(200, 300)) + list(range(301, 400))
    stamper = node._stream.stamper
    assert stamper.resyncs == 0, stamper.last_resync_reason
    assert stamper.late_arrivals == 100
    errors = {int(m.linear_acceleration.x): (stamp_ns(m) - truth[int(m.linear_acceleration.x)])
              * 1e-6 for m in sub.messages}
    assert max(abs(errors[s]) for s in range(200, 300)) < 2.0, errors
    assert max(abs(errors[s]) for s in range(350, 400)) < 2.0, errors
    err = capfd.readouterr().err
    assert err.count('samples come after later ones') == 1 and '(0 before these' in err


def test_the_state_file_carries_the_clock_across_cleanup_and_configure(
        ros, device, make_bridge, tmp_path, capfd):
    """
    Keep the clock in the state file from deactivate to the next configure.

    Written at deactivate, read at configure: the board's clock mapping, skew included, goes
    on where it was, and the stamps after the new configure are as right as before it.
    """
    path = tmp_path / 'clocks.json'
    node, sub = start(ros, make_bridge, serial__port=device.link, time_source='device',
                      device_time__state_file=str(path))
    boot_ns = time.monotonic_ns() - 3_000_000_000
    true_ns = {}

    def send(first: int, n: int) -> None:
        for i in range(first, first + n):
            true_ns[i] = time.time_ns()
            device.write(b'{"accel":{"x":%d},"t":%d}\n' % (
                i, (time.monotonic_ns() - boot_ns) // 1000))
            time.sleep(0.005)
        assert wait_until(lambda: len(sub) and sub.messages[-1].linear_acceleration.x
                          == first + n - 1, 10)
    send(0, 500)                                 # 2.5 s: long enough for a fitted skew
    assert ros.change_state(NODE, 'deactivate')
    entries = json.loads(path.read_text())['devices']
    key = f'serial {device.link}'
    assert list(entries) == [key]
    kept = node._stream.stamper
    assert ros.change_state(NODE, 'cleanup') and ros.change_state(NODE, 'configure')
    assert f'continued the device clock of {key} from {path}' in capfd.readouterr().err
    restored = node._stream.stamper
    assert restored is not kept and restored.offset_s == kept.offset_s
    assert restored.skew_ppm == kept.skew_ppm is not None
    assert ros.change_state(NODE, 'activate')
    sub.clear()
    send(500, 200)
    errors_ms = [(stamp_ns(m) - true_ns[int(m.linear_acceleration.x)]) * 1e-6
                 for m in sub.messages]
    assert restored.resyncs == 0 and max(map(abs, errors_ms)) < 2.0, max(errors_ms, key=abs)
    assert ros.change_state(NODE, 'shutdown')            # writes the file once more
    assert json.loads(path.read_text())['devices'][key]['last_sample_ns'] > \
        entries[key]['last_sample_ns']
