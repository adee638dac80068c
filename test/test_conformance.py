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

"""REP-145 / REP-103 output: covariances, SI units, axis mapping, temperature, QoS profiles."""

import math
import time

from harness import (probe_and_settle, probe_until_received, reading_line, SEED_LINE, stamp_ns,
                     wait_until)
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, Temperature

NODE = 'hardware_interface'


def activate(ros, device, make_bridge, **params):
    node = make_bridge(serial__port=device.link, **params)
    sub = ros.subscribe(Imu, 'imu_data')
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert probe_and_settle(lambda line: device.write(line + b'\n'), sub, lambda: node.published)
    return node, sub


def one_message(device, sub, line=SEED_LINE):
    sub.clear()
    device.write(line + b'\n')
    assert sub.wait_count(1)
    return sub.messages[0]


def test_defaults_follow_rep145(ros, device, make_bridge):
    node, sub = activate(ros, device, make_bridge)
    msg = one_message(device, sub)
    assert msg.orientation_covariance[0] == -1.0
    assert (msg.orientation.x, msg.orientation.y, msg.orientation.z,
            msg.orientation.w) == (0.0, 0.0, 0.0, 1.0)   # the default, as docs/output.md says
    assert list(msg.linear_acceleration_covariance) == [0.0] * 9       # unknown
    assert list(msg.angular_velocity_covariance) == [0.0] * 9


def test_covariances_from_matrix_and_from_stddev(ros, device, make_bridge):
    matrix = [0.01, 0.001, 0.0, 0.001, 0.02, 0.0, 0.0, 0.0, 0.03]
    node, sub = activate(ros, device, make_bridge, linear_acceleration_covariance=matrix,
                         angular_velocity_stddev=[0.1, 0.2, 0.3])
    msg = one_message(device, sub)
    assert list(msg.linear_acceleration_covariance) == matrix
    assert list(msg.angular_velocity_covariance) == pytest.approx(
        [0.01, 0, 0, 0, 0.04, 0, 0, 0, 0.09])


def test_both_covariance_forms_at_once_fail_configure(ros, device, make_bridge, capfd):
    make_bridge(serial__port=device.link, angular_velocity_covariance=[0.1] + [0.0] * 8,
                angular_velocity_stddev=[0.1, 0.1, 0.1])
    assert not ros.change_state(NODE, 'configure')
    assert 'either the covariance matrix or the standard deviations' in capfd.readouterr().err


def test_units_are_converted_to_si(ros, device, make_bridge):
    node, sub = activate(ros, device, make_bridge, accel_units='g', gyro_units='deg/s')
    msg = one_message(device, sub, b'{"accel":{"x":0,"y":0.5,"z":1},'
                                   b'"gyro":{"x":180,"y":-90,"z":0}}')
    assert msg.linear_acceleration.z == pytest.approx(9.80665)
    assert msg.linear_acceleration.y == pytest.approx(9.80665 / 2)
    assert msg.angular_velocity.x == pytest.approx(math.pi)
    assert msg.angular_velocity.y == pytest.approx(-math.pi / 2)


def test_axis_mapping_applies_to_both_vectors(ros, device, make_bridge):
    node, sub = activate(ros, device, make_bridge, axes=['y', '-x', '-z'])
    msg = one_message(device, sub, b'{"accel":{"x":1,"y":2,"z":3},"gyro":{"x":4,"y":5,"z":6}}')
    a, g = msg.linear_acceleration, msg.angular_velocity
    assert (a.x, a.y, a.z) == (2.0, -1.0, -3.0)
    assert (g.x, g.y, g.z) == (5.0, -4.0, -6.0)


def test_temperature_same_stamp_and_frame(ros, device, make_bridge):
    temps = ros.subscribe(Temperature, 'temperature')
    node, sub = activate(ros, device, make_bridge, frame_id='imu_top', temperature_rate_hz=0.0)
    msg = one_message(device, sub)
    # Found by its header, so that a probe's Temperature still on its way does not matter.
    assert wait_until(lambda: any(t.header == msg.header for t in temps.messages), 5), \
        [t.header for t in temps.messages]
    temp = next(t for t in temps.messages if t.header == msg.header)
    assert temp.temperature == 41.01
    assert msg.header.frame_id == 'imu_top'


def test_temperature_topic_is_a_parameter(ros, device, make_bridge):
    temps = ros.subscribe(Temperature, 'imu/chip_temperature')
    node, sub = activate(ros, device, make_bridge, temperature_rate_hz=0.0,
                         temperature_topic='imu/chip_temperature')
    msg = one_message(device, sub)
    assert wait_until(lambda: any(t.header == msg.header for t in temps.messages), 5)
    assert ros.client.count_publishers('/temperature') == 0


def test_temperature_can_be_switched_off(ros, device, make_bridge):
    node, sub = activate(ros, device, make_bridge, publish_temperature=False)
    one_message(device, sub)
    assert ros.client.count_publishers('/temperature') == 0
    assert ros.client.count_publishers('/imu_data') == 1


@pytest.mark.parametrize('reliability', ['reliable', 'best_effort'])
def test_qos_profiles(ros, device, make_bridge, reliability):
    reliable = ros.subscribe(Imu, 'imu_data', QoSProfile(
        depth=100, reliability=ReliabilityPolicy.RELIABLE))
    best_effort = ros.subscribe(Imu, 'imu_data', QoSProfile(
        depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    node = make_bridge(serial__port=device.link, qos__reliability=reliability, qos__depth=50)
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert probe_until_received(lambda: device.write(reading_line(-1) + b'\n'), best_effort)
    info = ros.client.get_publishers_info_by_topic('/imu_data')   # as discovery sees it
    assert [i.qos_profile.reliability for i in info] == [
        ReliabilityPolicy.RELIABLE if reliability == 'reliable' else ReliabilityPolicy.BEST_EFFORT]
    assert node._imu_pub.qos_profile.depth == 50           # depth is not shared by discovery
    for i in range(5):
        device.write(reading_line(i) + b'\n')
    assert wait_until(lambda: 4.0 in best_effort.values(), 5)
    if reliability == 'reliable':
        assert wait_until(lambda: 4.0 in reliable.values(), 5)
    else:   # a reliable subscriber is incompatible with a best-effort publisher
        assert not wait_until(lambda: len(reliable) > 0, 0.5)


def rate_limited(stamps, first: int, period_ns: int) -> list:
    """
    Return which of ``stamps`` get a Temperature, from the one at ``first`` on.

    The bridge's rule: a reading gets one when its stamp is at least one period after the stamp
    of the last reading that got one.
    """
    chosen, due = [], None
    for stamp in stamps:
        if stamp < first or (due is not None and stamp < due):
            continue
        chosen.append(stamp)
        due = stamp + period_ns
    return chosen


def test_temperature_rate_is_limited(ros, device, make_bridge):
    """
    At most ``temperature_rate_hz`` Temperature messages a second, each with an Imu stamp.

    How many there must be follows from the stamps the Imu messages really got, not from how
    fast this machine sent them: from the first Temperature of the stream on, the rule picks
    exactly one set of readings.
    """
    period_ns = 200_000_000                  # 5 Hz
    temps = ros.subscribe(Temperature, 'temperature')
    node, sub = activate(ros, device, make_bridge, temperature_rate_hz=5.0)
    for i in range(50):                      # spread over about half a second
        device.write(reading_line(i) + b'\n')
        time.sleep(0.01)
    assert sub.wait_count(50)
    stamps = [stamp_ns(m.header.stamp) for m in sub.messages]      # in the order of publishing
    start = stamps[0]
    assert stamps[-1] - start >= 2 * period_ns, 'the readings were expected to span 0.4 s'

    def in_stream():
        return sorted(t for t in (stamp_ns(m.header.stamp) for m in temps.messages) if t >= start)
    # The period that the probes' Temperature began ended within one period of the stream's
    # start, so the stream gets its first Temperature by then.
    assert wait_until(lambda: in_stream() and in_stream()[0] in stamps, 5), in_stream()
    first = in_stream()[0]
    assert not [s for s in stamps if start + period_ns <= s < first], \
        'a reading a period after the stream began got no Temperature'
    expected = rate_limited(stamps, first, period_ns)
    assert wait_until(lambda: in_stream() == expected, 5), (in_stream(), expected)
    assert not wait_until(lambda: len(in_stream()) > len(expected), 0.3), in_stream()
    assert all(t.header.frame_id == 'imu_link' for t in temps.messages)


@pytest.mark.parametrize('frame_id, axes, units', [
    ('imu_link', ['x', 'y', 'z'], ('m/s^2', 'rad/s')),
    ('a', ['-z', 'x', '-y'], ('g', 'deg/s')),
    ('a_much_longer_frame_name_x', ['y', 'z', 'x'], ('m/s^2', 'deg/s')),
])
def test_serialized_bytes_equal_the_filled_message(frame_id, axes, units):
    from imu_bridge.imu_parser import ImuReading
    from imu_bridge.messages import ImuMessageBuilder
    from rclpy.serialization import deserialize_message, serialize_message
    builder = ImuMessageBuilder(frame_id, units[0], units[1], axes,
                                [0.1 * i for i in range(9)], [0.2] * 9)
    for i, stamp in enumerate([0, 1, 1_797_000_000_123_456_789, 2**31 * 10**9 - 1]):
        reading = ImuReading((0.1 * i, -2.5, 9.81), (-0.01, 0.02 * i, 3.0), 40.0)
        raw = builder.serialized(reading, stamp)
        filled = builder.fill(reading, stamp)
        assert raw == serialize_message(filled)
        assert deserialize_message(raw, Imu) == filled
