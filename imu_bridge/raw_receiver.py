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
Take the raw messages of some subscriptions on a thread of their own, not through the executor.

An rclpy executor spends tens of microseconds on each wake-up (it rebuilds its wait set from
every entity of the node, makes a task per callback), which caps a Python subscriber near
10,000 messages/s; a thread that waits on the subscriptions alone and takes every message each
wake-up finds is limited by the take itself. The subscriptions belong to a callback group that
the executor never waits on for subscriptions (their QoS events still go through it), so each
message is taken exactly once, here.

The wait set is rclpy's own ``_rclpy.WaitSet``, which ``rclpy.wait_for_message`` uses in the same
way; rclpy 7 (Jazzy) has no public wait set.
"""

from contextlib import ExitStack
import threading
from typing import Callable, List, Tuple

from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription

Drain = Callable[[object], None]    # takes every message waiting on a subscription handle


class ReceiverGroup(ReentrantCallbackGroup):
    """A callback group whose subscriptions the executor leaves alone (and their events not)."""

    def can_execute(self, entity) -> bool:
        """Refuse subscriptions (the receiver takes them); allow everything else."""
        return not isinstance(entity, Subscription) and super().can_execute(entity)


class RawReceiver:
    """A thread that waits on its subscriptions and hands each ready one to its drain."""

    def __init__(self, context) -> None:
        self.group = ReceiverGroup()
        self._context = context
        self._wake = GuardCondition(None, None, context=context)
        self._subs: List[Tuple[Subscription, Drain]] = []
        self._changed = True
        self._stopping = False
        self._thread = None

    def add(self, sub: Subscription, drain: Drain) -> None:
        """Take ``sub``'s messages from now on (``sub`` created with :attr:`group`)."""
        self._subs = self._subs + [(sub, drain)]
        self._changed = True
        self._wake.trigger()

    def start(self) -> None:
        """Start the thread."""
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name='db-receive', daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread: no message is taken once this returns; forget the subscriptions."""
        thread, self._thread = self._thread, None
        self._stopping = True
        self._wake.trigger()
        if thread is not None:
            thread.join()
        self._subs = []
        self._changed = True

    def destroy(self) -> None:
        """Stop, and destroy the guard condition."""
        self.stop()
        self._wake.destroy()

    def _run(self) -> None:
        wait_set = None
        while not self._stopping:
            subs = self._subs
            if self._changed or wait_set is None:
                self._changed = False
                wait_set = _rclpy.WaitSet(len(subs), 1, 0, 0, 0, 0, self._context.handle)
            try:
                with ExitStack() as held:
                    for sub, _ in subs:
                        held.enter_context(sub.handle)
                    held.enter_context(self._wake.handle)
                    held.enter_context(self._context.handle)
                    wait_set.clear_entities()
                    for sub, _ in subs:
                        wait_set.add_subscription(sub.handle)
                    wait_set.add_guard_condition(self._wake.handle)
                    wait_set.wait(-1)
                    if self._stopping:
                        return
                    ready = wait_set.get_ready_entities('subscription')
                    for sub, drain in subs:
                        if sub.handle.pointer in ready:
                            drain(sub.handle)
            except InvalidHandle:
                self._changed = True        # a subscription went while it was waited on
