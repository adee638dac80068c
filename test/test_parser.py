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

"""The shared parser: the seed's JSON in, a validated reading or a counted ParseError out."""

from harness import SEED_LINE
from imu_bridge.imu_parser import ImuReading, Message, parse_message, parse_reading, ParseError
import pytest


def test_seed_message():
    assert parse_reading(SEED_LINE) == ImuReading((0.037, -1.164, 9.775),
                                                  (-0.024, -0.014, -0.001), 41.01)


@pytest.mark.parametrize('text, expected', [
    (b'{"accel":{"x":1}}', ImuReading((1.0, 0.0, 0.0), (0.0, 0.0, 0.0), None)),
    (b'{"gyro":{"z":-2},"Temp":20}', ImuReading((0.0, 0.0, 0.0), (0.0, 0.0, -2.0), 20.0)),
    ('{"accel":{"x":1,"y":2,"z":3}}', ImuReading((1.0, 2.0, 3.0), (0.0, 0.0, 0.0), None)),
    (b' {"accel":{"x":1e-3}} \r\n', ImuReading((0.001, 0.0, 0.0), (0.0, 0.0, 0.0), None)),
    (b'{"accel":{"x":1},"extra":[1,2,{"deep":null}]}',
     ImuReading((1.0, 0.0, 0.0), (0.0, 0.0, 0.0), None)),
    (b'{"accel":null,"gyro":{"x":null}}', ImuReading((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None)),
    # Three finite floats whose sum overflows: the one-test fast path fails, the checked path
    # must still accept them.
    (b'{"accel":{"x":1e308,"y":1e308,"z":0.5}}',
     ImuReading((1e308, 1e308, 0.5), (0.0, 0.0, 0.0), None)),
    (b'{"gyro":{"x":-1.7e308,"y":0.0,"z":-1.7e308}}',
     ImuReading((0.0, 0.0, 0.0), (-1.7e308, 0.0, -1.7e308), None)),
])
def test_valid(text, expected):
    reading = parse_reading(text)
    assert reading == expected
    assert all(type(v) is float for v in reading.accel + reading.gyro)


@pytest.mark.parametrize('text, kind', [
    (b'', 'empty'),
    (b'   \r\n', 'empty'),
    (b'not json', 'not_json'),
    (b'{"accel":', 'not_json'),
    (b'[1, 2, 3]', 'not_object'),
    (b'"a string"', 'not_object'),
    (b'42', 'not_object'),
    (b'null', 'not_object'),
    (b'{"accel":{"x":"1.0"}}', 'wrong_type'),
    (b'{"accel":{"x":true}}', 'wrong_type'),
    (b'{"accel":{"x":false}}', 'wrong_type'),
    (b'{"accel":{"x":[1]}}', 'wrong_type'),
    (b'{"accel":[1,2,3]}', 'wrong_type'),
    (b'{"accel":5}', 'wrong_type'),
    (b'{"gyro":"fast"}', 'wrong_type'),
    (b'{"gyro":{},"Temp":"hot"}', 'wrong_type'),
    (b'{"gyro":{},"Temp":true}', 'wrong_type'),
    (b'{"accel":{"x":NaN}}', 'not_finite'),
    (b'{"accel":{"x":Infinity}}', 'not_finite'),
    (b'{"accel":{"x":-Infinity}}', 'not_finite'),
    (b'{"accel":{"x":1e400}}', 'not_finite'),
    (b'{"accel":{"x":-1e400}}', 'not_finite'),
    (b'{"accel":{"x":1' + b'0' * 400 + b'}}', 'not_finite'),
    (b'{"accel":{},"Temp":NaN}', 'not_finite'),
    # neither vector: no sample, not a zero one (which reads as free fall)
    (b'{}', 'no_imu_data'),
    (b'{"x":0,"y":0,"z":0}', 'no_imu_data'),
    (b'{"accel":null,"gyro":null,"Temp":20}', 'no_imu_data'),
    (b'{"Temp":20,"t":5}', 'no_imu_data'),
    (b'{"a":"\xff"}', 'encoding'),
    (b'\xc3\x28', 'encoding'),
    (b'[' * 100_000, 'too_deep'),
    (b'{"a":' + b'{"b":' * 50_000 + b'1' + b'}' * 50_001, 'too_deep'),
    (b'{"accel":{"x":\x001}}', 'not_json'),
    # the device time
    (b'{"accel":{},"t":-1}', 'bad_time'),
    (b'{"accel":{},"t":18446744073709551616}', 'bad_time'),      # 2**64
    (b'{"accel":{},"t":12.5}', 'wrong_type'),                    # a counter is an integer
    (b'{"accel":{},"t":1e6}', 'wrong_type'),
    (b'{"accel":{},"t":"123"}', 'wrong_type'),
    (b'{"accel":{},"t":true}', 'wrong_type'),
    (b'{"accel":{},"t":[1]}', 'wrong_type'),
    (b'{"accel":{},"t":NaN}', 'wrong_type'),
])
def test_refused(text, kind):
    with pytest.raises(ParseError) as info:
        parse_reading(text)
    assert info.value.kind == kind


# -- device time and batches ---------------------------------------------------------------------
def test_device_time_is_kept_in_its_units():
    assert parse_reading(b'{"accel":{"x":1},"t":4294967295}').device_time == 4294967295
    assert parse_reading(b'{"gyro":{},"ts":7}', time_field='ts').device_time == 7
    assert parse_reading(b'{"gyro":{},"ts":7}').device_time is None
    assert parse_reading(SEED_LINE).device_time is None


def test_device_time_beyond_a_wrapping_counter_is_refused():
    assert parse_reading(b'{"accel":{},"t":255}', time_limit=256).device_time == 255
    with pytest.raises(ParseError) as info:
        parse_reading(b'{"accel":{},"t":256}', time_limit=256)
    assert info.value.kind == 'bad_time'


def test_a_single_sample_message():
    assert parse_message(SEED_LINE) == Message([parse_reading(SEED_LINE)], [], False)


@pytest.mark.parametrize('text', [
    b'[{"accel":{"x":1},"t":10},{"accel":{"x":2},"t":20}]',
    b'{"samples":[{"accel":{"x":1},"t":10},{"accel":{"x":2},"t":20}]}',
    b'{"samples":[{"accel":{"x":1},"t":10},{"accel":{"x":2},"t":20}],"extra":1}',
])
def test_batches_keep_their_order(text):
    message = parse_message(text)
    assert message.batch
    assert message.refused == []
    assert [(r.accel[0], r.device_time) for r in message.readings] == [(1.0, 10), (2.0, 20)]


def test_bad_samples_in_a_batch_are_refused_alone():
    message = parse_message(b'[{"gyro":{},"t":1},{"accel":{"x":"no"}},7,{"gyro":{"z":NaN}},'
                            b'{"gyro":{},"t":-3},[{"t":4}],{"samples":[{"t":4}]},{"t":6},'
                            b'{"gyro":{},"t":5}]')
    assert [r.device_time for r in message.readings] == [1, 5]
    assert message.refused == ['wrong_type', 'not_object', 'not_finite', 'bad_time',
                               'not_object', 'wrong_type', 'no_imu_data']


@pytest.mark.parametrize('text, kind', [
    (b'[]', 'empty'),
    (b'{"samples":[]}', 'empty'),
    (b'{"samples":{"t":1}}', 'wrong_type'),
    (b'[{"t":1},', 'not_json'),
    (b'"x"', 'not_object'),
    (b'[' + b','.join([b'{}'] * 101) + b']', 'batch_too_large'),
])
def test_refused_messages(text, kind):
    with pytest.raises(ParseError) as info:
        parse_message(text)
    assert info.value.kind == kind


def test_batch_limit_is_a_parameter():
    batch = b'[' + b','.join([b'{"accel":{}}'] * 5) + b']'
    assert len(parse_message(batch, max_samples=5).readings) == 5
    with pytest.raises(ParseError):
        parse_message(batch, max_samples=4)
