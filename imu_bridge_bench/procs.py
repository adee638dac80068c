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
The processes a run starts, and how it ends every one of them.

Each child gets a session (process group) of its own and is registered in :class:`Processes`,
which ends them in reverse order in a ``finally``: a polite request, then SIGINT to the group,
then SIGKILL to the group.
"""

import json
import os
from pathlib import Path
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Dict, List, Tuple

REPO = Path(__file__).resolve().parents[1]


class BenchError(RuntimeError):
    """A step of the benchmark could not be carried out."""


def _end_group(proc: subprocess.Popen, first: int, grace: float) -> None:
    if proc.poll() is not None:
        return
    for sig, wait in ((first, grace), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


class Processes:
    """Everything started by a run; :meth:`close` ends them all, newest first."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self._items: List[object] = []

    def add(self, item):
        self._items.append(item)
        return item

    def discard(self, item) -> None:
        if item in self._items:
            self._items.remove(item)

    def mark(self) -> int:
        """Return a mark for :meth:`close`: what was started after it can be ended alone."""
        return len(self._items)

    def close(self, mark: int = 0) -> None:
        """End everything started after ``mark`` (everything by default), newest first."""
        while len(self._items) > mark:
            item = self._items.pop()
            try:
                item.close()
            except Exception as exc:    # noqa: B902 -- end the others all the same
                print(f'bench: ending {item!r} failed: {exc}', file=sys.stderr)

    def log(self, name: str):
        return open(self.log_dir / f'{name}.log', 'ab')


class Agent:
    """A helper process of :mod:`imu_bridge_bench.agents`, driven one JSON line at a time."""

    def __init__(self, procs: Processes, role: str, *args: str, name: str = '') -> None:
        self.name = name or role
        with procs.log(self.name) as log:
            self.proc = subprocess.Popen(
                [sys.executable, '-m', 'imu_bridge_bench.roles', role, *args],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, cwd=REPO,
                start_new_session=True)
        procs.add(self)
        self._procs = procs
        self._buffer = b''
        reply = self._read(60.0)
        if 'error' in reply:
            raise BenchError(f'{self.name} did not start: {reply["error"]}')
        self.pid: int = reply['pid']
        self.hello: dict = reply['hello']

    def __repr__(self) -> str:
        return f'<agent {self.name} pid {self.proc.pid}>'

    def call(self, cmd: str, timeout: float = 60.0, **kwargs) -> dict:
        """Send one command and return its reply; raise :class:`BenchError` on an error."""
        self.proc.stdin.write(json.dumps(dict(cmd=cmd, **kwargs)).encode() + b'\n')
        self.proc.stdin.flush()
        reply = self._read(timeout)
        if 'error' in reply:
            raise BenchError(f'{self.name}: {reply["error"]}')
        return reply

    def _read(self, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        while b'\n' not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise BenchError(f'{self.name} did not answer within {timeout:g} s')
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                raise BenchError(f'{self.name} exited (see {self.name}.log)')
            self._buffer += chunk
        text, self._buffer = self._buffer.split(b'\n', 1)
        return json.loads(text)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.call('exit', timeout=5.0)
                self.proc.wait(timeout=5.0)
            except (BenchError, OSError, ValueError, subprocess.TimeoutExpired):
                pass
        _end_group(self.proc, signal.SIGINT, 3.0)
        for stream in (self.proc.stdin, self.proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
        self._procs.discard(self)


def free_port() -> int:
    """Return a TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


class Broker:
    """A mosquitto of the run's own on a free 127.0.0.1 port, from a written config file."""

    def __init__(self, procs: Processes, extra: str = '') -> None:
        self.port = free_port()
        self.config = (f'listener {self.port} 127.0.0.1\n'
                       'allow_anonymous true\n'
                       'persistence false\n'
                       'log_dest stderr\n'
                       'log_type error\n'
                       'log_type warning\n' + extra)
        conf = procs.log_dir / 'mosquitto.conf'
        conf.write_text(self.config)
        binary = shutil.which('mosquitto') or '/usr/sbin/mosquitto'   # sbin: not always in PATH
        with procs.log('mosquitto') as log:
            self.proc = subprocess.Popen([binary, '-c', str(conf)], stdout=subprocess.DEVNULL,
                                         stderr=log, start_new_session=True)
        procs.add(self)
        deadline = time.monotonic() + 10.0
        while not self._listening():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise BenchError('mosquitto did not start (see mosquitto.log)')
            time.sleep(0.02)

    def _listening(self) -> bool:
        with socket.socket() as sock:
            return sock.connect_ex(('127.0.0.1', self.port)) == 0

    def close(self) -> None:
        _end_group(self.proc, signal.SIGTERM, 3.0)

    def __repr__(self) -> str:
        return f'<mosquitto :{self.port}>'


class RosControl:
    """The run's own rclpy context: a node that calls the bridge's lifecycle services."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        self.context = Context()
        rclpy.init(args=[], context=self.context,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f'imu_bench_control_{os.getpid()}', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._clients: Dict[Tuple[str, str], object] = {}
        self._running = True
        self._thread = threading.Thread(target=self._spin, name='bench-executor', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self._running and self.context.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def _client(self, srv_type, name: str):
        key = (srv_type.__name__, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        return self._clients[key]

    def call(self, srv_type, name: str, request, timeout: float = 20.0):
        """
        Call a service and return ``(response, seconds)`` of the call alone.

        The wait for the service to be discovered is not part of the time.
        """
        client = self._client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise BenchError(f'service {name} did not appear')
        done = threading.Event()
        start = time.perf_counter()
        future = client.call_async(request)
        future.add_done_callback(lambda _: done.set())
        if not done.wait(timeout):
            raise BenchError(f'service {name} did not answer')
        return future.result(), time.perf_counter() - start

    def change_state(self, node: str, label: str) -> float:
        """Ask ``/<node>/change_state`` for a transition; return how long the call took."""
        from lifecycle_msgs.srv import ChangeState
        request = ChangeState.Request()
        request.transition.label = label
        response, seconds = self.call(ChangeState, f'/{node}/change_state', request)
        if not response.success:
            raise BenchError(f'{node}: {label} failed (see the bridge log)')
        return seconds

    def get_state(self, node: str) -> Tuple[str, float]:
        """Return ``/<node>``'s state label and how long the call took."""
        from lifecycle_msgs.srv import GetState
        response, seconds = self.call(GetState, f'/{node}/get_state', GetState.Request())
        return response.current_state.label, seconds

    def close(self) -> None:
        import rclpy
        self._running = False
        self.executor.wake()
        self._thread.join(timeout=5)
        for client in self._clients.values():
            self.node.destroy_client(client)
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)

    def __repr__(self) -> str:
        return '<bench rclpy context>'


def start_bridge(procs: 'Processes', name: str, ros_args: List[str]) -> subprocess.Popen:
    """Start ``python -m imu_bridge.lifecycle_node --ros-args ...`` in a session of its own."""
    with procs.log(name) as log:
        return subprocess.Popen(
            [sys.executable, '-m', 'imu_bridge.lifecycle_node', '--ros-args', *ros_args],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
            env=dict(os.environ, PYTHONUNBUFFERED='1'), start_new_session=True)


class Bridge:
    """The real node, ``python -m imu_bridge.lifecycle_node``, driven through its services."""

    node = 'hardware_interface'

    def __init__(self, procs: Processes, ros: RosControl, name: str, **params) -> None:
        self.name = name
        self.ros = ros
        args = []
        for key, value in params.items():
            if isinstance(value, bool):
                value = 'true' if value else 'false'
            args += ['-p', f'{key}:={value}']
        self.proc = start_bridge(procs, name, args)
        procs.add(self)
        self._procs = procs
        self.pid = self.proc.pid

    def __repr__(self) -> str:
        return f'<bridge {self.name} pid {self.pid}>'

    def transition(self, label: str) -> float:
        if self.proc.poll() is not None:
            raise BenchError(f'the bridge exited (see {self.name}.log)')
        return self.ros.change_state(self.node, label)

    def state(self) -> Tuple[str, float]:
        if self.proc.poll() is not None:
            raise BenchError(f'the bridge exited (see {self.name}.log)')
        return self.ros.get_state(self.node)

    def close(self) -> None:
        _end_group(self.proc, signal.SIGINT, 10.0)
        self._procs.discard(self)
