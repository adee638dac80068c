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
In process: the cost of one sample inside a batch, beside the single-message cost floor.

As :mod:`imu_bridge_bench.inproc` does for single messages, on a real :class:`ImuBridgeNode`
configured and active on a pty and matched by the measuring subscriber: the bridge path
``HardwareInterface._on_line`` (parse the batch, stamp every sample, fill and publish one ``Imu``
per sample) for batches of 10 and 50, and for one sample per message, against the floor
``json.loads`` of one sample + ``publish()`` of a prebuilt ``Imu``, taken in turn.

Every sample carries a device time ``t`` from a steady 20 kHz board whose messages arrive 1 ms
after their last sample, and each call goes on from where the last left off, so that the
bridge's clock follows one plausible stream (a repeated ``t`` would be dropped as going back,
and cost nothing). The inputs of a round are made before its timer starts.
"""

import json
import time
from typing import Callable, Dict, List, Tuple

from . import stats, wire
from .inproc import active_bridge
from .procs import BenchError, RosControl
from .streams import Say

SIZES = (10, 50)
PERIOD_NS = 50_000            # 20 kHz
DELAY_NS = 1_000_000          # receive time = last sample of the message + 1 ms


class Timeline:
    """The messages of a steady board with a device clock; each call continues the last."""

    def __init__(self, start_ns: int) -> None:
        self._host_ns = start_ns
        self._device_us = 100_000_000          # the counter: 100 s since power-on
        self._seq = 0

    def _sample(self) -> bytes:
        self._host_ns += PERIOD_NS
        self._device_us += PERIOD_NS // 1000
        self._seq = (self._seq + 1) % 1000
        return b'%s,"t":%d}' % (wire.line(self._seq)[:-1], self._device_us)

    def messages(self, size: int, count: int) -> List[Tuple[bytes, int]]:
        """Return ``count`` messages of ``size`` samples (1: a plain object), receive times."""
        out = []
        for _ in range(count):
            if size == 1:
                text = self._sample()
            else:
                text = b'[' + b','.join([self._sample() for _ in range(size)]) + b']'
            out.append((text, self._host_ns + DELAY_NS))
        return out


def batch_cost(ros: RosControl, rounds: int, samples: int, say: Say,
               params: Dict[str, str]) -> Dict:
    """
    Measure the per-sample cost of batches against the single-message floor.

    :param rounds: rounds of every case, taken in turn.
    :param samples: samples per case per round (a multiple of every batch size).
    :param params: bridge parameters (``--bridge-param``), values in ROS's YAML syntax.
    :return: per case the median and fastest per-sample microseconds; ``not_measured`` the
        batch sizes this bridge does not take, and why.
    """
    from sensor_msgs.msg import Imu

    with active_bridge(ros, 'imu_bench_batch_cost', params) as (node, floor_pub):
        hw = node.hardware
        on_line = getattr(hw, '_on_line', None)
        if on_line is None:
            raise BenchError('HardwareInterface._on_line not found: the per-message path moved')
        prebuilt = Imu()
        prebuilt.header.frame_id = 'imu_link'
        loads, publish = json.loads, floor_pub.publish
        timeline = Timeline(time.time_ns())

        def published() -> int:
            return getattr(node, 'published', 0)

        def floor(inputs: List[Tuple[bytes, int]]) -> None:
            for text, _ in inputs:
                loads(text)
                publish(prebuilt)

        def bridge(inputs: List[Tuple[bytes, int]]) -> None:
            for text, receive_ns in inputs:
                on_line(text, receive_ns)

        cases: Dict[str, Tuple[int, Callable]] = {'floor': (1, floor), 'single': (1, bridge)}
        cases.update({f'batch{size}': (size, bridge) for size in SIZES})
        not_measured: Dict[str, str] = {}
        for name, (size, function) in list(cases.items()):           # warm-up, and a check
            before, refused_before = published(), dict(hw.counters.parse_errors)
            function(timeline.messages(size, max(1, samples // 4 // size)))
            got, want = published() - before, max(1, samples // 4 // size) * size
            if name != 'floor' and got < want:
                refused = {k: v - refused_before.get(k, 0)
                           for k, v in hw.counters.parse_errors.items()
                           if v > refused_before.get(k, 0)}
                why = ', '.join(f'{k} {v}' for k, v in refused.items()) or 'no parse error'
                not_measured[name] = (f'the bridge published {got} of {want} samples ({why})'
                                      + ('; batches are not wired into the node yet'
                                         if size > 1 and 'not_object' in refused else ''))
                say(f'per-sample cost, {name}: not measured: {not_measured[name]}')
                del cases[name]
        times: Dict[str, List[float]] = {name: [] for name in cases}
        shortfall: Dict[str, int] = dict.fromkeys(cases, 0)
        for _ in range(rounds):
            for name, (size, function) in cases.items():
                inputs = timeline.messages(size, samples // size)
                before = published()
                start = time.perf_counter_ns()
                function(inputs)
                elapsed = time.perf_counter_ns() - start
                if name != 'floor':
                    shortfall[name] += samples - (published() - before)
                times[name].append(elapsed / samples / 1000.0)
        out: Dict = {'path': 'HardwareInterface._on_line (t in every sample, time_source as '
                             'configured)',
                     'samples_per_round': samples, 'rounds': rounds,
                     'not_measured': not_measured,
                     'unpublished': {k: v for k, v in shortfall.items() if k != 'floor'}}
        for name, values in times.items():
            out[name] = {'us': stats.median(values), 'best_us': min(values),
                         'rounds_us': values}
        text = ', '.join(f'{name} {out[name]["us"]:.1f}' for name in times)
        say(f'per-sample cost (us): {text}')
        if any(shortfall.values()):
            say(f'per-sample cost: samples not published during the rounds: {shortfall}')
        return out
