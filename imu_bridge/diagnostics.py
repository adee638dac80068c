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
The bridge's health as one ``diagnostic_msgs/DiagnosticStatus``, from plain numbers.

Levels: ERROR while the device or broker is lost; WARN while active when nothing was published
for longer than the stale timeout (messages that come but give no sample, such as parse errors,
do not count, and the message says that they come) or the rate is below the expected rate's
tolerance, or when
activate has waited for a subscriber (``qos.wait_for_subscriber``) longer than the stale
timeout, and in any state for ``Health.warning`` (an uncalibrated gyro that should be); OK
otherwise.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from .config import DiagnosticsSettings
from .hardware_interface import LinkHealth

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


class RateMeter:
    """
    Messages per second, from a running count read at each diagnostics tick.

    Until a first window of :data:`MIN_WINDOW_S` has passed since :meth:`restart` the rate is
    unknown (None): a shorter window (a tick just after activate) says too little.
    """

    MIN_WINDOW_S = 0.5        # a shorter window between two readings keeps the last rate

    def __init__(self) -> None:
        self.rate_hz: Optional[float] = None
        self._then = 0.0
        self._count = 0

    def restart(self, now: float, count: int) -> None:
        """Count from here: ``now`` (monotonic seconds) and the count at that moment."""
        self._then, self._count = now, count
        self.rate_hz = None

    def tick(self, now: float, count: int, running: bool = True) -> Optional[float]:
        """Return the rate since the last window; 0 while not ``running`` (not active)."""
        if not running:
            self.rate_hz = 0.0
        elif now - self._then >= self.MIN_WINDOW_S:
            self.rate_hz = (count - self._count) / (now - self._then)
            self._then, self._count = now, count
        return self.rate_hz


class Freshness:
    """
    How long ago the last of some counted events was, on the monotonic clock.

    A change of the count says that events came since the reading before; the last one's
    wall-clock (receive) stamp places it, turned into monotonic time once, at the first reading
    that sees the change, and never put earlier than the reading before: a host clock step then
    moves no age, and neither does a stamp that is no longer the newest (a fleet's newest stamp
    stays a silent device's after the host clock stepped back).
    """

    def __init__(self) -> None:
        self._count = 0
        self._at: Optional[float] = None    # when the last event was; None: none seen
        self._read = float('-inf')

    def age(self, now: float, wall_now_ns: int, count: int, stamp_ns: int) -> float:
        """
        Return the seconds since the last of ``count`` events; inf while none was seen.

        :param now: monotonic seconds now.
        :param wall_now_ns: ``time.time_ns()`` now, the clock of ``stamp_ns``.
        :param stamp_ns: the newest stamp of the events (where it lies in the last interval);
            0: none is stamped (a count kept from before a cleanup, say): not an event seen.
        """
        if count != self._count:
            self._count = count
            if stamp_ns:
                self._at = now - min(max((wall_now_ns - stamp_ns) * 1e-9, 0.0), now - self._read)
        self._read = now
        return float('inf') if self._at is None else now - self._at


class Staleness:
    """The ages of the last published sample and the last message, and messages unused since."""

    def __init__(self) -> None:
        self._published, self._received = Freshness(), Freshness()
        self._received_then = 0
        self._published_count = 0

    def tick(self, now: float, wall_now_ns: int, published: int, published_ns: int,
             received: int, received_ns: int) -> Tuple[float, float, int]:
        """
        Return ``(published age s, received age s, messages received since that publish)``.

        :param published: samples published so far.
        :param published_ns: receive time of the newest message with a sample published.
        :param received: messages received so far.
        :param received_ns: receive time of the newest message, whatever became of it.
        """
        if published != self._published_count:
            self._published_count, self._received_then = published, received
        return (self._published.age(now, wall_now_ns, published, published_ns),
                self._received.age(now, wall_now_ns, received, received_ns),
                received - self._received_then)


@dataclass
class Health:
    """What the node knows at one moment."""

    transport: str
    address: str
    state: str                       # lifecycle state label
    connected: bool
    link_detail: str
    received: int
    published: int
    dropped: int
    bytes_discarded: int
    reconnects: int
    rate_hz: Optional[float]         # None: not measured yet (just activated)
    age_s: float                     # since the last sample published; inf when none yet
    parse_errors: Dict[str, int] = field(default_factory=dict)
    extra: Dict[str, str] = field(default_factory=dict)     # further keys (the sample time)
    warning: str = ''                # a WARN of its own (the gyro bias), when nothing is worse
    waiting_s: Optional[float] = None   # how long activate has waited for a subscriber
    received_age_s: float = float('inf')   # since the last message, usable or not
    unused: int = 0                  # messages received since the last sample published


def evaluate(health: Health, stale_timeout: float, expected_rate: float,
             tolerance: float) -> tuple:
    """Return ``(level, message)`` for ``health``."""
    if not health.connected:
        return ERROR, f'{health.transport} link down: {health.link_detail}'
    waiting = health.waiting_s
    if waiting is not None and waiting > stale_timeout:
        return WARN, f'{health.state}: nothing read for {waiting:.1f} s'
    if health.state != 'active':
        if health.warning:
            return WARN, f'{health.state}: {health.warning}'
        return OK, f'{health.state}: connected, not publishing'
    if health.age_s > stale_timeout:
        age = 'no message yet' if health.age_s == float('inf') \
            else f'no message for {health.age_s:.1f} s'
        if health.unused and health.received_age_s <= stale_timeout:
            age = f'{health.unused} messages, none usable ({_unusable(health)}); ' + \
                age.replace('message', 'sample published')
        return WARN, f'{age} (stale_timeout {stale_timeout:g} s)'
    rate = health.rate_hz
    if rate is None:
        return (WARN, health.warning) if health.warning else \
            (OK, 'publishing (rate not measured yet)')
    if expected_rate > 0 and rate < expected_rate * (1.0 - tolerance):
        return WARN, f'rate {rate:.1f} Hz below the expected {expected_rate:g} Hz'
    if health.warning:
        return WARN, health.warning
    return OK, f'publishing at {rate:.1f} Hz'


def _unusable(health: Health) -> str:
    """Say what made messages unusable, from the counts so far, the largest first."""
    counts = {f'parse errors {kind}': n for kind, n in health.parse_errors.items() if n}
    for key in ('samples without time', 'time went backwards'):
        if health.extra.get(key, '0') not in ('0', ''):
            counts[key] = health.extra[key]
    if not counts:
        return 'nothing counted as refused: see the log'
    return ', '.join(f'{key}: {n}' for key, n in
                     sorted(counts.items(), key=lambda kv: -int(kv[1]))) + ' so far'


def bridge_health(link: LinkHealth, state: str, published: int, rate_hz: Optional[float],
                  ages: Tuple[float, float, int], extra: Dict[str, str], warning: str = '',
                  waiting_s: Optional[float] = None) -> Health:
    """
    Return the bridge's :class:`Health` from its interface's snapshot and the node's state.

    :param ages: what :meth:`Staleness.tick` returned.
    """
    age_s, received_age_s, unused = ages
    return Health(
        transport=link.transport, address=link.address, state=state, connected=link.connected,
        link_detail=link.detail, received=link.received, published=published,
        dropped=link.dropped, bytes_discarded=link.bytes_discarded, reconnects=link.reconnects,
        rate_hz=rate_hz, age_s=age_s, parse_errors=link.parse_errors, extra=extra,
        warning=warning, waiting_s=waiting_s, received_age_s=received_age_s, unused=unused)


def status(health: Health, name: str, hardware_id: str,
           settings: DiagnosticsSettings) -> DiagnosticStatus:
    """Return the ``DiagnosticStatus`` for ``health``, with every key-value."""
    level, message = evaluate(health, settings.stale_timeout_s, settings.expected_rate_hz,
                              settings.rate_tolerance)
    values = {
        'transport': health.transport,
        'device' if health.transport == 'serial' else 'broker': health.address,
        'lifecycle state': health.state,
        'connected': str(health.connected).lower(),
        'link': health.link_detail,
        'messages received': str(health.received),
        'messages published': str(health.published),
        'messages dropped': str(health.dropped),
        'bytes discarded': str(health.bytes_discarded),
        'reconnects': str(health.reconnects),
        'rate (Hz)': 'unknown' if health.rate_hz is None else f'{health.rate_hz:.2f}',
        'last message age (s)': _age(health.age_s),
        'last received age (s)': _age(health.received_age_s),
    }
    values.update(health.extra)
    for kind, count in sorted(health.parse_errors.items()):
        values[f'parse errors: {kind}'] = str(count)
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])


def _age(age_s: float) -> str:
    return 'never' if age_s == float('inf') else f'{age_s:.3f}'


def bridge_statuses(health: Health, node_name: str, settings: DiagnosticsSettings, fleet,
                    now_ns: int) -> List[DiagnosticStatus]:
    """Return the bridge's status, then one per device of ``fleet`` (None: a single device)."""
    hardware_id = settings.hardware_id or f'{health.transport}:{health.address}'
    out = [status(health, f'{node_name}: IMU link', hardware_id, settings)]
    if fleet is not None:
        out += fleet.statuses(health, node_name, settings, now_ns)
    return out
