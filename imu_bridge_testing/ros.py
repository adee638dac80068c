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
An rclpy context of its own on the run's domain, its executor on a thread, a client node.

ROS is imported inside the methods, so that importing this module imports no ROS.
"""

import os
import random
import threading
import time

from .streams import Collector


class RosContext:
    """
    A context on a random domain, an executor on a thread, and a client node.

    ROS is imported here and not at the top of the module, so that the tests of the pure
    modules, which use the harness's other helpers, import no ROS at all.
    """

    def __init__(self, name: str = 'test_client', signal_handlers: bool = True) -> None:
        """
        Create the context and start spinning it.

        :param name: the client node's name (the process id is added).
        :param signal_handlers: let rclpy install its own (a program that ends its children in
            a ``finally`` on Ctrl-C wants none).
        """
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        # conftest gives every test its own domain in ROS_DOMAIN_ID; outside pytest, pick one.
        self.domain_id = int(os.environ.get('ROS_DOMAIN_ID') or random.randint(1, 100))
        self.context = Context()
        rclpy.init(args=[], context=self.context, domain_id=self.domain_id,
                   signal_handler_options=None if signal_handlers else SignalHandlerOptions.NO)
        self.client = rclpy.create_node(f'{name}_{os.getpid()}', context=self.context)
        self.node = self.client
        self.last_call_s = 0.0        # how long the last answered call took, discovery aside
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.client)
        self._nodes = [self.client]
        self._clients = {}
        self._thread = threading.Thread(target=self._spin, name='test-executor', daemon=True)
        self._running = True
        self._thread.start()

    def _spin(self) -> None:
        while self._running and self.context.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def add_node(self, node) -> None:
        """Spin ``node`` too (created with ``context=harness.context``)."""
        self._nodes.append(node)
        self.executor.add_node(node)
        self.executor.wake()

    @property
    def env(self) -> dict:
        """Return an environment for child processes on this harness's domain."""
        env = dict(os.environ)
        env['ROS_DOMAIN_ID'] = str(self.domain_id)
        env['PYTHONUNBUFFERED'] = '1'
        return env

    def subscribe(self, msg_type, topic: str, qos=None) -> Collector:
        from rclpy.qos import QoSProfile
        collector = Collector()
        self.client.create_subscription(msg_type, topic, collector,
                                        qos if qos is not None else QoSProfile(depth=1000))
        return collector

    def _client_for(self, srv_type, name: str):
        # One client per service, kept: a brand-new client's first request can be lost when the
        # server has not yet matched the client's reply reader (DDS discovery is per endpoint).
        client = self._clients.get((srv_type, name))
        if client is None:
            client = self._clients[(srv_type, name)] = self.client.create_client(srv_type, name)
        return client

    def call(self, srv_type, name: str, request, timeout: float = 20.0,
             repeat: bool = False):
        """
        Call ``name`` and return the response.

        :param repeat: the request is safe to send again (a query): when no answer comes within
            a second, ask again, until ``timeout``. A server that has not matched this client's
            reply reader yet drops its answer (rmw_fastrtps waits 100 ms for the match, then
            gives up with "client will not receive response"), which a node that has just
            started in another process does on a loaded machine.
        :raises TimeoutError: when the service does not appear or does not answer in time.
        """
        client = self._client_for(srv_type, name)
        deadline = time.monotonic() + timeout
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'service {name} did not appear')
        while True:
            left = deadline - time.monotonic()
            done = threading.Event()
            start = time.perf_counter()
            future = client.call_async(request)
            future.add_done_callback(lambda _: done.set())
            if done.wait(max(min(left, 1.0) if repeat else left, 0.0)):
                self.last_call_s = time.perf_counter() - start
                return future.result()
            client.remove_pending_request(future)
            if not repeat or time.monotonic() >= deadline:
                raise TimeoutError(f'service {name} did not answer')

    def _lifecycle_ready(self, node: str, timeout: float) -> None:
        """
        Make sure that ``node`` can answer this harness's change_state before it is called.

        A transition cannot be asked for twice (a second configure is refused), so its answer
        must not be lost (see :meth:`call`). Both lifecycle clients are made together,
        change_state's first; get_state is then asked until it is answered. A server matches the
        readers of one participant in the order they were announced, so once get_state's reply
        reader is matched, change_state's is too.
        """
        from lifecycle_msgs.srv import ChangeState, GetState
        self._client_for(ChangeState, f'{node}/change_state')
        self.call(GetState, f'{node}/get_state', GetState.Request(), timeout, repeat=True)

    def change_state(self, node: str, label: str, timeout: float = 15.0) -> bool:
        """Ask ``/<node>/change_state`` for a transition, as ``ros2 lifecycle set`` does."""
        from lifecycle_msgs.srv import ChangeState
        self._lifecycle_ready(node, timeout)
        request = ChangeState.Request()
        request.transition.label = label
        return self.call(ChangeState, f'{node}/change_state', request, timeout).success

    def get_state(self, node: str, timeout: float = 15.0) -> str:
        """Return the label of ``/<node>``'s current lifecycle state."""
        from lifecycle_msgs.srv import ChangeState, GetState
        self._client_for(ChangeState, f'{node}/change_state')    # see _lifecycle_ready
        return self.call(GetState, f'{node}/get_state', GetState.Request(), timeout,
                         repeat=True).current_state.label

    def close(self) -> None:
        import rclpy
        self._running = False
        self.executor.wake()
        self._thread.join(timeout=5)
        for node in self._nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)
