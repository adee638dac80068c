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

"""The bridge's ``/diagnostics``, once a second, for the node that owns it (configured)."""

import time
from typing import Callable, Optional

from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Header

from .config import DiagnosticsSettings
from .diagnostics import bridge_health, bridge_statuses, Health, RateMeter, Staleness
from .subscriber_wait import SubscriberWait


class DiagnosticsManager:
    """Measure the rate, tick the fleet, and publish the bridge's health and each device's."""

    def __init__(self, node, settings: DiagnosticsSettings, hw, stream=None, fleet=None,
                 gyro_bias=None, published: Callable[[], int] = lambda: 0,
                 state: Callable[[], str] = lambda: 'inactive',
                 waiting: Callable[[], Optional[SubscriberWait]] = lambda: None) -> None:
        """
        Create the publisher and the timer on ``node``.

        :param hw: the HardwareInterface, for its health snapshot.
        :param stream: the single device's ImuStream, or None in fleet mode.
        :param fleet: the Fleet, or None for a single device.
        :param gyro_bias: the GyroBiasManager, if any.
        :param published: the node's count of published Imu messages.
        :param state: the node's lifecycle state.
        :param waiting: activate's SubscriberWait (qos.wait_for_subscriber), or None. While
            it waits, the state is said with why and the rate meter counts (0 Hz), so that the
            first rate once reading starts is not averaged over the wait.
        """
        self._node, self._settings = node, settings
        self._hw, self._stream, self._fleet, self._bias = hw, stream, fleet, gyro_bias
        self._published, self._state, self._waiting = published, state, waiting
        self.rate = RateMeter()
        self._staleness = Staleness()
        self._pub = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._timer = node.create_timer(1.0, self.publish)

    def activated(self) -> None:
        """Measure the rate from now."""
        self.rate.restart(time.monotonic(), self._published())

    def health(self) -> Health:
        """Return the bridge's health now."""
        link, now, bias = self._hw.health(), time.time_ns(), self._bias
        stream = self._stream
        extra = stream.diagnostic_values(now) if stream is not None else {}
        extra['batch samples'] = str(link.batch_samples)
        if self._fleet is not None:
            extra.update(self._fleet.summary())
        if bias is not None:
            extra.update(bias.diagnostic_values(now / 1e9))
        warning = (bias.warning() if bias is not None else '') or \
            (stream.warning if stream is not None else '')
        waiting = self._waiting()
        waiting_s = waiting.waiting_s() if waiting is not None else None
        state = self._state() if waiting_s is None else \
            f'{self._state()} (waiting for a subscriber: qos.wait_for_subscriber)'
        published_ns = stream.stamper.last_stamped_ns if stream is not None else \
            self._fleet.last_published_ns if self._fleet is not None else 0
        published = self._published()
        ages = self._staleness.tick(time.monotonic(), now, published, published_ns,
                                    link.received, link.last_stamp_ns)
        return bridge_health(link, state, published, self.rate.rate_hz, ages, extra, warning,
                             waiting_s)

    def publish(self) -> None:
        """Publish one ``DiagnosticArray`` (the timer's callback)."""
        active = self._state() == 'active'
        self.rate.tick(time.monotonic(), self._published(), active)
        if self._fleet is not None:
            self._fleet.tick(time.time_ns(), active)
        statuses = bridge_statuses(self.health(), self._node.get_name(), self._settings,
                                   self._fleet, time.time_ns())
        self._pub.publish(DiagnosticArray(
            header=Header(stamp=self._node.get_clock().now().to_msg()), status=statuses))

    def destroy(self) -> None:
        """Destroy the timer and the publisher."""
        timer, self._timer = self._timer, None
        if timer is not None:
            self._node.destroy_timer(timer)
            self._node.destroy_publisher(self._pub)
