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
Run one node as a process: until SIGINT or SIGTERM, release everything, exit 0 (1: crashed).

If a callback raises, the executor's thread ends: the exception is logged at ERROR, everything is
released as after a signal, and the status is :data:`EXIT_CALLBACK_FAILED` (1), so that a
supervisor that restarts on failure (systemd ``Restart=on-failure``) restarts the process.

rclpy's own signal handlers are off: SIGTERM has been seen to leave a process stuck in
``rcl_wait``. Instead both signals are blocked in every thread (DDS's included, which inherit the
mask) and the main thread takes them with ``sigtimedwait``, while the executor spins on a thread
of its own; a signal then stops the spin, and the node is destroyed (its device released)
before exit.
"""

import os
import signal
import threading
import traceback
from typing import Callable, List, Optional

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from .threads import name_this_thread

EXIT_CALLBACK_FAILED = 1


def run_node(make_node: Callable[[], Node], args=None,
             start: Optional[Callable[[Node], None]] = None,
             stopping: str = 'stopping: releasing the device') -> int:
    """
    Create the node, run ``start`` on it (e.g. autostart's transitions), spin until a signal.

    :param stopping: the line logged when a signal came, before the node is destroyed.
    :return: the process's exit status: 0 after a signal, :data:`EXIT_CALLBACK_FAILED` when a
        callback raised (the executor then stopped).
    """
    signals = {signal.SIGINT, signal.SIGTERM}
    signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    # A thread started before this point (numpy's OpenBLAS pool, at the import of sensor_msgs)
    # does not block them: a signal it takes must only ask for the stop, never raise
    # KeyboardInterrupt into the shutdown below or kill the process (SIGTERM's default).
    requested = threading.Event()
    for signum in signals:
        signal.signal(signum, lambda *_: requested.set())
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = make_node()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    if start is not None:
        start(node)
    stop = threading.Event()
    wakeup = node.create_guard_condition(lambda: None)   # ends a spin_once at once
    failure: List[Exception] = []

    def spin() -> None:
        name_this_thread('imu-executor')
        try:
            while not stop.is_set():
                executor.spin_once(timeout_sec=1.0)
        except ExternalShutdownException:
            pass
        except Exception as error:    # noqa: B902 -- kept for the log line and the status
            failure.append(error)

    spinner = threading.Thread(target=spin, name='imu-executor')
    spinner.start()
    while spinner.is_alive() and not requested.is_set():
        if signal.sigtimedwait(signals, 0.5) is not None:
            break
    for signum in signals:      # stopping now: a second Ctrl-C, or launch's own SIGINT, is moot
        signal.signal(signum, signal.SIG_IGN)
    stop.set()
    wakeup.trigger()
    spinner.join()
    if failure:
        node.get_logger().error(f'{stopping}, exit status {EXIT_CALLBACK_FAILED}: '
                                f'{_described(failure[0])}')
    else:
        node.get_logger().info(stopping)
    node.destroy_node()
    executor.shutdown()
    rclpy.try_shutdown()
    return EXIT_CALLBACK_FAILED if failure else 0


def _described(error: Exception) -> str:
    """Return one line that names ``error`` and where it was raised."""
    frames = traceback.extract_tb(error.__traceback__)
    where = f' at {os.path.basename(frames[-1].filename)}:{frames[-1].lineno}' if frames else ''
    return f'a callback raised {type(error).__name__}: {error}{where}'
