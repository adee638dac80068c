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
The ROS side of ``device_time.state_file``: restore each stream's clock, save them every second.

The node creates one :class:`ClockStateManager` at configure when the parameter names a file,
and destroys it when it releases (after the reader stopped, so the last save is the clocks'
state then). The file, its marks and what a restore may take are :mod:`imu_bridge.clock_state`'s
(no ROS there); this module only decides when, on the executor thread or in a transition.
"""

import time
from typing import Callable, Dict, Optional

from .clock_state import ClockFile
from .config import clock_address, clock_state_file, Getter, InterfaceConfig

SAVE_PERIOD_S = 1.0         # how often the kept device clocks are written to the state file


def clock_state_manager(node, p: Getter, config: InterfaceConfig,
                        streams: Callable[[], Dict[str, object]]) -> Optional['ClockStateManager']:
    """Return the manager of ``device_time.state_file``, or None when it names no file."""
    path = clock_state_file(p)
    if path is None:
        return None
    return ClockStateManager(node, path, clock_address(config), p('device_time.window_s'),
                             p('fleet.max_devices') if config.fleet else 1, streams)


class ClockStateManager:
    """Keep the device clocks of a node's streams in their state file."""

    def __init__(self, node, path: str, address: str, window_s: float, devices: int,
                 streams: Callable[[], Dict[str, object]]) -> None:
        """
        Open the state file, log what it holds and start saving.

        :param address: the device or broker the clocks are of (``config.clock_address``).
        :param devices: at most this many device clocks are kept (1, or ``fleet.max_devices``).
        :param streams: device name ('' for a single device) -> its ImuStream, now.
        :raises OSError: the file cannot be used (see :class:`ClockFile`).
        """
        clocks = ClockFile(path, address, window_s, time.time_ns(), devices)
        self._node, self._clocks, self._streams = node, clocks, streams
        self._saved: dict = {}      # what was last written: device -> the state taken
        try:
            node.get_logger().info(clocks.summary)
            self._timer = node.create_timer(SAVE_PERIOD_S, self.save)
        except BaseException:
            clocks.close()          # its marks file is locked: the next configure needs it
            raise

    def restore(self, device: str, stream) -> None:
        """Continue ``stream``'s clock from the file (before its first sample); log the result."""
        clocks = self._clocks
        self._node.get_logger().info(clocks.restore(device, stream.stamper, time.time_ns()))
        stream.keep_clock_state(clocks.marker(device))

    def forget(self, device: str, stream) -> None:
        """Let a device the fleet forgot go, keeping its clock's last state (under its lock)."""
        self._clocks.forget(device, stream.stamper.state())

    def save(self, final: bool = False) -> None:
        """
        Write the device clocks to the file (the executor's timer, or a transition).

        Periodically, the states the reader thread last took; ``final`` (the reader stopped):
        the clocks' states now. Nothing is written while no stream took a new state since the
        last write (after a final one: until reading starts again), so that a tick after
        deactivate does not write the reader's older state over the final one.
        """
        streams = self._streams()
        taken = {k: s.clock_state for k, s in streams.items()}
        if not final and taken.keys() == self._saved.keys() and all(
                v is self._saved[k] for k, v in taken.items()):
            return
        states = {k: s.stamper.state() for k, s in streams.items()} if final else taken
        try:
            self._clocks.save(states, time.time_ns())
        except Exception as exc:    # noqa: B902 -- the executor's timer, or release(): go on
            self._node.get_logger().warning(f'could not write device_time.state_file: {exc}',
                                            throttle_duration_sec=60.0)
        self._saved = taken

    def destroy(self) -> None:
        """Save the clocks' states now (the reader stopped), stop the timer, close the file."""
        self.save(final=True)
        self._node.destroy_timer(self._timer)
        self._clocks.close()
