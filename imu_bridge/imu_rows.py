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
Rows from serialized ``sensor_msgs/Imu`` and ``sensor_msgs/Temperature``, with no ROS here.

The writer subscribes raw: a message arrives as its CDR bytes, and the few fields a row needs are
read straight from them, which costs a few microseconds where building the Python message costs
several times that. The layout (a 4-byte encapsulation header, then the header's stamp and
frame_id, then doubles aligned to 8 from the end of the encapsulation header) is the plain CDR of
these types; a test checks every field against rclpy's own serialization, for frame ids of every
length modulo 8 and both byte orders.
"""

import struct
from typing import Optional, Tuple

_STAMP = {b'\x00\x01': struct.Struct('<iII'), b'\x00\x00': struct.Struct('>iII')}
_TEMPERATURE = {b'\x00\x01': struct.Struct('<2d'), b'\x00\x00': struct.Struct('>2d')}


class BadMessage(ValueError):
    """The bytes are not a CDR message of the expected type."""


def _header(data: bytes) -> Tuple[bytes, int, str, int]:
    """Return (byte order key, stamp in ns, frame_id, offset of the first double)."""
    order = bytes(data[:2])
    stamp = _STAMP.get(order)
    if stamp is None or len(data) < 16:
        raise BadMessage(f'not plain CDR (encapsulation {order.hex() or "missing"})')
    sec, nanosec, length = stamp.unpack_from(data, 4)
    end = 16 + length
    if length < 1 or end > len(data):
        raise BadMessage('frame_id runs past the message')
    frame_id = bytes(data[16:end - 1]).decode('utf-8', 'replace')
    body = end - 4
    return order, sec * 1_000_000_000 + nanosec, frame_id, 4 + body + (-body % 8)


_WHOLE = {}     # (byte order, frame_id length) -> the Struct of a whole Imu message


def _whole_imu(order: bytes, length: int) -> struct.Struct:
    """Return the Struct of a whole Imu: stamp, frame_id of ``length`` bytes, 37 doubles."""
    shape = _WHOLE.get((order, length))
    if shape is None:
        body = 12 + length
        shape = struct.Struct(('<' if order == b'\x00\x01' else '>') +
                              f'4xiII{length}s{-body % 8}x37d')
        if len(_WHOLE) < 64:
            _WHOLE[(order, length)] = shape
    return shape


def imu_row(stream: str, data: bytes, received_ns: int) -> tuple:
    """
    Return the row of one serialized Imu (storage.IMU_COLUMNS).

    The orientation is NULL when ``orientation_covariance[0]`` is -1 ("no estimate", REP-145).
    One ``unpack`` of the whole message, its shape kept per frame_id length.

    :raises BadMessage: for bytes too short or of another encoding.
    """
    order = bytes(data[:2])
    stamp = _STAMP.get(order)
    if stamp is None or len(data) < 16:
        raise BadMessage(f'not plain CDR (encapsulation {order.hex() or "missing"})')
    length = stamp.unpack_from(data, 4)[2]
    shape = _whole_imu(order, length)
    if length < 1 or shape.size > len(data):
        raise BadMessage('Imu message too short')
    sec, nanosec, _, frame, *v = shape.unpack_from(data)
    # orientation xyzw 0..3, its covariance 4..12, angular_velocity 13..15, its covariance
    # 16..24, linear_acceleration 25..27, its covariance 28..36
    q: Tuple[Optional[float], ...] = (None,) * 4 if v[4] == -1.0 else v[0:4]
    return (stream, sec * 1_000_000_000 + nanosec, frame[:-1].decode('utf-8', 'replace'),
            v[25], v[26], v[27], v[13], v[14], v[15], *q, received_ns)


def temperature_row(stream: str, data: bytes, received_ns: int) -> tuple:
    """Return the row of one serialized Temperature (storage.TEMPERATURE_COLUMNS)."""
    order, stamp_ns, frame_id, at = _header(data)
    values = _TEMPERATURE[order]
    if at + values.size > len(data):
        raise BadMessage('Temperature message too short')
    celsius, variance = values.unpack_from(data, at)
    return (stream, stamp_ns, frame_id, celsius, variance, received_ns)
