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
Processes: ports, waits, programs, and the bridge executable, each ended by who started it.

Every wait polls a condition with a deadline instead of sleeping a fixed time.
"""

import os
from pathlib import Path
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Callable, List, Optional

REPO = Path(__file__).resolve().parents[1]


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


def free_port() -> int:
    """Return a TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def listening(port: int) -> bool:
    """Return whether something accepts connections on 127.0.0.1:``port``."""
    with socket.socket() as sock:
        return sock.connect_ex(('127.0.0.1', port)) == 0


def require_programs(*names: str) -> List[str]:
    """
    Return the paths of the programs ``names``; under pytest, skip the caller if one is missing.

    A workspace that rosdep did not give every test dependency (no mosquitto, say) skips what it
    cannot run, with the reason. Where everything is meant to be installed (``make test``, CI), the
    Makefile sets ``IMU_BRIDGE_REQUIRE_ALL=1`` and a missing program fails instead, so that a
    broken set-up cannot pass as a run full of skips. Outside pytest (the bench) a missing
    program raises :class:`RuntimeError`.
    """
    found, missing = [], []
    for name in names:
        # sbin is not always in PATH (mosquitto lives in /usr/sbin)
        path = shutil.which(name) or shutil.which(name, path='/usr/sbin:/sbin')
        (found if path else missing).append(path or name)
    if missing:
        _unavailable(f'{", ".join(missing)} not installed (`rosdep install --from-paths src` '
                     'installs the test_depends of package.xml)')
    return found


def require_module(name: str, how: str):
    """
    Import and return the module ``name``, which rosdep cannot install; ``how`` says what does.

    Under pytest a missing module skips the caller, or fails under ``IMU_BRIDGE_REQUIRE_ALL=1``
    (``make test``, whose venv has it pinned), as :func:`require_programs` does.
    """
    import importlib
    try:
        return importlib.import_module(name)
    except ImportError:
        _unavailable(f'the Python module {name} is not installed ({how})')


def _unavailable(reason: str) -> None:
    if 'pytest' not in sys.modules:
        raise RuntimeError(reason)
    import pytest
    if os.environ.get('IMU_BRIDGE_REQUIRE_ALL') == '1':
        pytest.fail(f'{reason}; IMU_BRIDGE_REQUIRE_ALL is set, so this is an error',
                    pytrace=False)
    pytest.skip(reason, allow_module_level=True)


def open_fds(pid: Optional[int] = None) -> List[str]:
    """Return what the file descriptors of ``pid`` (this process by default) point to."""
    fd_dir = f'/proc/{pid or "self"}/fd'
    out = []
    for fd in os.listdir(fd_dir):
        try:
            out.append(os.readlink(f'{fd_dir}/{fd}'))
        except OSError:
            pass
    return out


def end_group(proc: subprocess.Popen, first: int = signal.SIGINT, grace: float = 10.0) -> None:
    """End a process started in a session of its own: ``first`` to its group, then SIGKILL."""
    for sig, wait in ((first, grace), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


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


def param_args(params: dict) -> List[str]:
    """Return ``-p name:=value`` arguments for ``params`` (booleans as ROS writes them)."""
    args: List[str] = []
    for key, value in params.items():
        if isinstance(value, bool):
            value = 'true' if value else 'false'
        args += ['-p', f'{key}:={value}']
    return args


class BridgeProcess:
    """
    The bridge executable in a process of its own.

    Its output is collected by a thread (:attr:`lines`), or with ``log_path`` appended to that
    file. With ``session`` it runs in a session of its own and :meth:`close` ends its whole
    group. :meth:`end` stops it as a user would (SIGINT) and kills it if it does not exit, so
    that nothing is left running.
    """

    def __init__(self, env: Optional[dict], *ros_args: str, executable: Optional[str] = None,
                 log_path: Optional[Path] = None, session: bool = False,
                 node: str = 'hardware_interface',
                 module: str = 'imu_bridge.lifecycle_node') -> None:
        self.node = node
        self.log_path = log_path
        self.lines: List[str] = []
        self._reader: Optional[threading.Thread] = None
        command = bridge_command(*ros_args, executable=executable, module=module)
        env = dict(os.environ if env is None else env, PYTHONUNBUFFERED='1')
        if log_path is not None:
            with open(log_path, 'ab') as log:
                self.proc = subprocess.Popen(command, env=env, stdin=subprocess.DEVNULL,
                                             stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                                             start_new_session=session)
        else:
            self.proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                                         stderr=subprocess.STDOUT, text=True,
                                         start_new_session=session)
            self._reader = threading.Thread(target=self._read, name='bridge-output',
                                            daemon=True)
            self._reader.start()
        self.pid = self.proc.pid
        self._session = session

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip('\n'))

    def __repr__(self) -> str:
        return f'<bridge {self.node} pid {self.pid}>'

    @property
    def output(self) -> str:
        return '\n'.join(self.lines)

    def holds(self, path: str) -> bool:
        """Return whether the process has ``path`` open."""
        return path in open_fds(self.pid)

    def stop(self, signum: int, timeout: float = 20.0) -> Optional[int]:
        """Send ``signum``; return the exit code, or None when it did not exit in time."""
        self.proc.send_signal(signum)
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        self._join()
        return code

    def stacks(self) -> str:
        """Return where each thread of a hung process waits, for the failure message."""
        out = []
        for task in sorted(os.listdir(f'/proc/{self.pid}/task')):
            base = f'/proc/{self.pid}/task/{task}'
            try:
                with open(f'{base}/comm') as comm, open(f'{base}/wchan') as wchan:
                    out.append(f'{task} {comm.read().strip()}: {wchan.read().strip()}')
            except OSError:
                pass
        return '\n'.join(out)

    def _join(self) -> None:
        if self._reader is not None:
            self._reader.join(timeout=5)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._join()

    def end(self, signum: int = signal.SIGINT, timeout: float = 15.0) -> int:
        """Send ``signum``, kill the process if it does not exit in time; return its exit code."""
        if self.proc.poll() is None and self.stop(signum, timeout) is None:
            self.lines.append(f'[test: no exit {timeout:g} s after '
                              f'{signal.Signals(signum).name}; killed]')
        self.kill()
        return self.proc.returncode

    def close(self) -> None:
        """End the process (its whole group when it has a session of its own)."""
        if self._session:
            end_group(self.proc, signal.SIGINT, 10.0)
            self._join()
        else:
            self.end()
