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
In-process figures: the cost of one message through the bridge, and ``stop_read()``.

The cost is taken on a real :class:`ImuBridgeNode`, configured and active on a pty, whose
lifecycle publisher is matched by the measuring subscriber in another process: the bridge path
``HardwareInterface._on_line -> ImuStream.publish`` (parse, validate, fill, publish)
against the floor ``json.loads`` of the same line + ``publish()`` of a message built once, both
in batches taken in turn, so that drift on this shared machine hits both alike.
"""

import contextlib
import json
import logging
import time
from typing import Callable, Dict, List

from . import inproc_bias, stats, wire
from .procs import Agent, BenchError, Processes, RosControl
from .streams import Say

LINES = [wire.line(seq) for seq in range(64)]


def _per_message(function: Callable[[int], None], batch: int) -> float:
    start = time.perf_counter_ns()
    function(batch)
    return (time.perf_counter_ns() - start) / batch / 1000.0      # microseconds


def _turns(cases: Dict[str, Callable[[int], None]], rounds: int, batch: int) -> Dict:
    """
    Run every case ``rounds`` times in turn; return per-message microseconds.

    ``us`` is the median over the rounds, ``best_us`` the fastest round: on a shared machine the
    least disturbed round is the better estimate of what the code itself costs. Every other round
    runs the cases in reverse order, so that no case always follows the same one (a case that
    leaves the DDS writer busy slows the next).
    """
    samples: Dict[str, List[float]] = {name: [] for name in cases}
    order = list(cases.items())
    for name, function in order:                  # warm-up
        function(batch // 4)
    for round_ in range(rounds):
        for name, function in (order if round_ % 2 == 0 else order[::-1]):
            samples[name].append(_per_message(function, batch))
    return {name: {'us': stats.median(values), 'best_us': min(values), 'rounds_us': values}
            for name, values in samples.items()}


@contextlib.contextmanager
def active_bridge(ros: RosControl, name: str, params: Dict[str, str]):
    """
    Bring an in-process bridge on a bench pty to active, beside a plain floor publisher.

    Both publish on ``imu_data`` and are matched by the measuring subscriber before this yields;
    everything is shut down and closed afterwards.

    :param params: bridge parameters (``--bridge-param``), values in ROS's YAML syntax.
    :return: (the yield) the node and the floor publisher.
    """
    from imu_bridge.lifecycle_node import ImuBridgeNode
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    import yaml
    device = wire.PtyWire()
    overrides = [Parameter('serial.port', value=device.path)]
    overrides += [Parameter(key, value=yaml.safe_load(value)) for key, value in params.items()]
    node = ImuBridgeNode(name, context=ros.context, parameter_overrides=overrides)
    try:
        if node.trigger_configure() != TransitionCallbackReturn.SUCCESS or \
                node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            raise BenchError('the in-process bridge did not become active')
        floor_pub = node.create_publisher(
            Imu, 'imu_data', QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        deadline = time.monotonic() + 15.0
        while floor_pub.get_subscription_count() < 1 or node.count_subscribers('imu_data') < 1:
            if time.monotonic() > deadline:
                raise BenchError('the measuring subscriber did not match the in-process bridge')
            time.sleep(0.05)
        time.sleep(0.5)            # let the lifecycle publisher match too
        yield node, floor_pub
    finally:
        node.trigger_shutdown()
        node.destroy_node()
        device.close()


def cost_per_message(ros: RosControl, rounds: int, batch: int, say: Say,
                     params: Dict[str, str]) -> Dict:
    """
    Measure the bridge's per-message path against its floor, and the pieces of it.

    :param params: bridge parameters (``--bridge-param``), values in ROS's YAML syntax.
    """
    from imu_bridge.imu_parser import parse_reading
    from imu_bridge.messages import ImuMessageBuilder
    from sensor_msgs.msg import Imu

    with active_bridge(ros, 'imu_bench_inproc', params) as (node, floor_pub):
        hw = node.hardware
        prebuilt = Imu()
        prebuilt.header.frame_id = 'imu_link'
        loads, publish = json.loads, floor_pub.publish
        stamp = time.time_ns()
        on_line = getattr(hw, '_on_line', None)
        stream = getattr(node, '_stream', None)
        if on_line is not None and stream is not None:
            path = 'HardwareInterface._on_line -> ImuStream.publish'
        else:                      # the private names moved: the same pieces, public
            builder = ImuMessageBuilder('imu_link')
            path = 'parse_reading + ImuMessageBuilder.fill + publish (private path not found)'

            def on_line(text: bytes, stamp_ns: int) -> None:
                publish(builder.fill(parse_reading(text), stamp_ns))
        feed = hw.framer.feed
        framed = [text + b'\n' for text in LINES]

        def bridge(n: int) -> None:
            for i in range(n):
                on_line(LINES[i & 63], stamp)

        def floor(n: int) -> None:
            for i in range(n):
                loads(LINES[i & 63])
                publish(prebuilt)

        def bridge_read(n: int) -> None:
            for i in range(n):
                for text in feed(framed[i & 63]):
                    on_line(text, stamp)

        def floor_read(n: int) -> None:
            for i in range(n):
                for text in framed[i & 63].split(b'\n')[:-1]:
                    loads(text)
                    publish(prebuilt)

        bias = inproc_bias.cases(stream, on_line, stamp) if stream is not None else {}
        main = _turns({'bridge': bridge, 'floor': floor, 'bridge_read': bridge_read,
                       'floor_read': floor_read, **bias}, rounds, batch)
        reading = parse_reading(LINES[0])
        builder = ImuMessageBuilder('imu_link')
        life_pub = getattr(node, '_imu_pub', None) or floor_pub
        filled = builder.fill(reading, stamp)
        pieces = {
            'json.loads': lambda n: [loads(LINES[i & 63]) for i in range(n)],
            'parse_reading': lambda n: [parse_reading(LINES[i & 63]) for i in range(n)],
            'ImuMessageBuilder.fill': lambda n: [builder.fill(reading, stamp) for _ in range(n)],
            'LineFramer.feed (1 line)': lambda n: [feed(framed[i & 63]) for i in range(n)],
            'lifecycle publish': lambda n: [life_pub.publish(filled) for _ in range(n)],
            'plain publish': lambda n: [publish(prebuilt) for _ in range(n)],
            'time.time_ns': lambda n: [time.time_ns() for _ in range(n)],
        }
        temp_pub, temp = getattr(stream, '_temp_pub', None), getattr(stream, '_temp', None)
        if temp_pub is not None and temp is not None:
            filled_temp = temp.fill(41.0, stamp)
            pieces['temperature publish'] = lambda n: [temp_pub.publish(filled_temp)
                                                       for _ in range(n)]
        parts = _turns(pieces, max(3, rounds // 2), batch)
        say(f'cost per message: bridge {main["bridge"]["us"]:.1f} us, floor '
            f'{main["floor"]["us"]:.1f} us ({path})')
        return {'path': path, 'main': main, 'pieces': parts,
                'published': getattr(node, 'published', None)}


def stop_read(procs: Processes, stops: int, say: Say) -> Dict:
    """Time how long ``HardwareInterface.stop_read`` takes while a device writes 1,000 lines/s."""
    from imu_bridge.hardware_interface import HardwareInterface, InterfaceConfig

    writer = Agent(procs, 'pty-writer', name='stop-writer')
    path = writer.hello['path']
    got = [0]

    def sink(reading, stamp_ns: int) -> None:
        got[0] += 1

    hw = HardwareInterface(InterfaceConfig(serial_port=path), sink, logging.getLogger('bench'))
    times: List[float] = []
    try:
        if not hw.open_device(path, 115200):
            raise BenchError(f'cannot open {path}: {hw.link_detail}')
        writer.call('stream', base=0, count=10 ** 12, rate=1000.0, drop=True)
        for _ in range(stops):
            hw.start_read()
            before = got[0]
            deadline = time.monotonic() + 2.0
            while got[0] < before + 3:             # data flows through the reader
                if time.monotonic() > deadline:
                    raise BenchError('no data reached the in-process HardwareInterface')
                time.sleep(0.001)
            start = time.perf_counter()
            hw.stop_read()
            times.append((time.perf_counter() - start) * 1000.0)
        writer.call('halt')
    finally:
        hw.close()
        writer.close()
    result = stats.summary(times)
    say(f'stop_read(): p50 {result["p50"]:.3f} ms, p99 {result["p99"]:.3f} ms over {stops}')
    return {'ms': result}
