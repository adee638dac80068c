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
Gyro bias through the node: ``~/calibrate``, ``gyro_bias``, the file, tracking, the topic.

A simulated board (``imu_bridge.simulator``) plays on a pty in real time, still or turning about
a level axis, with a known bias and noise; what is checked is what a real subscriber receives on
``imu_data``, ``~/gyro_bias`` and ``/diagnostics`` and what the services answer.
"""

import math
import statistics
import subprocess
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
from harness import bridge_command, end_process, quiet, REPO, wait_until
from imu_bridge.calibration_file import read_calibration, StoredCalibration, write_calibration
from imu_bridge.device_clock import Stamper
from imu_bridge.gyro_bias import BiasTracker, Calibration, STANDARD_GRAVITY as G
from imu_bridge.gyro_bias_node import BIAS_QOS, CalibrationWindow
from imu_bridge.imu_parser import ImuReading
from imu_bridge.imu_stream import ImuStream
from imu_bridge.messages import ImuMessageBuilder
from imu_bridge.simulator import Board, Player, Schedule
import pytest
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

NODE = 'hardware_interface'
BIAS = (0.021, -0.013, 0.0072)          # rad/s, a few hundredths as MEMS gyros have
GYRO_NOISE = 0.002                      # rad/s
ACCEL_NOISE = 0.02                      # m/s^2
RATE = 100.0


def still_board(bias=BIAS, **kwargs) -> Board:
    return Board(None, motion='still', gyro_bias=bias, gyro_noise=GYRO_NOISE,
                 accel_noise=ACCEL_NOISE, **kwargs)


class Playing:
    """A board that plays on the pty until stopped (a context manager)."""

    def __init__(self, device, board: Board, seconds: float = 0.0) -> None:
        self.player = Player(Schedule(board, RATE, seconds=seconds), device)

    def __enter__(self) -> 'Playing':
        self.player.start()
        return self

    def __exit__(self, *exc) -> None:
        self.player.stop()
        assert self.player.error is None, self.player.error

    def join(self, timeout: float = 30.0) -> None:
        assert self.player.join(timeout), 'the simulated board did not finish'


def calibrate_client(ros):
    """
    Make the ``~/calibrate`` client before the lifecycle ones, so it is matched when they are.

    A calibration must not be asked for twice, so its answer must not be lost to discovery
    (see ``RosHarness._lifecycle_ready``).
    """
    ros._client_for(Trigger, f'/{NODE}/calibrate')


def call(ros, srv_type, name: str, request, timeout: float = 30.0):
    """Call a service of the node; return a future (answered on the harness's executor)."""
    client = ros._client_for(srv_type, name)
    assert client.wait_for_service(timeout_sec=10.0), f'{name} did not appear'
    future = client.call_async(request)
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    return future, done


def calibrate(ros, timeout: float = 30.0) -> Trigger.Response:
    future, done = call(ros, Trigger, f'/{NODE}/calibrate', Trigger.Request())
    assert done.wait(timeout), '~/calibrate did not answer'
    return future.result()


def get_bias_parameter(ros, timeout: float = 15.0):
    request = GetParameters.Request(names=['gyro_bias'])
    response = ros.call(GetParameters, f'/{NODE}/get_parameters', request, timeout,
                        repeat=True)
    value = response.values[0]
    assert value.type == ParameterType.PARAMETER_DOUBLE_ARRAY
    return tuple(value.double_array_value)


def bias_topic(ros):
    """Subscribe to ``~/gyro_bias`` as a late joiner does (transient local, depth 1)."""
    return ros.subscribe(Vector3Stamped, f'/{NODE}/gyro_bias', BIAS_QOS)


def last_vector(collector):
    v = collector.messages[-1].vector
    return (v.x, v.y, v.z)


def our_status(collector):
    """Return the latest status of the node on /diagnostics, or None."""
    for array in reversed(collector.messages):
        for status in array.status:
            if status.name.startswith(f'{NODE}:'):
                return status
    return None


def values_of(status: DiagnosticStatus):
    return {kv.key: kv.value for kv in status.values}


def start(ros, make_bridge, device, **params):
    node = make_bridge(serial__port=device.link, **params)
    calibrate_client(ros)
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    return node


def parse_response_bias(message: str):
    """Read ``gyro bias x +0.02100 y ... rad/s from N samples (stddev a b c rad/s)``."""
    words = message.split()
    bias = tuple(float(words[words.index(axis) + 1]) for axis in ('x', 'y', 'z'))
    samples = int(words[words.index('from') + 1])
    at = words.index('(stddev')
    stddev = tuple(float(w) for w in words[at + 1:at + 4])
    return bias, samples, stddev


def close(a, b, tolerance: float) -> bool:
    return all(abs(x - y) <= tolerance for x, y in zip(a, b))


# -- calibrate ------------------------------------------------------------------------------
def test_a_still_board_is_calibrated_and_imu_data_is_bias_free(ros, device, make_bridge):
    bridge = start(ros, make_bridge, device, calibration__duration_s=3.0)
    poll = bridge._gyro_bias._timer
    assert poll.is_canceled(), 'the calibration poll runs with no calibration to poll'
    sub = ros.subscribe(Imu, 'imu_data')
    with Playing(device, still_board()):
        assert wait_until(lambda: len(sub) > 10, 10), 'no imu_data'
        assert abs(statistics.fmean(m.angular_velocity.x for m in sub.messages) - BIAS[0]) \
            < 0.005, 'before the calibration the bias is published'
        response = calibrate(ros)
        assert response.success, response.message
        bias, n_cal, stddev_cal = parse_response_bias(response.message)
        assert close(bias, BIAS, 0.001), response.message
        assert get_bias_parameter(ros) == pytest.approx(bias, abs=1e-5)
        assert poll.is_canceled(), 'the poll outlived the calibration'
        sub.clear()
        # 2 s of samples, every one published after the bias was set.
        assert wait_until(lambda: len(sub) >= 2 * RATE + 10, 15)
    for axis, name in enumerate('xyz'):
        # The first few may have been published before the bias was set, and be in flight.
        rates = [getattr(m.angular_velocity, name) for m in sub.messages[10:10 + int(2 * RATE)]]
        mean = statistics.fmean(rates)
        # The standard error of the mean of (sample - estimated bias): the window's own noise
        # and the estimate's, which came from n_cal samples of the same noise.
        se = math.sqrt(statistics.variance(rates) / len(rates) + stddev_cal[axis] ** 2 / n_cal)
        assert abs(mean) <= 3 * se, f'{name}: mean {mean:.2e} rad/s, 3 SE {3 * se:.2e}'


def test_a_moving_board_is_refused_and_the_bias_stays(ros, device, make_bridge):
    start(ros, make_bridge, device, calibration__duration_s=2.0, gyro_bias=[0.01, 0.0, 0.0])
    topic = bias_topic(ros)
    assert wait_until(lambda: len(topic), 10)
    # Turning about a level axis: gravity turns in the body frame.
    with Playing(device, still_board(rotate=(0.4, 0.0, 0.0))):
        response = calibrate(ros)
    assert not response.success
    assert response.message.startswith('refused: moving'), response.message
    assert get_bias_parameter(ros) == (0.01, 0.0, 0.0)
    assert last_vector(topic) == (0.01, 0.0, 0.0) and len(topic) == 1


def test_calibrate_while_inactive_is_refused_with_a_reason(ros, device, make_bridge):
    make_bridge(serial__port=device.link)
    calibrate_client(ros)
    assert ros.change_state(NODE, 'configure')
    response = calibrate(ros)
    assert not response.success
    assert 'not active' in response.message, response.message


def test_services_and_diagnostics_answer_while_a_calibration_runs(ros, device, make_bridge):
    start(ros, make_bridge, device, calibration__duration_s=6.0)
    diagnostics = ros.subscribe(DiagnosticArray, '/diagnostics')
    with Playing(device, still_board()):
        future, done = call(ros, Trigger, f'/{NODE}/calibrate', Trigger.Request())
        assert wait_until(lambda: (our_status(diagnostics) is not None and values_of(
            our_status(diagnostics)).get('calibrating') == 'yes'), 10), \
            '/diagnostics did not report the running calibration'
        assert ros.get_state(NODE) == 'active'
        assert get_bias_parameter(ros) == (0.0, 0.0, 0.0)
        second = calibrate(ros)
        assert not second.success and 'already running' in second.message, second.message
        assert not done.is_set(), 'the calibration ended before the other calls were answered'
        assert done.wait(30)
    assert future.result().success, future.result().message


# -- the file -------------------------------------------------------------------------------
def test_the_file_is_written_and_read_at_the_next_configure(ros, device, make_bridge, tmp_path):
    path = tmp_path / 'calib' / 'gyro.yaml'
    path.parent.mkdir()
    node = start(ros, make_bridge, device, calibration__duration_s=2.0,
                 calibration__file=str(path))
    with Playing(device, still_board()):
        response = calibrate(ros)
    assert response.success and str(path) in response.message, response.message
    stored = read_calibration(path)
    assert close(stored.gyro_bias, BIAS, 0.001) and stored.samples > 100
    assert stored.frame_id == 'imu_link' and stored.calibrated_at is not None
    assert stored.axes == ('+x', '+y', '+z')
    assert ros.change_state(NODE, 'deactivate') and ros.change_state(NODE, 'cleanup')
    node.set_parameters([Parameter('gyro_bias', value=[0.0, 0.0, 0.0])])
    assert ros.change_state(NODE, 'configure')
    assert get_bias_parameter(ros) == pytest.approx(stored.gyro_bias, abs=1e-12)
    values = values_of(_status(node))
    assert values['calibrated'] == 'from file'
    assert values['calibration age (s)'] != 'never'


def test_a_file_taken_under_other_axes_is_not_applied(ros, device, make_bridge, tmp_path):
    upright = tmp_path / 'upright.yaml'
    write_calibration(upright, StoredCalibration(BIAS, axes=('+x', '+y', '+z')))
    old = tmp_path / 'old.yaml'                     # written before the axes were kept
    old.write_text('gyro_bias: [0.021, -0.013, 0.0072]\n')
    node = make_bridge(serial__port=device.link, axes=['x', '-y', '-z'],
                       gyro_bias=[0.001, 0.0, 0.0])
    for path in (upright, old):
        node.set_parameters([Parameter('calibration.file', value=str(path))])
        assert ros.change_state(NODE, 'configure')
        assert get_bias_parameter(ros) == (0.001, 0.0, 0.0), path
        assert values_of(_status(node))['calibrated'] == 'from parameter'
        assert ros.change_state(NODE, 'cleanup')
    node.set_parameters([Parameter('axes', value=['x', 'y', 'z'])])
    assert ros.change_state(NODE, 'configure')      # the old file under the identity: as before
    assert get_bias_parameter(ros) == BIAS
    assert values_of(_status(node))['calibrated'] == 'from file'


def test_the_file_name_may_start_with_home(ros, device, make_bridge, tmp_path, monkeypatch):
    monkeypatch.setenv('HOME', str(tmp_path))
    (tmp_path / 'gyro.yaml').write_text('gyro_bias: [0.021, -0.013, 0.0072]\n')
    node = make_bridge(serial__port=device.link, calibration__file='~/gyro.yaml')
    assert ros.change_state(NODE, 'configure')
    assert get_bias_parameter(ros) == BIAS
    assert values_of(_status(node))['calibrated'] == 'from file'


def _status(node) -> DiagnosticStatus:
    from imu_bridge.config import DiagnosticsSettings
    from imu_bridge.diagnostics import status
    return status(node.health(), 'x', 'x', DiagnosticsSettings('x', 1.0, 0.0, 0.2))


def test_the_file_survives_a_process_restart(ros, device, tmp_path):
    path = tmp_path / 'gyro.yaml'
    args = ('-p', f'serial.port:={device.link}', '-p', f'calibration.file:={path}',
            '-p', 'calibration.duration_s:=2.0')
    outputs = []
    calibrate_client(ros)
    for run in range(2):
        proc = subprocess.Popen(bridge_command(*args), env=ros.env, cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert ros.change_state(NODE, 'configure', timeout=30)
            if run == 0:
                assert ros.change_state(NODE, 'activate')
                with Playing(device, still_board()):
                    response = calibrate(ros)
                assert response.success, response.message
                found, _, _ = parse_response_bias(response.message)
            else:
                topic = bias_topic(ros)
                assert wait_until(lambda: len(topic), 10), 'no ~/gyro_bias'
                assert last_vector(topic) == pytest.approx(found, abs=1e-5)
                assert get_bias_parameter(ros) == pytest.approx(found, abs=1e-5)
        finally:
            outputs.append(end_process(proc))
    assert close(read_calibration(path).gyro_bias, BIAS, 0.001), outputs


def test_a_corrupt_file_gives_one_warning_and_configure_goes_on(ros, device, tmp_path):
    path = tmp_path / 'gyro.yaml'
    path.write_text('gyro_bias: [1, 2\n  - what\n')
    proc = subprocess.Popen(
        bridge_command('-p', f'serial.port:={device.link}', '-p', f'calibration.file:={path}',
                       '-p', 'gyro_bias:=[0.01, 0.02, 0.03]'),
        env=ros.env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert ros.change_state(NODE, 'configure', timeout=30)
        topic = bias_topic(ros)
        assert wait_until(lambda: len(topic), 10), 'no ~/gyro_bias'
        assert last_vector(topic) == (0.01, 0.02, 0.03)
    finally:
        out = end_process(proc)
    warnings = [line for line in out.splitlines() if 'WARN' in line and str(path) in line]
    assert len(warnings) == 1, out


# -- on activate, tracking, the parameter ---------------------------------------------------
def test_calibration_on_activate_and_the_warn_until_then(ros, device, make_bridge):
    node = make_bridge(serial__port=device.link, calibration__on_activate=True,
                       calibration__duration_s=1.5)
    calibrate_client(ros)
    topic = bias_topic(ros)
    diagnostics = ros.subscribe(DiagnosticArray, '/diagnostics')
    assert ros.change_state(NODE, 'configure')
    assert wait_until(lambda: our_status(diagnostics) is not None, 10)
    status = our_status(diagnostics)
    assert status.level == DiagnosticStatus.WARN and 'not calibrated' in status.message
    values = values_of(status)
    assert values['calibrated'] == 'no' and values['calibration age (s)'] == 'never'
    assert values['gyro bias (rad/s)'] == '+0.00000 +0.00000 +0.00000'
    sub = ros.subscribe(Imu, 'imu_data')
    with Playing(device, still_board()):
        assert ros.change_state(NODE, 'activate')
        assert wait_until(lambda: len(topic) and close(last_vector(topic), BIAS, 0.001), 15), \
            'on_activate did not calibrate'
        assert len(sub) > 0, 'publishing did not go on while calibrating'
    assert wait_until(lambda: values_of(our_status(diagnostics))['calibrated'] == 'yes', 5)
    status = our_status(diagnostics)
    assert 'not calibrated' not in status.message
    assert get_bias_parameter(ros) == pytest.approx(last_vector(topic), abs=1e-5)
    assert values_of(_status(node))['calibration age (s)'] != 'never'


class _Recorder:
    """A logger that keeps what it was told (rclpy's refuses one call site for two levels)."""

    def __init__(self) -> None:
        self.lines = []

    def __getattr__(self, level):
        return lambda message, **kwargs: self.lines.append((level, message))


def test_on_activate_warns_once_for_its_refusals_and_counts_them(ros, device, make_bridge):
    node = make_bridge(serial__port=device.link, calibration__on_activate=True,
                       calibration__duration_s=0.6)
    calibrate_client(ros)
    assert ros.change_state(NODE, 'configure')
    log = node._gyro_bias._log = _Recorder()

    def refused():
        return int(values_of(_status(node))['automatic calibrations refused'])
    assert ros.change_state(NODE, 'activate')          # no board: too few samples, again
    assert wait_until(lambda: refused() >= 2, 15)
    warnings = [m for level, m in log.lines if level == 'warning']
    assert len(warnings) == 1 and 'too few samples' in warnings[0], warnings
    with Playing(device, still_board()):
        assert wait_until(lambda: values_of(_status(node))['calibrated'] == 'yes', 30)
    assert refused() == 0
    done = [m for level, m in log.lines if level == 'info' and m.startswith('gyro bias')]
    assert len(done) == 1 and 'refused automatic attempts' in done[0], done
    assert len([m for level, m in log.lines if level == 'warning']) == 1


def test_on_activate_waits_until_reading_starts_for_a_subscriber(ros, device, make_bridge):
    """qos.wait_for_subscriber: a window opened at activate would only see too few samples."""
    node = make_bridge(serial__port=device.link, calibration__on_activate=True,
                       calibration__duration_s=1.0, qos__wait_for_subscriber=True)
    calibrate_client(ros)
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert node._waiting.waiting_s() is not None, 'a subscriber was there already'
    assert node._gyro_bias._window is None              # not before reading starts
    with Playing(device, still_board()):
        ros.subscribe(Imu, 'imu_data')                  # heard: reading starts, then the window
        assert wait_until(lambda: values_of(_status(node))['calibrated'] == 'yes', 30)
    assert values_of(_status(node))['automatic calibrations refused'] == '0'


def test_calibrate_takes_over_an_automatic_window(ros, device, make_bridge):
    node = make_bridge(serial__port=device.link, calibration__on_activate=True,
                       calibration__duration_s=5.0)
    calibrate_client(ros)
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert node._gyro_bias._window is not None         # on_activate's, with no samples
    with Playing(device, still_board()):
        response = calibrate(ros)
    assert response.success, response.message
    assert close(parse_response_bias(response.message)[0], BIAS, 0.001), response.message


def test_tracking_follows_a_drift_while_still_and_holds_while_moving(ros, device, make_bridge):
    # alpha 0.02 at 100 Hz: a time constant of 0.5 s, a lag of drift * 0.5 s.
    node = start(ros, make_bridge, device, calibration__track_when_still=True,
                 calibration__track_alpha=0.02)
    topic = bias_topic(ros)
    sub = ros.subscribe(Imu, 'imu_data')
    drift = (0.0, 0.0, 0.01)                # rad/s per second
    with Playing(device, still_board(bias=(0.01, 0.0, 0.0), gyro_drift=drift), 5.0) as play:
        play.join()
    assert wait_until(lambda: close(node._stream.gyro_bias, (0.01, 0.0, 0.05), 0.01), 5), \
        node._stream.gyro_bias
    assert wait_until(lambda: close(last_vector(topic), node._stream.gyro_bias, 0.005), 5)
    assert len(topic) >= 3, 'the tracked bias was not published as it changed'
    assert wait_until(lambda: quiet(sub, 0.3), 5)
    held = node._stream.gyro_bias
    moving = Board(None, motion='still', rotate=(0.5, 0.0, 0.0), gyro_bias=held,
                   gyro_noise=GYRO_NOISE, accel_noise=ACCEL_NOISE)
    received = len(sub)
    with Playing(device, moving, 2.0) as play:
        play.join()
    assert wait_until(lambda: len(sub) >= received + 150, 10)
    assert node._stream.gyro_bias == held


class Feeding:
    """Samples handed to the stream as the reader thread would, 100 a second, until stopped."""

    def __init__(self, stream, reading: ImuReading) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(stream, reading), daemon=True)

    def _run(self, stream, reading) -> None:
        while not self._stop.wait(1.0 / RATE):      # the pace of a board, not a wait
            stream.publish([reading], time.time_ns())

    def __enter__(self) -> 'Feeding':
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def test_tracking_compares_with_the_measured_gravity(ros, device, make_bridge, tmp_path):
    """An accelerometer 0.15 m/s^2 off standard gravity (the tracker allows 0.1); a restart."""
    path = tmp_path / 'gyro.yaml'
    node = start(ros, make_bridge, device, calibration__track_when_still=True,
                 calibration__duration_s=1.0, calibration__file=str(path))
    heavy = ImuReading((0.0, 0.0, G + 0.15), BIAS, None)
    with Feeding(node._stream, heavy):
        assert wait_until(lambda: node._stream.published >= 20, 10)
        assert values_of(_status(node))['tracking samples accepted'] == '0'
        response = calibrate(ros)
        assert response.success, response.message
        assert wait_until(
            lambda: int(values_of(_status(node))['tracking samples accepted']) > 0, 10)
    assert read_calibration(path).gravity == pytest.approx(G + 0.15, abs=1e-9)
    for transition in ('deactivate', 'cleanup', 'configure', 'activate'):
        assert ros.change_state(NODE, transition)
    assert values_of(_status(node))['tracking samples accepted'] == '0'
    with Feeding(node._stream, heavy):
        assert wait_until(
            lambda: int(values_of(_status(node))['tracking samples accepted']) > 0, 10)


def test_gyro_bias_is_applied_while_active(ros, device, make_bridge):
    node = start(ros, make_bridge, device)
    topic = bias_topic(ros)
    sub = ros.subscribe(Imu, 'imu_data')
    assert wait_until(lambda: len(topic), 10)
    result = node.set_parameters([Parameter('gyro_bias', value=list(BIAS))])[0]
    assert result.successful, result.reason
    assert wait_until(lambda: len(topic) >= 2, 5)
    assert last_vector(topic) == BIAS
    with Playing(device, still_board()):
        assert wait_until(lambda: len(sub) >= 50, 10)
    for name in 'xyz':
        assert abs(statistics.fmean(getattr(m.angular_velocity, name) for m in sub.messages)) \
            < 0.002
    assert values_of(_status(node))['calibrated'] == 'from parameter'
    refused = node.set_parameters([Parameter('gyro_bias', value=[0.0, math.nan, 0.0])])[0]
    assert not refused.successful and 'finite' in refused.reason


# -- the per-sample part, without ROS transport ---------------------------------------------
def test_the_window_counts_samples_as_they_arrive_whatever_their_stamps():
    """The host clock stepped back an hour: the stamps are long before the window started."""
    now = [1000.0]
    window = CalibrationWindow(Calibration(3.0, start_s=now[0]), clock=lambda: now[0])
    stamp = 1.7e9 - 3600.0          # received on the same (stepped) clock, at once
    for i in range(100):
        window.add((0.01, 0.0, 0.0), (0.0, 0.0, G), stamp + i / RATE, stamp + i / RATE)
        now[0] += 1.0 / RATE
        assert window.finish(now[0]) is None
    now[0] += 2.5
    window.add((9.0, 0.0, 0.0), (0.0, 0.0, G), stamp, stamp)   # after the window: not counted
    result = window.finish(now[0])
    assert result.ok and result.samples == 100, result.reason
    assert window.finish(now[0] + 1.0) is None                 # judged once


def test_the_window_does_not_count_a_backlog_stamped_long_before_it_arrived():
    """A kept MQTT session's backlog at activate: samples of seconds ago, maybe moving."""
    now = [50.0]
    window = CalibrationWindow(Calibration(3.0, start_s=now[0]), clock=lambda: now[0])
    receive = 1.7e9
    for i in range(200):                        # 2 s of backlog, from 30 s ago, in one burst
        window.add((0.5, 0.0, 0.0), (0.0, 0.0, G), receive - 30.0 + i / RATE, receive)
    now[0] += 0.1
    for i in range(60):                         # then fresh batches of ten: 0.1 s old at most
        now[0] += 0.01
        window.add((0.01, 0.0, 0.0), (0.0, 0.0, G), receive + (i - 9 - i % 10) / RATE,
                   receive + (i - i % 10) / RATE)
    result = window.finish(now[0] + 3.0)
    assert result.samples == 60 and result.bias[0] == pytest.approx(0.01), result


def batches_into(window, now, rate_hz, batch, first, count, sample):
    """Feed samples ``first`` to ``first + count`` in batches, each sent after its last sample."""
    for i in range(first, first + count, batch):
        now[0] = 100.0 + (i + batch) / rate_hz
        receive = 1.7e9 + (i + batch) / rate_hz
        for j in range(i, i + batch):
            window.add(*sample(j / rate_hz), receive - (i + batch - 1 - j) / rate_hz, receive)


def test_a_long_batch_counts_whole_and_keeps_its_spacing():
    """
    10 Hz in batches of 20 (2 s each) into a 6 s window; 100 Hz in batches of 100, tilting.

    By arrival, a batch's samples all fell in one part of the window: the tilt check, with
    fewer than 6 parts, could not tell, and a 0.03 rad/s tilt was stored as bias. By a fixed
    1 s age, the older half of each long batch was left out: too few samples, every time.
    """
    still = lambda t: ((0.01, 0.0, 0.0), (0.0, 0.0, G))     # noqa: E731
    now = [100.0]
    window = CalibrationWindow(Calibration(6.0, start_s=now[0]), clock=lambda: now[0])
    batches_into(window, now, 10.0, 20, 0, 40, still)           # taken 100.1 to 104 s
    assert window.finish(106.2) is None     # the batch with the window's last samples: due
    batches_into(window, now, 10.0, 20, 40, 20, still)          # 104.1 to 106 s, sent at 106 s
    result = window.finish(108.0)
    assert result.ok and result.samples == 59, result.reason   # 100.1 to 105.9 s

    def tilting(t):
        angle = 0.03 * t
        return (0.03, 0.0, 0.0), (0.0, G * math.sin(angle), G * math.cos(angle))
    now = [100.0]
    window = CalibrationWindow(Calibration(3.0, start_s=now[0]), clock=lambda: now[0])
    batches_into(window, now, 100.0, 100, 0, 400, tilting)
    result = window.finish(now[0] + 0.01)
    assert not result.ok and "gravity's direction turned at 0.03" in result.reason, result


def test_a_backlog_draining_slowly_delays_the_verdict_by_two_windows_at_most():
    """Batches 3.4 s old at their oldest (2 s long, late) still count; a backlog stops at 2."""
    now = [103.5]
    window = CalibrationWindow(Calibration(3.0, min_samples=2, start_s=100.0),
                               clock=lambda: now[0])
    window.add((0.01, 0.0, 0.0), (0.0, 0.0, G), 1.7e9 - 3.4, 1.7e9)        # taken at 100.1 s
    assert window.finish(106.1) is None     # the next batch, as late: due (a window's wait: not)
    now[0] = 106.2
    window.add((0.01, 0.0, 0.0), (0.0, 0.0, G), 1.7e9 - 3.3, 1.7e9)        # taken at 102.9 s
    now[0] = 110.0
    window.add((0.01, 0.0, 0.0), (0.0, 0.0, G), 1.7e9 - 9.9, 1.7e9)        # at 100.1 s too
    result = window.finish(109.1)
    assert result is not None and result.samples == 3, result


class _Publisher:
    def __init__(self) -> None:
        self.sent = []

    def publish(self, data) -> None:
        self.sent.append(deserialize_message(data, Imu))


class _Window:
    def __init__(self) -> None:
        self.samples = []

    def add(self, gyro, accel, t_s, receive_s) -> None:
        self.samples.append((gyro, accel, t_s, receive_s))


def test_the_stream_feeds_si_values_and_publishes_them_less_the_bias():
    builder = ImuMessageBuilder('imu_link', accel_units='g', gyro_units='deg/s',
                                axes=['y', 'x', '-z'])
    pub = _Publisher()
    stream = ImuStream(pub, builder, Stamper('receive', None), None, gyro_bias=BIAS)
    window = _Window()
    stream.calibration = window
    reading = ImuReading((0.0, 0.0, -1.0), (10.0, 20.0, 30.0), None)
    stream.publish([reading], 5_000_000_000)
    d = math.pi / 180
    gyro, accel, t_s, receive_s = window.samples[0]
    assert gyro == pytest.approx((20 * d, 10 * d, -30 * d))       # after units and axes
    assert accel == pytest.approx((0.0, 0.0, 9.80665)) and t_s == receive_s == 5.0
    out = pub.sent[0].angular_velocity
    assert (out.x, out.y, out.z) == pytest.approx(tuple(g - b for g, b in zip(gyro, BIAS)))
    assert deserialize_message(builder.serialized(reading, 1), Imu).angular_velocity == \
        builder.fill(reading, 1).angular_velocity


def test_each_sample_is_published_less_the_bias_tracked_up_to_it():
    pub = _Publisher()
    builder = ImuMessageBuilder('imu_link', gyro_units='deg/s', axes=('y', 'x', '-z'))
    stream = ImuStream(pub, builder, Stamper('receive', None), None)
    stream.tracker = BiasTracker((0.0, 0.0, 0.0), alpha=0.5)
    d = math.pi / 180
    still = ImuReading((0.0, 0.0, -9.80665), (0.0, 0.5, 0.0), None)     # 0.5 deg/s on x out
    stream.publish([still, still, still], 1)
    # First sample: no previous one, not steady; then the bias halves the gap each time.
    got = [m.angular_velocity.x for m in pub.sent]
    assert got == pytest.approx([0.5 * d, 0.25 * d, 0.125 * d])
    assert stream.gyro_bias == pytest.approx((0.375 * d, 0.0, 0.0))
    assert all(m.angular_velocity.y == m.angular_velocity.z == 0.0 for m in pub.sent)
    assert all(m.linear_acceleration.z == pytest.approx(9.80665) for m in pub.sent)
    stream.set_gyro_bias((0.1, 0.2, 0.3))
    assert stream.gyro_bias == (0.1, 0.2, 0.3)
    moving = ImuReading((0.0, 0.0, -9.80665), (90.0, 0.0, 0.0), None)  # not steady: held
    stream.publish([moving], 2)
    out = pub.sent[-1].angular_velocity
    assert (out.x, out.y, out.z) == pytest.approx((-0.1, 90 * d - 0.2, -0.3))
    stream.tracker = None            # tracking ends: the bias it held stays in use
    stream.publish([moving], 3)
    assert pub.sent[-1].angular_velocity == pub.sent[-2].angular_velocity
    assert stream.gyro_bias == (0.1, 0.2, 0.3)


def test_the_simulator_drifts_its_bias_from_the_command_line():
    from imu_bridge.simulator import build_parser, schedules_from_args
    args = build_parser().parse_args(['--still', '--gyro-bias', '0.01,0,0',
                                      '--gyro-drift', '0,0,0.002'])
    board = schedules_from_args(args)[0].board
    board.start(0)
    gyro = board.reading(5_000_000_000)['gyro']
    assert (gyro['x'], gyro['y'], gyro['z']) == pytest.approx((0.01, 0.0, 0.01))


def test_a_link_that_comes_back_is_a_gap_for_the_tracker():
    pub = _Publisher()
    stream = ImuStream(pub, ImuMessageBuilder('imu_link'), Stamper('receive', None), None)
    stream.tracker = BiasTracker((0.0, 0.0, 0.0), alpha=0.5)
    still = ImuReading((0.0, 0.0, 9.80665), (0.01, 0.0, 0.0), None)
    stream.publish([still, still], 1)
    after_two = stream.gyro_bias
    assert after_two[0] == pytest.approx(0.005)
    stream.link_changed(False, 'lost')
    stream.publish([still], 2)                 # no gap seen yet: steady, the bias moves
    assert stream.gyro_bias[0] == pytest.approx(0.0075)
    stream.link_changed(True, 'back')
    stream.publish([still], 3)                 # the first sample after the gap is never steady
    assert stream.gyro_bias[0] == pytest.approx(0.0075)
    stream.publish([still], 4)
    assert stream.gyro_bias[0] == pytest.approx(0.00875)
