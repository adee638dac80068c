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
The ``hardware_interface`` lifecycle node: parameters, transitions and publishers.

==========  =================================  ====================================
transition  serial                             mqtt
==========  =================================  ====================================
configure   open the device                    connect, wait for the broker's CONNACK
activate    start the reader thread            subscribe and dispatch
deactivate  stop the reader (cancelled read)   unsubscribe, keep the connection
cleanup     close the device                   disconnect
shutdown    release whatever is open           release whatever is open
==========  =================================  ====================================

The node knows no transport details: it hands an :class:`InterfaceConfig` to the
:class:`HardwareInterface` and calls ``connect/start/stop/close``. Every transition catches what it
raises, logs one line and returns FAILURE (rclpy would otherwise swallow the exception and return
ERROR without a word).
"""

import sys
import time
from typing import List, Optional

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.lifecycle.publisher import LifecyclePublisher
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, Temperature
from std_msgs.msg import String

from .config import ConfigError, interface_config, stream_config
from .device_clock import DeviceClock, Stamper
from .diagnostics import Health, RateMeter, status
from .errors import TransportError
from .fleet import Fleet
from .gyro_bias_node import GyroBiasManager
from .hardware_interface import HardwareInterface
from .imu_stream import ImuStream
from .messages import ImuMessageBuilder, TemperatureMessageBuilder
from .parameters import declare_all, SPECS
from .process import run_node

NODE_NAME = 'hardware_interface'
SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE
RELIABILITY = {'reliable': ReliabilityPolicy.RELIABLE,
               'best_effort': ReliabilityPolicy.BEST_EFFORT}


class ImuBridgeNode(LifecycleNode):
    """Publish ``sensor_msgs/Imu`` on ``imu_data`` from an ESP32 over serial or MQTT."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs) -> None:
        self._hw: Optional[HardwareInterface] = None
        self._imu_pub: Optional[LifecyclePublisher] = None
        self._temp_pub: Optional[LifecyclePublisher] = None
        self._stream: Optional[ImuStream] = None
        self._fleet: Optional[Fleet] = None
        self._diag_pub = None
        self._diag_timer = None
        self._command_sub = None
        self._gyro_bias: Optional[GyroBiasManager] = None
        self._state = 'unconfigured'
        self._rate = RateMeter()
        self._published_before = 0           # by the streams of earlier configures
        super().__init__(node_name, **kwargs)
        self._refused = declare_all(self)
        for reason in self._refused.values():
            self.get_logger().error(f'{reason}; configure will fail until it is fixed')
        self.add_on_set_parameters_callback(self._on_set_parameters)

    # -- parameters ---------------------------------------------------------------------------
    def _on_set_parameters(self, params: List[Parameter]) -> SetParametersResult:
        for param in params:
            spec = SPECS.get(param.name)
            if spec is None:
                continue
            if self._state != 'unconfigured' and not spec.live:
                return SetParametersResult(
                    successful=False,
                    reason=f'{param.name} is read at configure; run cleanup first '
                           f'(the node is {self._state})')
            reason = spec.check(param.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        for param in params:
            self._refused.pop(param.name, None)
            if param.name == 'gyro_bias' and self._gyro_bias is not None:
                self._gyro_bias.on_parameter(param.value)
        return SetParametersResult(successful=True)

    def _param(self, name: str):
        return self.get_parameter(name).value

    def _make_stream(self, qos: QoSProfile, device: str = '') -> ImuStream:
        """Create one device's builders, clock and lifecycle publishers (see stream_config)."""
        c = stream_config(self._param, device)
        imu = ImuMessageBuilder(c.frame_id, c.accel_units, c.gyro_units, c.axes,
                                c.accel_covariance, c.gyro_covariance)
        clock = DeviceClock(**c.clock) if c.clock is not None else None
        imu_pub = self.create_lifecycle_publisher(Imu, c.imu_topic, qos)
        temp = temp_pub = None
        if c.temperature_topic is not None:
            temp = TemperatureMessageBuilder(c.frame_id)
            temp_pub = self.create_lifecycle_publisher(Temperature, c.temperature_topic, qos)
        return ImuStream(imu_pub, imu, Stamper(c.time_source, clock), self.get_logger(),
                         temp_pub, temp, c.temperature_period_ns, qos.depth)

    # -- transitions --------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Read parameters, create the publishers and open the device or broker connection."""
        try:
            if self._refused:
                raise ConfigError('; '.join(self._refused.values()))
            config = interface_config(self._param)
            qos = QoSProfile(depth=self._param('qos.depth'),
                             reliability=RELIABILITY[self._param('qos.reliability')])
            if config.fleet:
                self._fleet = Fleet(
                    self, lambda name: self._make_stream(qos, name),
                    lambda text, topic: self._hw.send(text, topic), self._param('command_topic'),
                    config.command_topic, self._param('fleet.max_devices'),
                    self._param('fleet.forget_after_s'), config.fleet_level)
                sink, on_link = self._fleet.publish, None
            else:
                self._stream = self._make_stream(qos)
                self._imu_pub, self._temp_pub = (self._stream.publishers + (None,))[:2]
                sink, on_link = self._stream.publish, self._stream.link_changed
            self._hw = HardwareInterface(config, sink, self.get_logger(), on_link=on_link)
            self._hw.connect()
            self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
            self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)
            self._command_sub = self.create_subscription(
                String, self._param('command_topic'), self._on_command, 10)
            if self._stream is not None:      # fleet mode: no per-device calibration (yet)
                self._gyro_bias = GyroBiasManager(self, self._stream)
        except Exception as exc:    # noqa: B902 -- report every failure, leave nothing open
            self.get_logger().error(f'configure failed: {exc}')
            self.release()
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
            self._hw.start()
        except Exception as exc:    # noqa: B902
            self.get_logger().error(f'activate failed: {exc}')
            self._hw.stop()
            super().on_deactivate(state)
            return FAILURE
        self._state = 'active'
        if self._gyro_bias is not None:
            self._gyro_bias.on_activate()
        self._rate.restart(time.monotonic(), self.published)
        topic = self._imu_pub.topic_name if self._imu_pub is not None else \
            f'<device>/imu_data for {self._hw.config.mqtt.topic}'
        self.get_logger().info(f'active: publishing {topic}')
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop reading; no message is published once this returns."""
        try:
            if self._gyro_bias is not None:
                self._gyro_bias.on_deactivate()
            self._hw.stop()
        except Exception as exc:    # noqa: B902
            # FAILURE would leave it 'active' with dispatching already off: an error instead,
            # and on_error releases everything (DESIGN.md, lifecycle contract).
            self.get_logger().error(f'deactivate failed: {exc}')
            return TransitionCallbackReturn.ERROR
        self._state = 'inactive'
        self.get_logger().info(f'inactive ({self.published} messages published so far)')
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Close the device or broker connection and destroy the publishers."""
        if not self._released('cleanup'):
            return TransitionCallbackReturn.ERROR      # on_error releases what is left
        self._state = 'unconfigured'
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything, from whichever state."""
        released = self._released('shutdown')
        self._state = 'finalized'
        return super().on_shutdown(state) if released else FAILURE

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything and go back to unconfigured."""
        self.get_logger().error(f'error while {state.label}: releasing the device')
        self._state = 'unconfigured'
        return SUCCESS if self._released('error processing') else FAILURE

    def _released(self, transition: str) -> bool:
        try:
            self.release()
        except Exception as exc:    # noqa: B902 -- one line, and a result, never a traceback
            self.get_logger().error(f'{transition} failed: {exc}')
            return False
        return True

    def release(self) -> None:
        """Stop and close whatever is open, and destroy the publishers; safe in any state."""
        hw, self._hw = self._hw, None
        if hw is not None:
            try:
                hw.close()
            except Exception as exc:    # noqa: B902 -- releasing must go on
                self.get_logger().error(f'closing the device failed: {exc}')
        gyro_bias, self._gyro_bias = self._gyro_bias, None
        if gyro_bias is not None:
            gyro_bias.destroy()
        stream, self._stream = self._stream, None
        if stream is not None:
            self._published_before += stream.published
        fleet, self._fleet = self._fleet, None
        if fleet is not None:
            self._published_before += fleet.published
            fleet.close()
        for name, destroy in (('_imu_pub', self.destroy_lifecycle_publisher),
                              ('_temp_pub', self.destroy_lifecycle_publisher),
                              ('_diag_pub', self.destroy_publisher),
                              ('_diag_timer', self.destroy_timer),
                              ('_command_sub', self.destroy_subscription)):
            entity = getattr(self, name)
            if entity is not None:
                setattr(self, name, None)
                destroy(entity)

    def destroy_node(self) -> None:
        """Release the device, then destroy the node."""
        self.release()
        super().destroy_node()

    @property
    def published(self) -> int:
        """Return the Imu messages this node has published."""
        stream, fleet = self._stream, self._fleet
        return self._published_before + (stream.published if stream is not None else 0) + \
            (fleet.published if fleet is not None else 0)

    # -- commands and diagnostics (executor thread) -------------------------------------------
    def _on_command(self, msg: String) -> None:
        hw = self._hw
        try:
            if hw is None:
                raise TransportError('not configured')
            hw.send(msg.data)
        except TransportError as exc:
            self.get_logger().warning(f'command not sent: {exc}', throttle_duration_sec=5.0)

    def health(self) -> Optional[Health]:
        """Return the bridge's health now, or None while unconfigured."""
        hw = self._hw
        if hw is None:
            return None
        link = hw.health()
        now = time.time_ns()
        extra = self._stream.time_values(now) if self._stream is not None else {}
        extra['batch samples'] = str(link.batch_samples)
        if self._fleet is not None:
            extra.update(self._fleet.summary())
        gyro_bias = self._gyro_bias
        if gyro_bias is not None:
            extra.update(gyro_bias.diagnostic_values(now / 1e9))
        return Health(
            transport=link.transport, address=link.address, state=self._state,
            connected=link.connected, link_detail=link.detail, received=link.received,
            published=self.published, dropped=link.dropped,
            bytes_discarded=link.bytes_discarded, reconnects=link.reconnects,
            rate_hz=self._rate.rate_hz,
            age_s=(now - link.last_stamp_ns) / 1e9 if link.last_stamp_ns else float('inf'),
            parse_errors=link.parse_errors, extra=extra,
            warning=gyro_bias.warning() if gyro_bias is not None else '')

    def _publish_diagnostics(self) -> None:
        self._rate.tick(time.monotonic(), self.published, self._state == 'active')
        fleet = self._fleet
        if fleet is not None:
            fleet.tick(time.time_ns(), self._state == 'active')
        health = self.health()
        if health is None or self._diag_pub is None:
            return
        p = self._param
        hardware_id = p('diagnostics.hardware_id') or f'{health.transport}:{health.address}'
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status(health, f'{self.get_name()}: IMU link', hardware_id,
                               p('diagnostics.stale_timeout_s'),
                               p('diagnostics.expected_rate_hz'),
                               p('diagnostics.rate_tolerance'))]
        if fleet is not None:
            array.status += fleet.statuses(
                health, self.get_name(), p('diagnostics.hardware_id'),
                p('diagnostics.stale_timeout_s'), p('diagnostics.expected_rate_hz'),
                p('diagnostics.rate_tolerance'), time.time_ns())
        self._diag_pub.publish(array)

    @property
    def hardware(self) -> Optional[HardwareInterface]:
        """Return the hardware interface while configured (for tests and diagnostics)."""
        return self._hw


def _autostart(node: ImuBridgeNode) -> None:
    if node.get_parameter('autostart').value and node.trigger_configure() == SUCCESS:
        node.trigger_activate()


def main(args=None) -> int:
    """Run the node until SIGINT or SIGTERM (see :mod:`imu_bridge.process`), then exit 0."""
    return run_node(ImuBridgeNode, args, _autostart)


if __name__ == '__main__':
    sys.exit(main())
