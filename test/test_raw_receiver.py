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

"""The writer's receiving thread takes every subscription it is given, whenever it is added."""

from harness import wait_until
from imu_bridge.raw_receiver import RawReceiver
from rclpy.duration import Duration
from rclpy.qos import QoSProfile
from std_msgs.msg import String


class _Receiver(RawReceiver):
    """A receiver whose thread, as it reads its list the first time, meets an add()."""

    def __init__(self, context, late) -> None:
        self._late = late                    # (sub, drain) added while the list is read
        super().__init__(context)

    @property
    def _subs(self):
        value = self.__dict__['_subs']
        late, self._late = self._late, None
        if late is not None:
            self.add(*late)                  # what the executor thread may do just then
        return value

    @_subs.setter
    def _subs(self, value) -> None:
        self.__dict__['_subs'] = value


def test_a_subscription_added_while_the_thread_reads_its_list_is_served(ros):
    """
    The lost update behind a writer that stored nothing (make test's chaos run, once).

    on_activate starts the thread, then adds the subscriptions; an add that came between the
    thread's reading of the list and its clearing of the changed flag was lost: the thread
    then waited on the old list for good.
    """
    node = ros.client
    got = []
    receiver = _Receiver(ros.context, None)
    sub = node.create_subscription(String, 'raw_receiver_test', lambda _: None,
                                   QoSProfile(depth=10), raw=True, callback_group=receiver.group)

    def drain(handle) -> None:
        while (taken := handle.take_message(String, True)) is not None:
            got.append(taken[0])
    receiver._late = (sub, drain)
    pub = node.create_publisher(String, 'raw_receiver_test', 10)
    receiver.start()
    try:
        assert wait_until(lambda: pub.get_subscription_count() == 1, 10)
        assert wait_until(lambda: pub.publish(String(data='x')) or got, 10, 0.1), \
            'the subscription added during the read was never waited on'
    finally:
        receiver.destroy()
        node.destroy_subscription(sub)
        node.destroy_publisher(pub)


def test_a_drain_that_raises_ends_the_thread_and_says_why(ros):
    """Not InvalidHandle: the thread used to end unseen, the writer "storing" 0 rows/s."""
    node = ros.client
    receiver = RawReceiver(ros.context)
    sub = node.create_subscription(String, 'raw_receiver_fails', lambda _: None,
                                   QoSProfile(depth=10), raw=True, callback_group=receiver.group)

    def drain(handle) -> None:
        handle.take_message(String, True)
        raise RuntimeError('a defect in a drain')
    receiver.add(sub, drain)
    pub = node.create_publisher(String, 'raw_receiver_fails', 10)
    receiver.start()
    try:
        assert receiver.failure == ''
        assert wait_until(lambda: pub.publish(String(data='x')) or receiver.failure, 10, 0.1)
        assert receiver.failure == 'RuntimeError: a defect in a drain'
        assert wait_until(lambda: not receiver._thread.is_alive(), 5)
    finally:
        receiver.destroy()
        node.destroy_subscription(sub)
        node.destroy_publisher(pub)


def test_stop_takes_what_dds_holds_and_the_thread_had_not_taken(ros):
    """Messages in the reader's cache at stop (deactivate, SIGTERM) went with the subscription."""
    node = ros.client
    got = []
    receiver = RawReceiver(ros.context)
    sub = node.create_subscription(String, 'raw_receiver_stop', lambda _: None,
                                   QoSProfile(depth=10), raw=True, callback_group=receiver.group)

    def drain(handle) -> None:
        while (taken := handle.take_message(String, True)) is not None:
            got.append(taken[0])
    receiver.add(sub, drain)                        # its thread never runs: nothing taken yet
    pub = node.create_publisher(String, 'raw_receiver_stop', 10)
    try:
        assert wait_until(lambda: pub.get_subscription_count() == 1, 10)
        for i in range(5):
            pub.publish(String(data=str(i)))
        assert pub.wait_for_all_acked(Duration(seconds=10))     # in the reader's cache
        receiver.stop()
        assert len(got) == 5
    finally:
        receiver.destroy()
        node.destroy_subscription(sub)
        node.destroy_publisher(pub)
