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
A simulated ESP32 + IMU: the device's JSON lines on a pseudo-terminal or an MQTT topic.

No ROS here. ``fake_esp32`` opens a pty, prints its path (and links it at ``--link``), and writes
one JSON object per line at ``--rate`` Hz, like the firmware does over USB serial; ``--mqtt`` sends
the same objects to a broker instead. ``--faults`` mixes in what real links do: lines cut into
fragments, noise before a line, and broken JSON.
"""

import argparse
import errno
import json
import math
import os
import pty
import random
import select
import signal
import sys
import time
import tty
from typing import Callable, Iterator, Optional


def sample(t: float) -> dict:
    """Return a plausible reading at time ``t``: gravity on z, a slow wobble, warm chip."""
    return {
        'accel': {'x': round(0.3 * math.sin(t), 3), 'y': round(0.3 * math.cos(t), 3),
                  'z': round(9.81 + 0.05 * math.sin(3 * t), 3)},
        'gyro': {'x': round(0.02 * math.sin(2 * t), 3), 'y': round(-0.01 * math.cos(t), 3),
                 'z': round(0.005, 3)},
        'Temp': round(41.0 + 0.5 * math.sin(t / 10), 2),
    }


def encode(reading: dict) -> bytes:
    """Return the reading as the firmware prints it: compact JSON and a newline."""
    return json.dumps(reading, separators=(',', ':')).encode() + b'\n'


def with_faults(lines: Iterator[bytes], rng: random.Random,
                probability: float) -> Iterator[bytes]:
    """Yield the lines, some broken the way serial links break them."""
    for line in lines:
        roll = rng.random()
        if roll >= probability:
            yield line
        elif roll < probability / 3:                  # noise before the line
            yield b'\x00\xffgarbage ' + line
        elif roll < 2 * probability / 3:              # broken JSON
            yield line[:len(line) // 2] + b'#' + line[len(line) // 2:]
        else:                                         # fragments, written one by one
            cut = rng.randrange(1, len(line))
            yield line[:cut]
            yield line[cut:]


class PtyDevice:
    """The device end of a pseudo-terminal; the bridge opens ``path`` (or the link)."""

    def __init__(self, link: Optional[str] = None) -> None:
        self.master, self._slave = pty.openpty()
        tty.setraw(self._slave)                       # no echo, no CR/NL translation
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.link = link
        if link:
            tmp = f'{link}.{os.getpid()}.tmp'
            os.symlink(self.path, tmp)
            os.replace(tmp, link)
        self.overruns = 0
        self._received = b''

    def try_write(self, data: bytes) -> bool:
        """Write without blocking; a full buffer loses the data, as a UART would."""
        try:
            os.write(self.master, data)
            return True
        except BlockingIOError:
            self.overruns += 1
            return False

    def write(self, data: bytes, timeout: float = 5.0) -> None:
        """
        Write all of ``data``, waiting while the reader catches up.

        :raises TimeoutError: when nobody reads for ``timeout`` seconds (a stalled bridge).
        """
        view = memoryview(data)
        deadline = time.monotonic() + timeout
        while view:
            try:
                view = view[os.write(self.master, view):]
                continue
            except BlockingIOError:
                pass
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([], [self.master], [], left)[1]:
                raise TimeoutError(f'nobody read {len(view)} bytes from {self.path}')

    def read_line(self, timeout: float = 5.0) -> bytes:
        """
        Return the next line the bridge wrote to the device (a command), newline included.

        :raises TimeoutError: when no full line comes within ``timeout`` seconds.
        """
        deadline = time.monotonic() + timeout
        while b'\n' not in self._received:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.master], [], [], left)[0]:
                raise TimeoutError(f'no line from the bridge on {self.path}')
            self._received += os.read(self.master, 4096)
        line, _, self._received = self._received.partition(b'\n')
        return line + b'\n'

    def close(self) -> None:
        """Unplug: close both ends and remove the link."""
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link:
            try:
                if os.readlink(self.link) == self.path:
                    os.unlink(self.link)
            except OSError:
                pass


class MqttDevice:
    """The device as an MQTT client: each line becomes one message on ``topic``."""

    def __init__(self, host: str, port: int, topic: str, qos: int) -> None:
        from .mqtt_link import new_client
        self.client = new_client(f'fake_esp32-{os.getpid()}')
        self.topic, self.qos = topic, qos
        self.client.connect(host, port, keepalive=20)
        self.client.loop_start()

    def try_write(self, payload: bytes) -> bool:
        """Publish one line (without its newline) as one message."""
        self.client.publish(self.topic, payload.rstrip(b'\n'), qos=self.qos)
        return True

    def close(self) -> None:
        """Disconnect and stop paho's thread."""
        self.client.disconnect()
        self.client.loop_stop()


def run(write: Callable[[bytes], bool], rate: float, seconds: float, faults: float,
        seed: int) -> int:
    """Send readings at ``rate`` Hz for ``seconds`` (0 = until a signal); return lines sent."""
    rng = random.Random(seed)
    period = 1.0 / rate
    start = time.monotonic()
    sent = 0

    def lines() -> Iterator[bytes]:
        while True:
            yield encode(sample(time.monotonic() - start))

    next_at = start
    for piece in with_faults(lines(), rng, faults):
        if seconds and time.monotonic() - start >= seconds:
            break
        write(piece)
        if piece.endswith(b'\n'):
            sent += 1
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_at = time.monotonic()
    return sent


def main(argv=None) -> int:
    """Run the simulated ESP32 until Ctrl-C, SIGTERM or ``--seconds``."""
    parser = argparse.ArgumentParser(prog='fake_esp32', description=__doc__.split('\n\n')[0])
    parser.add_argument('--rate', type=float, default=100.0, help='lines per second')
    parser.add_argument('--seconds', type=float, default=0.0, help='stop after (0: never)')
    parser.add_argument('--link', help='also make this path a symlink to the pty')
    parser.add_argument('--mqtt', metavar='HOST:PORT', help='publish to a broker, not a pty')
    parser.add_argument('--topic', default='esp32/imu')
    parser.add_argument('--qos', type=int, default=1, choices=(0, 1, 2))
    parser.add_argument('--faults', type=float, default=0.0,
                        help='share of lines to break (0..1)')
    parser.add_argument('--seed', type=int, default=1)
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    device = None
    try:
        if args.mqtt:
            host, _, port = args.mqtt.rpartition(':')
            device = MqttDevice(host or 'localhost', int(port), args.topic, args.qos)
            print(f'fake_esp32: publishing on {args.mqtt} topic {args.topic}', flush=True)
        else:
            device = PtyDevice(args.link)
            print(device.link or device.path, flush=True)
        run(device.try_write, args.rate, args.seconds, args.faults, args.seed)
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        if exc.errno != errno.EIO:
            print(f'fake_esp32: {exc}', file=sys.stderr)
            return 1
    finally:
        if device is not None:
            device.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
