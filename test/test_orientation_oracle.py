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
An oracle from outside this project: the ``ahrs`` package's Madgwick MARG filter.

The simulator's board turns slowly in Earth's field and reports its true orientation; the
bridge publishes ``imu_data`` (with that orientation, from ``use_orientation``) and ``mag``.
Madgwick, fed only the bridge's published gyro, acceleration and field, must find the same
orientation the bridge published from the board's quaternion, and, with no axes mapping, the
simulator's truth, within 2 degrees once it has converged. Its world frame is North-West-Up;
turning that into REP-103's East-North-Up is a quarter turn about z.
"""

import math

from harness import probe_and_settle, require_module, stamp_ns, wait_until
from imu_bridge.simulator import Board, Crystal, Player, Schedule
import numpy as np
import pytest
from sensor_msgs.msg import Imu, MagneticField

ahrs = require_module('ahrs', 'no rosdep key exists: pip install -r requirements.txt')
NODE = 'hardware_interface'
RATE_HZ, SECONDS, CONVERGED_S = 100.0, 8.0, 4.0
# A gain that converges from any start within 3 s of this motion (the filter's default 0.041 is
# for a filter that starts near the truth and takes minutes from far off); its noise stays
# below 1 degree here.
GAIN = 0.6
NWU_TO_ENU = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))   # (w, x, y, z): +90 degrees about z


def multiply(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def degrees_between(a, b) -> float:
    """Return the angle of the rotation from ``a`` to ``b`` (unit quaternions), in degrees."""
    dot = abs(sum(x * y for x, y in zip(a, b)))
    return math.degrees(2.0 * math.acos(min(1.0, dot)))


def madgwick(imu, mag) -> list:
    """Return Madgwick's estimate after each sample, in ENU, ``(w, x, y, z)``."""
    estimate = ahrs.filters.Madgwick(frequency=RATE_HZ, gain=GAIN)
    q, last = np.array([1.0, 0, 0, 0]), None
    out = []
    for m, f in zip(imu, mag):
        stamp = stamp_ns(m)
        dt = 1.0 / RATE_HZ if last is None else (stamp - last) * 1e-9
        last = stamp
        g, a, b = m.angular_velocity, m.linear_acceleration, f.magnetic_field
        q = estimate.updateMARG(q, gyr=np.array([g.x, g.y, g.z]), acc=np.array([a.x, a.y, a.z]),
                                mag=np.array([b.x, b.y, b.z]) * 1e9, dt=dt)     # nT
        out.append(multiply(NWU_TO_ENU, tuple(float(v) for v in q)))
    return out


@pytest.mark.parametrize('axes, frame', [
    (['+x', '+y', '+z'], 'enu'),
    (['-y', '+x', '+z'], 'enu'),             # the board mounted a quarter turn about z
    (['+y', '+x', '-z'], 'enu'),             # upside down and turned
    (['+x', '+y', '+z'], 'ned'),             # a board that reports North-East-Down
])
def test_madgwick_on_the_published_data_finds_the_published_orientation(ros, device,
                                                                        make_bridge, axes,
                                                                        frame):
    board = Board(Crystal(skew_ppm=30), motion='still', rotate=(0.05, -0.1, 0.15),
                  attitude=(0.8, 0.2, -0.3, 0.4), field_ut=48.0, inclination_deg=62.0,
                  orientation='wxyz', orientation_frame=frame, gyro_noise=0.002,
                  accel_noise=0.02, seed=3)
    node = make_bridge(serial__port=device.link, axes=axes, use_orientation=True,
                       orientation__frame=frame)
    imu, mag = ros.subscribe(Imu, 'imu_data'), ros.subscribe(MagneticField, 'mag')
    assert ros.change_state(NODE, 'configure') and ros.change_state(NODE, 'activate')
    assert probe_and_settle(lambda text: device.write(text + b'\n'), imu, lambda: node.published)
    # The probes match imu_data only; the field's endpoints match on their own.
    assert wait_until(lambda: node._stream._mag_pub.get_subscription_count() >= 1 and
                      ros.client.count_publishers('mag') >= 1, 10)
    player = Player(Schedule(board, RATE_HZ, seconds=SECONDS), device)
    player.start()
    try:
        assert player.join(SECONDS + 20) and player.error is None, player.error
    finally:
        player.stop()
    samples = player.samples()
    assert imu.wait_count(len(samples), 10) and mag.wait_count(len(samples), 10)
    assert [stamp_ns(m) for m in imu.messages] == [stamp_ns(f) for f in mag.messages]
    estimates = madgwick(imu.messages, mag.messages)
    settled = int(CONVERGED_S * RATE_HZ)
    published = [(m.orientation.w, m.orientation.x, m.orientation.y, m.orientation.z)
                 for m in imu.messages]
    worst = max(degrees_between(e, p) for e, p in zip(estimates[settled:], published[settled:]))
    assert worst <= 2.0, f'Madgwick and the published orientation differ by {worst:.2f} deg'
    if axes == ['+x', '+y', '+z']:            # the published frame is the board's: the truth
        truth = [board.true_orientation(s.true_ns) for s in samples]
        worst = max(degrees_between(e, t) for e, t in zip(estimates[settled:], truth[settled:]))
        assert worst <= 2.0, f'Madgwick is {worst:.2f} deg from the true orientation'
        assert max(degrees_between(p, t) for p, t in zip(published, truth)) < 1e-3
