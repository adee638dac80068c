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
What the benchmark's device sends, and the two wires it sends it on.

Every message is the seed's JSON line with ``accel.x`` replaced by a sequence number, so that the
subscriber at the far end can say which message it got; the sender keeps the send times. A
probe (sequence -1) is sent until one arrives, because a new DDS subscriber needs a moment of
discovery before a stream is counted. No ROS here.
"""

import socket
import struct
import threading
import time
from typing import Optional

from imu_bridge.simulator import PtyDevice

PROBE = -1
_HEAD = b'{"accel":{"x":'
_REST = b'.0,"y":-1.164,"z":9.775},"gyro":{"x":-0.024,"y":-0.014,"z":-0.001},"Temp":41.01}'
_HEAD_LEN = len(_HEAD)
MAX_BATCH = 1024          # lines per write when a paced writer catches up


def line(seq: int) -> bytes:
    """Return the device line that carries ``seq`` in ``accel.x``, without its newline."""
    return b'%s%d%s' % (_HEAD, seq, _REST)


def seq_of(text: bytes) -> int:
    """Return the sequence number of a line made by :func:`line`."""
    return int(text[_HEAD_LEN:text.index(b'.', _HEAD_LEN)])


# The pty device is the simulator's own: write() waits for the reader and raises TimeoutError
# when nobody reads (a stalled bridge); try_write() drops, as a UART would.
PtyWire = PtyDevice
WriteTimeout = TimeoutError


def _varint(length: int) -> bytes:
    out = bytearray()
    while True:
        length, digit = divmod(length, 128)
        out.append(digit | (0x80 if length else 0))
        if not length:
            return bytes(out)


def _utf8(text: str) -> bytes:
    data = text.encode()
    return struct.pack('!H', len(data)) + data


class MqttWire:
    """
    A lean MQTT 3.1.1 publisher on a raw socket, as an ESP32's C client would be.

    paho's Python client would cost the device more CPU than the bridge it feeds on this
    2-core machine, and at QoS 1 waits for acknowledgements 20 at a time; this one writes
    PUBLISH packets in batches and counts the broker's PUBACKs on a thread.
    """

    def __init__(self, host: str, port: int, topic: str, qos: int, client_id: str) -> None:
        self.qos = qos
        self.acked = 0
        self._pid = 0
        self._header = bytes([0x30 | (qos << 1)])
        self._topic = _utf8(topic)
        sock = socket.create_connection((host, port), timeout=5.0)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        body = _utf8('MQTT') + bytes([4, 0x02]) + struct.pack('!H', 0) + _utf8(client_id)
        sock.sendall(b'\x10' + _varint(len(body)) + body)     # CONNECT, clean, no keepalive
        ack = b''
        while len(ack) < 4:
            chunk = sock.recv(4 - len(ack))
            if not chunk:
                raise ConnectionError('broker closed the connection before CONNACK')
            ack += chunk
        if ack[0] != 0x20 or ack[3] != 0:
            raise ConnectionError(f'broker refused the connection: {ack!r}')
        self._sock = sock
        self._reader = threading.Thread(target=self._count_acks, name='mqtt-acks', daemon=True)
        self._reader.start()

    def packet(self, payload: bytes) -> bytes:
        """Return one PUBLISH packet for ``payload``."""
        if self.qos:
            self._pid = self._pid % 65535 + 1
            body = self._topic + struct.pack('!H', self._pid) + payload
        else:
            body = self._topic + payload
        return self._header + _varint(len(body)) + body

    def write(self, data: bytes, timeout: float) -> None:
        """
        Send packets (already framed) to the broker.

        :raises WriteTimeout: when the broker does not take them within ``timeout`` seconds.
        """
        self._sock.settimeout(timeout)
        try:
            self._sock.sendall(data)
        except socket.timeout:
            raise WriteTimeout('the broker did not take the data') from None

    def _count_acks(self) -> None:
        # Only PUBACKs (4 bytes each) come back: no subscription and no keep-alive.
        received = 0
        while True:
            try:
                chunk = self._sock.recv(65536)
            except OSError:
                return
            if not chunk:
                return
            received += len(chunk)
            self.acked = received // 4

    def wait_acked(self, count: int, timeout: float) -> bool:
        """Wait until the broker has acknowledged ``count`` packets (QoS 1)."""
        deadline = time.monotonic() + timeout
        while self.acked < count:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)
        return True

    def close(self) -> None:
        """Send DISCONNECT and close."""
        try:
            self._sock.sendall(b'\xe0\x00')
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()


def cdr_offsets(frame_id: str = 'imu_link') -> Optional[dict]:
    """
    Return where ``stamp`` and ``linear_acceleration.x`` sit in a serialized ``Imu``.

    A raw (CDR) subscription then reads the sequence number without building a Python message.
    """
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu
    msg = Imu()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec = 0x13579BDF
    msg.header.stamp.nanosec = 0x2468ACE0
    msg.linear_acceleration.x = 12345.678
    raw = serialize_message(msg)
    return {'sec': raw.find(struct.pack('<I', 0x13579BDF)),
            'nanosec': raw.find(struct.pack('<I', 0x2468ACE0)),
            'accel_x': raw.find(struct.pack('<d', 12345.678)),
            'size': len(raw)}
