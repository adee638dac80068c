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
The cost of the gyro bias per message: correction and tracking on, beside both off.

Both cases run the same path as the bridge case of :func:`imu_bridge_bench.inproc.cost_per_message`
(``HardwareInterface._on_line -> ImuStream.publish``) on lines of a still board with a bias, so
that the tracker takes its longest branch (every sample is steady: the bias moves, the builder
gets a new one); they run in turn with the other cases, so drift hits them alike.
"""

from typing import Callable, Dict, List

from imu_bridge.gyro_bias import BiasTracker
from imu_bridge.simulator import Board, encode

BIAS = (0.021, -0.013, 0.0072)


def still_lines(count: int = 64, seed: int = 1) -> List[bytes]:
    """Return device lines of the simulator's still board: gravity on z, the gyro at ``BIAS``."""
    board = Board(motion='still', gyro_bias=BIAS, gyro_noise=0.002, accel_noise=0.02, seed=seed)
    return [encode(board.reading(0))[:-1] for _ in range(count)]


def cases(stream, on_line: Callable[[bytes, int], None], stamp: int) -> Dict[str, Callable]:
    """
    Return the cases ``bias_off`` and ``bias_on`` for the in-process cost's turns.

    :param stream: the node's ``ImuStream``; each case sets its bias and tracker, then restores.
    :param on_line: the bridge's per-line path.
    :param stamp: the receive time to pass.
    """
    lines = still_lines()

    def run(n: int) -> None:
        for i in range(n):
            on_line(lines[i & 63], stamp)

    def bias_off(n: int) -> None:
        stream.tracker = None
        stream.set_gyro_bias((0.0, 0.0, 0.0))
        run(n)

    def bias_on(n: int) -> None:
        stream.tracker = BiasTracker(BIAS)
        stream.set_gyro_bias(BIAS)
        try:
            run(n)
        finally:
            stream.tracker = None
            stream.set_gyro_bias((0.0, 0.0, 0.0))

    return {'bias_on': bias_on, 'bias_off': bias_off}
