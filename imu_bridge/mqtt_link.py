"""
The MQTT path: one paho-mqtt client per configure, one payload = one message.

No ROS here. Works with paho-mqtt 2.x (PyPI) and 1.6.x (Ubuntu 24.04's ``python3-paho-mqtt``, which
has no ``CallbackAPIVersion``). :meth:`MqttLink.connect` waits for the broker's CONNACK so that a
configure fails at once, with the reason, when the broker is away or refuses us; afterwards paho's
network thread reconnects with a backoff, and the subscription is renewed in ``on_connect`` so that
it survives a broker restart and a clean session.
"""

from dataclasses import dataclass
import os
import socket
import ssl
import threading
import time
from typing import Callable, Optional
import uuid

import paho.mqtt.client as mqtt

from .errors import TransportError

PayloadSink = Callable[[bytes, int], None]
LinkSink = Callable[[bool, str], None]

try:                                      # paho-mqtt >= 2.0
    from paho.mqtt.enums import CallbackAPIVersion
except ImportError:                       # paho-mqtt 1.6.x
    CallbackAPIVersion = None

PAHO_MAJOR = 1 if CallbackAPIVersion is None else 2


@dataclass
class MqttSettings:
    """What a connection needs; ``password`` never appears in a log line or repr."""

    host: str = 'localhost'
    port: int = 1883
    topic: str = 'esp32/imu'
    qos: int = 1
    keepalive: int = 20
    clean_session: bool = True
    client_id: str = ''
    username: str = ''
    password: str = ''
    tls_enabled: bool = False
    tls_ca_file: str = ''
    tls_cert_file: str = ''
    tls_key_file: str = ''
    tls_insecure: bool = False
    connect_timeout: float = 5.0
    backoff_min: float = 0.5
    backoff_max: float = 5.0

    def __repr__(self) -> str:
        return f'MqttSettings(mqtt{"s" if self.tls_enabled else ""}://{self.host}:{self.port}, ' \
               f'topic={self.topic!r}, qos={self.qos}, client_id={self.client_id!r})'

    @property
    def address(self) -> str:
        """Return the broker as a URL for log lines."""
        return f'{"mqtts" if self.tls_enabled else "tcp"}://{self.host}:{self.port}'


def unique_client_id() -> str:
    """Return a client id unique to this process and call, so two bridges never collide."""
    return f'imu_bridge-{socket.gethostname()[:16]}-{os.getpid()}-{uuid.uuid4().hex[:8]}'


def _code(rc) -> int:
    """Return a paho result/reason code as an int (2.x passes ReasonCode objects)."""
    value = getattr(rc, 'value', rc)
    try:
        return int(value)
    except (TypeError, ValueError):
        return -1


def _connack_text(rc) -> str:
    if PAHO_MAJOR == 1:
        return mqtt.connack_string(rc)
    return str(rc)


_CONNACK_HINTS = {
    1: 'the broker does not speak this MQTT protocol version',
    2: 'the broker rejected the client id',
    3: 'the broker is unavailable',
    4: 'bad user name or password',
    5: 'not authorised (check mqtt.username / mqtt.password)',
    134: 'bad user name or password',
    135: 'not authorised (check mqtt.username / mqtt.password)',
}


class MqttLink:
    """A broker connection that can subscribe, stop dispatching, publish and close."""

    def __init__(self, settings: MqttSettings, on_payload: PayloadSink, on_link: LinkSink,
                 logger) -> None:
        self.settings = settings
        self.client_id = settings.client_id or unique_client_id()
        self._on_payload = on_payload
        self._on_link = on_link
        self._log = logger
        self._client: Optional[mqtt.Client] = None
        self._connected = threading.Event()
        self._gone = threading.Event()             # set by on_disconnect
        self._first_result: Optional[str] = None    # why the first connection failed, if it did
        self._first_done = threading.Event()
        self._subscribed = False                     # dispatching wanted (active)
        self.reconnects = 0
        self._ever_connected = False

    # -- set-up -------------------------------------------------------------------------------
    def configure(self) -> None:
        """
        Create the client with credentials, TLS and backoff; does not connect.

        :raises TransportError: for unusable TLS files or settings.
        """
        s = self.settings
        if CallbackAPIVersion is not None:
            client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=self.client_id,
                                 clean_session=s.clean_session, protocol=mqtt.MQTTv311)
        else:
            client = mqtt.Client(client_id=self.client_id, clean_session=s.clean_session,
                                 protocol=mqtt.MQTTv311)
        if s.username:
            client.username_pw_set(s.username, s.password or None)
        if s.tls_enabled:
            try:
                context = ssl.create_default_context(cafile=s.tls_ca_file or None)
                if s.tls_cert_file:
                    context.load_cert_chain(s.tls_cert_file, s.tls_key_file or None)
                if s.tls_insecure:
                    context.check_hostname = False
                    context.verify_mode = ssl.CERT_NONE
            except (OSError, ssl.SSLError, ValueError) as exc:
                raise TransportError(f'MQTT TLS set-up failed: {exc}') from None
            client.tls_set_context(context)
        client.reconnect_delay_set(min_delay=s.backoff_min, max_delay=s.backoff_max)
        if PAHO_MAJOR == 2:
            client.connect_timeout = s.connect_timeout
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        self._client = client

    def connect(self) -> None:
        """
        Connect and wait for the broker to accept us, then leave paho's thread running.

        :raises TransportError: when the broker is unreachable, refuses the connection or does
            not answer within ``connect_timeout``; nothing is left running then.
        """
        if self._client is None:
            self.configure()
        s = self.settings
        client = self._client
        self._first_done.clear()
        self._first_result = None
        try:
            client.connect(s.host, s.port, keepalive=s.keepalive)
        except ssl.SSLCertVerificationError as exc:
            self._drop_client()
            raise TransportError(f'MQTT broker {s.address}: TLS certificate not trusted '
                                 f'({exc.verify_message})') from None
        except ssl.SSLError as exc:
            self._drop_client()
            raise TransportError(f'MQTT broker {s.address}: TLS handshake failed '
                                 f'({exc.reason or exc}); is this a TLS port?') from None
        except (OSError, ValueError) as exc:
            self._drop_client()
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            raise TransportError(f'cannot reach MQTT broker {s.address}: {reason}') from None
        client.loop_start()
        if not self._first_done.wait(s.connect_timeout):
            self._drop_client()
            raise TransportError(f'MQTT broker {s.address} did not accept the connection within '
                                 f'{s.connect_timeout:g} s (plain MQTT sent to a TLS port?)')
        if self._first_result is not None:
            reason = self._first_result
            self._drop_client()
            raise TransportError(f'MQTT broker {s.address} refused the connection: {reason}')

    # -- dispatch -----------------------------------------------------------------------------
    def subscribe(self) -> None:
        """Subscribe now and after every reconnect, and hand payloads to the sink."""
        self._subscribed = True
        if self._client is not None and self._connected.is_set():
            self._client.subscribe(self.settings.topic, self.settings.qos)

    def unsubscribe(self) -> None:
        """Stop dispatching at once and drop the subscription; keep the connection."""
        was, self._subscribed = self._subscribed, False
        if was and self._client is not None and self._connected.is_set():
            self._client.unsubscribe(self.settings.topic)

    def publish(self, topic: str, payload: bytes, qos: int = 0) -> None:
        """
        Publish ``payload`` on ``topic`` (commands to the device).

        :raises TransportError: when there is no connection.
        """
        if self._client is None or not self._connected.is_set():
            raise TransportError(f'not connected to MQTT broker {self.settings.address}')
        self._client.publish(topic, payload, qos=qos)

    def is_connected(self) -> bool:
        """Return whether the broker connection is up now."""
        return self._connected.is_set()

    def close(self) -> None:
        """Disconnect cleanly and stop paho's thread; safe in any state."""
        self._subscribed = False
        client = self._client
        if client is None:
            return
        if self._connected.is_set():
            self._gone.clear()
            client.disconnect()
            # paho's thread sends DISCONNECT; stopping it first would just drop the socket.
            self._gone.wait(2.0)
        self._drop_client()

    def _drop_client(self) -> None:
        client, self._client = self._client, None
        self._connected.clear()
        if client is not None:
            client.loop_stop()
            try:
                client.socket() and client.socket().close()
            except Exception:  # noqa: B902
                pass

    # -- paho callbacks (network thread); nothing may escape them ----------------------------
    def _on_connect(self, client, userdata, flags, rc, properties=None) -> None:
        code = _code(rc)
        if code != 0:
            text = _CONNACK_HINTS.get(code, _connack_text(rc))
            if not self._first_done.is_set():
                self._first_result = text
                self._first_done.set()
                client.disconnect()   # no retry loop behind a refusal we already report
            else:
                self._log.warning(f'MQTT broker {self.settings.address} refused: {text}')
            return
        self._connected.set()
        if self._ever_connected:
            self.reconnects += 1
        self._ever_connected = True
        self._first_done.set()
        if self._subscribed:
            client.subscribe(self.settings.topic, self.settings.qos)
        self._on_link(True, f'connected to MQTT broker {self.settings.address} as '
                            f'{self.client_id!r}')

    def _on_disconnect(self, client, userdata, *args) -> None:
        was_up = self._connected.is_set()
        self._connected.clear()
        self._gone.set()
        if not self._first_done.is_set():
            self._first_result = ('the broker closed the connection before accepting it '
                                  '(a TLS port without mqtt.tls.enabled?)')
            self._first_done.set()
            return
        rc = args[0] if len(args) == 1 else args[1]
        if was_up and _code(rc) != 0 and self._client is not None:
            self._on_link(False, f'lost MQTT broker {self.settings.address}; reconnecting')

    def _on_message(self, client, userdata, message) -> None:
        if not self._subscribed:
            return
        stamp = time.time_ns()
        try:
            self._on_payload(message.payload, stamp)
        except Exception as exc:    # noqa: B902 -- an escaping exception kills paho's thread
            self._log.error(f'dropping MQTT message, handler failed: {exc!r}')
