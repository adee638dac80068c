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

"""Untrusted input, through the serial path and the MQTT path: dropped, counted, stream goes on."""

from harness import MqttPublisher, probe_until_received, reading_line, wait_until
import pytest
from sensor_msgs.msg import Imu


NODE = 'hardware_interface'
MAX_LINE = 1 << 20
GOOD = reading_line(0)[:-1]     # ...,"Temp":30  (a valid object lacks only its final brace)

# name, bytes sent as one serial line / one MQTT payload, the counter that must go up
CASES = [
    ('not JSON', b'{this is not json}', 'not_json'),
    ('invalid UTF-8', b'{"accel":{"x":1},"name":"\xff\xfe"}', 'encoding'),
    ('NaN', b'{"accel":{"x":NaN,"y":0,"z":9.8}}', 'not_finite'),
    ('Infinity', b'{"gyro":{"x":-Infinity}}', 'not_finite'),
    ('1e400', b'{"accel":{"x":1e400}}', 'not_finite'),
    ('true for a number', b'{"accel":{"x":true,"y":0,"z":9.8}}', 'wrong_type'),
    ('number as a string', b'{"accel":{"x":"0.5","y":0,"z":9.8}}', 'wrong_type'),
    ('accel is a list', b'{"accel":[0.1,0.2,9.8]}', 'wrong_type'),
    ('accel is a number', b'{"accel":9.8}', 'wrong_type'),
    ('Temp is an object', b'{"Temp":{"c":40}}', 'wrong_type'),
    ('NUL inside', b'{"accel":{"x":\x001}}', 'not_json'),
    ('deeply nested', b'{"a":' + b'[' * 100_000 + b']' * 100_000 + b'}', 'too_deep'),
]
MQTT_ONLY = [
    ('empty payload', b'', 'empty'),
    ('a batch of one number', b'[7]', 'not_object'),
    ('a batch too large', b'[' + b','.join([b'{}'] * 101) + b']', 'batch_too_large'),
    ('JSON string', b'"accel"', 'not_object'),
    ('16 MB payload', b'{"x":"' + b'7' * (16 << 20) + b'"}', 'oversize'),
]


def counts(hw) -> dict:
    out = dict(hw.counters.parse_errors)
    out['oversize'] = hw.counters.oversize
    out['overflow'] = hw.framer.overflows
    out['discarded'] = hw.framer.bytes_discarded
    return out


def delta(before: dict, after: dict) -> dict:
    return {k: after.get(k, 0) - before.get(k, 0) for k in set(before) | set(after)
            if after.get(k, 0) != before.get(k, 0)}


@pytest.fixture
def serial_bridge(ros, device, make_bridge):
    node = make_bridge(serial__port=device.link, max_line_bytes=MAX_LINE)
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert probe_until_received(lambda: device.write(reading_line(-1) + b'\n'), sub)
    return node.hardware, sub, lambda data: device.write(data, timeout=20)


@pytest.fixture
def mqtt_bridge(ros, broker, make_bridge):
    node = make_bridge(transport='mqtt', mqtt__host='127.0.0.1', mqtt__port=broker.port,
                       max_line_bytes=MAX_LINE)
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    esp32 = MqttPublisher(broker.port)
    assert probe_until_received(lambda: esp32.send(reading_line(-1)), sub)
    yield node.hardware, sub, esp32.send
    esp32.close()


def check_stream_goes_on(hw, sub, send, cases, frame=lambda b: b):
    for seq, (name, payload, kind) in enumerate(cases, start=1):
        before = counts(hw)
        sub.clear()
        send(frame(payload))
        send(frame(reading_line(seq)))
        assert wait_until(lambda: float(seq) in sub.values(), 10), \
            f'{name}: the next good message did not arrive'
        assert sub.values() == [float(seq)], f'{name}: published something it should not'
        changed = delta(before, counts(hw))
        assert changed.get(kind) == 1, f'{name}: expected one {kind}, counters moved {changed}'


def test_serial_hostile_lines(serial_bridge):
    hw, sub, send = serial_bridge
    check_stream_goes_on(hw, sub, send, CASES, frame=lambda b: b + b'\n')


def test_serial_framing_faults(serial_bridge):
    hw, sub, send = serial_bridge
    before = counts(hw)
    send(b'[1,2,3]\n' + b'\n\n' + b'\x00\x00\x00' + reading_line(1) + b'\x00\r\n')
    send(reading_line(2) + b'\r\n')
    assert wait_until(lambda: sub.values()[-2:] == [1.0, 2.0], 5), sub.values()
    assert delta(before, counts(hw)).get('discarded', 0) >= len(b'[1,2,3]')
    # 16 MB without a newline: bounded by max_line_bytes, counted once, next line parses.
    send(b'{"junk":"' + b'x' * (16 << 20))
    assert wait_until(lambda: hw.framer.overflows == before['overflow'] + 1, 20)
    assert hw.framer.buffered == 0
    send(b'"}\n' + reading_line(3) + b'\n')
    assert wait_until(lambda: 3.0 in sub.values(), 10)
    assert hw.framer.buffered <= MAX_LINE


def test_mqtt_hostile_payloads(mqtt_bridge):
    hw, sub, send = mqtt_bridge
    check_stream_goes_on(hw, sub, send, CASES + MQTT_ONLY)


def test_mqtt_crlf_and_padding_parse(mqtt_bridge):
    hw, sub, send = mqtt_bridge
    sub.clear()
    send(b'  ' + reading_line(5) + b'\r\n')
    assert wait_until(lambda: sub.values() == [5.0], 5)
