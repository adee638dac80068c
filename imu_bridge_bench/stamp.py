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
Stamp accuracy (issue 9): how far each ``imu_data`` stamp is from the instant of its sample.

The device is the simulator's board (:mod:`imu_bridge_bench.agents_time`), which knows the true
time of every sample it sends; the measuring subscriber reads each message's stamp and sequence
number; the error of a sample is its stamp minus its true time. Each link runs through a real
bridge twice, with ``time_source: receive`` (the floor: what stamping at arrival gives on that
link) and ``time_source: device``:

* serial at 200 Hz through a 16 ms latency timer (an FTDI's default), the crystal 80 ppm fast;
* MQTT at 500 Hz in batches of 10, each payload delayed 0-30 ms (order kept), the crystal
  50 ppm slow;
* serial as above with a 32-bit counter that wraps a third of the way in and a reboot (1 s of
  silence, the counter from 0) two thirds of the way in, device time only.

Figures per run: |error| p50/p99/max over all samples and "settled" (after the first 3 s and
outside 2 s after a reboot), the error of ``dt`` between consecutive samples, samples lost,
and the bridge's own view from ``/diagnostics`` (clock skew, resyncs, drops) at the end of the run.
A bridge that does not declare ``time_source`` (the device clock not wired yet) is not measured
in device mode; the run says so and the others go on.
"""

from dataclasses import asdict, dataclass, replace
import threading
import time
from typing import Dict, List, Optional, Sequence, Tuple

from . import stats
from .procs import Agent, BenchError, Bridge, Broker, Processes, RosControl
from .sections import _start_bridge, Plan
from .streams import Rig, Say

STATUS = 'hardware_interface: IMU link'       # the bridge's diagnostics status
SETTLE_S = 3.0           # "after the first 3 s"
REBOOT_GUARD_S = 2.0     # "outside 2 s after a reboot"
OFFSET_S = 100.0         # counter reading at power-on: probes before the play stay positive
US_WRAP_S = (1 << 32) * 1e-6


@dataclass(frozen=True)
class StampPlan:
    """How long each run plays (the full plan reads the skew after 60 s or more)."""

    receive_seconds: float
    device_seconds: float
    reboot_seconds: float


PLANS = {'full': StampPlan(receive_seconds=20.0, device_seconds=65.0, reboot_seconds=30.0),
         'quick': StampPlan(receive_seconds=8.0, device_seconds=15.0, reboot_seconds=15.0)}


@dataclass(frozen=True)
class Scenario:
    """One link and board of the section."""

    name: str
    label: str
    transport: str
    rate_hz: float
    skew_ppm: float               # the simulator's sign: positive = the crystal runs fast
    batch: int = 0
    bunch_ms: float = 0.0
    delay_ms: float = 0.0
    wrap_bits: int = 0
    reboot: bool = False
    modes: Tuple[str, ...] = ('receive', 'device')


SCENARIOS = (
    Scenario('serial', 'serial 200 Hz, 16 ms latency timer, +80 ppm', 'serial', 200.0, 80.0,
             bunch_ms=16.0),
    Scenario('mqtt', 'MQTT 500 Hz, batches of 10, 0-30 ms delay, -50 ppm', 'mqtt', 500.0, -50.0,
             batch=10, delay_ms=30.0),
    Scenario('serial_reboot', 'serial as above, 32-bit wrap and a reboot', 'serial', 200.0,
             80.0, bunch_ms=16.0, wrap_bits=32, reboot=True, modes=('device',)),
)


def expected_skew_estimate(skew_ppm: float) -> float:
    """
    Return what the bridge should estimate for a crystal ``skew_ppm`` fast (simulator's sign).

    ``imu_bridge.device_clock`` reports how fast the board's clock runs (device seconds per host
    second, minus one), the simulator's convention, so the two are the same number.
    """
    return skew_ppm


# -- the figures, from plain numbers ------------------------------------------------------------
def stamp_errors(seqs: Sequence[int], true_ns: Sequence[int], got_seqs: Sequence[int],
                 got_stamps: Sequence[int], start_ns: int, reboots_ns: Sequence[int] = (),
                 settle_s: float = SETTLE_S, guard_s: float = REBOOT_GUARD_S) -> Dict:
    """
    Compare the stamps received with the true times of the samples sent.

    :param seqs: sequence numbers of the samples sent, in order; ``true_ns`` their true times.
    :param got_seqs: sequence numbers of the messages received; ``got_stamps`` their stamps.
    :param start_ns: when the play started; the first ``settle_s`` are not "settled".
    :param reboots_ns: when the board's counter restarted; ``guard_s`` after each are not
        "settled" either.
    :return: |stamp - true| and |dt error| summaries in ms (all, settled), the signed error,
        samples lost, duplicates, stamps that did not increase, and stamps of no sample sent.
    """
    stamps: Dict[int, int] = {}
    duplicates = 0
    for seq, stamp in zip(got_seqs, got_stamps):
        if seq in stamps:
            duplicates += 1
        else:
            stamps[seq] = stamp
    settle_ns = start_ns + int(settle_s * 1e9)
    guard_ns = int(guard_s * 1e9)

    def settled(t: int) -> bool:
        return t >= settle_ns and not any(r <= t < r + guard_ns for r in reboots_ns)

    signed: List[float] = []
    errors: List[float] = []
    settled_errors: List[float] = []
    dt_errors: List[float] = []
    settled_dt: List[float] = []
    lost = not_increasing = 0
    previous: Optional[Tuple[int, int, bool]] = None     # true, stamp, settled of the last
    last_stamp: Optional[int] = None
    for seq, true in zip(seqs, true_ns):
        stamp = stamps.get(seq)
        if stamp is None:
            lost += 1
            previous = None
            continue
        error = (stamp - true) / 1e6
        signed.append(error)
        errors.append(abs(error))
        calm = settled(true)
        if calm:
            settled_errors.append(abs(error))
        if last_stamp is not None and stamp <= last_stamp:
            not_increasing += 1
        last_stamp = stamp
        if previous is not None:
            dt_error = abs((stamp - previous[1]) - (true - previous[0])) / 1e6
            dt_errors.append(dt_error)
            if calm and previous[2]:
                settled_dt.append(dt_error)
        previous = (true, stamp, calm)
    return {'sent': len(seqs), 'received': len(stamps), 'lost': lost, 'duplicates': duplicates,
            'unexpected': len(set(stamps) - set(seqs)), 'stamps_not_increasing': not_increasing,
            'error_ms': stats.summary(errors), 'settled_error_ms': stats.summary(settled_errors),
            'signed_error_ms': {'min': min(signed, default=None),
                                'p50': stats.percentile(signed, 50),
                                'max': max(signed, default=None)},
            'dt_error_ms': stats.summary(dt_errors),
            'settled_dt_error_ms': stats.summary(settled_dt)}


# -- what the bridge says about itself ----------------------------------------------------------
class DiagnosticsWatch:
    """Every ``/diagnostics`` status of one name, heard by the bench's own node."""

    def __init__(self, ros: RosControl, name: str = STATUS) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        self.name = name
        self._ros = ros
        self._lock = threading.Lock()
        self._heard: List[Tuple[int, Dict[str, str]]] = []
        self._sub = ros.node.create_subscription(DiagnosticArray, '/diagnostics',
                                                 self._on_array, 10)

    def _on_array(self, msg) -> None:
        now = time.time_ns()
        for status in msg.status:
            if status.name == self.name:
                values = {kv.key: kv.value for kv in status.values}
                values['(level)'] = str(int.from_bytes(status.level, 'little')
                                        if isinstance(status.level, bytes) else status.level)
                values['(message)'] = status.message
                with self._lock:
                    self._heard.append((now, values))

    def clear(self) -> None:
        with self._lock:
            self._heard = []

    def heard(self) -> List[Tuple[int, Dict[str, str]]]:
        with self._lock:
            return list(self._heard)

    def close(self) -> None:
        self._ros.node.destroy_subscription(self._sub)

    def __repr__(self) -> str:
        return f'<diagnostics watch {self.name!r}>'


def _number(values: Dict[str, str], key: str) -> Optional[float]:
    try:
        return float(values[key])
    except (KeyError, ValueError):
        return None


def undeclared(ros: RosControl, node: str, names: Sequence[str]) -> List[str]:
    """Return which of ``names`` the node does not declare."""
    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import GetParameters
    missing = []
    for name in names:
        # One name per call: rclpy answers no values at all when any name is undeclared.
        request = GetParameters.Request()
        request.names = [name]
        response, _ = ros.call(GetParameters, f'/{node}/get_parameters', request)
        if not response.values or response.values[0].type == ParameterType.PARAMETER_NOT_SET:
            missing.append(name)
    return missing


# -- one run ------------------------------------------------------------------------------------
class _Context:
    def __init__(self, plan: Plan, procs: Processes, ros: RosControl, subscriber: Agent,
                 say: Say, diag: DiagnosticsWatch, broker: Optional[Broker]) -> None:
        self.plan, self.procs, self.ros, self.subscriber = plan, procs, ros, subscriber
        self.say, self.diag, self.broker = say, diag, broker


def _bridge(ctx: _Context, name: str, params: Dict) -> Bridge:
    # The run's own time parameters win over --bridge-param; the rest (QoS, ...) still apply.
    user = {k: v for k, v in ctx.plan.bridge_params.items() if k not in params}
    return _start_bridge(ctx.procs, ctx.ros, replace(ctx.plan, bridge_params=user), name,
                         **params)


def _run(ctx: _Context, scenario: Scenario, mode: str, seconds: float) -> Dict:
    procs = ctx.procs
    tag = f'{scenario.name}-{mode}'
    mark = procs.mark()
    try:
        if scenario.transport == 'serial':
            writer = Agent(procs, 'sim-pty-writer', name=f'sim-writer-{tag}')
            link = {'transport': 'serial', 'serial.port': writer.hello['path']}
        else:
            topic = f'bench/time/{tag}'
            writer = Agent(procs, 'sim-mqtt-writer', '--port', str(ctx.broker.port),
                           '--topic', topic, '--qos', '1', name=f'sim-writer-{tag}')
            link = {'transport': 'mqtt', 'mqtt.host': '127.0.0.1',
                    'mqtt.port': ctx.broker.port, 'mqtt.topic': topic, 'mqtt.qos': 1}
        timing = {'time_source': mode, 'device_time.units': 'us',
                  'device_time.wrap_bits': scenario.wrap_bits}
        bridge = _bridge(ctx, f'bridge-time-{tag}', dict(link, **timing))
        missing = undeclared(ctx.ros, bridge.node, list(timing))
        out: Dict = {'seconds': seconds, 'time_source': mode}
        if missing:
            text = (f'this bridge does not declare {", ".join(missing)} (the device clock is '
                    'not wired into the node yet)')
            if mode != 'receive':
                return {'not_measured': text}
            out['note'] = text + '; it stamps with receive time anyway'
        offset = OFFSET_S
        wrap_at = reboot_at = None
        if scenario.wrap_bits:
            wrap_at, reboot_at = seconds / 3, 2 * seconds / 3
            offset = US_WRAP_S - wrap_at - 1.0       # about 1 s of probes before the play
        writer.call('setup', skew_ppm=scenario.skew_ppm, offset_s=offset,
                    wrap_bits=scenario.wrap_bits)
        rig = Rig(writer, ctx.subscriber, ctx.say)        # probes until the DDS match
        if scenario.transport == 'mqtt':
            # The first message after the bridge subscribes waits in mosquitto for the bridge's
            # delayed ACK of the SUBACK (Nagle's algorithm: 20-40 ms here), a delay of the
            # bench's sequence, not of the link: one more probe crosses at the link's own delay,
            # so that the play starts, as a board's stream goes on, from a clock already seen.
            rig.probe()
        ctx.subscriber.call('arm', base=0, count=1 << 40, record=True)
        ctx.diag.clear()
        writer.call('play', rate_hz=scenario.rate_hz, seconds=seconds, batch=scenario.batch,
                    bunch_ms=scenario.bunch_ms, delay_ms=scenario.delay_ms,
                    reboot_after_s=reboot_at if scenario.reboot else None,
                    reboot_silence_s=1.0)
        sent = writer.call('wait', timeout=seconds + 120.0)
        heard = ctx.diag.heard()
        truth = writer.call('truth', timeout=60.0)
        rig.drain(len(truth['seqs']), settle=1.0)
        got = ctx.subscriber.call('report', timeout=120.0)
        if sent['fault']:
            raise BenchError(f'the simulated board failed: {sent["fault"]}')
        start = sent['start_ns']
        out.update(stamp_errors(truth['seqs'], truth['true_ns'], got['seqs'], got['stamp_ns'],
                                start, sent['reboots_ns']))
        kept = ('sent', 'messages', 'never_sent', 'writes', 'write_late_ms')
        out['device'] = {k: sent[k] for k in kept}
        if sent['wrap_ns']:
            out['device']['wrap_at_s'] = (sent['wrap_ns'] - start) / 1e9
        out['device']['reboots_at_s'] = [(r - start) / 1e9 for r in sent['reboots_ns']]
        out.update(_diagnostics(heard, start, scenario))
        if not out['received'] and out['sent']:
            refused = {k: v for k, v in out.get('diagnostics', {}).items()
                       if k.startswith('parse errors')}
            if scenario.batch and any('not_object' in k for k in refused):
                return {'not_measured': 'this bridge refused every batch ('
                        + ', '.join(f'{k} {v}' for k, v in refused.items())
                        + '): batches are not wired into the node yet'}
            raise BenchError(f'none of {out["sent"]} samples arrived (see the bridge log)')
        return out
    finally:
        procs.close(mark)


def _diagnostics(heard: List[Tuple[int, Dict[str, str]]], start_ns: int,
                 scenario: Scenario) -> Dict:
    """Return the bridge's last status of the run and its skew estimates over time."""
    if not heard:
        return {'diagnostics': {}}
    at, values = heard[-1]
    out: Dict = {'diagnostics': values, 'diagnostics_at_s': (at - start_ns) / 1e9}
    history = [(round((ns - start_ns) / 1e9, 1), _number(v, 'clock skew (ppm)'))
               for ns, v in heard]
    estimate = _number(values, 'clock skew (ppm)')
    expected = expected_skew_estimate(scenario.skew_ppm)
    out['skew'] = {'simulated_ppm': scenario.skew_ppm, 'expected_estimate_ppm': expected,
                   'estimate_ppm': estimate, 'after_s': out['diagnostics_at_s'],
                   'error_ppm': None if estimate is None else estimate - expected,
                   'history': [h for h in history if h[1] is not None]}
    if estimate is not None and abs(estimate + expected) < abs(estimate - expected):
        out['skew']['note'] = ('the estimate has the opposite sign of the device_clock '
                               'convention (device s per host s - 1)')
    out['resyncs'] = _number(values, 'clock resyncs')
    return out


# -- the section --------------------------------------------------------------------------------
def section(plan: Plan, procs: Processes, ros: RosControl, subscriber: Agent, say: Say,
            errors: Dict[str, str]) -> Dict:
    """
    Run every scenario in every time source; a failed run is listed in ``errors``.

    :return: per scenario and time source the figures of :func:`stamp_errors` and the bridge's
        diagnostics; ``not_measured`` lists the runs this bridge cannot do yet, and why.
    """
    splan = PLANS.get(plan.name, PLANS['full'])
    out: Dict = {'plan': asdict(splan), 'not_measured': {}}
    mark = procs.mark()
    try:
        diag = procs.add(DiagnosticsWatch(ros))
        broker = Broker(procs) if any(s.transport == 'mqtt' for s in SCENARIOS) else None
        ctx = _Context(plan, procs, ros, subscriber, say, diag, broker)
        for scenario in SCENARIOS:
            entry = out.setdefault(scenario.name, {'scenario': asdict(scenario)})
            for mode in scenario.modes:
                seconds = (splan.reboot_seconds if scenario.reboot else
                           splan.receive_seconds if mode == 'receive' else splan.device_seconds)
                key = f'{scenario.name} {mode}'
                say(f'stamp accuracy: {scenario.label}, time_source {mode}, {seconds:g} s')
                try:
                    result = _run(ctx, scenario, mode, seconds)
                except BenchError as exc:
                    say(f'stamp accuracy: {key}: FAILED: {exc}')
                    errors[f'stamp: {key}'] = str(exc)
                    continue
                entry[mode] = result
                if 'not_measured' in result:
                    out['not_measured'][key] = result['not_measured']
                    say(f'stamp accuracy: {key}: not measured: {result["not_measured"]}')
                    continue
                say(_summary_line(key, result))
    finally:
        procs.close(mark)
    return out


def _summary_line(key: str, result: Dict) -> str:
    def ms(value: Optional[float]) -> str:
        return '-' if value is None else f'{value:.3f}'
    err, dt = result['error_ms'], result['dt_error_ms']
    text = (f'stamp accuracy: {key}: |error| p50 {ms(err["p50"])} p99 {ms(err["p99"])} '
            f'max settled {ms(result["settled_error_ms"]["max"])} ms, dt p99 {ms(dt["p99"])} '
            f'ms, lost {result["lost"]} of {result["sent"]}; board writes late p99 '
            f'{ms(result["device"]["write_late_ms"]["p99"])} ms')
    skew = result.get('skew', {})
    if skew.get('estimate_ppm') is not None:
        text += (f', skew {skew["estimate_ppm"]:+.1f} ppm (expected '
                 f'{skew["expected_estimate_ppm"]:+.1f}) after {skew["after_s"]:.0f} s')
    return text
