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

"""Orientation and field math with plain numbers: a simulated still board, any attitude."""

import itertools
import math

from hypothesis import given, strategies as st
from imu_bridge.config import parse_axes
from imu_bridge.orientation import (field_is_plausible, is_reflection, MAG_SCALE, multiply,
                                    NED_TO_ENU, OrientationMap, quaternion_from_matrix,
                                    quaternion_of, rotate, transpose)
import pytest

GRAVITY_UP = (0.0, 0.0, 9.80665)         # what a still accelerometer measures, in ENU
FIELD_ENU = (0.0, 19e-6, -45e-6)         # Earth's field here: north and down (inclination 67)

SIGNED = [''.join(p) for p in itertools.product('+-', repeat=3)]
MAPPINGS = [[s + a for s, a in zip(signs, axes)]
            for axes in itertools.permutations('xyz') for signs in SIGNED]
PROPER = [m for m in MAPPINGS if not is_reflection(parse_axes(m))]
MIRRORS = [m for m in MAPPINGS if is_reflection(parse_axes(m))]

unit = st.tuples(*[st.floats(-1, 1)] * 4).filter(
    lambda q: sum(v * v for v in q) > 1e-3).map(
    lambda q: tuple(v / math.sqrt(sum(u * u for u in q)) for v in q))


def conjugate(q):
    return (q[0], -q[1], -q[2], -q[3])


def matrix_of(q):
    return transpose(tuple(rotate(q, e) for e in ((1, 0, 0), (0, 1, 0), (0, 0, 1))))


def close(a, b, tolerance=1e-9):
    scale = max(1.0, max(abs(v) for v in b))
    return all(abs(x - y) <= tolerance * scale for x, y in zip(a, b))


def board(attitude, mapping):
    """Return the published accel and field of a still board of this device attitude (ENU)."""
    m = parse_axes(mapping)
    inverse = conjugate(attitude)                 # world -> device
    accel_dev, field_dev = rotate(inverse, GRAVITY_UP), rotate(inverse, FIELD_ENU)
    return ([s * accel_dev[i] for i, s in m], [s * field_dev[i] for i, s in m])


def as_wxyz(xyzw):
    return (xyzw[3], xyzw[0], xyzw[1], xyzw[2])


def test_half_of_the_mappings_are_rotations():
    assert (len(PROPER), len(MIRRORS)) == (24, 24)
    assert ['+x', '-y', '-z'] in PROPER and ['+x', '+y', '-z'] in MIRRORS


@given(attitude=unit, mapping=st.sampled_from(PROPER))
def test_the_published_orientation_describes_the_published_vectors(attitude, mapping):
    accel, field = board(attitude, mapping)
    published = as_wxyz(OrientationMap(parse_axes(mapping)).publish(attitude))
    assert close(rotate(published, accel), GRAVITY_UP)     # still board: +z up
    assert close(rotate(published, field), FIELD_ENU)      # north and down, as simulated
    assert published[0] >= 0 and math.isclose(sum(v * v for v in published), 1.0)


@given(attitude=unit, mapping=st.sampled_from(PROPER))
def test_ned_input_publishes_what_its_enu_equivalent_does(attitude, mapping):
    to_ned = quaternion_from_matrix(transpose(NED_TO_ENU))
    ned = multiply(to_ned, attitude)          # the same body, its world NED
    axes = parse_axes(mapping)
    enu_out = OrientationMap(axes, 'enu').publish(attitude)
    ned_out = OrientationMap(axes, 'ned').publish(ned)
    assert close(ned_out, enu_out) or close(ned_out, tuple(-v for v in enu_out))


@given(attitude=unit, scale=st.floats(0.91, 1.09))
def test_orders_agree_and_a_near_unit_quaternion_is_normalised(attitude, scale):
    w, x, y, z = (v * scale for v in attitude)
    forms = [quaternion_of([w, x, y, z], 'wxyz'), quaternion_of([x, y, z, w], 'xyzw'),
             quaternion_of({'w': w, 'x': x, 'y': y, 'z': z}),
             quaternion_of({'i': x, 'j': y, 'k': z, 'real': w})]
    assert all(form == forms[0] for form in forms)
    out = OrientationMap(parse_axes(['x', 'y', 'z'])).publish(forms[0])
    want = attitude if attitude[0] >= 0 else tuple(-v for v in attitude)
    assert close(as_wxyz(out), want, 1e-12)


@given(q=st.tuples(*[st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                               st.just(0.0))] * 4))
def test_no_orientation_comes_of_a_zero_nan_or_far_from_unit_quaternion(q):
    norm = math.sqrt(sum(v * v for v in q)) if all(math.isfinite(v) for v in q) else math.nan
    out = OrientationMap(parse_axes(['x', 'y', 'z'])).publish(q)
    if not abs(norm - 1.0) <= 0.1:
        assert out is None
    else:
        assert out is not None and all(math.isfinite(v) for v in out)


@pytest.mark.parametrize('mapping', MIRRORS)
def test_a_mirroring_mapping_is_refused_for_orientation(mapping):
    with pytest.raises(ValueError, match='mirrors the board'):
        OrientationMap(parse_axes(mapping))


@pytest.mark.parametrize('unit, reading, tesla', [
    ('uT', 45.0, 45e-6), ('gauss', 0.45, 45e-6), ('mgauss', 450.0, 45e-6), ('nT', 45000.0, 45e-6),
    ('T', 45e-6, 45e-6)])
def test_every_field_unit_converts_to_tesla(unit, reading, tesla):
    assert math.isclose(reading * MAG_SCALE[unit], tesla, rel_tol=1e-12)


def test_earths_field_is_plausible_and_a_units_mistake_is_not():
    assert field_is_plausible(FIELD_ENU)
    assert not field_is_plausible([v * 1e6 for v in FIELD_ENU])     # uT published as T
    assert not field_is_plausible([v * 1e-4 for v in FIELD_ENU])    # gauss taken as uT
    with pytest.raises(ValueError, match='lacks'):
        quaternion_of({'w': 1.0, 'x': 0.0})
    with pytest.raises(ValueError, match='not a number'):
        quaternion_of([1.0, 0.0, 'a', 0.0])
