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
Fleet mode: many boards through one bridge, one :class:`ImuStream` per device.

The transport hands every good message over with the device id (the text of the MQTT topic's
``+`` level). The first one from a new id creates that device's stream: its publishers
``<device>/imu_data`` and ``<device>/temperature`` under the node's namespace, its builders (frame
``frame_id`` with ``{device}`` replaced), its clock, its counters, and a ``<device>/imu_command``
subscription whose text goes to ``mqtt.command_topic`` with ``{device}`` replaced.

Device ids come from anyone who may publish on the broker, so the registry is bounded: an id that
is not a ROS name component is mapped to one (:func:`ros_name`), or refused; two ids that map to
the same name are refused, not merged; beyond ``fleet.max_devices`` ids are refused. Each refusal
is counted by reason, with one warning per id (the first :data:`NAMED_REFUSALS` ids; later ones are
counted only), so that 10,000 made-up ids grow neither memory nor the ROS graph.
"""

from collections import Counter
from dataclasses import dataclass, field
import re
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence, Set

from diagnostic_msgs.msg import DiagnosticStatus
from std_msgs.msg import String

from .config import DiagnosticsSettings
from .diagnostics import Health, RateMeter, Staleness, status
from .errors import TransportError
from .imu_parser import ImuReading
from .imu_stream import ImuStream

MAX_ID_CHARS = 64            # longer ids are refused: a name, not a payload
NAMED_REFUSALS = 1024        # refused ids remembered (one warning each); later ones only counted
_NOT_NAME = re.compile(r'[^A-Za-z0-9_]')

REFUSED_INVALID = 'invalid id'
REFUSED_COLLISION = 'id collision'
REFUSED_FULL = 'over fleet.max_devices'


def ros_name(device_id: str) -> Optional[str]:
    """
    Return the ROS name component for ``device_id``, or None when it cannot have one.

    Every character other than an ASCII letter, digit or ``_`` becomes ``_``; a name that would
    start with a digit gets a leading ``_`` (``01-a`` -> ``_01_a``). Empty ids, ids longer than
    :data:`MAX_ID_CHARS` and ids of nothing but such characters are refused.
    """
    if not device_id or len(device_id) > MAX_ID_CHARS:
        return None
    name = _NOT_NAME.sub('_', device_id)
    if not name.strip('_'):
        return None
    return '_' + name if name[0].isdigit() else name


@dataclass
class Device:
    """One board of the fleet: its id, its ROS name, its stream and what came from it."""

    device_id: str
    name: str
    stream: ImuStream
    command_sub: object
    received: int = 0
    last_ns: int = 0            # receive time of its last message with samples (its silence)
    heard_ns: int = 0           # ... of its last message, whatever became of it
    rate: RateMeter = field(default_factory=RateMeter)
    staleness: Staleness = field(default_factory=Staleness)
    parse_errors: Counter = field(default_factory=Counter)     # and 'oversize' payloads


class Fleet:
    """The devices of one fleet bridge, created on their first message, bounded."""

    def __init__(self, node, make_stream: Callable[[str], ImuStream],
                 send: Callable[[str, str], None], command_topic: str, mqtt_command_topic: str,
                 max_devices: int, forget_after_s: float, level: int,
                 forget: Optional[Callable[[str, ImuStream], None]] = None) -> None:
        """
        Keep what a new device needs.

        :param node: the lifecycle node (creates the command subscriptions, destroys entities).
        :param make_stream: ROS name -> a new stream with its lifecycle publishers.
        :param send: ``send(text, mqtt_topic)`` publishes a command on the broker.
        :param command_topic: the ROS topic of commands, under ``<device>/``.
        :param mqtt_command_topic: the MQTT topic of commands, ``{device}`` = the device id.
        :param max_devices: most devices (publishers) at once.
        :param forget_after_s: silence after which a device is removed; 0: never.
        :param level: the level of the MQTT topic whose text is the device id.
        :param forget: called with a forgotten device's ROS name and stream, before its
            publishers go (the state file keeps its clock), or None.
        """
        self.level = level
        self.max_devices = max_devices
        self.forget_after_s = forget_after_s
        self.refused: Counter = Counter()
        self.forgotten = 0
        self._node = node
        self._log = node.get_logger()
        self._make_stream = make_stream
        self._forget = forget
        self._send = send
        self._command_topic = command_topic
        self._mqtt_command_topic = mqtt_command_topic
        self._lock = threading.Lock()
        self._by_id: Dict[str, Device] = {}
        self._by_name: Dict[str, Device] = {}
        self._named_refusals: Set[str] = set()
        self._published_before = 0          # by devices since forgotten
        self._last_published_before = 0     # ... and the last receive time they published
        self._active_since_ns = 0           # silence while inactive is ours, not a device's

    # -- the transport thread -----------------------------------------------------------------
    def publish(self, readings: Sequence[ImuReading], receive_ns: int, topic: str,
                refused: Sequence[str] = ()) -> None:
        """
        Take one message of a device: count it and what was refused of it, publish its samples.

        The device is the text of the topic's ``level``.

        A device's stream is created by its first message with samples. Drops of ids without a
        stream are counted by the bridge's status only: counting them per id would let made-up
        ids grow memory.
        """
        device_id = topic.split('/')[self.level]
        with self._lock:
            device = self._by_id.get(device_id)
            if device is None:
                if not readings:
                    return
                device = self._admit(device_id)
                if device is None:
                    return
            device.received += 1
            device.heard_ns = receive_ns
            for kind in refused:
                device.parse_errors[kind] += 1
            if readings:
                device.last_ns = receive_ns
                device.stream.publish(readings, receive_ns)

    def _admit(self, device_id: str) -> Optional[Device]:
        name = ros_name(device_id)
        if name is None:
            return self._refuse(device_id, REFUSED_INVALID, 'it is not a usable ROS name')
        other = self._by_name.get(name)
        if other is not None:
            return self._refuse(device_id, REFUSED_COLLISION,
                                f'it maps to {name!r}, as device {other.device_id!r} does')
        if len(self._by_id) >= self.max_devices:
            return self._refuse(device_id, REFUSED_FULL,
                                f'{self.max_devices} devices are already bridged')
        try:
            stream = self._make_stream(name)
        except Exception as exc:    # noqa: B902 -- the id is refused, the others go on
            return self._refuse(device_id, REFUSED_INVALID, f'its publishers cannot be made: '
                                f'{exc}')
        for pub in stream.publishers:
            pub.on_activate(None)     # the sink is called only while active
        mqtt_topic = self._mqtt_command_topic.replace('{device}', device_id)
        sub = self._node.create_subscription(
            String, f'{name}/{self._command_topic}',
            lambda msg: self._on_command(msg, device_id, mqtt_topic), 10)
        device = Device(device_id, name, stream, sub)
        device.rate.restart(time.monotonic(), 0)
        self._by_id[device_id] = self._by_name[name] = device
        self._log.info(f'new device {device_id!r}: publishing {stream.publishers[0].topic_name}')
        return device

    def _refuse(self, device_id: str, reason: str, why: str) -> None:
        self.refused[reason] += 1
        if device_id in self._named_refusals:
            return None
        if len(self._named_refusals) < NAMED_REFUSALS:
            self._named_refusals.add(device_id)
            self._log.warning(f'dropping the messages of device {device_id[:80]!r}: {why} '
                              f'({reason})')
        elif len(self._named_refusals) == NAMED_REFUSALS:
            self._named_refusals.add('')         # said once: no more names from here on
            self._log.warning(f'{NAMED_REFUSALS} device ids refused so far; further ones are '
                              f'counted in diagnostics, not named')
        return None

    # -- the executor thread ------------------------------------------------------------------
    def _on_command(self, msg: String, device_id: str, mqtt_topic: str) -> None:
        try:
            self._send(msg.data, mqtt_topic)
        except TransportError as exc:
            self._log.warning(f'command to {device_id!r} not sent: {exc}',
                              throttle_duration_sec=5.0)

    def activated(self, now_ns: int) -> None:
        """Note that dispatching starts: silence is counted from now, not from before."""
        self._active_since_ns = now_ns

    def tick(self, now_ns: int, active: bool) -> None:
        """Measure each device's rate and forget those silent for ``forget_after_s`` (active)."""
        now = time.monotonic()
        with self._lock:
            for device in list(self._by_id.values()):
                device.rate.tick(now, device.stream.published, active)
                silent_s = (now_ns - max(device.last_ns, self._active_since_ns)) / 1e9
                if active and self.forget_after_s > 0 and silent_s > self.forget_after_s:
                    self._log.info(f'forgetting device {device.device_id!r}: silent for '
                                   f'{silent_s:.1f} s (fleet.forget_after_s)')
                    if self._forget is not None:
                        self._forget(device.name, device.stream)
                    self._remove(device)
                    self.forgotten += 1

    def _remove(self, device: Device) -> None:
        del self._by_id[device.device_id]
        del self._by_name[device.name]
        self._published_before += device.stream.published
        self._last_published_before = max(self._last_published_before,
                                          device.stream.stamper.last_stamped_ns)
        for pub in device.stream.publishers:
            self._node.destroy_lifecycle_publisher(pub)
        self._node.destroy_subscription(device.command_sub)

    def close(self) -> None:
        """Destroy every device's publishers and subscription (cleanup)."""
        with self._lock:
            for device in list(self._by_id.values()):
                self._remove(device)
            self._named_refusals.clear()

    # -- what the node reports ----------------------------------------------------------------
    @property
    def devices(self) -> Dict[str, Device]:
        """Return a snapshot of the devices, by id."""
        with self._lock:
            return dict(self._by_id)

    @property
    def published(self) -> int:
        """Return the Imu messages published by every device, forgotten ones included."""
        with self._lock:
            return self._published_before + sum(d.stream.published
                                                for d in self._by_id.values())

    @property
    def last_published_ns(self) -> int:
        """Return the newest receive time of a message any device published a sample of."""
        with self._lock:
            return max([self._last_published_before] +
                       [d.stream.stamper.last_stamped_ns for d in self._by_id.values()])

    def summary(self) -> Dict[str, str]:
        """Return the bridge-wide diagnostics key-values of the fleet."""
        values = {'devices': str(len(self._by_id)),
                  'fleet.max_devices': str(self.max_devices),
                  'devices forgotten': str(self.forgotten)}
        for reason in (REFUSED_INVALID, REFUSED_COLLISION, REFUSED_FULL):
            values[f'messages refused: {reason}'] = str(self.refused[reason])
        return values

    def statuses(self, base: Health, node_name: str, settings: DiagnosticsSettings,
                 now_ns: int) -> List[DiagnosticStatus]:
        """Return one status per device, ``<node>: <device>``, with the keys of the bridge's."""
        out = []
        for device in sorted(self.devices.values(), key=lambda d: d.name):
            stream = device.stream
            extra = stream.diagnostic_values(now_ns)
            extra['device id'] = device.device_id
            extra['topic'] = stream.publishers[0].topic_name
            errors = dict(device.parse_errors)
            age_s, received_age_s, unused = device.staleness.tick(
                time.monotonic(), now_ns, stream.published, stream.stamper.last_stamped_ns,
                device.received, device.heard_ns)
            health = Health(
                transport=base.transport, address=base.address, state=base.state,
                connected=base.connected, link_detail=base.link_detail,
                received=device.received,
                published=stream.published, dropped=sum(errors.values()),
                bytes_discarded=0, reconnects=base.reconnects, rate_hz=device.rate.rate_hz,
                age_s=age_s, parse_errors={k: v for k, v in errors.items() if k != 'oversize'},
                extra=extra, warning=stream.warning, received_age_s=received_age_s,
                unused=unused)
            out.append(status(health, f'{node_name}: {device.name}',
                              settings.hardware_id or f'{base.transport}:{device.device_id}',
                              settings))
        return out
