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

"""/diagnostics at 1 Hz: OK, WARN (stale, slow) and ERROR (device lost), read by a subscriber."""

import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from harness import probe_until_received, reading_line, wait_until
import pytest
from sensor_msgs.msg import Imu

NODE = 'hardware_interface'
KEYS = {'transport', 'device', 'lifecycle state', 'connected', 'messages received',
        'messages published', 'messages dropped', 'bytes discarded', 'rate (Hz)',
        'last message age (s)', 'reconnects'}


class Writer:
    """The device sending at a rate on its own thread, until stopped."""

    def __init__(self, device, rate):
        self.device, self.period = device, 1.0 / rate
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        i = 0
        next_at = time.monotonic()
        while not self._stop.is_set():
            try:
                self.device.write(reading_line(i) + b'\n', timeout=1)
            except (OSError, TimeoutError):
                return
            i += 1
            next_at += self.period
            self._stop.wait(max(0.0, next_at - time.monotonic()))

    def stop(self):
        self._stop.set()
        self._thread.join()


@pytest.fixture
def diag(ros):
    return ros.subscribe(DiagnosticArray, '/diagnostics')


def latest(diag):
    msg = diag.messages[-1].status[0]
    return msg.level, msg.message, {kv.key: kv.value for kv in msg.values}


def wait_level(diag, level, timeout=6.0):
    start = len(diag)
    assert wait_until(lambda: any(m.status[0].level == level for m in diag.messages[start:]),
                      timeout), [m.status[0].message for m in diag.messages[start:]]
    return next(m.status[0] for m in diag.messages[start:] if m.status[0].level == level)


def test_ok_then_stale_then_slow_then_error(ros, device, make_bridge, diag):
    make_bridge(serial__port=device.link, diagnostics__stale_timeout_s=0.5,
                diagnostics__expected_rate_hz=100.0, diagnostics__hardware_id='esp32-test')
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert probe_until_received(lambda: device.write(reading_line(-1) + b'\n'), sub)
    device.write(b'not json at all {x}\n')

    writer = Writer(device, 100)
    try:
        ok = wait_level(diag, DiagnosticStatus.OK)
    finally:
        writer.stop()
    values = {kv.key: kv.value for kv in ok.values}
    assert KEYS <= set(values), KEYS - set(values)
    assert ok.hardware_id == 'esp32-test'
    assert values['transport'] == 'serial' and values['device'] == device.link
    assert values['connected'] == 'true' and int(values['messages published']) > 0
    assert values['parse errors: not_json'] == '1' and values['messages dropped'] == '1'
    assert 'publishing at' in ok.message

    stale = wait_level(diag, DiagnosticStatus.WARN)      # the writer stopped
    assert 'no message for' in stale.message

    writer = Writer(device, 10)                           # 10 Hz, far below 100 +- 20 %
    try:
        assert wait_until(lambda: 'below the expected' in latest(diag)[1], 8), latest(diag)
    finally:
        writer.stop()
    assert latest(diag)[0] == DiagnosticStatus.WARN

    device.close()                                       # unplug
    lost = wait_level(diag, DiagnosticStatus.ERROR)
    assert 'link down' in lost.message
    assert {kv.key: kv.value for kv in lost.values}['connected'] == 'false'
    assert ros.get_state(NODE) == 'active'


def test_inactive_is_ok_and_says_so(ros, device, make_bridge, diag):
    make_bridge(serial__port=device.link)
    assert ros.change_state(NODE, 'configure')
    status = wait_level(diag, DiagnosticStatus.OK)
    assert status.message.startswith('inactive')
    assert status.hardware_id == f'serial:{device.link}'


def test_broker_lost_is_an_error(ros, broker, make_bridge, diag):
    make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=broker.port)
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    status = wait_level(diag, DiagnosticStatus.WARN)        # active, nothing sent yet: stale
    values = {kv.key: kv.value for kv in status.values}
    assert values['broker'] == f'tcp://127.0.0.1:{broker.port}'
    assert values['last message age (s)'] == 'never'
    broker.stop()
    lost = wait_level(diag, DiagnosticStatus.ERROR)
    assert 'link down' in lost.message
    assert ros.get_state(NODE) == 'active'
