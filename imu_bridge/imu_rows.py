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
Rows from serialized ``sensor_msgs/Imu``, ``Temperature`` and ``MagneticField``, with no ROS here.

The writer subscribes raw: a message arrives as its CDR bytes, and the few fields a row needs are
read straight from them, which costs a few microseconds where building the Python message costs
several times that. The layout (a 4-byte encapsulation header, then the header's stamp and
frame_id, then doubles aligned to 8 from the end of the encapsulation header) is the plain CDR of
these types; a test checks every field against rclpy's own serialization, for frame ids of every
length modulo 8 and both byte orders.

A NaN where a column holds a number (an acceleration, a rate, a temperature, a field) makes the
message a bad one, refused and counted: SQLite cannot store it (it would become NULL, which those
columns refuse) and the two back ends are to hold the same rows.
"""

import struct
from typing import Optional, Tuple

_STAMP = {b'\x00\x01': struct.Struct('<iII'), b'\x00\x00': struct.Struct('>iII')}
_TEMPERATURE = {b'\x00\x01': struct.Struct('<2d'), b'\x00\x00': struct.Struct('>2d')}
_FIELD = {b'\x00\x01': struct.Struct('<3d'), b'\x00\x00': struct.Struct('>3d')}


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
    if nanosec >= 1_000_000_000:
        raise BadMessage(_UNNORMALISED)
    frame_id = _text(bytes(data[16:end]))
    body = end - 4
    return order, sec * 1_000_000_000 + nanosec, frame_id, 4 + body + (-body % 8)


_UNNORMALISED = 'stamp nanosec of 10^9 or more (another stamp of the same instant)'


def _text(frame: bytes) -> str:
    """
    Return a CDR string's text: up to its first NUL, as ROS's C strings read it.

    A NUL inside is possible from a publisher that writes CDR itself; PostgreSQL's text cannot
    hold one, and a batch with it would be refused, and retried, for good.
    """
    return frame.split(b'\0', 1)[0].decode('utf-8', 'replace')


_SHAPES = {}    # (byte order, frame_id length) -> the Struct of the fields a row needs
_FRAMES = {}    # frame_id bytes -> str


def _row_shape(order: bytes, length: int) -> struct.Struct:
    """
    Return the Struct of an Imu's stamp, frame_id of ``length`` bytes and the row's doubles.

    Only what a row needs is unpacked: the orientation and its covariance's first element, the
    angular velocity and the linear acceleration; the rest of the covariances are skipped, so
    an unpack makes 11 floats where the whole message has 37. Its size is the whole message's.
    """
    shape = _SHAPES.get((order, length))
    if shape is None:
        body = 12 + length
        # orientation (4d), its covariance (9d: the first read, 8 skipped), angular_velocity
        # (3d), its covariance (9d skipped), linear_acceleration (3d), its covariance (skipped)
        shape = struct.Struct(('<' if order == b'\x00\x01' else '>') +
                              f'4xiII{length}s{-body % 8}x4dd64x3d72x3d72x')
        if len(_SHAPES) < 64:
            _SHAPES[(order, length)] = shape
    return shape


def imu_row(stream: str, data: bytes, received_ns: int) -> tuple:
    """
    Return the row of one serialized Imu (storage.IMU_COLUMNS).

    The orientation is NULL when ``orientation_covariance[0]`` is -1 ("no estimate", REP-145)
    or it holds a NaN.
    One ``unpack`` of the fields a row needs (3 us a row became 0.8 us), its shape kept per
    frame_id length, and the frame_id's text kept per its bytes.

    :raises BadMessage: for bytes too short or of another encoding, or a NaN acceleration or rate.
    """
    order = bytes(data[:2])
    stamp = _STAMP.get(order)
    if stamp is None or len(data) < 16:
        raise BadMessage(f'not plain CDR (encapsulation {order.hex() or "missing"})')
    length = stamp.unpack_from(data, 4)[2]
    shape = _row_shape(order, length)
    if length < 1 or shape.size > len(data):
        raise BadMessage('Imu message too short')
    sec, nanosec, _, frame, qx, qy, qz, qw, q_cov, gx, gy, gz, ax, ay, az = \
        shape.unpack_from(data)
    if ax != ax or ay != ay or az != az or gx != gx or gy != gy or gz != gz:     # a NaN
        raise BadMessage('Imu with a NaN acceleration or angular velocity')
    if nanosec >= 1_000_000_000:
        raise BadMessage(_UNNORMALISED)
    frame_id = _FRAMES.get(frame)
    if frame_id is None:
        frame_id = _text(frame)
        if len(_FRAMES) < 256:
            _FRAMES[frame] = frame_id
    # Unknown, or NaN (which SQLite would store as NULL and PostgreSQL as NaN): NULL on both.
    q: Tuple[Optional[float], ...] = (None,) * 4 \
        if q_cov == -1.0 or qx != qx or qy != qy or qz != qz or qw != qw else (qx, qy, qz, qw)
    return (stream, sec * 1_000_000_000 + nanosec, frame_id, ax, ay, az, gx, gy, gz, *q,
            received_ns)


def temperature_row(stream: str, data: bytes, received_ns: int) -> tuple:
    """Return the row of one serialized Temperature (storage.TEMPERATURE_COLUMNS)."""
    order, stamp_ns, frame_id, at = _header(data)
    values = _TEMPERATURE[order]
    if at + values.size > len(data):
        raise BadMessage('Temperature message too short')
    celsius, variance = values.unpack_from(data, at)
    if celsius != celsius or variance != variance:
        raise BadMessage('Temperature with a NaN')
    return (stream, stamp_ns, frame_id, celsius, variance, received_ns)


def magnetic_field_row(stream: str, data: bytes, received_ns: int) -> tuple:
    """Return the row of one serialized MagneticField (storage.MAGNETIC_FIELD_COLUMNS)."""
    order, stamp_ns, frame_id, at = _header(data)
    values = _FIELD[order]
    if at + values.size > len(data):
        raise BadMessage('MagneticField message too short')
    x, y, z = values.unpack_from(data, at)
    if x != x or y != y or z != z:
        raise BadMessage('MagneticField with a NaN')
    return (stream, stamp_ns, frame_id, x, y, z, received_ns)
