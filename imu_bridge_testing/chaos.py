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
The whole chain under faults: board -> mosquitto -> bridge -> writer -> database, real processes.

A board publishes 100 Hz at QoS 1 with its device time and keeps its own record (sequence
number, when it sampled). The bridge runs the durable profile (config/mqtt_durable.yaml), the
writer config/db_writer_durable.yaml, the broker with persistence. Then, one at a time with a few
seconds down: the bridge is SIGKILLed and started again (or, ``restart``, stopped as a service
manager does, SIGTERM: a planned restart), the writer SIGKILLed likewise, the broker ended
and started again (as a service manager restarts it: it saves what it persists; or,
``broker-kill``, SIGKILLed: what it had not saved is gone), PostgreSQL stopped at once
(``pg_ctl -m immediate``, a crash for its clients) and started again. At the end
the database is compared with the board's record: every sample stored once, and the stamps of
the samples held while the bridge was down (by the broker) or the broker was (by the board)
against when they were sampled.

Used by test_chaos.py (short, SQLite) and by the benchmark's chaos row (with PostgreSQL, and
the same run with receive-time stamps and volatile publishers, to show what each part buys).
:func:`run_serial` measures what serial, which has no broker, loses while the bridge is down.
Every process is ended here, by PID, whatever fails.
"""

from dataclasses import dataclass, field
from pathlib import Path
import random
import signal
import sqlite3
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from .mosquitto import Mosquitto
from .processes import BridgeProcess, REPO, wait_until

BRIDGE_EVENT, WRITER_EVENT, BROKER_EVENT, POSTGRES_EVENT = 'bridge', 'writer', 'broker', 'postgres'
RESTART_EVENT = 'restart'          # the bridge stopped as a service manager does (SIGTERM)
BROKER_KILL_EVENT = 'broker-kill'  # the broker SIGKILLed: it keeps what it saved, no more
PERIOD_S = 0.01
UDP_ONLY = {'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}   # a SIGKILLed SHM peer can mute the next


@dataclass
class Plan:
    """What a chaos run does: its faults, in order, and how the chain is set up."""

    events: Sequence[str]
    gap_s: float = 4.0                  # streaming between two faults
    down_s: float = 2.5                 # how long a killed part stays down
    time_source: str = 'device'
    durability: str = 'transient_local'
    state_file: bool = True
    broker_conf: str = ''               # more mosquitto.conf lines (autosave_interval, ...)


@dataclass
class Result:
    """What the database holds against what the board sent."""

    sent: int = 0                       # acknowledged by the broker: handed over
    unsent: int = 0                     # sampled, never acknowledged (the board's loss)
    stored: int = 0                     # distinct samples stored
    rows: int = 0
    duplicated: int = 0                 # rows beyond one per sample
    lost: int = 0
    replayed: int = 0                   # samples sampled while the bridge or broker was down
    replayed_error_ms: List[float] = field(default_factory=list)
    events: List[Tuple[float, str]] = field(default_factory=list)
    lost_spans: List[Tuple[float, float]] = field(default_factory=list)   # s from the start
    outage_error_ms: List[float] = field(default_factory=list)   # max |error| per outage
    down_s: float = 0.0                 # how long no bridge read, summed over its kills
    seconds: float = 0.0

    def error_ms(self, q: float) -> Optional[float]:
        """Return the ``q`` quantile (0-1) of |stamp - true| of the replayed samples."""
        errors = sorted(abs(e) for e in self.replayed_error_ms)
        if not errors:
            return None
        return errors[min(len(errors) - 1, int(q * len(errors)))]

    def summary(self) -> str:
        p99, worst = self.error_ms(0.99), self.error_ms(1.0)
        stamps = 'no replayed samples' if p99 is None else \
            f'replayed stamps |error| p99 {p99:.3f} max {worst:.3f} ms (by outage: ' \
            + ', '.join(f'{e:.3f}' for e in self.outage_error_ms) + ')'
        return (f'sent {self.sent} (unsent {self.unsent}), stored {self.stored} '
                f'({self.rows} rows), duplicated {self.duplicated}, lost {self.lost}'
                + ''.join(f' [{a:.2f}-{b:.2f} s]' for a, b in self.lost_spans[:5])
                + f'; {self.replayed} replayed, {stamps}; faults: '
                + ', '.join(f'{e} at {t:.1f} s' for t, e in self.events)
                + f' in {self.seconds:.0f} s')


def sqlite_rows(path: Path) -> Callable[[str], list]:
    """Return ``sql -> rows`` on an SQLite file, read-only; no rows before its schema."""
    def rows(sql: str) -> list:
        if not Path(path).exists():
            return []
        with sqlite3.connect(f'file:{path}?mode=ro', uri=True) as db:
            try:
                return db.execute(sql).fetchall()
            except sqlite3.OperationalError:
                return []               # no schema yet
    return rows


class Board:
    """
    An ESP32 at 100 Hz over MQTT QoS 1, with its device time, on a thread of its own.

    paho keeps what is published while the broker is away and sends it when the broker is back
    (1.6 and 2.x: ``MQTT_ERR_NO_CONN``, queued), as firmware with a sample buffer would. Its
    record: when each sample was taken (:attr:`true_ns`) and which ones the broker acknowledged
    (:attr:`acked`, handed over for good).
    """

    def __init__(self, port: int, topic: str = 'esp32/imu') -> None:
        from imu_bridge.mqtt_link import new_client
        self.client = new_client(f'chaos-esp32-{random.randrange(1 << 30)}')
        self.client.reconnect_delay_set(0.1, 0.5)      # back soon after the broker is
        self.client.on_publish = self._on_publish
        self.topic = topic
        self.true_ns: Dict[int, int] = {}
        self.acked: set = set()
        self._mids: Dict[int, int] = {}
        self._early: set = set()
        self._lock = threading.Lock()
        self._boot_ns = time.monotonic_ns() - 5_000_000_000
        self._stop = threading.Event()
        self.client.connect('127.0.0.1', port, keepalive=20)
        self.client.loop_start()
        self._thread = threading.Thread(target=self._run, name='chaos-board')

    def start(self) -> None:
        self._thread.start()

    def _on_publish(self, client, userdata, mid, *rest) -> None:
        # paho's thread, inside paho's locks: never wait here for one that publish() holds
        with self._lock:
            seq = self._mids.pop(mid, None)
            if seq is None:
                self._early.add(mid)     # acknowledged before _run learnt its mid
            else:
                self.acked.add(seq)

    def _run(self) -> None:
        i = 0
        next_s = time.monotonic()
        while not self._stop.is_set():
            self.true_ns[i] = time.time_ns()
            t_us = (time.monotonic_ns() - self._boot_ns) // 1000
            info = self.client.publish(self.topic, b'{"accel":{"x":%d,"y":0,"z":9.81},'
                                       b'"gyro":{"x":0,"y":0,"z":0},"t":%d}' % (i, t_us), qos=1)
            with self._lock:
                if info.mid in self._early:
                    self._early.discard(info.mid)
                    self.acked.add(i)
                else:
                    self._mids[info.mid] = i
            i += 1
            next_s += PERIOD_S
            self._stop.wait(max(0.0, next_s - time.monotonic()))

    def probe(self, stored: Callable[[], int], timeout: float = 30.0) -> None:
        """
        Send probes (``accel.x`` -1) until one is stored: the whole chain is up.

        "active" does not mean subscribed (paho connects in the background, and a fresh
        session's SUBSCRIBE may come after the first sample, which the broker then drops),
        nor a writer matched: the record starts after this.
        """
        deadline = time.monotonic() + timeout
        while not stored():
            if time.monotonic() > deadline:
                raise AssertionError(f'no probe stored within {timeout:g} s')
            t_us = (time.monotonic_ns() - self._boot_ns) // 1000
            self.client.publish(self.topic, b'{"accel":{"x":-1,"y":0,"z":9.81},"t":%d}' % t_us,
                                qos=1)
            time.sleep(0.05)

    def drain(self, timeout: float = 30.0) -> bool:
        """Return once the broker acknowledged every sample (or at ``timeout``)."""
        return wait_until(lambda: len(self.acked) == len(self.true_ns), timeout, 0.05)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def close(self) -> None:
        self.stop()
        self.client.disconnect()
        self.client.loop_stop()


class Chain:
    """The processes of one run, each replaceable; :meth:`close` ends every one."""

    def __init__(self, env: dict, workdir: Path, database_url: str, plan: Plan,
                 postgres=None) -> None:
        self.env = dict(env, **UDP_ONLY)
        self.workdir = Path(workdir)
        self.plan = plan
        self.postgres = postgres
        self.database_url = database_url
        store = self.workdir / 'mosquitto-store'
        store.mkdir(parents=True, exist_ok=True)
        self.broker = Mosquitto(self.workdir,
                                extra='max_queued_messages 100000\n' + plan.broker_conf,
                                persistence=store, log_types=('error', 'warning'))
        self.bridges: List[BridgeProcess] = []
        self.writers: List[BridgeProcess] = []

    def bridge_args(self) -> List[str]:
        plan = self.plan
        args = ['--params-file', str(REPO / 'config' / 'mqtt_durable.yaml'),
                '-p', 'mqtt.host:=127.0.0.1', '-p', f'mqtt.port:={self.broker.port}',
                '-p', 'mqtt.client_id:=chaos-bridge', '-p', 'autostart:=true',
                '-p', f'time_source:={plan.time_source}',
                '-p', f'qos.durability:={plan.durability}',
                '-p', 'device_time.state_file:=' + (
                    str(self.workdir / 'device_clocks.json') if plan.state_file else "''")]
        return args

    def start_bridge(self) -> BridgeProcess:
        bridge = BridgeProcess(self.env, *self.bridge_args(),
                               log_path=self.workdir / f'bridge-{len(self.bridges)}.log')
        self.bridges.append(bridge)
        return bridge

    def start_writer(self) -> BridgeProcess:
        args = ['--params-file', str(REPO / 'config' / 'db_writer_durable.yaml'),
                '-p', f'database.url:={self.database_url}', '-p', 'autostart:=true',
                '-p', f'qos.durability:={self.plan.durability}']
        writer = BridgeProcess(self.env, *args, module='imu_bridge.db_writer',
                               node='database_writer',
                               log_path=self.workdir / f'writer-{len(self.writers)}.log')
        self.writers.append(writer)
        return writer

    def logs(self) -> str:
        parts = []
        for path in sorted(self.workdir.glob('*.log')):
            text = path.read_text(errors='replace')
            parts.append(f'--- {path.name}\n{text[-3000:]}')
        return '\n'.join(parts)

    def close(self) -> None:
        try:
            for process in self.bridges + self.writers:
                process.end()
        finally:
            self.broker.stop()


def _active(process: BridgeProcess, timeout: float = 30.0) -> bool:
    """Return once ``process`` logged that it is active (its log file)."""
    def said() -> bool:
        text = process.log_path.read_text(errors='replace') if process.log_path.exists() else ''
        if process.proc.poll() is not None:
            raise AssertionError(f'{process} exited:\n{text[-3000:]}')
        return ']: active: ' in text
    return wait_until(said, timeout, 0.05)


def run(env: dict, workdir: Path, database_url: str, rows: Callable[[str], list], plan: Plan,
        postgres=None, log: Callable[[str], None] = lambda line: None) -> Result:
    """
    Run the chain through ``plan``'s faults and return what the database holds of the board's.

    :param rows: runs a query on the database, returns its rows.
    :param postgres: the PostgreSQL server (for a ``postgres`` event), or None.
    :raises AssertionError: a part did not come up (with the logs).
    """
    chain = Chain(env, workdir, database_url, plan, postgres)
    result = Result()
    board = None
    started = time.monotonic()
    started_ns = time.time_ns()
    down: List[Tuple[int, int]] = []        # host ns while the bridge was away
    held: List[Tuple[int, int]] = []        # ... or the broker: the board held its samples
    try:
        chain.broker.start()
        writer = chain.start_writer()
        bridge = chain.start_bridge()
        assert _active(writer) and _active(bridge), chain.logs()
        board = Board(chain.broker.port)

        def probes() -> int:
            found = rows('SELECT count(*) FROM imu WHERE ax < 0')
            return found[0][0] if found else 0
        board.probe(probes)
        board.start()
        for event in plan.events:
            time.sleep(plan.gap_s)
            result.events.append((time.monotonic() - started, event))
            log(f'chaos: {event} down for {plan.down_s:g} s')
            if event in (BRIDGE_EVENT, RESTART_EVENT):
                if event == BRIDGE_EVENT:
                    chain.bridges[-1].kill()
                else:
                    chain.bridges[-1].end(signal.SIGTERM)
                killed = time.time_ns()
                time.sleep(plan.down_s)
                bridge = chain.start_bridge()
                assert _active(bridge), chain.logs()
                down.append((killed, time.time_ns()))
                result.down_s += (down[-1][1] - killed) * 1e-9
            elif event == WRITER_EVENT:
                chain.writers[-1].kill()
                time.sleep(plan.down_s)
                assert _active(chain.start_writer()), chain.logs()
            elif event in (BROKER_EVENT, BROKER_KILL_EVENT):
                stopped = time.time_ns()
                chain.broker.stop(graceful=event == BROKER_EVENT)
                time.sleep(plan.down_s)
                chain.broker.start()
                held.append((stopped, time.time_ns()))
            elif event == POSTGRES_EVENT:
                postgres.restart(plan.down_s)
            else:
                raise ValueError(f'no such event {event!r}')
        time.sleep(plan.gap_s)
        board.stop()
        board.drain()
        result.sent = len(board.acked)
        result.unsent = len(board.true_ns) - result.sent
        query = ("SELECT stamp_ns, ax FROM imu WHERE stream = '/imu_data' AND ax >= 0")
        # Done when every sample is in, or when nothing more comes for a while.
        last = [-1, time.monotonic()]

        def settled() -> bool:
            n = len(rows(query))
            if n != last[0]:
                last[:] = [n, time.monotonic()]
            return n >= result.sent or time.monotonic() - last[1] > 10.0
        wait_until(settled, 90.0, 0.5)
        stored = rows(query)
    finally:
        if board is not None:
            board.close()
        chain.close()
    result.seconds = time.monotonic() - started
    result.rows = len(stored)
    seqs = [int(ax) for _, ax in stored]
    result.stored = len(set(seqs))
    result.duplicated = result.rows - result.stored
    lost = sorted(board.acked - set(seqs))
    result.lost = len(lost)
    truth = board.true_ns
    spans: List[List[int]] = []
    for seq in lost:
        if spans and spans[-1][1] == seq - 1:
            spans[-1][1] = seq
        else:
            spans.append([seq, seq])
    result.lost_spans = [((truth[a] - started_ns) * 1e-9, (truth[b] - started_ns) * 1e-9)
                         for a, b in spans]
    outages = sorted(down + held)
    worst = [0.0] * len(outages)
    for seq, stamp in sorted({int(ax): stamp for stamp, ax in stored}.items()):
        true = truth.get(seq)
        for k, (a, b) in enumerate(outages):
            if a <= true <= b:
                error = (stamp - true) * 1e-6
                result.replayed += 1
                result.replayed_error_ms.append(error)
                worst[k] = max(worst[k], abs(error))
    result.outage_error_ms = worst
    return result


def run_serial(env: dict, workdir: Path, kills: int = 1, gap_s: float = 3.0,
               down_s: float = 2.5) -> Result:
    """
    Kill a serial bridge ``kills`` times and count what is lost meanwhile: no broker holds it.

    The board writes 100 Hz lines into a pty as a UART would (a full buffer loses the line);
    the bridge drops what waited in the kernel's buffer when it starts reading (it would carry
    the wrong time), so a bridge down loses what the board sent until the next one reads. The
    writer stores into SQLite; its own kills are the MQTT run's business.
    """
    from imu_bridge.simulator import PtyDevice
    workdir = Path(workdir)
    db = workdir / 'serial.sqlite3'
    env = dict(env, **UDP_ONLY)
    device = PtyDevice(str(workdir / 'ttyIMU'))
    args = ['-p', f'serial.port:={device.link}', '-p', 'autostart:=true',
            '-p', 'qos.durability:=transient_local', '-p', 'qos.depth:=6000',
            '-p', 'time_source:=device',
            '-p', f'device_time.state_file:={workdir / "serial_clocks.json"}']
    processes: List[BridgeProcess] = []
    result = Result()
    true_ns: Dict[int, int] = {}
    stop = threading.Event()
    boot_ns = time.monotonic_ns() - 5_000_000_000
    down: List[Tuple[int, int]] = []

    def board() -> None:
        i, next_s = 0, time.monotonic()
        while not stop.is_set():
            true_ns[i] = time.time_ns()
            device.try_write(b'{"accel":{"x":%d,"y":0,"z":9.81},"gyro":{"x":0,"y":0,"z":0},'
                             b'"t":%d}\n' % (i, (time.monotonic_ns() - boot_ns) // 1000))
            i += 1
            next_s += PERIOD_S
            stop.wait(max(0.0, next_s - time.monotonic()))

    def start(kind: str, *extra: str, module: str = 'imu_bridge.lifecycle_node',
              node: str = 'hardware_interface') -> BridgeProcess:
        process = BridgeProcess(env, *extra, module=module, node=node,
                                log_path=workdir / f'serial-{kind}-{len(processes)}.log')
        processes.append(process)
        assert _active(process), process.log_path.read_text(errors='replace')
        return process

    query = sqlite_rows(db)

    def rows() -> list:
        return query("SELECT stamp_ns, ax FROM imu WHERE stream = '/imu_data' AND ax >= 0")
    feeder = threading.Thread(target=board, name='chaos-serial-board')
    started = time.monotonic()
    try:
        start('writer', '--params-file', str(REPO / 'config' / 'db_writer_durable.yaml'),
              '-p', f'database.url:=sqlite://{db}', '-p', 'autostart:=true',
              module='imu_bridge.db_writer', node='database_writer')
        bridge = start('bridge', *args)
        feeder.start()
        for _ in range(kills):
            time.sleep(gap_s)
            result.events.append((time.monotonic() - started, BRIDGE_EVENT))
            bridge.kill()
            killed = time.time_ns()
            time.sleep(down_s)
            bridge = start('bridge', *args)
            down.append((killed, time.time_ns()))
            result.down_s += (down[-1][1] - killed) * 1e-9
        time.sleep(gap_s)
        stop.set()
        feeder.join()
        last = [-1, time.monotonic()]

        def settled() -> bool:
            n = len(rows())
            if n != last[0]:
                last[:] = [n, time.monotonic()]
            return time.monotonic() - last[1] > 2.0
        wait_until(settled, 30.0, 0.2)
        stored = rows()
    finally:
        stop.set()
        if feeder.is_alive():
            feeder.join()
        for process in processes:
            process.end()
        device.close()
    result.seconds = time.monotonic() - started
    result.sent = len(true_ns)
    result.rows = len(stored)
    seqs = {int(ax) for _, ax in stored}
    result.stored = len(seqs)
    result.duplicated = result.rows - result.stored
    result.lost = len(set(true_ns) - seqs)
    result.replayed = sum(1 for s in seqs if any(a <= true_ns[s] <= b for a, b in down))
    return result
