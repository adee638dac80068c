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
The ``hardware_interface`` lifecycle node: parameters, transitions and publishers, wired.

configure opens the device or connects to the broker, activate starts reading or subscribes,
deactivate stops that, cleanup closes, shutdown releases from any state (docs/running.md). What
the parameters mean is :mod:`imu_bridge.config`; the transport is behind the HardwareInterface;
the samples go through an ImuStream per device. Every transition catches what it raises, logs
one line and returns a result (rclpy would otherwise swallow it and return ERROR silently).
"""

import sys
import time
from typing import List, Optional

from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from std_msgs.msg import String

from .clock_state import ClockFile
from .config import clock_address, clock_state_file, ConfigError, diagnostics_settings, \
    interface_config, stream_config, waits_for_subscriber
from .diagnostics import Health
from .diagnostics_node import DiagnosticsManager
from .errors import TransportError
from .fleet import Fleet
from .gyro_bias_node import GyroBiasManager
from .hardware_interface import HardwareInterface
from .imu_stream import ImuStream, make_stream
from .managed_node import autostart, ERROR, FAILURE, ManagedNode, SUCCESS
from .parameters import declare_all, qos_profile, refused_change
from .process import run_node

NODE_NAME = 'hardware_interface'
CLOCK_SAVE_PERIOD_S = 1.0        # how often a kept device clock is written to its state file
SUBSCRIBER_POLL_S = 0.05         # qos.wait_for_subscriber: how often imu_data's matches are asked


class ImuBridgeNode(ManagedNode):
    """Publish ``sensor_msgs/Imu`` on ``imu_data`` from an ESP32 over serial or MQTT."""

    RELEASING = 'releasing the device'

    def __init__(self, node_name: str = NODE_NAME, **kwargs) -> None:
        self._hw: Optional[HardwareInterface] = None
        self._stream: Optional[ImuStream] = None
        self._fleet: Optional[Fleet] = None
        self._owned: List[tuple] = []        # (destroy, entity) created at configure
        self._gyro_bias: Optional[GyroBiasManager] = None
        self._diagnostics: Optional[DiagnosticsManager] = None
        self._clocks: Optional[ClockFile] = None       # device_time.state_file, if kept
        self._saved_clocks: dict = {}
        self._wait_for_subscriber = False    # qos.wait_for_subscriber, read at configure
        self._waiting = None                 # the timer that starts reading once heard
        self._state = 'unconfigured'
        self._published_before = 0           # by the streams of earlier configures
        super().__init__(node_name, **kwargs)
        self._refused = declare_all(self)     # and logs what it refused
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _on_set_parameters(self, params: List[Parameter]) -> SetParametersResult:
        reason = refused_change([(p.name, p.value) for p in params], self._state)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        for param in params:
            self._refused.pop(param.name, None)
            if param.name == 'gyro_bias' and self._gyro_bias is not None:
                self._gyro_bias.on_parameter(param.value)
        return SetParametersResult(successful=True)

    def _param(self, name: str):
        return self.get_parameter(name).value

    # -- transitions --------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Read parameters, create the publishers and open the device or broker connection."""
        p = self._param
        try:
            if self._refused:
                raise ConfigError('; '.join(self._refused.values()))
            config = interface_config(p)
            qos = qos_profile(p)
            self._wait_for_subscriber = waits_for_subscriber(p, config)
            path = clock_state_file(p)
            if path is not None:
                self._clocks = ClockFile(
                    path, clock_address(config), p('device_time.window_s'), time.time_ns(),
                    p('fleet.max_devices') if config.fleet else 1)
                self.get_logger().info(self._clocks.summary)
                self._owned.append((self.destroy_timer, self.create_timer(
                    CLOCK_SAVE_PERIOD_S, self._save_clocks)))

            def new_stream(device: str = '') -> ImuStream:
                stream = make_stream(self, stream_config(p, device), qos)
                if self._clocks is not None:
                    self.get_logger().info(
                        self._clocks.restore(device, stream.stamper, time.time_ns()))
                    stream.keep_clock_state(self._clocks.marker(device))
                return stream
            if config.fleet:
                self._fleet = Fleet(
                    self, new_stream,
                    lambda text, topic: self._hw.send(text, topic), p('command_topic'),
                    config.command_topic, p('fleet.max_devices'), p('fleet.forget_after_s'),
                    config.fleet_level)
                sink, on_link = self._fleet.publish, None
            else:
                self._stream = new_stream()
                self._owned += [(self.destroy_lifecycle_publisher, pub)
                                for pub in self._stream.publishers]
                sink, on_link = self._stream.publish, self._stream.link_changed
            self._hw = HardwareInterface(config, sink, self.get_logger(), on_link=on_link)
            self._hw.connect()
            self._owned.append((self.destroy_subscription, self.create_subscription(
                String, p('command_topic'), self._on_command, 10)))
            if self._stream is not None:      # fleet mode: no per-device calibration (yet)
                self._gyro_bias = GyroBiasManager(self, self._stream)
            self._diagnostics = DiagnosticsManager(
                self, diagnostics_settings(p), self._hw, self._stream, self._fleet,
                self._gyro_bias, lambda: self.published, self._state_label)
        except Exception as exc:    # noqa: B902 -- report every failure, leave nothing open
            self.get_logger().error(f'configure failed: {exc}')
            self._released('cleaning up after the failed configure')
            return FAILURE
        self._state = 'inactive'
        self.get_logger().info(f'configured: {config.transport} {config.address}')
        return SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Enable the publishers, then start reading (so no first reading meets a closed door)."""
        result = super().on_activate(state)
        try:
            if self._fleet is not None:
                self._fleet.activated(time.time_ns())
            if self._wait_for_subscriber and not self._imu_pub.get_subscription_count():
                self._waiting = self.create_timer(SUBSCRIBER_POLL_S, self._start_when_heard)
            else:
                self._hw.start()
        except Exception as exc:    # noqa: B902
            self.get_logger().error(f'activate failed: {exc}')
            self._stop_waiting()
            self._hw.stop()
            super().on_deactivate(state)
            return FAILURE
        self._state = 'active'
        if self._gyro_bias is not None:
            self._gyro_bias.on_activate()
        self._diagnostics.activated()
        topic = self._imu_pub.topic_name if self._imu_pub is not None else \
            f'<device>/imu_data for {self._hw.config.mqtt.topic}'
        waiting = ', reading once a subscriber is matched (qos.wait_for_subscriber)' \
            if self._waiting is not None else ''
        self.get_logger().info(f'active: publishing {topic}{waiting}')
        return result

    def _start_when_heard(self) -> None:
        """Start reading once imu_data has a subscriber (the executor's timer, while active)."""
        if self._waiting is None or not self._imu_pub.get_subscription_count():
            return
        try:
            self._hw.start()
        except Exception as exc:    # noqa: B902 -- the executor's timer: try again next tick
            self.get_logger().error(f'could not start reading: {exc}', throttle_duration_sec=5.0)
            return
        self._stop_waiting()
        self.get_logger().info(f'a subscriber on {self._imu_pub.topic_name}: reading '
                               f'{self._hw.config.address}')

    def _state_label(self) -> str:
        """Return the lifecycle state for diagnostics, and whether activate still waits."""
        if self._waiting is not None:
            return f'{self._state} (waiting for a subscriber: qos.wait_for_subscriber)'
        return self._state

    def _stop_waiting(self) -> None:
        timer, self._waiting = self._waiting, None
        if timer is not None:
            self.destroy_timer(timer)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop reading; no message is published once this returns."""
        try:
            if self._gyro_bias is not None:
                self._gyro_bias.on_deactivate()
            self._stop_waiting()
            self._hw.stop()
            self._save_clocks(final=True)
        except Exception as exc:    # noqa: B902
            # FAILURE would leave it 'active' with dispatching already off: an error instead,
            # and on_error releases everything (DESIGN.md, lifecycle contract).
            self.get_logger().error(f'deactivate failed: {exc}')
            return ERROR
        self._state = 'inactive'
        self.get_logger().info(f'inactive ({self.published} messages published so far)')
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Close the device or broker connection and destroy the publishers."""
        if not self._released('cleanup'):
            return ERROR                      # on_error releases what is left
        self._state = 'unconfigured'
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything, from whichever state."""
        released = self._released('shutdown')
        self._state = 'finalized'
        return super().on_shutdown(state) if released else FAILURE

    def release(self) -> None:
        """Stop and close whatever is open, and destroy the publishers; safe in any state."""
        self._stop_waiting()
        hw, self._hw = self._hw, None
        if hw is not None:
            try:
                hw.close()
            except Exception as exc:    # noqa: B902 -- releasing must go on
                self.get_logger().error(f'closing the device failed: {exc}')
        self._save_clocks(final=True)
        if self._clocks is not None:
            self._clocks.close()
        self._clocks, self._saved_clocks = None, {}
        for name in ('_diagnostics', '_gyro_bias'):
            part = getattr(self, name)
            setattr(self, name, None)
            if part is not None:
                part.destroy()
        self._published_before = self.published
        fleet, self._stream, self._fleet = self._fleet, None, None
        if fleet is not None:
            fleet.close()
        while self._owned:
            destroy, entity = self._owned.pop()
            destroy(entity)

    def _save_clocks(self, final: bool = False) -> None:
        """
        Write the device clocks to their state file (the executor thread, or a transition).

        Periodically, the states the reader thread last took; ``final`` (the reader stopped):
        the clocks' states now. Nothing is written while nothing changed.
        """
        clocks = self._clocks
        if clocks is None:
            return
        if self._fleet is not None:
            streams = {d.name: d.stream for d in self._fleet.devices.values()}
        else:
            streams = {'': self._stream} if self._stream is not None else {}
        states = {k: s.stamper.state() if final else s.clock_state for k, s in streams.items()}
        if states.keys() == self._saved_clocks.keys() and all(
                v is self._saved_clocks[k] for k, v in states.items()):
            return
        try:
            clocks.save(states, time.time_ns())
        except Exception as exc:    # noqa: B902 -- the executor's timer, or release(): go on
            self.get_logger().warning(f'could not write device_time.state_file: {exc}',
                                      throttle_duration_sec=60.0)
        self._saved_clocks = states

    @property
    def published(self) -> int:
        """Return the Imu messages this node has published."""
        parts = (self._stream, self._fleet)
        return self._published_before + sum(p.published for p in parts if p is not None)

    @property
    def _imu_pub(self):
        return self._stream.publishers[0] if self._stream is not None else None

    @property
    def hardware(self) -> Optional[HardwareInterface]:
        """Return the hardware interface while configured (for tests and diagnostics)."""
        return self._hw

    # -- commands and diagnostics (executor thread) -------------------------------------------
    def _on_command(self, msg: String) -> None:
        try:
            if self._hw is None:
                raise TransportError('not configured')
            self._hw.send(msg.data)
        except TransportError as exc:
            self.get_logger().warning(f'command not sent: {exc}', throttle_duration_sec=5.0)

    def health(self) -> Optional[Health]:
        """Return the bridge's health now, or None while unconfigured."""
        diagnostics = self._diagnostics
        return diagnostics.health() if diagnostics is not None else None


def main(args=None) -> int:
    """Run the node until SIGINT or SIGTERM (see :mod:`imu_bridge.process`), then exit 0."""
    return run_node(ImuBridgeNode, args, autostart)


if __name__ == '__main__':
    sys.exit(main())
