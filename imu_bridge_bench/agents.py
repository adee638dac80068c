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
The bench's helper processes, one role each (:mod:`imu_bridge_bench.roles` serves them).

* writers (the device): ``pty-writer``, ``mqtt-writer``, ``ros-talker`` (bare rclpy),
  ``ros-raw-talker`` (the same, prebuilt bytes); commands ``stream``, ``wait``, ``progress``,
  ``halt``, ``probe``;
* observers (what arrived, when): ``ros-subscriber`` on ``imu_data``, and the bare transport
  floors ``pty-reader`` and ``paho-reader``; commands ``arm``, ``status``, ``report``;
* the minimal relays the bridge is measured against, ``serial-relay`` and ``mqtt-relay``: read
  the link as its bare floor does, ``json.loads``, fill one prebuilt ``Imu``, publish.

Times are ``time.time_ns()``: one clock for every process here, the one the bridge stamps with.
"""

import json
import os
import struct
import threading
import time
from typing import Callable, List, Optional

from . import wire

IMU_QOS_DEPTH = 10          # the bridge's publisher: depth 10, reliable
SUBSCRIBER_DEPTH = 10000    # the measuring subscriber keeps up, and queues deep when it cannot


class Role:
    """What every role answers: ``hello`` (what the controller needs to know of it)."""

    def hello(self) -> dict:
        return {}


# -- writers -----------------------------------------------------------------------------------
class Writer(Role):
    """Send sequence-numbered messages at a rate (0: as fast as the wire takes them)."""

    timeout = 2.0

    def __init__(self) -> None:
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._result: dict = {}
        self._sent = 0

    def emit(self, first: int, last: int) -> None:
        """Send messages ``first`` .. ``last - 1`` in one write."""
        raise NotImplementedError

    def emit_recorded(self, seq: int) -> int:
        """
        Send one message in one write; return its send time.

        The time is taken just before the write that carries the whole message: once the write
        returns, the reader it woke may already have run (and stamped it) on the other core.
        """
        now = time.time_ns()
        self.emit(seq, seq + 1)
        return now

    def emit_dropping(self, seq: int) -> bool:
        """Send one message without waiting; return False when the wire was full."""
        self.emit(seq, seq + 1)
        return True

    def finish(self, sent: int) -> dict:
        return {}

    def cmd_probe(self) -> dict:
        self.emit(wire.PROBE, wire.PROBE + 1)
        return {}

    def cmd_stream(self, base: int, count: int, rate: float, record: bool = False,
                   drop: bool = False) -> dict:
        if self._thread is not None:
            raise RuntimeError('a stream is already running')
        self._stop.clear()
        self._result, self._sent = {}, 0
        self._thread = threading.Thread(target=self._run, name='stream', daemon=True,
                                        args=(base, count, rate, record, drop))
        self._thread.start()
        return {}

    def cmd_wait(self, timeout: float = 600.0) -> dict:
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
            if thread.is_alive():
                raise RuntimeError('the stream did not finish in time')
            self._thread = None
        return self._result

    def cmd_progress(self) -> dict:
        return {'running': self._thread is not None and self._thread.is_alive(),
                'sent': self._sent}

    def cmd_halt(self) -> dict:
        self._stop.set()
        return self.cmd_wait()

    def _run(self, base: int, count: int, rate: float, record: bool, drop: bool) -> None:
        send_ns: List[int] = []
        sent = overruns = 0
        error = ''
        start = time.monotonic()
        t0 = time.time_ns()
        try:
            while sent < count and not self._stop.is_set():
                if rate > 0:
                    due = min(count, int((time.monotonic() - start) * rate) + 1,
                              sent + wire.MAX_BATCH)
                    if due <= sent:
                        delay = start + sent / rate - time.monotonic()
                        if delay > 0:
                            time.sleep(delay)
                        continue
                else:
                    due = min(count, sent + 256)
                if drop:
                    for seq in range(sent, due):
                        overruns += not self.emit_dropping(base + seq)
                elif record:
                    for seq in range(sent, due):
                        send_ns.append(self.emit_recorded(base + seq))
                else:
                    self.emit(base + sent, base + due)
                sent = self._sent = due
        except Exception as exc:    # noqa: B902 -- reported to the controller, not raised here
            error = f'{type(exc).__name__}: {exc}'
        t1 = time.time_ns()
        result = {'sent': sent, 'overruns': overruns, 't0_ns': t0, 't1_ns': t1,
                  'achieved': sent / max(1e-9, (t1 - t0) / 1e9), 'fault': error}
        if record:
            result['send_ns'] = send_ns
        result.update(self.finish(sent))
        self._result = result


class PtyWriter(Writer):
    """The device on a pseudo-terminal, with no baud limit."""

    def __init__(self) -> None:
        super().__init__()
        self.wire = wire.PtyWire()

    def hello(self) -> dict:
        return {'path': self.wire.path}

    def emit(self, first: int, last: int) -> None:
        self.wire.write(b''.join([wire.line(seq) + b'\n' for seq in range(first, last)]),
                        self.timeout)

    def emit_dropping(self, seq: int) -> bool:
        return self.wire.try_write(wire.line(seq) + b'\n')

    def close(self) -> None:
        self.wire.close()


class MqttWriter(Writer):
    """The device publishing to the broker over a raw socket."""

    def __init__(self, port: int, topic: str, qos: int) -> None:
        super().__init__()
        self.wire = wire.MqttWire('127.0.0.1', port, topic, qos, f'bench-device-{os.getpid()}')
        self._base_acked = 0

    def emit(self, first: int, last: int) -> None:
        packet = self.wire.packet
        self.wire.write(b''.join([packet(wire.line(seq)) for seq in range(first, last)]),
                        self.timeout)

    def cmd_stream(self, **kwargs) -> dict:
        self._base_acked = self.wire.acked
        return super().cmd_stream(**kwargs)

    def finish(self, sent: int) -> dict:
        return {'acked': self.wire.wait_acked(self._base_acked + sent, 10.0)} \
            if self.wire.qos else {}

    def close(self) -> None:
        self.wire.close()


class RosTalker(Writer):
    """
    Bare rclpy: publish ``Imu`` messages carrying the sequence number (latency floor).

    With ``raw``, it publishes prebuilt CDR bytes (the stamp and the sequence number written
    into them), as the bridge does: 4 us a message here where ``publish()`` of an ``Imu``
    object takes 10 us, CPU that a subscriber on the same two cores then has.
    """

    def __init__(self, raw: bool = False) -> None:
        super().__init__()
        self.ros, self.pub, self.msg = _imu_publisher('imu_bench_talker')
        self.raw = raw
        if raw:
            self.cdr, self.x_at, self.stamp_at = _imu_bytes(self.msg)

    def emit(self, first: int, last: int) -> None:
        if self.raw:
            buf, publish, x_at, stamp_at = self.cdr, self.pub.publish, self.x_at, self.stamp_at
            for seq in range(first, last):
                _STAMP.pack_into(buf, stamp_at, *divmod(time.time_ns(), 1_000_000_000))
                _X.pack_into(buf, x_at, seq)
                publish(bytes(buf))
            return
        msg, publish = self.msg, self.pub.publish
        stamp, accel = msg.header.stamp, msg.linear_acceleration
        for seq in range(first, last):
            stamp.sec, stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
            accel.x = float(seq)
            publish(msg)

    def close(self) -> None:
        self.ros.close()


class RosFleetTalker(Writer):
    """Bare rclpy for a fleet: each sequence number published on ``/imuNN/imu_data`` of each."""

    def __init__(self, devices: int) -> None:
        super().__init__()
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        self.ros, pub, self.msg = _imu_publisher('imu_bench_fleet_talker')
        self.ros.node.destroy_publisher(pub)
        qos = QoSProfile(depth=IMU_QOS_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = [self.ros.node.create_publisher(type(self.msg), f'/imu{i:02d}/imu_data', qos)
                     for i in range(devices)]

    def emit(self, first: int, last: int) -> None:
        msg = self.msg
        stamp, accel = msg.header.stamp, msg.linear_acceleration
        for seq in range(first, last):
            accel.x = float(seq)
            for pub in self.pubs:
                stamp.sec, stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
                pub.publish(msg)

    def close(self) -> None:
        self.ros.close()


# -- observers ---------------------------------------------------------------------------------
class Tally:
    """What arrived of the stream ``base`` .. ``base + count - 1``; replaced on every arm."""

    def __init__(self, base: int = 0, count: int = 0, record: bool = False) -> None:
        self.base, self.end, self.record = base, base + count, record
        self.count = self.first_ns = self.last_ns = 0
        self.seqs: List[int] = []
        self.recv_ns: List[int] = []
        self.stamp_ns: List[int] = []


class Observer(Role):
    """Count (and with ``record``, time) what arrives; probes and strays are counted apart."""

    def __init__(self) -> None:
        self.tally = Tally()
        self.probes = self.others = 0

    def cmd_arm(self, base: int, count: int, record: bool = False) -> dict:
        self.tally = Tally(base, count, record)
        return {}

    def cmd_status(self) -> dict:
        tally = self.tally
        return {'count': tally.count, 'probes': self.probes, 'others': self.others,
                'first_ns': tally.first_ns, 'last_ns': tally.last_ns}

    def cmd_report(self) -> dict:
        tally = self.tally
        return dict(self.cmd_status(), seqs=tally.seqs, recv_ns=tally.recv_ns,
                    stamp_ns=tally.stamp_ns)

    def add(self, seq: int, now: int, stamp: int = 0) -> None:
        tally = self.tally
        if seq == wire.PROBE:
            self.probes += 1
        elif not tally.base <= seq < tally.end:
            self.others += 1
        else:
            if not tally.count:
                tally.first_ns = now
            tally.count += 1
            tally.last_ns = now
            if tally.record:
                tally.seqs.append(seq)
                tally.recv_ns.append(now)
                tally.stamp_ns.append(stamp)


class RosSubscriber(Observer):
    """
    A subscriber on ``imu_data`` in its own process: raw CDR, taken in a loop of its own.

    It also takes (and counts) ``mag``, so that a bridge's ``MagneticField`` publishes reach a
    matched reader, as they would on a robot. The stock ``SingleThreadedExecutor`` takes about
    3,000 messages/s here, less than the bridge publishes; this take loop (an rclpy wait set,
    then every waiting message) keeps up with 40,000/s, so that a loss it counts is the bridge's.
    """

    def __init__(self, reliability: str = 'reliable') -> None:
        super().__init__()
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Imu
        policy = {'reliable': ReliabilityPolicy.RELIABLE,
                  'best_effort': ReliabilityPolicy.BEST_EFFORT}[reliability]
        self.ros = _Ros('imu_bench_subscriber')
        self.imu = Imu
        self.offsets = wire.cdr_offsets()
        from sensor_msgs.msg import MagneticField
        qos = QoSProfile(depth=SUBSCRIBER_DEPTH, reliability=policy)
        self.sub = self.ros.node.create_subscription(Imu, 'imu_data', lambda _: None, qos,
                                                     raw=True)
        self.mag = MagneticField
        self.mag_sub = self.ros.node.create_subscription(MagneticField, 'mag', lambda _: None,
                                                         qos, raw=True)
        self.mag_count = 0
        self._running = True
        self._thread = threading.Thread(target=self._take_loop, name='take', daemon=True)
        self._thread.start()

    def hello(self) -> dict:
        return {'offsets': self.offsets}

    def cmd_mag_taken(self) -> dict:
        """Return how many ``MagneticField`` messages were taken."""
        return {'count': self.mag_count}

    def _take_loop(self) -> None:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        read_x = struct.Struct('<d').unpack_from
        read_u32 = struct.Struct('<I').unpack_from
        off_x, off_sec, off_ns = (self.offsets[k] for k in ('accel_x', 'sec', 'nanosec'))
        imu, add, now_ns = self.imu, self.add, time.time_ns
        handle, mag_handle = self.sub.handle, self.mag_sub.handle
        context = self.ros.node.context.handle
        with handle, mag_handle, context:
            wait_set = _rclpy.WaitSet(2, 0, 0, 0, 0, 0, context)
            while self._running:
                wait_set.clear_entities()
                wait_set.add_subscription(handle)
                wait_set.add_subscription(mag_handle)
                wait_set.wait(100_000_000)
                while mag_handle.take_message(self.mag, True) is not None:
                    self.mag_count += 1
                while True:
                    taken = handle.take_message(imu, True)
                    if taken is None:
                        break
                    now = now_ns()
                    raw = taken[0]
                    stamp = read_u32(raw, off_sec)[0] * 1_000_000_000 + read_u32(raw, off_ns)[0]
                    add(int(read_x(raw, off_x)[0]), now, stamp)

    def close(self) -> None:
        self._running = False
        self._thread.join(2.0)
        self.ros.close()


class SerialSource:
    """Read a pty with pyserial as the bridge does, split lines, hand them on with their time."""

    def __init__(self, path: str, on_lines: Callable[[List[bytes], int], None]) -> None:
        import serial
        self.port = serial.Serial(path, 115200, timeout=None)
        self._on_lines = on_lines
        self._running = True
        self._thread = threading.Thread(target=self._read_loop, name='read', daemon=True)
        self._thread.start()

    def _read_loop(self) -> None:
        port, buf = self.port, b''
        while self._running:
            try:
                data = port.read(port.in_waiting or 1)
            except Exception:   # noqa: B902 -- cancelled or closed: the loop ends
                return
            now = time.time_ns()
            lines = (buf + data).split(b'\n')
            buf = lines.pop()
            self._on_lines(lines, now)

    def close(self) -> None:
        self._running = False
        try:
            self.port.cancel_read()
        except Exception:   # noqa: B902
            pass
        self._thread.join(2.0)
        self.port.close()


class WakeSource(SerialSource):
    """
    The least a serial reader can do: one ``select`` and one ``read`` of all there is per wake-up.

    The tty is opened by pyserial (the bridge's settings); then each wake-up takes every byte
    waiting and hands on the complete lines, as the bridge's reader does, without its framer.
    """

    def _read_loop(self) -> None:
        import select
        fd, abort, buf = self.port.fd, self.port.pipe_abort_read_r, b''
        while self._running:
            ready, _, _ = select.select([fd, abort], [], [])
            if abort in ready:
                return
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:         # a wake-up with nothing after all
                continue
            except OSError:
                return
            now = time.time_ns()
            lines = (buf + data).split(b'\n')
            buf = lines.pop()
            self._on_lines(lines, now)


class PahoSource:
    """Subscribe with paho and hand on every payload (as a list of one) with its time."""

    def __init__(self, port: int, topic: str, qos: int,
                 on_lines: Callable[[List[bytes], int], None]) -> None:
        from imu_bridge.mqtt_link import new_client
        self.client = new_client(f'bench-paho-{os.getpid()}')
        subscribed = threading.Event()
        self.client.on_connect = lambda c, *a: c.subscribe(topic, qos)
        self.client.on_subscribe = lambda *a: subscribed.set()
        self.client.on_message = lambda c, u, m: on_lines([m.payload], time.time_ns())
        self.client.connect('127.0.0.1', port, keepalive=60)
        self.client.loop_start()
        if not subscribed.wait(10.0):
            raise RuntimeError('paho: no SUBACK')

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


class BareReader(Observer):
    """A bare transport floor: count what arrives (and with ``record``, time each message)."""

    def __init__(self, source: Callable[..., object]) -> None:
        super().__init__()
        self.source = source(self._on_lines)

    def _on_lines(self, lines: List[bytes], now: int) -> None:
        tally = self.tally
        if tally.record:
            for text in lines:
                self.add(wire.seq_of(text), now)
        else:
            if not tally.count:
                tally.first_ns = now
            tally.count += len(lines)
            tally.last_ns = now

    def close(self) -> None:
        self.source.close()


class Relay(Role):
    """A minimal relay: ``json.loads`` of a line, fill one prebuilt ``Imu``, publish; no checks."""

    def __init__(self, name: str, source: Callable[..., object]) -> None:
        self.ros, self.pub, self.msg = _imu_publisher(name)
        self.received = 0
        self.prepare()
        self.source = source(self.relay)

    def prepare(self) -> None:
        """Make ready what :meth:`relay` needs, before the first line can come."""

    def hello(self) -> dict:
        return {'pid': os.getpid()}

    def cmd_status(self) -> dict:
        return {'received': self.received}

    def relay(self, lines: List[bytes], stamp_ns: int) -> None:
        msg, publish, loads = self.msg, self.pub.publish, json.loads
        stamp, accel, gyro = msg.header.stamp, msg.linear_acceleration, msg.angular_velocity
        stamp.sec, stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        self.received += len(lines)
        for text in lines:
            try:
                obj = loads(text)
                a, g = obj['accel'], obj['gyro']
            except (ValueError, KeyError, TypeError):
                continue
            accel.x, accel.y, accel.z = a['x'], a['y'], a['z']
            gyro.x, gyro.y, gyro.z = g['x'], g['y'], g['z']
            publish(msg)

    def close(self) -> None:
        self.source.close()
        self.ros.close()


class Forwarder(Relay):
    """
    The process floor: each line that arrives becomes one publish of prebuilt ``Imu`` bytes.

    No parsing: only the sequence number (a slice of the line, for the subscriber's count) and
    the stamp are written into the bytes, with two ``pack_into``.
    """

    def prepare(self) -> None:
        self.cdr, self.x_at, self.stamp_at = _imu_bytes(self.msg)

    def relay(self, lines: List[bytes], stamp_ns: int) -> None:
        buf, publish, seq_of = self.cdr, self.pub.publish, wire.seq_of
        _STAMP.pack_into(buf, self.stamp_at, *divmod(stamp_ns, 1_000_000_000))
        self.received += len(lines)
        for text in lines:
            try:
                _X.pack_into(buf, self.x_at, seq_of(text))
            except ValueError:
                continue
            publish(bytes(buf))


_STAMP = struct.Struct('<iI')
_X = struct.Struct('<d')


def _imu_bytes(msg) -> tuple:
    """Return ``msg`` serialized (a bytearray), where accel.x and the stamp's sec are in it."""
    from rclpy.serialization import serialize_message
    offsets = wire.cdr_offsets(msg.header.frame_id)
    return bytearray(serialize_message(msg)), offsets['accel_x'], offsets['sec']


class _Ros:
    """One rclpy context and node; nothing spins it (publishers and take loops need no spin)."""

    def __init__(self, name: str) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions
        self.context = Context()
        rclpy.init(args=[], context=self.context,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f'{name}_{os.getpid()}', context=self.context)

    def close(self) -> None:
        import rclpy
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _imu_publisher(name: str):
    """Return a node of its own, a publisher as the bridge's on ``imu_data``, and an ``Imu``."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu
    ros = _Ros(name)
    pub = ros.node.create_publisher(Imu, 'imu_data', QoSProfile(
        depth=IMU_QOS_DEPTH, reliability=ReliabilityPolicy.RELIABLE))
    msg = Imu()
    msg.header.frame_id = 'imu_link'
    msg.orientation_covariance[0] = -1.0
    return ros, pub, msg
