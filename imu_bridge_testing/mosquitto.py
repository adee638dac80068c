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

"""A mosquitto of the caller's own: a written config, a free loopback port, a log file."""

import os
from pathlib import Path
import re
import subprocess
from typing import Optional, Sequence

from .processes import free_port, listening, require_programs, wait_until


class Mosquitto:
    """
    A mosquitto broker on 127.0.0.1, started from a config file written into ``directory``.

    :meth:`stop` kills it (or, ``graceful``, ends it as a service manager would, so that it
    saves what it persists); :meth:`start` again brings it back on the same port (a restart).

    :param extra: more config lines (TLS listeners, queue limits, ...).
    :param log_types: what it logs (``all`` for the tests, which read connections from the log).
    :param nodelay: ``set_tcp_nodelay true``: without it the first message after a SUBSCRIBE
        waits 20-40 ms for the subscriber's delayed ACK (Nagle's algorithm).
    :param persistence: a directory where it keeps sessions and their queued messages across
        its restarts (``persistence true``), or None.
    """

    def __init__(self, directory: Path, port: Optional[int] = None, extra: str = '',
                 log_types: Sequence[str] = ('all',), nodelay: bool = True,
                 persistence: Optional[Path] = None) -> None:
        self.directory = Path(directory)
        self.port = port or free_port()
        self.extra = extra
        self.log_types = tuple(log_types)
        self.nodelay = nodelay
        self.persistence = persistence
        self.log_path = self.directory / f'mosquitto-{self.port}.log'
        self.proc: Optional[subprocess.Popen] = None

    def __repr__(self) -> str:
        return f'<mosquitto :{self.port}>'

    @property
    def config(self) -> str:
        return (f'listener {self.port} 127.0.0.1\n'
                'allow_anonymous true\n'
                + (f'persistence true\npersistence_location {self.persistence}/\n'
                   # as root it would write its store as the user mosquitto: denied here
                   + ('user root\n' if os.geteuid() == 0 else '')
                   if self.persistence else 'persistence false\n')
                + 'log_dest stderr\n'
                + ''.join(f'log_type {kind}\n' for kind in self.log_types)
                + ('connection_messages true\n' if 'all' in self.log_types else '')
                + ('set_tcp_nodelay true\n' if self.nodelay else '')
                + self.extra)

    def start(self, timeout: float = 10.0) -> 'Mosquitto':
        conf = self.directory / f'mosquitto-{self.port}.conf'
        conf.write_text(self.config)
        binary, = require_programs('mosquitto')
        with open(self.log_path, 'ab') as log:       # stderr: unbuffered, line by line
            # A session of its own: a Ctrl-C in the terminal reaches the caller, which ends it.
            self.proc = subprocess.Popen([binary, '-c', str(conf)], stdout=subprocess.DEVNULL,
                                         stderr=log, start_new_session=True)
        if not wait_until(self._listening, timeout, 0.02):
            self.stop()
            raise RuntimeError(f'mosquitto did not listen on {self.port}: {self.log()[-500:]}')
        return self

    def _listening(self) -> bool:
        if self.proc.poll() is not None:
            raise RuntimeError(f'mosquitto exited: {self.log()[-500:]}')
        return listening(self.port)

    def stop(self, graceful: bool = False) -> None:
        if self.proc is not None and self.proc.poll() is None:
            if graceful:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None

    close = stop

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors='replace')
        except FileNotFoundError:
            return ''

    def wait_log(self, pattern: str, timeout: float = 5.0) -> bool:
        regex = re.compile(pattern)
        return wait_until(lambda: regex.search(self.log()), timeout, 0.02)
