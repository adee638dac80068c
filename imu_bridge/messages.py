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
Build ``sensor_msgs/Imu``, ``MagneticField`` and ``Temperature`` from readings (REP-145, REP-103).

Without the board's own orientation (``use_orientation``), ``orientation_covariance[0]`` is -1;
with it, a sample's quaternion goes through :class:`~imu_bridge.orientation.OrientationMap`
(normalised, into ENU, through ``axes``), and a sample whose quaternion is refused keeps the -1.
The device's units and mounting are undone here, once per message: each output axis is one input
axis times a sign and a unit scale, so the published vectors are SI (m/s^2, rad/s, Tesla) in the
frame ``frame_id`` names.

Building a message (header, three vectors, three covariance arrays) costs more than filling one, so
each builder owns one message and refills it; the caller publishes it before the next fill
(publishing copies it). Turning the Python message into CDR costs about as much again, although
only the stamp and six numbers change: :meth:`ImuMessageBuilder.serialized` serializes the
message once and then patches those bytes in place, for ``publish(bytes)``; so does
:class:`MagneticFieldBuilder`.
"""

import struct
from typing import Optional, Sequence, Tuple

from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu, MagneticField, Temperature

from .config import ACCEL_SCALE, GYRO_SCALE, parse_axes
from .imu_parser import ImuReading
from .orientation import MAG_SCALE, OrientationMap

Published = Tuple[float, float, float, float]       # an orientation (x, y, z, w) as published
NO_ORIENTATION: Published = (0.0, 0.0, 0.0, 1.0)
UNKNOWN_ORIENTATION = (-1.0,) + (0.0,) * 8           # its covariance (REP-145, the message)


class ImuMessageBuilder:
    """Fill one ``Imu`` message from readings."""

    def __init__(self, frame_id: str, accel_units: str = 'm/s^2', gyro_units: str = 'rad/s',
                 axes: Sequence[str] = ('x', 'y', 'z'),
                 accel_covariance: Sequence[float] = (0.0,) * 9,
                 gyro_covariance: Sequence[float] = (0.0,) * 9,
                 orientation_frame: Optional[str] = None,
                 orientation_covariance: Sequence[float] = (0.0,) * 9) -> None:
        """
        Prepare the message and its bytes.

        :param orientation_frame: the world frame of the board's own orientation (``enu`` or
            ``ned``), or None when the board sends none.
        :raises ValueError: for an orientation with ``axes`` that mirror the board.
        """
        mapping = parse_axes(axes)
        self.orientation = None if orientation_frame is None else \
            OrientationMap(mapping, orientation_frame)
        msg = Imu()
        msg.header.frame_id = frame_id
        msg.orientation_covariance[0] = -1.0     # no orientation estimate
        msg.linear_acceleration_covariance = list(accel_covariance)
        msg.angular_velocity_covariance = list(gyro_covariance)
        self.msg = msg
        self._stamp = msg.header.stamp
        self._accel = msg.linear_acceleration
        self._gyro = msg.angular_velocity
        self._orientation_covariance = [float(v) for v in orientation_covariance]
        a, g = ACCEL_SCALE[accel_units], GYRO_SCALE[gyro_units]
        self._accel_map = tuple((i, s * a) for i, s in mapping)
        self._gyro_map = tuple((i, s * g) for i, s in mapping)
        self._cdr, self._offsets = _cdr_template(msg)
        self._oriented = False                   # the bytes hold an orientation now
        # Subtracted from every published angular_velocity (rad/s, output axes). Replaced whole
        # from any thread (one assignment), read once per message: no lock.
        self.gyro_bias: Tuple[float, float, float] = (0.0, 0.0, 0.0)

    def si(self, reading: ImuReading) -> Tuple[Tuple[float, float, float],
                                               Tuple[float, float, float]]:
        """Return ``(gyro, accel)`` of ``reading`` in SI and output axes, before the bias."""
        (ax, sx), (ay, sy), (az, sz) = self._gyro_map
        v = reading.gyro
        gyro = (v[ax] * sx, v[ay] * sy, v[az] * sz)
        (ax, sx), (ay, sy), (az, sz) = self._accel_map
        v = reading.accel
        return gyro, (v[ax] * sx, v[ay] * sy, v[az] * sz)

    def fill(self, reading: ImuReading, stamp_ns: int) -> Imu:
        """
        Put ``reading`` (device units and axes) and its stamp into the message, less the bias.

        :return: the (shared) message, ready to publish.
        """
        self._stamp.sec, self._stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        (gx, gy, gz), accel = self.si(reading)
        bx, by, bz = self.gyro_bias
        out = self._accel
        out.x, out.y, out.z = accel
        out = self._gyro
        out.x, out.y, out.z = gx - bx, gy - by, gz - bz
        q = self.published_orientation(reading)
        out = self.msg.orientation
        out.x, out.y, out.z, out.w = NO_ORIENTATION if q is None else q
        if q is None:
            self.msg.orientation_covariance = list(UNKNOWN_ORIENTATION)
        else:
            self.msg.orientation_covariance = self._orientation_covariance
        return self.msg

    def published_orientation(self, reading: ImuReading) -> Optional[Published]:
        """Return the orientation ``(x, y, z, w)`` to publish for ``reading``, or None."""
        q, orientation = reading.orientation, self.orientation
        return None if q is None or orientation is None else orientation.publish(q)

    def pack(self, gyro: Tuple[float, float, float], accel: Tuple[float, float, float],
             bias: Tuple[float, float, float], stamp_ns: int,
             orientation: Optional[Published] = None) -> bytes:
        """
        Return the CDR bytes of the message, from SI values in output axes, for ``publish(bytes)``.

        The bytes of one serialization are patched in place: a test checks that they
        deserialize to exactly what :meth:`fill` builds.

        :param orientation: the published orientation ``(x, y, z, w)``, None for none.
        """
        buf, (stamp_at, gyro_at, accel_at, pack_stamp, pack_vector, quat_at, pack_quat,
              covariance_at, pack_matrix) = self._cdr, self._offsets
        pack_stamp(buf, stamp_at, *divmod(stamp_ns, 1_000_000_000))
        pack_vector(buf, gyro_at, gyro[0] - bias[0], gyro[1] - bias[1], gyro[2] - bias[2])
        pack_vector(buf, accel_at, *accel)
        if orientation is not None:
            pack_quat(buf, quat_at, *orientation)
            if not self._oriented:
                self._oriented = True
                pack_matrix(buf, covariance_at, *self._orientation_covariance)
        elif self._oriented:                   # back to "no orientation" (identity, -1)
            self._oriented = False
            pack_quat(buf, quat_at, *NO_ORIENTATION)
            pack_matrix(buf, covariance_at, *UNKNOWN_ORIENTATION)
        return bytes(buf)

    def serialized(self, reading: ImuReading, stamp_ns: int) -> bytes:
        """Return the CDR bytes of the message :meth:`fill` would give."""
        gyro, accel = self.si(reading)
        return self.pack(gyro, accel, self.gyro_bias, stamp_ns,
                         self.published_orientation(reading))


def _find(data: bytes, packer: struct.Struct, *values) -> int:
    """Return where ``values``, packed, sit in ``data`` (exactly once)."""
    packed = packer.pack(*values)
    at = data.index(packed)
    if data.find(packed, at + 1) >= 0:
        raise RuntimeError('a marker value occurs twice in the serialized probe')
    return at


_STAMP_MARK = (-123456789, 987654321)
_MARKS = (0.0123456789012345, 0.0234567890123456, 0.0345678901234567, 0.0456789012345678)


def _structs(data: bytes) -> Tuple[struct.Struct, struct.Struct, struct.Struct, struct.Struct]:
    order = '<' if data[1] == 1 else '>'            # the CDR encapsulation header says
    return (struct.Struct(order + 'iI'), struct.Struct(order + 'ddd'),
            struct.Struct(order + 'dddd'), struct.Struct(order + 'd' * 9))


def _cdr_template(msg: Imu):
    """
    Serialize ``msg`` once and find where its stamp, vectors and orientation sit in the bytes.

    The places are found, not computed, so nothing here depends on CDR's alignment rules: the
    stamp and the vectors are set to marker values, serialized, and looked up.
    """
    probe = Imu()
    probe.header.frame_id = msg.header.frame_id
    probe.orientation_covariance = [_MARKS[0]] * 9
    probe.linear_acceleration_covariance = msg.linear_acceleration_covariance
    probe.angular_velocity_covariance = msg.angular_velocity_covariance
    probe.header.stamp.sec, probe.header.stamp.nanosec = _STAMP_MARK
    probe.angular_velocity.x = probe.angular_velocity.y = probe.angular_velocity.z = _MARKS[1]
    probe.linear_acceleration.x = _MARKS[2]
    probe.linear_acceleration.y = probe.linear_acceleration.z = _MARKS[2]
    probe.orientation.x = probe.orientation.y = probe.orientation.z = _MARKS[3]
    probe.orientation.w = _MARKS[3]
    data = serialize_message(probe)
    stamp, vector, quat, matrix = _structs(data)
    offsets = (_find(data, stamp, *_STAMP_MARK), _find(data, vector, *[_MARKS[1]] * 3),
               _find(data, vector, *[_MARKS[2]] * 3), stamp.pack_into, vector.pack_into,
               _find(data, quat, *[_MARKS[3]] * 4), quat.pack_into,
               _find(data, matrix, *[_MARKS[0]] * 9), matrix.pack_into)
    buf = bytearray(data)
    quat.pack_into(buf, offsets[5], *NO_ORIENTATION)
    matrix.pack_into(buf, offsets[7], *UNKNOWN_ORIENTATION)
    return buf, offsets


class MagneticFieldBuilder:
    """The bytes of one ``sensor_msgs/MagneticField``: a sample's field, in Tesla, output axes."""

    def __init__(self, frame_id: str, units: str = 'uT', axes: Sequence[str] = ('x', 'y', 'z'),
                 covariance: Sequence[float] = (0.0,) * 9) -> None:
        scale = MAG_SCALE[units]
        self.units = units
        self._map = tuple((i, s * scale) for i, s in parse_axes(axes))
        probe = MagneticField()
        probe.header.frame_id = frame_id
        probe.magnetic_field_covariance = list(covariance)
        probe.header.stamp.sec, probe.header.stamp.nanosec = _STAMP_MARK
        probe.magnetic_field.x = probe.magnetic_field.y = probe.magnetic_field.z = _MARKS[0]
        data = serialize_message(probe)
        stamp, vector, _, _ = _structs(data)
        self._stamp_at, self._field_at = _find(data, stamp, *_STAMP_MARK), \
            _find(data, vector, *[_MARKS[0]] * 3)
        self._pack_stamp, self._pack_vector = stamp.pack_into, vector.pack_into
        self._buf = bytearray(data)

    def tesla(self, mag: Sequence[float]) -> Tuple[float, float, float]:
        """Return a device field (device units and axes) in Tesla and output axes."""
        (ax, sx), (ay, sy), (az, sz) = self._map
        return (mag[ax] * sx, mag[ay] * sy, mag[az] * sz)

    def pack(self, tesla: Sequence[float], stamp_ns: int) -> bytes:
        """Return the CDR bytes of the message with this field (Tesla, output axes) and stamp."""
        buf = self._buf
        self._pack_stamp(buf, self._stamp_at, *divmod(stamp_ns, 1_000_000_000))
        self._pack_vector(buf, self._field_at, *tesla)
        return bytes(buf)


class TemperatureMessageBuilder:
    """Fill one ``Temperature`` message (degrees Celsius) from readings that carry ``Temp``."""

    def __init__(self, frame_id: str) -> None:
        self.msg = Temperature()
        self.msg.header.frame_id = frame_id
        self.msg.variance = 0.0                  # unknown
        self._stamp = self.msg.header.stamp

    def fill(self, celsius: float, stamp_ns: int) -> Temperature:
        """Put the temperature and its receive time into the message; return it."""
        self._stamp.sec, self._stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        self.msg.temperature = celsius
        return self.msg
