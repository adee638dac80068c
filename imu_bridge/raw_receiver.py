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
10,000 messages/s. A thread that waits on the subscriptions alone, takes every message each
wake-up finds, and after a wake-up that took messages lets the next ones gather for
:data:`GATHER_S` (so that under load one wake-up takes many) is limited by the take itself. The
subscriptions belong to a callback group that the executor never waits on for subscriptions, so
each message is taken exactly once, here.

The wait set is rclpy's own ``_rclpy.WaitSet``, which ``rclpy.wait_for_message`` uses in the same
way; rclpy 7 (Jazzy) has no public wait set.
"""

from contextlib import ExitStack
import threading
import time
from typing import Callable, List, Tuple

from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription

from .threads import name_this_thread

Drain = Callable[[object], None]    # takes every message waiting on a subscription handle
GATHER_S = 0.002                    # after a wake-up that took messages, before the next wait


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
        self.failure = ''                   # why the thread ended, when it was not stopped

    def add(self, sub: Subscription, drain: Drain) -> None:
        """Take ``sub``'s messages from now on (``sub`` created with :attr:`group`)."""
        self._subs = self._subs + [(sub, drain)]
        self._changed = True
        self._wake.trigger()

    def start(self) -> None:
        """Start the thread."""
        self._stopping = False
        self.failure = ''
        self._thread = threading.Thread(target=self._run, name='db-receive', daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """
        Stop the thread, take what DDS holds for it once more, forget the subscriptions.

        No message is taken once this returns. The last take runs on the caller's thread: a
        message that had arrived but was not taken yet (the thread gathers for a moment after
        each wake-up) is kept, not dropped with the subscription.
        """
        thread, self._thread = self._thread, None
        self._stopping = True
        self._wake.trigger()
        if thread is not None:
            thread.join()
        for sub, drain in self._subs:
            try:
                with sub.handle:
                    drain(sub.handle)
            except Exception:   # noqa: B902 -- a handle gone, or the drain that ended the thread
                pass
        self._subs = []
        self._changed = True

    def destroy(self) -> None:
        """Stop, and destroy the guard condition."""
        self.stop()
        self._wake.destroy()

    def _run(self) -> None:
        name_this_thread('db-receive')
        try:
            self._receive()
        except Exception as exc:    # noqa: B902 -- the node's status says it: nothing is taken
            self.failure = f'{type(exc).__name__}: {exc}'

    def _receive(self) -> None:
        # The subscriptions' handles are held while the set is unchanged (entering them is the
        # dearer part of a wake-up); a change, or the stop, wakes the wait and lets them go.
        while not self._stopping:
            # The flag first: a subscription added after the list is read sets it again and
            # ends the wait; read first, such an add was lost, and its messages never taken.
            self._changed = False
            subs = self._subs
            try:
                with ExitStack() as held:
                    for sub, _ in subs:
                        held.enter_context(sub.handle)
                    held.enter_context(self._wake.handle)
                    held.enter_context(self._context.handle)
                    self._serve(subs)
            except InvalidHandle:
                self._changed = True        # a subscription went while it was waited on

    def _serve(self, subs) -> None:
        wait_set = _rclpy.WaitSet(len(subs), 1, 0, 0, 0, 0, self._context.handle)
        handles = [(sub.handle, sub.handle.pointer, drain) for sub, drain in subs]
        wake = self._wake.handle
        while not self._stopping and not self._changed:
            wait_set.clear_entities()
            for handle, _, _ in handles:
                wait_set.add_subscription(handle)
            wait_set.add_guard_condition(wake)
            wait_set.wait(-1)
            ready = wait_set.get_ready_entities('subscription')
            if not ready:
                continue
            for handle, pointer, drain in handles:
                if pointer in ready:
                    drain(handle)
            # Let the next messages gather: one wake-up then takes many. The writer commits
            # every commit.interval_s, so a few milliseconds here cost nothing, and DDS holds
            # qos.depth messages meanwhile.
            time.sleep(GATHER_S)
