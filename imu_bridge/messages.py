"""
Build ``sensor_msgs/Imu`` from readings: one prebuilt message, refilled per reading.

The ESP32 sends no orientation, so ``orientation_covariance[0]`` is -1 (REP-145). Building a
message (header, three vectors, three covariance arrays) costs more than filling one, so each
builder owns a message and refills it; callers publish it before the next fill (publish copies).
"""

from sensor_msgs.msg import Imu

from .imu_parser import ImuReading


class ImuMessageBuilder:
    """Fill one ``Imu`` message from readings."""

    def __init__(self, frame_id: str) -> None:
        msg = Imu()
        msg.header.frame_id = frame_id
        msg.orientation_covariance[0] = -1.0     # no orientation estimate
        self.msg = msg
        self._stamp = msg.header.stamp
        self._accel = msg.linear_acceleration
        self._gyro = msg.angular_velocity

    def fill(self, reading: ImuReading, stamp_ns: int) -> Imu:
        """
        Put ``reading`` and its receive time into the message.

        :return: the (shared) message, ready to publish.
        """
        self._stamp.sec, self._stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        accel, gyro = self._accel, self._gyro
        accel.x, accel.y, accel.z = reading.accel
        gyro.x, gyro.y, gyro.z = reading.gyro
        return self.msg
