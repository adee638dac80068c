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
Test helpers: a ROS context per test, a mosquitto per test, the bridge as a process.

Everything a helper starts it also ends; every wait polls a condition with a deadline instead of
sleeping a fixed time.
"""

import os
from pathlib import Path
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Callable, List, Optional

import pytest

REPO = Path(__file__).resolve().parents[1]
SEED_LINE = (b'{"accel":{"x":0.037,"y":-1.164,"z":9.775},'
             b'"gyro":{"x":-0.024,"y":-0.014,"z":-0.001},"Temp":41.01}')


def wait_until(predicate: Callable[[], object], timeout: float = 5.0,
               interval: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` passes; return its last truth."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() > deadline:
            return bool(predicate())
        time.sleep(interval)


def quiet(collector, seconds: float) -> bool:
    """Tell whether nothing reached ``collector`` for ``seconds`` (for ``wait_until``)."""
    count = len(collector)
    return not wait_until(lambda: len(collector) > count, seconds)


def require_programs(*names: str) -> List[str]:
    """
    Return the paths of the programs ``names``; skip the calling test or module if one is missing.

    A workspace that rosdep did not give every test dependency (no mosquitto, say) skips what it
    cannot run, with the reason. Where everything is meant to be installed (``make test``, CI), the
    Makefile sets ``IMU_BRIDGE_REQUIRE_ALL=1`` and a missing program fails instead, so that a
    broken set-up cannot pass as a run full of skips.
    """
    found, missing = [], []
    for name in names:
        # sbin is not always in PATH (mosquitto lives in /usr/sbin)
        path = shutil.which(name) or shutil.which(name, path='/usr/sbin:/sbin')
        (found if path else missing).append(path or name)
    if missing:
        reason = (f'{", ".join(missing)} not installed (`rosdep install --from-paths src` '
                  'installs the test_depends of package.xml)')
        if os.environ.get('IMU_BRIDGE_REQUIRE_ALL') == '1':
            pytest.fail(f'{reason}; IMU_BRIDGE_REQUIRE_ALL is set, so this is an error',
                        pytrace=False)
        pytest.skip(reason, allow_module_level=True)
    return found


def free_port() -> int:
    """Return a TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def error_lines(text: str) -> List[str]:
    """Return the ``[ERROR]`` lines of a captured log."""
    return [line for line in text.splitlines() if line.startswith('[ERROR]')]


def mqtt_params(port: int, **extra) -> dict:
    """Return the parameters of a bridge on the test's broker at ``port``, plus ``extra``."""
    return {'transport': 'mqtt', 'mqtt__host': '127.0.0.1', 'mqtt__port': port,
            'mqtt__client_id': 'bridge-under-test', **extra}


def stamp_ns(msg) -> int:
    """Return the stamp of a message with a header (or a ``Time`` itself) in nanoseconds."""
    stamp = getattr(getattr(msg, 'header', None), 'stamp', msg)
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def reading_line(i: int) -> bytes:
    """Return a valid device line whose accel.x is ``i`` (a sequence number)."""
    return (b'{"accel":{"x":%d,"y":0.5,"z":9.8},"gyro":{"x":0.1,"y":0.2,"z":0.3},"Temp":30}'
            % i)


class Collector:
    """A real subscription that keeps what it receives."""

    def __init__(self) -> None:
        self.messages: List = []
        self._lock = threading.Lock()

    def __call__(self, msg) -> None:
        with self._lock:
            self.messages.append(msg)

    def __len__(self) -> int:
        return len(self.messages)

    def clear(self) -> None:
        with self._lock:
            self.messages.clear()

    def wait_count(self, count: int, timeout: float = 5.0) -> bool:
        return wait_until(lambda: len(self.messages) >= count, timeout)

    def values(self) -> List[float]:
        """Return linear_acceleration.x of every Imu received (the tests' sequence numbers)."""
        return [m.linear_acceleration.x for m in self.messages]


class RosHarness:
    """
    A context on a random domain, an executor on a thread, and a client node.

    ROS is imported here and not at the top of the module, so that the tests of the pure
    modules, which use the harness's other helpers, import no ROS at all.
    """

    def __init__(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        # conftest gives every test its own domain in ROS_DOMAIN_ID; outside pytest, pick one.
        self.domain_id = int(os.environ.get('ROS_DOMAIN_ID') or random.randint(1, 100))
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.client = rclpy.create_node(f'test_client_{os.getpid()}', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.client)
        self._nodes = [self.client]
        self._clients = {}
        self._thread = threading.Thread(target=self._spin, name='test-executor', daemon=True)
        self._running = True
        self._thread.start()

    def _spin(self) -> None:
        while self._running and self.context.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def add_node(self, node) -> None:
        """Spin ``node`` too (created with ``context=harness.context``)."""
        self._nodes.append(node)
        self.executor.add_node(node)
        self.executor.wake()

    @property
    def env(self) -> dict:
        """Return an environment for child processes on this harness's domain."""
        env = dict(os.environ)
        env['ROS_DOMAIN_ID'] = str(self.domain_id)
        env['PYTHONUNBUFFERED'] = '1'
        return env

    def subscribe(self, msg_type, topic: str, qos=None) -> Collector:
        from rclpy.qos import QoSProfile
        collector = Collector()
        self.client.create_subscription(msg_type, topic, collector,
                                        qos if qos is not None else QoSProfile(depth=1000))
        return collector

    def _client_for(self, srv_type, name: str):
        # One client per service, kept: a brand-new client's first request can be lost when the
        # server has not yet matched the client's reply reader (DDS discovery is per endpoint).
        client = self._clients.get((srv_type, name))
        if client is None:
            client = self._clients[(srv_type, name)] = self.client.create_client(srv_type, name)
        return client

    def _call(self, srv_type, name: str, request, timeout: float, repeat: bool = False):
        """
        Call ``name`` and return the response.

        :param repeat: the request is safe to send again (a query): when no answer comes within
            a second, ask again, until ``timeout``. A server that has not matched this client's
            reply reader yet drops its answer (rmw_fastrtps waits 100 ms for the match, then
            gives up with "client will not receive response"), which a node that has just
            started in another process does on a loaded machine.
        :raises TimeoutError: when the service does not appear or does not answer in time.
        """
        client = self._client_for(srv_type, name)
        deadline = time.monotonic() + timeout
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'service {name} did not appear')
        while True:
            left = deadline - time.monotonic()
            future = client.call_async(request)
            done = threading.Event()
            future.add_done_callback(lambda _: done.set())
            if done.wait(max(min(left, 1.0) if repeat else left, 0.0)):
                return future.result()
            client.remove_pending_request(future)
            if not repeat or time.monotonic() >= deadline:
                raise TimeoutError(f'service {name} did not answer')

    def _lifecycle_ready(self, node: str, timeout: float) -> None:
        """
        Make sure that ``node`` can answer this harness's change_state before it is called.

        A transition cannot be asked for twice (a second configure is refused), so its answer
        must not be lost (see :meth:`_call`). Both lifecycle clients are made together,
        change_state's first; get_state is then asked until it is answered. A server matches the
        readers of one participant in the order they were announced, so once get_state's reply
        reader is matched, change_state's is too.
        """
        from lifecycle_msgs.srv import ChangeState, GetState
        self._client_for(ChangeState, f'{node}/change_state')
        self._call(GetState, f'{node}/get_state', GetState.Request(), timeout, repeat=True)

    def change_state(self, node: str, label: str, timeout: float = 15.0) -> bool:
        """Ask ``/<node>/change_state`` for a transition, as ``ros2 lifecycle set`` does."""
        from lifecycle_msgs.srv import ChangeState
        self._lifecycle_ready(node, timeout)
        request = ChangeState.Request()
        request.transition.label = label
        return self._call(ChangeState, f'{node}/change_state', request, timeout).success

    def get_state(self, node: str, timeout: float = 15.0) -> str:
        """Return the label of ``/<node>``'s current lifecycle state."""
        from lifecycle_msgs.srv import ChangeState, GetState
        self._client_for(ChangeState, f'{node}/change_state')    # see _lifecycle_ready
        return self._call(GetState, f'{node}/get_state', GetState.Request(), timeout,
                          repeat=True).current_state.label

    def close(self) -> None:
        import rclpy
        self._running = False
        self.executor.wake()
        self._thread.join(timeout=5)
        for node in self._nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)


def probe_until_received(send: Callable[[], None], collector: Collector,
                         timeout: float = 10.0) -> bool:
    """Send probes until one arrives: DDS discovery takes a moment after a subscription."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        send()
        if wait_until(lambda: len(collector) > 0, 0.2):
            return True
    return False


def settle(collector: Collector, published: Optional[Callable[[], int]] = None,
           send_marker: Optional[Callable[[bytes], None]] = None, timeout: float = 5.0) -> bool:
    """
    Wait until every probe on its way has arrived, then clear the collector.

    A probe sent just before one was received may still be in flight: taken later for a
    message the test counts, it would fail the test now and then. Settling waits for a
    condition, never a fixed time: ``published`` (the bridge's count of what it published on
    the collector's topic, for a bridge in this process) equals what arrived, or a marker line
    (``reading_line(-2)``) sent with ``send_marker`` after the probes has arrived: a stream
    keeps its order, so all before it came first.
    """
    if published is not None:
        done = wait_until(lambda: published() == len(collector), timeout)
    else:
        send_marker(reading_line(-2))
        done = wait_until(lambda: -2.0 in collector.values(), timeout)
    collector.clear()
    return done


def probe_and_settle(send: Callable[[bytes], None], collector: Collector,
                     published: Optional[Callable[[], int]] = None,
                     timeout: float = 10.0) -> bool:
    """
    Probe with ``reading_line(-1)`` until the collector hears the bridge, then :func:`settle`.

    :param send: sends one reading line to the board (adding the framing it needs).
    :return: whether the stream was heard and settled; the collector is left empty.
    """
    if not probe_until_received(lambda: send(reading_line(-1)), collector, timeout):
        return False
    return settle(collector, published, send)


class Mosquitto:
    """A mosquitto broker of the test's own, on a free loopback port."""

    def __init__(self, directory: Path, port: Optional[int] = None, extra: str = '') -> None:
        self.directory = directory
        self.port = port or free_port()
        self.extra = extra
        self.log_path = directory / f'mosquitto-{self.port}.log'
        self.proc: Optional[subprocess.Popen] = None

    @property
    def config(self) -> str:
        return (f'listener {self.port} 127.0.0.1\n'
                'allow_anonymous true\n'
                'persistence false\n'
                'log_dest stderr\n'
                'log_type all\n'
                'connection_messages true\n'
                'set_tcp_nodelay true\n'
                f'{self.extra}')

    def start(self, timeout: float = 10.0) -> 'Mosquitto':
        conf = self.directory / f'mosquitto-{self.port}.conf'
        conf.write_text(self.config)
        binary, = require_programs('mosquitto')
        with open(self.log_path, 'ab') as log:       # stderr: unbuffered, line by line
            self.proc = subprocess.Popen([binary, '-c', str(conf)],
                                         stdout=subprocess.DEVNULL, stderr=log)
        if not wait_until(self._listening, timeout):
            self.stop()
            raise RuntimeError(f'mosquitto did not listen on {self.port}: {self.log()[-500:]}')
        return self

    def _listening(self) -> bool:
        if self.proc.poll() is not None:
            raise RuntimeError(f'mosquitto exited: {self.log()[-500:]}')
        with socket.socket() as sock:
            return sock.connect_ex(('127.0.0.1', self.port)) == 0

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors='replace')
        except FileNotFoundError:
            return ''

    def wait_log(self, pattern: str, timeout: float = 5.0) -> bool:
        regex = re.compile(pattern)
        return wait_until(lambda: regex.search(self.log()), timeout, 0.02)


class MqttPublisher:
    """Another MQTT client, as the ESP32 would be."""

    def __init__(self, port: int, topic: str = 'esp32/imu', qos: int = 1) -> None:
        from imu_bridge.mqtt_link import new_client
        self.client = new_client(f'test-esp32-{random.randrange(1 << 30)}')
        self.topic = topic
        self.qos = qos
        self.client.connect('127.0.0.1', port, keepalive=20)
        self.client.loop_start()

    def send(self, payload: bytes, wait: bool = True) -> None:
        info = self.client.publish(self.topic, payload, qos=self.qos)
        if wait and self.qos:
            info.wait_for_publish(timeout=5)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def open_fds() -> List[str]:
    """Return what this process's file descriptors point to."""
    out = []
    for fd in os.listdir('/proc/self/fd'):
        try:
            out.append(os.readlink(f'/proc/self/fd/{fd}'))
        except OSError:
            pass
    return out


def end_process(proc: subprocess.Popen, signum: int = signal.SIGINT,
                timeout: float = 15.0) -> str:
    """
    Send ``signum`` to ``proc`` unless it has exited, and return its output once it has.

    A process that does not exit within ``timeout`` is killed, so that no test leaves one
    running; its output then ends with a line that says so (and its exit code is SIGKILL's).
    """
    if proc.poll() is None:
        proc.send_signal(signum)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=10)
        out = (out or '') + (f'\n[test: no exit {timeout:g} s after '
                             f'{signal.Signals(signum).name}; killed]')
    return out or ''


def bridge_command(*ros_args: str, executable: Optional[str] = None,
                   module: str = 'imu_bridge.lifecycle_node') -> List[str]:
    """Return the command line that runs the bridge (or ``module``) with ``--ros-args``."""
    head = [executable] if executable else [sys.executable, '-m', module]
    return head + ['--ros-args', *ros_args]


class BridgeProcess:
    """
    The bridge executable in a process of its own, its output collected by a thread.

    :meth:`end` stops it as a user would (SIGINT) and kills it if it does not exit, so that no
    test leaves one running.
    """

    def __init__(self, env: dict, *ros_args: str, executable: Optional[str] = None,
                 module: str = 'imu_bridge.lifecycle_node') -> None:
        self.lines: List[str] = []
        self.proc = subprocess.Popen(bridge_command(*ros_args, executable=executable,
                                                    module=module), env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self._reader = threading.Thread(target=self._read, name='bridge-output', daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip('\n'))

    @property
    def output(self) -> str:
        return '\n'.join(self.lines)

    def holds(self, path: str) -> bool:
        """Return whether the process has ``path`` open."""
        fd_dir = f'/proc/{self.proc.pid}/fd'
        targets = []
        for fd in os.listdir(fd_dir):
            try:
                targets.append(os.readlink(f'{fd_dir}/{fd}'))
            except OSError:
                pass
        return path in targets

    def stop(self, signum: int, timeout: float = 20.0) -> Optional[int]:
        """Send ``signum``; return the exit code, or None when it did not exit in time."""
        self.proc.send_signal(signum)
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        self._reader.join(timeout=5)
        return code

    def stacks(self) -> str:
        """Return where each thread of a hung process waits, for the failure message."""
        out = []
        for task in sorted(os.listdir(f'/proc/{self.proc.pid}/task')):
            base = f'/proc/{self.proc.pid}/task/{task}'
            try:
                with open(f'{base}/comm') as comm, open(f'{base}/wchan') as wchan:
                    out.append(f'{task} {comm.read().strip()}: {wchan.read().strip()}')
            except OSError:
                pass
        return '\n'.join(out)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._reader.join(timeout=5)

    def end(self, signum: int = signal.SIGINT, timeout: float = 15.0) -> int:
        """Send ``signum``, kill the process if it does not exit in time; return its exit code."""
        if self.proc.poll() is None and self.stop(signum, timeout) is None:
            self.lines.append(f'[test: no exit {timeout:g} s after '
                              f'{signal.Signals(signum).name}; killed]')
        self.kill()
        return self.proc.returncode


def defaults_getter(specs: dict, **overrides) -> Callable[[str], object]:
    """Return a parameter getter over ``specs``' defaults, with ``a__b=v`` setting ``a.b``."""
    values = {name: spec.default for name, spec in specs.items()}
    for key, value in overrides.items():
        name = key.replace('__', '.')
        assert name in values, name
        values[name] = value
    return values.__getitem__
