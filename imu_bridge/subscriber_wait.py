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
``qos.wait_for_subscriber``: activate starts reading only once ``imu_data`` has a subscriber.

A kept MQTT session then holds the board's messages unacknowledged (or the broker queues them)
until a subscriber, such as the database writer, is matched, so that a bridge killed before DDS
discovery found it has taken nothing it could not publish (docs/durable.md). The executor's timer
asks the publisher for its matches; nothing here runs on the reader's thread.
"""

import time
from typing import Callable, Optional

POLL_S = 0.05           # how often imu_data's matches are asked while waiting


class SubscriberWait:
    """Start reading: at once, or once a publisher has a subscriber, from a timer that polls."""

    def __init__(self, node, publisher, start: Callable[[], None], source: str,
                 wait: bool = True) -> None:
        """
        Call ``start`` (which may raise) now, or with ``wait`` once ``publisher`` is heard.

        :param start: starts reading (``HardwareInterface.start``).
        :param source: what is then read (the device or broker address), for the log line.
        :param wait: ``qos.wait_for_subscriber``; False: start now.
        """
        self._node, self._pub, self._start, self._source = node, publisher, start, source
        self._since = time.monotonic()
        self._timer = None
        if not wait or publisher.get_subscription_count():
            start()
        else:
            node.get_logger().info(f'{publisher.topic_name}: reading once a subscriber is '
                                   'matched (qos.wait_for_subscriber)')
            self._timer = node.create_timer(POLL_S, self._poll)

    def waiting_s(self) -> Optional[float]:
        """Return how long reading has not started (s); None once it did or it was cancelled."""
        return time.monotonic() - self._since if self._timer is not None else None

    def _poll(self) -> None:
        if self._timer is None or not self._pub.get_subscription_count():
            return
        try:
            self._start()
        except Exception as exc:    # noqa: B902 -- the executor's timer: try again next tick
            self._node.get_logger().error(f'could not start reading: {exc}',
                                          throttle_duration_sec=5.0)
            return
        self.cancel()
        self._node.get_logger().info(f'a subscriber on {self._pub.topic_name}: reading '
                                     f'{self._source}')

    def cancel(self) -> None:
        """Stop waiting (deactivate, release); safe to call again."""
        timer, self._timer = self._timer, None
        if timer is not None:
            self._node.destroy_timer(timer)
