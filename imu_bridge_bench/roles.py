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
Run one helper process of the benchmark: ``python -m imu_bridge_bench.roles ROLE [options]``.

The roles are the classes of :mod:`imu_bridge_bench.agents` and
:mod:`imu_bridge_bench.agents_time`; this module only names them and serves one, one JSON
command per line on stdin, one reply per line on a private copy of stdout.
"""

import argparse
import json
import os
import signal
import sys
from typing import Callable

from . import agents_time
from .agents import (BareReader, Forwarder, MqttWriter, PahoSource, PtyWriter, Relay,
                     RosFleetTalker, RosSubscriber, RosTalker, SerialSource, WakeSource)


def _serial(a):
    return lambda sink: SerialSource(a.path, sink)


def _wake(a):
    return lambda sink: WakeSource(a.path, sink)


def _paho(a):
    return lambda sink: PahoSource(a.port, a.topic, a.qos, sink)


ROLES = {
    'pty-writer': lambda a: PtyWriter(),
    'mqtt-writer': lambda a: MqttWriter(a.port, a.topic, a.qos),
    'ros-talker': lambda a: RosTalker(),
    'ros-raw-talker': lambda a: RosTalker(raw=True),
    'ros-fleet-talker': lambda a: RosFleetTalker(a.devices),
    'ros-subscriber': lambda a: RosSubscriber(a.reliability),
    'pty-reader': lambda a: BareReader(_serial(a)),
    'paho-reader': lambda a: BareReader(_paho(a)),
    'serial-relay': lambda a: Relay('imu_bench_serial_relay', _serial(a)),
    'mqtt-relay': lambda a: Relay('imu_bench_mqtt_relay', _paho(a)),
    'serial-floor': lambda a: Forwarder('imu_bench_serial_floor', _wake(a)),
    'mqtt-floor': lambda a: Forwarder('imu_bench_mqtt_floor', _paho(a)),
    **agents_time.ROLES,          # the devices of the sample-time figures
}


def serve(make: Callable[[], object], channel) -> None:
    """Create the role, say hello, then answer one command per line until ``exit``."""
    def send(reply: dict) -> None:
        channel.write(json.dumps(reply, separators=(',', ':')) + '\n')
        channel.flush()

    try:
        role = make()
    except Exception as exc:    # noqa: B902 -- the controller shows why the role did not start
        send({'error': f'{type(exc).__name__}: {exc}'})
        return
    try:
        send({'hello': role.hello(), 'pid': os.getpid()})
        for text in sys.stdin:
            request = json.loads(text)
            name = request.pop('cmd')
            if name == 'exit':
                send({})
                break
            try:
                send(getattr(role, 'cmd_' + name)(**request))
            except Exception as exc:    # noqa: B902 -- reported, the role keeps serving
                send({'error': f'{name}: {type(exc).__name__}: {exc}'})
    finally:
        close = getattr(role, 'close', None)
        if close is not None:
            close()


def main(argv=None) -> int:
    """Run one role; the controller ends it with ``exit``, SIGINT or SIGTERM."""
    parser = argparse.ArgumentParser(prog='imu_bridge_bench.roles')
    parser.add_argument('role', choices=sorted(ROLES))
    parser.add_argument('--path', default='')
    parser.add_argument('--port', type=int, default=1883)
    parser.add_argument('--topic', default='esp32/imu')
    parser.add_argument('--qos', type=int, default=1)
    parser.add_argument('--devices', type=int, default=50, help='of the ros-fleet-talker')
    parser.add_argument('--reliability', choices=('reliable', 'best_effort'), default='reliable',
                        help='of the ros-subscriber (a best-effort bridge matches no other)')
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    # The reply channel is a private copy of stdout; fd 1 goes to stderr, so that nothing a
    # library prints can corrupt a reply.
    channel = os.fdopen(os.dup(1), 'w', encoding='utf-8')
    os.dup2(2, 1)
    try:
        serve(lambda: ROLES[args.role](args), channel)
    except KeyboardInterrupt:
        pass
    finally:
        sys.stderr.flush()
        # DDS threads can make interpreter teardown slow or stuck; everything is closed by now.
        os._exit(0)
    return 0


if __name__ == '__main__':
    sys.exit(main())
