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
The devices of the sample-time figures (issue 9), as roles of :mod:`imu_bridge_bench.agents`.

* ``sim-pty-writer`` and ``sim-mqtt-writer``: the simulator's board (crystal with skew, offset
  and wrap, batches, latency-timer bunching, delays, reboots) played by its ``Player``, keeping
  the true time of every sample. Commands ``setup``, ``probe``, ``play``, ``wait``, ``truth``,
  ``halt``. The MQTT board writes each PUBLISH from the player's thread on a raw socket, as an
  ESP32's C client does: paho's hand-over to its network thread would add 0.2-0.5 ms.
* ``mqtt-batch-writer``: the throughput device, ``set_batch`` samples per payload, each with
  its own device time ``t``. No ROS here.
"""

import os
import time
from typing import Dict, List, Optional, Tuple

from imu_bridge.simulator import Board, Crystal, encode, Player, PtyDevice, Schedule

from . import stats, wire
from .agents import MqttWriter

PROBE_TIMEOUT = 2.0
SPIN_S = 0.001            # Player.spin_s: a wake-up here is 0.1-0.5 ms late, a poll 0.05 ms


class WireDevice:
    """The simulated board's MQTT client: one PUBLISH per message, written by the caller."""

    framed = True

    def __init__(self, port: int, topic: str, qos: int) -> None:
        self.wire = wire.MqttWire('127.0.0.1', port, topic, qos,
                                  f'bench-sim-device-{os.getpid()}')
        self._written = 0

    def try_write(self, payload: bytes) -> bool:
        self.wire.write(self.wire.packet(payload.rstrip(b'\n')), PROBE_TIMEOUT)
        self._written += 1
        return True

    def flush(self, timeout: float) -> bool:
        """Wait for the broker to acknowledge every message written (QoS 1)."""
        return not self.wire.qos or self.wire.wait_acked(self._written, timeout)

    def close(self) -> None:
        self.wire.close()


class SimWriter:
    """The simulator's board behind a pty or an MQTT client, played from this process."""

    def __init__(self, device) -> None:
        self.device = device
        self.crystal: Optional[Crystal] = None
        self.board: Optional[Board] = None
        self.player: Optional[Player] = None
        self._result: Dict = {}

    def hello(self) -> dict:
        return {'path': getattr(self.device, 'path', '')}

    def cmd_setup(self, skew_ppm: float, offset_s: float, units: str = 'us',
                  wrap_bits: int = 0, time_field: str = 't') -> dict:
        """
        Power the board on now: its counter reads ``offset_s`` and runs ``skew_ppm`` fast.

        Probes sent from now on carry the same counter, so that the bridge sees one clock from
        the first probe to the last sample.
        """
        self.crystal = Crystal(skew_ppm, offset_s, units, wrap_bits)
        self.board = Board(self.crystal, time_field=time_field, seq=True)
        self.board.start(time.time_ns())
        return {}

    def _write(self, data: bytes) -> None:
        if self.device.framed:
            self.device.try_write(data)
        else:
            self.device.write(data, PROBE_TIMEOUT)

    def cmd_probe(self) -> dict:
        if self.board is None:
            self._write(wire.line(wire.PROBE) + b'\n')
        else:
            self._write(encode(self.board.reading(time.time_ns(), wire.PROBE)))
        return {}

    def cmd_play(self, rate_hz: float, seconds: float, batch: int = 0, bunch_ms: float = 0.0,
                 delay_ms: float = 0.0, reboot_after_s: Optional[float] = None,
                 reboot_silence_s: float = 1.0, seed: int = 1) -> dict:
        """Start the samples now, the counter going on from where the probes left it."""
        if self.board is None or self.crystal is None:
            raise RuntimeError('setup first')
        if self.player is not None:
            raise RuntimeError('a writer plays once')
        start = time.time_ns()
        # Schedule.sends() restarts the board (and its crystal) at the start of the play: let
        # the counter read there what it reads now, so that it runs on without a step.
        self.crystal.offset_s = self.crystal.device_ns(start) / 1e9
        schedule = Schedule(self.board, rate_hz, seconds=seconds, batch=batch,
                            bunch_ms=bunch_ms, delay_ms=delay_ms, framed=self.device.framed,
                            reboot_after_s=reboot_after_s, reboot_silence_s=reboot_silence_s,
                            seed=seed)
        self.player = Player(schedule, self.device, blocking=True, write_timeout=5.0, keep=True,
                             spin_s=SPIN_S)
        self.player.start(start)
        return {'start_ns': start}

    def cmd_wait(self, timeout: float = 600.0) -> dict:
        """Wait for the play to end and for the wire to deliver it; return what was sent."""
        player = self.player
        if player is None:
            raise RuntimeError('nothing is playing')
        if not player.join(timeout):
            raise RuntimeError('the play did not end in time')
        if isinstance(self.device, WireDevice):
            self.device.flush(10.0)
        else:
            self.device.drain(5.0)
        late = [(sent.written_ns - sent.send.at_ns) / 1e6 for sent in player.record]
        samples = player.samples()
        numbered = max((s.seq for s in samples), default=-1) + 1
        return {'start_ns': player.start_ns, 'sent': len(samples),
                'messages': player.sent_messages,
                'never_sent': numbered - len(samples),      # a batch lost in a reboot
                'writes': len(player.record), 'write_late_ms': stats.summary(late),
                'reboots_ns': self.crystal.reboots,
                'fault': '' if player.error is None else repr(player.error)}

    def cmd_truth(self) -> dict:
        """Return the sequence number and true time (host ns) of every sample sent."""
        samples = self.player.samples() if self.player is not None else []
        return {'seqs': [s.seq for s in samples], 'true_ns': [s.true_ns for s in samples]}

    def cmd_halt(self) -> dict:
        if self.player is not None:
            self.player.stop()
        return {}

    def close(self) -> None:
        if self.player is not None:
            self.player.stop()
        self.device.close()


def _sim_pty_writer(args) -> SimWriter:
    return SimWriter(PtyDevice())


def _sim_mqtt_writer(args) -> SimWriter:
    return SimWriter(WireDevice(args.port, args.topic, args.qos))


class BatchMqttWriter(MqttWriter):
    """
    The throughput device: ``batch`` samples per PUBLISH, each with its device time ``t``.

    A sample's ``t`` (microseconds of the host's monotonic clock) is when it fell due at the
    stream's rate, and always 1 us or more after the one before: a batch then carries samples
    taken one period apart, as a board that buffers its IMU readings sends them. A batch leaves
    when its last sample is due; the last, partial batch of a stream leaves at its end. A probe
    is one plain sample object, which any bridge takes.
    """

    def __init__(self, port: int, topic: str, qos: int) -> None:
        super().__init__(port, topic, qos)
        self.batch = 1
        self._pending: List[Tuple[int, int]] = []
        self._packets = 0
        self._period_us = 1.0
        self._last_t = 0

    def cmd_set_batch(self, batch: int) -> dict:
        if not 1 <= batch <= 10000:
            raise ValueError('batch must be 1..10000')
        self.batch = batch
        return {}

    def cmd_stream(self, **kwargs) -> dict:
        self._pending = []
        self._packets = 0
        rate = kwargs.get('rate', 0)
        self._period_us = 1e6 / rate if rate > 0 else 1.0
        return super().cmd_stream(**kwargs)

    def _sample(self, seq: int, t: int) -> bytes:
        return b'%s,"t":%d}' % (wire.line(seq)[:-1], t)

    def _payload(self, samples: List[Tuple[int, int]]) -> bytes:
        if self.batch == 1:
            return self._sample(*samples[0])
        return b'[' + b','.join([self._sample(seq, t) for seq, t in samples]) + b']'

    def emit(self, first: int, last: int) -> None:
        now_us = time.monotonic_ns() // 1000
        count = last - first
        t = self._last_t
        pending = self._pending
        for i, seq in enumerate(range(first, last)):
            t = max(t + 1, int(now_us - (count - 1 - i) * self._period_us))
            pending.append((seq, t))
        self._last_t = t
        size = self.batch
        packets = []
        while len(pending) >= size:
            packets.append(self.wire.packet(self._payload(pending[:size])))
            del pending[:size]
        if packets:
            self._packets += len(packets)
            self.wire.write(b''.join(packets), self.timeout)

    def cmd_probe(self) -> dict:
        self._last_t = max(self._last_t + 1, time.monotonic_ns() // 1000)
        self.wire.write(self.wire.packet(self._sample(wire.PROBE, self._last_t)), self.timeout)
        return {}

    def finish(self, sent: int) -> dict:
        if self._pending:                 # batch > 1: a plain sample never waits
            self.wire.write(self.wire.packet(self._payload(self._pending)), self.timeout)
            self._packets += 1
            self._pending = []
        out = {'payloads': self._packets}
        if self.wire.qos:
            out['acked'] = self.wire.wait_acked(self._base_acked + self._packets, 10.0)
        return out


ROLES = {
    'sim-pty-writer': _sim_pty_writer,
    'sim-mqtt-writer': _sim_mqtt_writer,
    'mqtt-batch-writer': lambda a: BatchMqttWriter(a.port, a.topic, a.qos),
}
