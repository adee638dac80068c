"""
The node's parameters: one table that declares, validates and documents them.

Every parameter is read at configure. Its descriptor carries a description, the type, a range where
one exists and the allowed choices, so ``ros2 param describe`` explains it; the README's table is
checked against this one by a test.
"""

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

CONFIGURE_NOTE = 'read at configure; changes are refused unless the node is unconfigured'


@dataclass(frozen=True)
class Spec:
    """One parameter: name, default (which fixes its type) and what it means."""

    name: str
    default: Any
    description: str
    int_range: Optional[Tuple[int, int]] = None
    float_range: Optional[Tuple[float, float]] = None
    choices: Tuple[str, ...] = ()
    secret: bool = False

    def descriptor(self) -> ParameterDescriptor:
        """Return the ROS descriptor for this parameter."""
        text = self.description
        if self.choices:
            text += f' One of: {", ".join(self.choices)}.'
        desc = ParameterDescriptor(name=self.name, description=text,
                                   additional_constraints=CONFIGURE_NOTE)
        if self.int_range:
            desc.integer_range = [IntegerRange(from_value=self.int_range[0],
                                               to_value=self.int_range[1], step=1)]
        if self.float_range:
            desc.floating_point_range = [FloatingPointRange(from_value=self.float_range[0],
                                                            to_value=self.float_range[1],
                                                            step=0.0)]
        return desc

    def check(self, value: Any) -> Optional[str]:
        """Return why ``value`` is refused, or None; ranges are also enforced by rclpy."""
        if self.choices and value not in self.choices:
            return f'{self.name} must be one of {", ".join(self.choices)}, not {value!r}'
        if self.int_range and not self.int_range[0] <= value <= self.int_range[1]:
            return f'{self.name} must be in [{self.int_range[0]}, {self.int_range[1]}], ' \
                   f'not {value}'
        if self.float_range and not self.float_range[0] <= value <= self.float_range[1]:
            return f'{self.name} must be in [{self.float_range[0]:g}, ' \
                   f'{self.float_range[1]:g}], not {value}'
        return None


PARAMETERS: List[Spec] = [
    Spec('transport', 'serial', 'Where the IMU data comes from.', choices=('serial', 'mqtt')),
    Spec('frame_id', 'imu_link', 'header.frame_id of the published messages.'),
    Spec('max_line_bytes', 65536, 'Longest message accepted; longer lines or payloads are '
         'dropped and counted, which bounds memory.', int_range=(64, 16 * 1024 * 1024)),
    Spec('serial.port', '/dev/ttyUSB0', 'Serial device path (a stable /dev/serial/by-id/... '
         'link survives re-enumeration).'),
    Spec('serial.baud_rate', 115200, 'Serial speed in baud.', int_range=(50, 4000000)),
    Spec('serial.reconnect_min_s', 0.1, 'First wait before reopening a lost device, in '
         'seconds; doubles up to serial.reconnect_max_s.', float_range=(0.01, 60.0)),
    Spec('serial.reconnect_max_s', 2.0, 'Longest wait between reopen attempts, in seconds.',
         float_range=(0.01, 300.0)),
    Spec('mqtt.host', 'localhost', 'MQTT broker host name or address.'),
    Spec('mqtt.port', 1883, 'MQTT broker port.', int_range=(1, 65535)),
    Spec('mqtt.topic', 'esp32/imu', 'Topic the device publishes its JSON on.'),
    Spec('mqtt.qos', 1, 'Subscription QoS.', int_range=(0, 2)),
    Spec('mqtt.keepalive', 20, 'Keep-alive interval in seconds.', int_range=(1, 65535)),
    Spec('mqtt.clean_session', True, 'Start a clean MQTT session on every connect.'),
    Spec('mqtt.client_id', '', 'MQTT client id; empty means unique per process (a fixed id '
         'makes two bridges kick each other off the broker).'),
    Spec('mqtt.username', '', 'Broker user name; empty for anonymous.'),
    Spec('mqtt.password', '', 'Broker password (readable by anyone on the ROS graph: prefer '
         'mqtt.password_file). Never logged.', secret=True),
    Spec('mqtt.password_file', '', 'File whose first line is the broker password; used when '
         'mqtt.password is empty.'),
    Spec('mqtt.connect_timeout_s', 5.0, 'How long configure waits for the broker to accept '
         'the connection, in seconds.', float_range=(0.1, 120.0)),
    Spec('mqtt.reconnect_min_s', 0.5, 'First wait before reconnecting to a lost broker, in '
         'seconds; doubles up to mqtt.reconnect_max_s.', float_range=(0.1, 60.0)),
    Spec('mqtt.reconnect_max_s', 4.0, 'Longest wait between reconnect attempts, in seconds.',
         float_range=(0.1, 300.0)),
    Spec('mqtt.tls.enabled', False, 'Connect with TLS (mqtts).'),
    Spec('mqtt.tls.ca_file', '', 'CA certificate(s) that signed the broker certificate; empty '
         'uses the system store.'),
    Spec('mqtt.tls.cert_file', '', 'Client certificate for mutual TLS; empty for none.'),
    Spec('mqtt.tls.key_file', '', 'Private key of the client certificate.'),
    Spec('mqtt.tls.insecure', False, 'Skip verification of the broker certificate (testing '
         'only: it allows a man in the middle).'),
]

SPECS: Dict[str, Spec] = {spec.name: spec for spec in PARAMETERS}


def declare_all(node) -> Dict[str, str]:
    """
    Declare every parameter on ``node``.

    A bad value given at start-up (``--params-file``, ``-p``) must not kill the process: the
    parameter falls back to its default and the returned mapping says why, so that configure can
    fail naming it.

    :return: parameter name -> reason, for the overrides that were refused.
    """
    refused: Dict[str, str] = {}
    for spec in PARAMETERS:
        descriptor = spec.descriptor()
        try:
            node.declare_parameter(spec.name, spec.default, descriptor)
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            refused[spec.name] = f'invalid value for {spec.name}: {exc}'
            node.declare_parameter(spec.name, spec.default, descriptor, ignore_override=True)
            continue
        reason = spec.check(node.get_parameter(spec.name).value)
        if reason:
            refused[spec.name] = reason
    return refused
