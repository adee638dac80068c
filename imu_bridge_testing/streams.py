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
What a test device sends and what a test subscriber keeps, and the probe-and-settle step.

A new subscriber needs a moment of DDS discovery: messages published before the match are lost.
A test that counts a stream first sends probes until one arrives, then settles, then the stream.
"""

import random
import threading
import time
from typing import Callable, List, Optional

from .processes import wait_until

SEED_LINE = (b'{"accel":{"x":0.037,"y":-1.164,"z":9.775},'
             b'"gyro":{"x":-0.024,"y":-0.014,"z":-0.001},"Temp":41.01}')
SEED_VALUES = ('imu_link', (0.037, -1.164, 9.775), (-0.024, -0.014, -0.001))


def imu_values(msg) -> tuple:
    """Return an Imu's frame id, acceleration and angular velocity (``SEED_VALUES``' shape)."""
    a, g = msg.linear_acceleration, msg.angular_velocity
    return msg.header.frame_id, (a.x, a.y, a.z), (g.x, g.y, g.z)


def quiet(collector, seconds: float) -> bool:
    """Tell whether nothing reached ``collector`` for ``seconds`` (for ``wait_until``)."""
    count = len(collector)
    return not wait_until(lambda: len(collector) > count, seconds)


def error_lines(text: str) -> List[str]:
    """
    Return the ``[ERROR]`` lines of a captured log.

    NUL bytes are dropped: a line a thread writes while capfd's readouterr() truncates its file
    is lost, and the next one is written at the old offset, after a run of NULs (seen once
    in 55 runs of an MQTT lifecycle test, its "[ERROR]" line behind 120 NULs).
    """
    return [line for line in text.replace('\x00', '').splitlines()
            if line.startswith('[ERROR]')]


def mqtt_params(port: int, **extra) -> dict:
    """Return the parameters of a bridge on the test's broker at ``port``, plus ``extra``."""
    return {'transport': 'mqtt', 'mqtt__host': '127.0.0.1', 'mqtt__port': port,
            'mqtt__client_id': 'bridge-under-test', **extra}


def stamp_ns(msg) -> int:
    """Return the stamp of a message with a header (or a ``Time`` itself) in nanoseconds."""
    stamp = getattr(getattr(msg, 'header', None), 'stamp', msg)
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def reading_line(i: int) -> bytes:
    """Return a valid device line whose accel.x is ``i`` (a sequence number)."""
    return (b'{"accel":{"x":%d,"y":0.5,"z":9.8},"gyro":{"x":0.1,"y":0.2,"z":0.3},"Temp":30}'
            % i)


class Collector:
    """A real subscription that keeps what it receives."""

    def __init__(self) -> None:
        self.messages: List = []
        self._lock = threading.Lock()

    def __call__(self, msg) -> None:
        with self._lock:
            self.messages.append(msg)

    def __len__(self) -> int:
        return len(self.messages)

    def clear(self) -> None:
        with self._lock:
            self.messages.clear()

    def wait_count(self, count: int, timeout: float = 5.0) -> bool:
        return wait_until(lambda: len(self.messages) >= count, timeout)

    def values(self) -> List[float]:
        """Return linear_acceleration.x of every Imu received (the tests' sequence numbers)."""
        return [m.linear_acceleration.x for m in self.messages]


def probe_until_received(send: Callable[[], None], collector: Collector,
                         timeout: float = 10.0) -> bool:
    """Send probes until one arrives: DDS discovery takes a moment after a subscription."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        send()
        if wait_until(lambda: len(collector) > 0, 0.2):
            return True
    return False


def settle(collector: Collector, published: Optional[Callable[[], int]] = None,
           send_marker: Optional[Callable[[bytes], None]] = None, timeout: float = 5.0) -> bool:
    """
    Wait until every probe on its way has arrived, then clear the collector.

    A probe sent just before one was received may still be in flight: taken later for a
    message the test counts, it would fail the test now and then. Settling waits for a
    condition, never a fixed time: ``published`` (the bridge's count of what it published on
    the collector's topic, for a bridge in this process) equals what arrived, or a marker line
    (``reading_line(-2)``) sent with ``send_marker`` after the probes has arrived: a stream
    keeps its order, so all before it came first.
    """
    if published is not None:
        done = wait_until(lambda: published() == len(collector), timeout)
    else:
        send_marker(reading_line(-2))
        done = wait_until(lambda: -2.0 in collector.values(), timeout)
    collector.clear()
    return done


def probe_and_settle(send: Callable[[bytes], None], collector: Collector,
                     published: Optional[Callable[[], int]] = None,
                     timeout: float = 10.0) -> bool:
    """
    Probe with ``reading_line(-1)`` until the collector hears the bridge, then :func:`settle`.

    :param send: sends one reading line to the board (adding the framing it needs).
    :return: whether the stream was heard and settled; the collector is left empty.
    """
    if not probe_until_received(lambda: send(reading_line(-1)), collector, timeout):
        return False
    return settle(collector, published, send)


class MqttPublisher:
    """Another MQTT client, as the ESP32 would be."""

    def __init__(self, port: int, topic: str = 'esp32/imu', qos: int = 1) -> None:
        from imu_bridge.mqtt_link import new_client
        self.client = new_client(f'test-esp32-{random.randrange(1 << 30)}')
        self.topic = topic
        self.qos = qos
        self.client.connect('127.0.0.1', port, keepalive=20)
        self.client.loop_start()

    def send(self, payload: bytes, wait: bool = True) -> None:
        info = self.client.publish(self.topic, payload, qos=self.qos)
        if wait and self.qos:
            info.wait_for_publish(timeout=5)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


class ListLog:
    """A logger that keeps its lines as (level, text), for code tested without ROS."""

    def __init__(self) -> None:
        self.lines: List[tuple] = []

    def debug(self, text: str) -> None:
        self.lines.append(('debug', text))

    def info(self, text: str) -> None:
        self.lines.append(('info', text))

    def warning(self, text: str) -> None:
        self.lines.append(('warning', text))

    def error(self, text: str) -> None:
        self.lines.append(('error', text))
