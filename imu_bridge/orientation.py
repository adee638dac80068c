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
A board's own orientation and magnetic field, in the frame the bridge publishes, with no ROS here.

Conventions (REP-103, REP-145): the orientation of ``Imu`` rotates vectors of the published
frame (``frame_id``) into the world frame, East-North-Up; a quaternion is ``(w, x, y, z)`` here
and ``(x, y, z, w)`` in the message. The ``axes`` mapping ``M`` turns device vectors into
published ones (``v_pub = M v_dev``), so a device orientation ``R_dev`` becomes
``R_pub = W R_dev M^T``, where ``W`` turns the device's world (ENU, or NED) into ENU. ``M`` must
be a rotation for that to be an orientation at all: a mapping that mirrors the board
(an odd number of sign flips and swaps) cannot be applied to one, and is refused.
"""

import math
from typing import Optional, Sequence, Tuple

Quaternion = Tuple[float, float, float, float]      # (w, x, y, z)
Matrix = Tuple[Tuple[float, float, float], ...]

MAG_SCALE = {'uT': 1e-6, 'gauss': 1e-4, 'mgauss': 1e-7, 'nT': 1e-9, 'T': 1.0}   # to Tesla
EARTH_FIELD_T = (20e-6, 70e-6)          # Earth's field strength, everywhere on its surface
PLAUSIBLE_FIELD_T = (5e-6, 200e-6)      # outside this, it is most likely a units mistake
UNIT_TOLERANCE = 0.1                    # a quaternion whose norm is further from 1 is refused
ORDERS = ('wxyz', 'xyzw')
FRAMES = ('enu', 'ned')

# NED (x north, y east, z down) to ENU (x east, y north, z up): a rotation (det +1).
NED_TO_ENU: Matrix = ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
IDENTITY: Matrix = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def axes_matrix(mapping: Sequence[Tuple[int, float]]) -> Matrix:
    """Return ``M`` of an axes mapping (``config.parse_axes``): row i has sign s at column j."""
    return tuple(tuple(sign if column == index else 0.0 for column in range(3))
                 for index, sign in mapping)


def determinant(m: Matrix) -> float:
    """Return the determinant of a 3x3 matrix."""
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) -
            m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0]) +
            m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


def is_reflection(mapping: Sequence[Tuple[int, float]]) -> bool:
    """Tell whether an axes mapping mirrors the board (then no orientation can follow it)."""
    return determinant(axes_matrix(mapping)) < 0


def quaternion_from_matrix(m: Matrix) -> Quaternion:
    """Return the unit quaternion of a rotation matrix (Shepperd's method; ``w >= 0``)."""
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2])
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2])
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1])
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def multiply(a: Quaternion, b: Quaternion) -> Quaternion:
    """Return the Hamilton product ``a b`` (first rotate by ``b``, then by ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def rotate(q: Quaternion, v: Sequence[float]) -> Tuple[float, float, float]:
    """Return the vector ``v`` rotated by the unit quaternion ``q``."""
    w, x, y, z = q
    vx, vy, vz = v
    # v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    return (vx + 2.0 * (w * cx + y * cz - z * cy), vy + 2.0 * (w * cy + z * cx - x * cz),
            vz + 2.0 * (w * cz + x * cy - y * cx))


def transpose(m: Matrix) -> Matrix:
    """Return the transpose of a 3x3 matrix."""
    return tuple(tuple(m[row][column] for row in range(3)) for column in range(3))


class OrientationMap:
    """Turn device quaternions into published ones: normalised, into ENU, through ``axes``."""

    def __init__(self, mapping: Sequence[Tuple[int, float]], frame: str = 'enu') -> None:
        """
        Precompute the two fixed rotations.

        :raises ValueError: for a mapping that mirrors the board, or an unknown frame.
        """
        if frame not in FRAMES:
            raise ValueError(f'orientation frame must be one of {", ".join(FRAMES)}, not '
                             f'{frame!r}')
        m = axes_matrix(mapping)
        if determinant(m) < 0:
            raise ValueError('the axes mapping mirrors the board (an odd number of sign flips '
                             'and swaps), so no orientation can follow it: flip one more sign '
                             '(e.g. [x, -y, -z] rather than [x, y, -z])')
        self._world = quaternion_from_matrix(NED_TO_ENU if frame == 'ned' else IDENTITY)
        self._body = quaternion_from_matrix(transpose(m))
        self.identity = self._world == (1.0, 0.0, 0.0, 0.0) and self._body == self._world

    def publish(self, q: Quaternion) -> Optional[Tuple[float, float, float, float]]:
        """
        Return the published orientation ``(x, y, z, w)`` of a device quaternion ``(w, x, y, z)``.

        :return: None for a quaternion that is no orientation: NaN, infinite, zero, or with a
            norm further than :data:`UNIT_TOLERANCE` from 1.
        """
        norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        if not abs(norm - 1.0) <= UNIT_TOLERANCE:       # NaN compares false: refused too
            return None
        q = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
        if not self.identity:
            q = multiply(multiply(self._world, q), self._body)
        w, x, y, z = q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])
        return (x, y, z, w)


def quaternion_of(value, order: str = 'wxyz') -> Quaternion:
    """
    Return ``(w, x, y, z)`` from what a board sends: an array in ``order``, or an object.

    Objects may be ``{w, x, y, z}`` or ``{real, i, j, k}`` (BNO08x reports), in any order.

    :raises ValueError: naming what is missing or not a number.
    """
    if isinstance(value, dict):
        for keys in (('w', 'x', 'y', 'z'), ('real', 'i', 'j', 'k')):
            if keys[0] in value:
                try:
                    return tuple(_number(value[key]) for key in keys)
                except KeyError as exc:
                    raise ValueError(f'orientation lacks {exc.args[0]!r}') from None
        raise ValueError('orientation object needs w, x, y, z or real, i, j, k')
    if isinstance(value, (list, tuple)) and len(value) == 4:
        numbers = tuple(_number(v) for v in value)
        return numbers if order == 'wxyz' else (numbers[3], numbers[0], numbers[1], numbers[2])
    raise ValueError('orientation must be an object or an array of 4 numbers')


def _number(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f'orientation value {value!r} is not a number')
    return float(value)


_PLAUSIBLE_SQUARED = (PLAUSIBLE_FIELD_T[0] ** 2, PLAUSIBLE_FIELD_T[1] ** 2)


def field_is_plausible(tesla: Sequence[float]) -> bool:
    """Tell whether a field's strength (in Tesla) could be Earth's, give or take a magnet."""
    x, y, z = tesla                        # once per published field: no root, no generator
    return _PLAUSIBLE_SQUARED[0] <= x * x + y * y + z * z <= _PLAUSIBLE_SQUARED[1]
