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
What the package's lifecycle nodes share: a ``release()`` that frees everything.

Every transition that must free what it holds uses it; transitions log one line and return a
result, never raise.
"""

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE
ERROR = TransitionCallbackReturn.ERROR


class ManagedNode(LifecycleNode):
    """A lifecycle node whose :meth:`release` frees all it holds, in any state."""

    RELEASING = 'releasing what it holds'     # what on_error says it does, in the node's words

    def release(self) -> None:
        """Free everything the node holds; safe in any state (each node says what)."""
        raise NotImplementedError

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything and go back to unconfigured."""
        self.get_logger().error(f'error while {state.label}: {self.RELEASING}')
        self._state = 'unconfigured'
        return SUCCESS if self._released('error processing') else FAILURE

    def _released(self, transition: str) -> bool:
        try:
            self.release()
        except Exception as exc:    # noqa: B902 -- one line, and a result, never a traceback
            self.get_logger().error(f'{transition} failed: {exc}')
            return False
        return True

    def destroy_node(self) -> None:
        """Release everything, then destroy the node."""
        self.release()
        super().destroy_node()


def autostart(node: LifecycleNode) -> None:
    """Configure and activate ``node`` when its ``autostart`` parameter says so."""
    if node.get_parameter('autostart').value and node.trigger_configure() == SUCCESS:
        node.trigger_activate()
