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

import signal
import sys
import threading
import time
from typing import List, Optional

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.lifecycle.publisher import LifecyclePublisher
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import Imu, Temperature
from std_msgs.msg import String

from .device_clock import DeviceClock, Stamper
from .diagnostics import Health, status
from .errors import TransportError
from .fleet import Fleet
from .gyro_bias_node import GyroBiasManager
from .hardware_interface import fleet_level, HardwareInterface, InterfaceConfig, MqttSettings
from .imu_stream import ImuStream
from .messages import covariance, ImuMessageBuilder, TemperatureMessageBuilder
from .parameters import declare_all, SPECS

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
        self._rate_window = (0.0, 0)         # (monotonic time, published) of the last tick
        self._rate_hz = 0.0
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

    def _interface_config(self) -> InterfaceConfig:
        p = self._param
        password = p('mqtt.password')
        if not password and p('mqtt.password_file'):
            try:
                with open(p('mqtt.password_file'), encoding='utf-8') as stream:
                    password = stream.readline().rstrip('\r\n')
            except OSError as exc:
                raise TransportError(f'cannot read mqtt.password_file '
                                     f'{p("mqtt.password_file")}: {exc.strerror}') from None
        mqtt = MqttSettings(
            host=p('mqtt.host'), port=p('mqtt.port'), topic=p('mqtt.topic'), qos=p('mqtt.qos'),
            keepalive=p('mqtt.keepalive'), clean_session=p('mqtt.clean_session'),
            client_id=p('mqtt.client_id'), username=p('mqtt.username'), password=password,
            tls_enabled=p('mqtt.tls.enabled'), tls_ca_file=p('mqtt.tls.ca_file'),
            tls_cert_file=p('mqtt.tls.cert_file'), tls_key_file=p('mqtt.tls.key_file'),
            tls_insecure=p('mqtt.tls.insecure'), connect_timeout=p('mqtt.connect_timeout_s'),
            backoff_min=p('mqtt.reconnect_min_s'), backoff_max=p('mqtt.reconnect_max_s'),
            protocol=p('mqtt.protocol'),
            max_packet_bytes=p('mqtt.max_packet_bytes') or p('max_line_bytes') + 65536)
        level = fleet_level(mqtt.topic) if p('transport') == 'mqtt' else -1
        if mqtt.topic.split('/').count('+') > 1:
            raise TransportError(f'mqtt.topic {mqtt.topic!r} has more than one + level: fleet '
                                 f'mode takes the device id from exactly one')
        command_topic = p('mqtt.command_topic')
        if level >= 0 and command_topic == SPECS['mqtt.command_topic'].default:
            command_topic = 'esp32/{device}/cmd'
        return InterfaceConfig(
            transport=p('transport'), serial_port=p('serial.port'),
            baud_rate=p('serial.baud_rate'), reconnect_min=p('serial.reconnect_min_s'),
            reconnect_max=p('serial.reconnect_max_s'), max_line_bytes=p('max_line_bytes'),
            max_batch_samples=p('max_batch_samples'), time_field=p('device_time.field'),
            time_limit=1 << (p('device_time.wrap_bits') or 64),
            mqtt=mqtt, command_topic=command_topic, fleet_level=level)

    def _make_stream(self, qos: QoSProfile, device: str = '') -> ImuStream:
        """
        Create the device's builders, clock and lifecycle publishers from the parameters.

        :param device: the device's ROS name in fleet mode: its topics are under ``<device>/``
            and ``{device}`` in ``frame_id`` becomes it; empty for the single device.
        """
        p = self._param
        try:
            accel_cov = covariance(p('linear_acceleration_covariance'),
                                   p('linear_acceleration_stddev'))
            gyro_cov = covariance(p('angular_velocity_covariance'), p('angular_velocity_stddev'))
        except ValueError as exc:
            raise TransportError(f'covariance parameters: {exc}') from None
        frame = p('frame_id')
        if device:
            if frame == SPECS['frame_id'].default:
                frame = '{device}_imu_link'
            frame = frame.replace('{device}', device)
        prefix = f'{device}/' if device else ''
        imu = ImuMessageBuilder(frame, p('accel_units'), p('gyro_units'), p('axes'),
                                accel_cov, gyro_cov)
        source = p('time_source')
        clock = None if source == 'receive' else DeviceClock(
            units=p('device_time.units'), wrap_bits=p('device_time.wrap_bits'),
            window_s=p('device_time.window_s'), max_jump_s=p('device_time.max_jump_s'))
        imu_pub = self.create_lifecycle_publisher(Imu, prefix + 'imu_data', qos)
        temp = temp_period_ns = temp_pub = None
        if p('publish_temperature'):
            temp = TemperatureMessageBuilder(frame)
            rate = p('temperature_rate_hz')
            temp_period_ns = int(1e9 / rate) if rate > 0 else 0
            temp_pub = self.create_lifecycle_publisher(
                Temperature, prefix + p('temperature_topic'), qos)
        return ImuStream(imu_pub, imu, Stamper(source, clock), self.get_logger(),
                         temp_pub, temp, temp_period_ns or 0, qos.depth)

    # -- transitions --------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Read parameters, create the publishers and open the device or broker connection."""
        try:
            if self._refused:
                raise TransportError('; '.join(self._refused.values()))
            config = self._interface_config()
            qos = QoSProfile(depth=self._param('qos.depth'),
                             reliability=RELIABILITY[self._param('qos.reliability')])
            if config.fleet:
                self._fleet = Fleet(
                    self, lambda name: self._make_stream(qos, name),
                    lambda text, topic: self._hw.send(text, topic), self._param('command_topic'),
                    config.command_topic, self._param('fleet.max_devices'),
                    self._param('fleet.forget_after_s'))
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
        self._rate_window = (time.monotonic(), self.published)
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
        self.release()
        self._state = 'unconfigured'
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything, from whichever state."""
        self.release()
        self._state = 'finalized'
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything and go back to unconfigured."""
        self.get_logger().error(f'error while {state.label}: releasing the device')
        self.release()
        self._state = 'unconfigured'
        return SUCCESS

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

    def _measure_rate(self) -> None:
        # Once per diagnostics tick: messages published since the last tick, per second.
        now = time.monotonic()
        then, count = self._rate_window
        if self._state != 'active':
            self._rate_hz = 0.0
        elif now - then >= 0.5:
            self._rate_hz = (self.published - count) / (now - then)
            self._rate_window = (now, self.published)

    def health(self) -> Optional[Health]:
        """Return the bridge's health now, or None while unconfigured."""
        hw = self._hw
        if hw is None:
            return None
        last = hw.counters.last_stamp_ns
        now = time.time_ns()
        extra = self._stream.time_values(now) if self._stream is not None else {}
        extra['batch samples'] = str(hw.counters.batch_samples)
        if self._fleet is not None:
            extra.update(self._fleet.summary())
        gyro_bias = self._gyro_bias
        if gyro_bias is not None:
            extra.update(gyro_bias.diagnostic_values(now / 1e9))
        return Health(
            transport=hw.transport, address=hw.config.address, state=self._state,
            connected=hw.link_up, link_detail=hw.link_detail, received=hw.counters.received,
            published=self.published, dropped=hw.dropped,
            bytes_discarded=hw.framer.bytes_discarded, reconnects=hw.reconnects,
            rate_hz=self._rate_hz,
            age_s=(now - last) / 1e9 if last else float('inf'),
            parse_errors=dict(hw.counters.parse_errors), extra=extra,
            warning=gyro_bias.warning() if gyro_bias is not None else '')

    def _publish_diagnostics(self) -> None:
        self._measure_rate()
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


def main(args=None) -> int:
    """
    Run the node until SIGINT or SIGTERM, then release the device and exit 0.

    rclpy's own signal handlers are off: SIGTERM has been seen to leave a process stuck in
    ``rcl_wait``. Instead both signals are blocked in every thread (DDS's included, which inherit
    the mask) and the main thread takes them with ``sigtimedwait``, while the executor spins on a
    thread of its own; a signal then stops the spin, and the device is released before exit.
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
    node = ImuBridgeNode()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    if node.get_parameter('autostart').value:
        if node.trigger_configure() == SUCCESS:
            node.trigger_activate()
    stop = threading.Event()
    wakeup = node.create_guard_condition(lambda: None)   # ends a spin_once at once

    def spin() -> None:
        try:
            while not stop.is_set():
                executor.spin_once(timeout_sec=1.0)
        except ExternalShutdownException:
            pass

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
    node.get_logger().info('stopping: releasing the device')
    node.destroy_node()
    executor.shutdown()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
