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
From the simulated board's JSON to the bytes the bridge publishes: Imu and MagneticField agree.

The simulator turns a still board of any attitude into the JSON its firmware would print; the
bridge's parser and builders turn that into CDR bytes, read back here as messages. Whatever the
attitude, mounting (``axes``), quaternion form, world frame and field units, the published
orientation must rotate the published acceleration onto +z and the published field onto the
simulated north-and-down.
"""

import itertools
import math

from hypothesis import given, settings, strategies as st
from imu_bridge.config import parse_axes
from imu_bridge.imu_parser import Fields, parse_reading
from imu_bridge.messages import ImuMessageBuilder, MagneticFieldBuilder
from imu_bridge.orientation import is_reflection, MAG_SCALE, rotate
from imu_bridge.simulator import Board, encode, GRAVITY, ORIENTATION_FORMS
import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Imu, MagneticField

SIGNED = [''.join(p) for p in itertools.product('+-', repeat=3)]
MAPPINGS = [[s + a for s, a in zip(signs, axes)]
            for axes in itertools.permutations('xyz') for signs in SIGNED]
PROPER = [m for m in MAPPINGS if not is_reflection(parse_axes(m))]

unit = st.tuples(*[st.floats(-1, 1)] * 4).filter(
    lambda q: sum(v * v for v in q) > 1e-2).map(
    lambda q: tuple(v / math.sqrt(sum(u * u for u in q)) for v in q))


def published(board: Board, mapping, form: str, units: str, frame: str):
    """Return (Imu, MagneticField) as the bridge publishes them for the board's first sample."""
    line = encode(board.reading(0))
    order = 'xyzw' if form == 'xyzw' else 'wxyz'
    reading = parse_reading(line, fields=Fields(orientation=('orientation',), order=order))
    imu = ImuMessageBuilder('imu_link', axes=mapping, orientation_frame=frame,
                            orientation_covariance=[0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.04])
    mag = MagneticFieldBuilder('imu_link', units, mapping)
    stamp = 1_700_000_000_123_456_789
    msg = deserialize_message(imu.serialized(reading, stamp), Imu)
    assert msg == imu.fill(reading, stamp)          # the patched bytes are the message
    field = deserialize_message(mag.pack(mag.tesla(reading.mag), stamp), MagneticField)
    assert field.header == msg.header
    return msg, field


def wxyz(q):
    return (q.w, q.x, q.y, q.z)


def xyz(v):
    return (v.x, v.y, v.z)


@settings(max_examples=300, deadline=None)
@given(attitude=unit, mapping=st.sampled_from(PROPER), form=st.sampled_from(ORIENTATION_FORMS),
       frame=st.sampled_from(['enu', 'ned']), units=st.sampled_from(sorted(MAG_SCALE)),
       inclination=st.floats(-80, 80), strength=st.floats(25, 65))
def test_orientation_acceleration_and_field_describe_one_board(attitude, mapping, form, frame,
                                                               units, inclination, strength):
    board = Board(motion='still', attitude=attitude, field_ut=strength,
                  inclination_deg=inclination, mag_units=units, orientation=form,
                  orientation_frame=frame)
    msg, field = published(board, mapping, form, units, frame)
    q = wxyz(msg.orientation)
    assert sum(v * v for v in q) == pytest.approx(1.0, abs=1e-12)
    assert list(msg.orientation_covariance) == [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.04]
    assert rotate(q, xyz(msg.linear_acceleration)) == pytest.approx((0, 0, GRAVITY), abs=1e-4)
    dip = math.radians(inclination)
    north_down = (0.0, strength * 1e-6 * math.cos(dip), -strength * 1e-6 * math.sin(dip))
    assert rotate(q, xyz(field.magnetic_field)) == pytest.approx(north_down, abs=1e-10)
    # The same board reported in the other world frame, or in another form, publishes the same.
    other = 'ned' if frame == 'enu' else 'enu'
    twin = Board(motion='still', attitude=attitude, field_ut=strength,
                 inclination_deg=inclination, orientation='object', orientation_frame=other)
    again, _ = published(twin, mapping, 'object', 'uT', other)
    same = abs(sum(a * b for a, b in zip(wxyz(again.orientation), q)))   # q and -q: one turn
    assert same == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize('units, sent, tesla', [
    ('uT', 48.5, 48.5e-6), ('gauss', 0.485, 48.5e-6), ('mgauss', 485.0, 48.5e-6),
    ('nT', 48500.0, 48.5e-6), ('T', 48.5e-6, 48.5e-6)])
def test_every_unit_is_published_in_tesla(units, sent, tesla):
    mag = MagneticFieldBuilder('imu_link', units, ['-y', '+x', '+z'])
    field = deserialize_message(mag.pack(mag.tesla((sent, 0.0, -sent)), 5), MagneticField)
    assert xyz(field.magnetic_field) == pytest.approx((0.0, tesla, -tesla), rel=1e-12)


@pytest.mark.parametrize('line', [
    b'{"gyro":{},"orientation":[0,0,0,0]}', b'{"gyro":{},"orientation":[NaN,0,0,1]}',
    b'{"gyro":{},"orientation":[2,0,0,0]}', b'{"gyro":{},"orientation":"north"}',
    b'{"gyro":{},"orientation":{"w":1,"x":0,"y":0}}'])
def test_a_refused_orientation_publishes_as_no_orientation(line):
    fields = Fields(orientation=('orientation',))
    imu = ImuMessageBuilder('imu_link', orientation_frame='enu',
                            orientation_covariance=[0.01] + [0.0] * 8)
    good = parse_reading(b'{"gyro":{},"orientation":[0,0,0.6,0.8]}', fields=fields)
    assert deserialize_message(imu.serialized(good, 1), Imu).orientation_covariance[0] == 0.01
    reading = parse_reading(line, fields=fields)
    assert imu.published_orientation(reading) is None
    msg = deserialize_message(imu.serialized(reading, 2), Imu)
    assert wxyz(msg.orientation) == (1.0, 0.0, 0.0, 0.0)
    assert list(msg.orientation_covariance) == [-1.0] + [0.0] * 8
    assert msg == imu.fill(reading, 2)


def test_a_builder_refuses_an_orientation_through_a_mirror():
    with pytest.raises(ValueError, match='mirrors the board'):
        ImuMessageBuilder('imu_link', axes=['x', 'y', '-z'], orientation_frame='enu')
    ImuMessageBuilder('imu_link', axes=['x', 'y', '-z'])     # no orientation: any mapping
