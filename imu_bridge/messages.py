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
Build ``sensor_msgs/Imu`` and ``sensor_msgs/Temperature`` from readings (REP-145, REP-103).

The ESP32 sends no orientation, so ``orientation_covariance[0]`` is -1. The device's units and
mounting are undone here, once per message: each output axis is one input axis times a sign and
a unit scale, so the published vectors are SI (m/s^2, rad/s) in the frame ``frame_id`` names.

Building a message (header, three vectors, three covariance arrays) costs more than filling one, so
each builder owns one message and refills it; the caller publishes it before the next fill
(publishing copies it). Turning the Python message into CDR costs about as much again, although
only the stamp and six numbers change: :meth:`ImuMessageBuilder.serialized` serializes the
message once and then patches those bytes in place, for ``publish(bytes)``.
"""

import struct
from typing import Sequence, Tuple

from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu, Temperature

from .config import ACCEL_SCALE, GYRO_SCALE, parse_axes
from .imu_parser import ImuReading


class ImuMessageBuilder:
    """Fill one ``Imu`` message from readings."""

    def __init__(self, frame_id: str, accel_units: str = 'm/s^2', gyro_units: str = 'rad/s',
                 axes: Sequence[str] = ('x', 'y', 'z'),
                 accel_covariance: Sequence[float] = (0.0,) * 9,
                 gyro_covariance: Sequence[float] = (0.0,) * 9) -> None:
        msg = Imu()
        msg.header.frame_id = frame_id
        msg.orientation_covariance[0] = -1.0     # no orientation estimate
        msg.linear_acceleration_covariance = list(accel_covariance)
        msg.angular_velocity_covariance = list(gyro_covariance)
        self.msg = msg
        self._stamp = msg.header.stamp
        self._accel = msg.linear_acceleration
        self._gyro = msg.angular_velocity
        mapping = parse_axes(axes)
        a, g = ACCEL_SCALE[accel_units], GYRO_SCALE[gyro_units]
        self._accel_map = tuple((i, s * a) for i, s in mapping)
        self._gyro_map = tuple((i, s * g) for i, s in mapping)
        self._cdr, self._offsets = _cdr_template(msg)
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
        return self.msg

    def pack(self, gyro: Tuple[float, float, float], accel: Tuple[float, float, float],
             bias: Tuple[float, float, float], stamp_ns: int) -> bytes:
        """
        Return the CDR bytes of the message, from SI values in output axes, for ``publish(bytes)``.

        The bytes of one serialization are patched in place: a test checks that they
        deserialize to exactly what :meth:`fill` builds.
        """
        buf, (stamp_at, gyro_at, accel_at, pack_stamp, pack_vector) = self._cdr, self._offsets
        pack_stamp(buf, stamp_at, *divmod(stamp_ns, 1_000_000_000))
        pack_vector(buf, gyro_at, gyro[0] - bias[0], gyro[1] - bias[1], gyro[2] - bias[2])
        pack_vector(buf, accel_at, *accel)
        return bytes(buf)

    def serialized(self, reading: ImuReading, stamp_ns: int) -> bytes:
        """Return the CDR bytes of the message :meth:`fill` would give."""
        gyro, accel = self.si(reading)
        return self.pack(gyro, accel, self.gyro_bias, stamp_ns)


def _cdr_template(msg: Imu):
    """
    Serialize ``msg`` once and find where its stamp and vectors sit in the bytes.

    The places are found, not computed, so nothing here depends on CDR's alignment rules: the
    stamp and the vectors are set to marker values, serialized, and looked up.
    """
    markers = (-123456789, 987654321, 0.0123456789012345, 0.0234567890123456)
    probe = Imu()
    probe.header.frame_id = msg.header.frame_id
    probe.orientation_covariance = msg.orientation_covariance
    probe.linear_acceleration_covariance = msg.linear_acceleration_covariance
    probe.angular_velocity_covariance = msg.angular_velocity_covariance
    probe.header.stamp.sec, probe.header.stamp.nanosec = markers[0], markers[1]
    probe.angular_velocity.x = probe.angular_velocity.y = probe.angular_velocity.z = markers[2]
    probe.linear_acceleration.x = markers[3]
    probe.linear_acceleration.y = probe.linear_acceleration.z = markers[3]
    data = serialize_message(probe)
    order = '<' if data[1] == 1 else '>'            # the CDR encapsulation header says
    stamp = struct.Struct(order + 'iI')
    vector = struct.Struct(order + 'ddd')
    stamp_at = data.index(stamp.pack(markers[0], markers[1]))
    gyro_at = data.index(vector.pack(*[markers[2]] * 3))
    accel_at = data.index(vector.pack(*[markers[3]] * 3))
    return bytearray(data), (stamp_at, gyro_at, accel_at, stamp.pack_into, vector.pack_into)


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
