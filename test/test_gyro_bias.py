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
The gyro bias estimators with plain numbers: calibration windows and tracking while still.

Samples are simulated with numpy from a seed that hypothesis draws, so a failing example is
reproduced exactly. Statistical bounds are 5 standard errors per axis: a correct estimator fails
one by chance about once in 1.7 million axes.
"""

import math
from pathlib import Path
import re

from hypothesis import assume, given, settings, strategies as st
from imu_bridge.gyro_bias import (alpha_for_time_constant, BiasTracker, Calibration,
                                  CALIBRATION_ACCEL_TOLERANCE, CALIBRATION_MAX_ACCEL_STDDEV,
                                  CALIBRATION_MAX_GYRO_STDDEV, CALIBRATION_MAX_TILT_RATE,
                                  Retries, STANDARD_GRAVITY,
                                  TRACK_ANGULAR_THRESHOLD, TRACK_DELTA_THRESHOLD)
import numpy as np
import pytest

G = STANDARD_GRAVITY
RATE_HZ = 100.0
AXES = 'xyz'

seeds = st.integers(0, 2 ** 32 - 1)
biases = st.tuples(*[st.floats(-0.1, 0.1)] * 3)
# Still noise of the gyros the issue names, at 100 Hz to 1 kHz (see gyro_bias.py).
gyro_noises = st.tuples(*[st.floats(0.0003, 0.006)] * 3)
accel_noises = st.floats(0.0, 0.1)
# An uncalibrated accelerometer's norm when still: within CALIBRATION_ACCEL_TOLERANCE of g.
accel_offsets = st.floats(-0.8, 0.8)
counts = st.integers(50, 3000)


def unit(rng: np.random.Generator) -> np.ndarray:
    """Return a random direction: any mounting of the board."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def still(rng, n, bias, gyro_sigma, accel_sigma=0.02, accel_norm=G):
    """Return gyro and accel arrays of a board that does not move."""
    gyro = np.asarray(bias) + rng.normal(size=(n, 3)) * np.asarray(gyro_sigma)
    accel = unit(rng) * accel_norm + rng.normal(0.0, accel_sigma, (n, 3))
    return gyro, accel


def calibrate(gyro, accel, **thresholds):
    """Feed every sample (at RATE_HZ, all inside the window) and return the verdict."""
    cal = Calibration(len(gyro) / RATE_HZ + 1.0, start_s=0.0, **thresholds)
    for i, (g, a) in enumerate(zip(gyro.tolist(), accel.tolist())):
        assert cal.add(tuple(g), tuple(a), i / RATE_HZ)
    return cal.result()


@settings(max_examples=150, deadline=None)
@given(seeds, biases, gyro_noises, accel_noises, accel_offsets, counts)
def test_still_board_gives_the_mean_within_five_standard_errors(seed, bias, sigma, accel_sigma,
                                                                offset, n):
    rng = np.random.default_rng(seed)
    gyro, accel = still(rng, n, bias, sigma, accel_sigma, G + offset)
    result = calibrate(gyro, accel)
    assert result.ok, result.reason
    assert result.reason == ''
    assert result.samples == n
    for axis in range(3):
        assert abs(result.bias[axis] - bias[axis]) <= 5 * sigma[axis] / math.sqrt(n), AXES[axis]
        # The sample stddev is within 5 of its standard errors (sigma / sqrt(2n)) too.
        assert abs(result.stddev[axis] - sigma[axis]) <= 5 * sigma[axis] / math.sqrt(2 * n)


@settings(max_examples=100, deadline=None)
@given(seeds, biases, gyro_noises, st.integers(0, 2), st.sampled_from(['step', 'swing']),
       st.floats(0.04, 2.0), st.booleans(), st.floats(0.2, 0.8), st.integers(100, 3000))
def test_rotation_on_any_axis_is_refused_naming_it(seed, bias, sigma, axis, kind, amplitude,
                                                   negative, where, n):
    rng = np.random.default_rng(seed)
    gyro, accel = still(rng, n, bias, sigma)
    amplitude = -amplitude if negative else amplitude
    if kind == 'step':              # starts turning part way through the window
        gyro[int(where * n):, axis] += amplitude
    else:                           # swings back and forth, at least twice in the window
        t = np.arange(n) / RATE_HZ
        frequency = (2.0 + where * 20.0) / (n / RATE_HZ)
        gyro[:, axis] += amplitude * np.sin(2 * math.pi * frequency * t + 10 * where)
    result = calibrate(gyro, accel)
    assert not result.ok
    assert result.reason.startswith(f'moving: gyro stddev on {AXES[axis]} ')
    for other in set(range(3)) - {axis}:
        assert f'on {AXES[other]}' not in result.reason
    assert 'accel' not in result.reason


@settings(max_examples=100, deadline=None)
@given(seeds, biases, gyro_noises, st.integers(0, 2), st.floats(-20.0, 20.0), counts)
def test_acceleration_off_g_is_refused_naming_it(seed, bias, sigma, axis, push, n):
    rng = np.random.default_rng(seed)
    gyro, accel = still(rng, n, bias, sigma)
    accel[:, axis] += push              # a sustained acceleration along one axis
    norm = float(np.linalg.norm(accel.mean(axis=0)))
    tolerance = CALIBRATION_ACCEL_TOLERANCE
    assume(abs(norm - G) > 1.05 * tolerance)          # beyond the threshold, clearly
    result = calibrate(gyro, accel)
    assert not result.ok
    assert result.accel_norm == pytest.approx(norm, rel=1e-9)
    found = re.match(r'moving: \|mean accel\| (\S+) m/s\^2 is (\S+) from g \(tolerance (\S+)\)',
                     result.reason)
    assert found, result.reason
    assert float(found[1]) == pytest.approx(norm, rel=5e-3)
    assert float(found[2]) == pytest.approx(abs(norm - G), rel=5e-3, abs=5e-3)
    assert float(found[3]) == tolerance
    assert 'gyro' not in result.reason


@settings(max_examples=50, deadline=None)
@given(seeds, biases, st.floats(0.4, 1.5), st.booleans(), st.integers(300, 3000))
def test_tilting_at_a_steady_rate_is_refused(seed, bias, angle, negative, n):
    """A constant rotation about a level axis: the gyro is steady, gravity turns in the frame."""
    rng = np.random.default_rng(seed)
    gyro, accel = still(rng, n, bias, (0.002, 0.002, 0.002))
    rate = (-angle if negative else angle) / (n / RATE_HZ)
    gyro[:, 0] += rate
    turned = rate * np.arange(n) / RATE_HZ
    accel = np.stack([np.zeros(n), G * np.sin(turned), G * np.cos(turned)], axis=1)
    accel += rng.normal(0.0, 0.02, (n, 3))
    result = calibrate(gyro, accel)
    assert not result.ok
    assert 'accel stddev on y' in result.reason
    assert 'gyro stddev' not in result.reason
    # What would have been accepted without that check: the rotation as bias.
    assert abs(result.bias[0] - bias[0]) > 5 * 0.002 / math.sqrt(n)


def tilting(rng, n, rate, accel_sigma, gyro_sigma=0.0009, bias=(0.0, 0.0, 0.0)):
    """Return a board turning at ``rate`` rad/s about a level axis, from a random mounting."""
    down = unit(rng)                                    # gravity's direction at the start
    axis = np.cross(down, unit(rng))
    axis /= np.linalg.norm(axis)                        # level: across gravity
    angle = rate * np.arange(n) / RATE_HZ
    # Gravity in the body frame turns the other way round the axis (Rodrigues).
    across = np.cross(-axis, down)
    direction = np.outer(np.cos(angle), down) + np.outer(np.sin(angle), across)
    accel = G * direction + rng.normal(0.0, accel_sigma, (n, 3))
    gyro = np.asarray(bias) + rate * axis + rng.normal(0.0, gyro_sigma, (n, 3))
    return gyro, accel


def test_a_slow_tilt_below_the_stddev_rules_is_refused():
    """The review's case: 0.03 rad/s about x, no bias, 100 Hz for 3 s, MPU6050-like noise."""
    rng = np.random.default_rng(11)
    n = 300
    angle = 0.03 * np.arange(n) / RATE_HZ
    accel = np.stack([np.zeros(n), G * np.sin(angle), G * np.cos(angle)], axis=1)
    accel += rng.normal(0.0, 0.08, (n, 3))
    gyro = rng.normal(0.0, 0.0009, (n, 3))
    gyro[:, 0] += 0.03
    cal = Calibration(start_s=0.0)                      # the defaults, a 3 s window
    for i, (g, a) in enumerate(zip(gyro.tolist(), accel.tolist())):
        assert cal.add(tuple(g), tuple(a), i / RATE_HZ)
    result = cal.result()
    assert not result.ok
    assert result.reason.startswith("moving: gravity's direction turned at 0.03"), result.reason
    assert 'stddev' not in result.reason                # what the other rules did not see
    assert result.bias[0] == pytest.approx(0.03, abs=5e-4)


@settings(max_examples=100, deadline=None)
@given(seeds, biases, st.floats(3 * CALIBRATION_MAX_TILT_RATE, 0.05), st.floats(0.0, 0.08),
       st.integers(300, 3000))
def test_a_slow_tilt_about_any_level_axis_is_refused(seed, bias, rate, accel_sigma, n):
    """
    A tilt from three times the limit up is refused, at any mounting, noise and length.

    At the corner (300 samples of 0.08 m/s^2 in 3 s of a 4 s window, 12 parts with samples)
    0.015 rad/s was refused in 2,000 of 2,000 seeds, 0.01 in 1,969.
    """
    rng = np.random.default_rng(seed)
    gyro, accel = tilting(rng, n, rate, accel_sigma, bias=bias)
    result = calibrate(gyro, accel)
    assert not result.ok
    assert "gravity's direction turned at" in result.reason, result.reason


@settings(max_examples=100, deadline=None)
@given(seeds, biases, st.floats(0.06, 0.1), accel_offsets, counts)
def test_a_still_board_with_noisy_accel_is_not_taken_for_a_tilt(seed, bias, accel_sigma, offset,
                                                                n):
    """MPU6050 accel noise (0.08 m/s^2 at 256 Hz) and more, in windows of 50 samples on."""
    rng = np.random.default_rng(seed)
    gyro, accel = still(rng, n, bias, (0.0009,) * 3, accel_sigma, G + offset)
    result = calibrate(gyro, accel)
    assert result.ok, result.reason


def filtered_noise(rng, n, rate_hz, cutoff_hz, density=400e-6 * G):
    """
    Return accel noise behind an accelerometer's low-pass filter (an MPU6050's DLPF).

    White noise of ``density`` (m/s^2/sqrt(Hz); 400 ug for an MPU6050) through a 2-pole
    Butterworth low-pass (bilinear transform), run in first so that it starts steady:
    consecutive samples are alike, as a real accelerometer's are.
    """
    w = math.tan(math.pi * cutoff_hz / rate_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * w + w * w)
    b0, a1 = w * w * norm, 2.0 * (w * w - 1.0) * norm
    a2 = (1.0 - math.sqrt(2.0) * w + w * w) * norm
    warm = int(20 * rate_hz / cutoff_hz)
    white = rng.normal(0.0, density * math.sqrt(rate_hz / 2), (warm + n, 3))
    out = np.empty_like(white)
    x1 = x2 = y1 = y2 = np.zeros(3)
    for i, x in enumerate(white):
        y = b0 * (x + 2.0 * x1 + x2) - a1 * y1 - a2 * y2
        x2, x1, y2, y1 = x1, x, y1, y
        out[i] = y
    return out[warm:]


@pytest.mark.parametrize('rate_hz, cutoff_hz', [(100.0, 10.0), (1000.0, 44.0), (100.0, 5.0)])
def test_a_still_board_behind_a_low_pass_filter_is_not_taken_for_a_tilt(rate_hz, cutoff_hz):
    """
    Correlated noise in a short window (0.5 s), 50 seeds each, any mounting.

    A per-sample regression took these samples for independent and refused one window in ten
    or more; the regression through the means of parts of the window does not. The hardest
    case (100 Hz behind a 5 Hz filter) is still refused about once in 1,000 windows (seeds 1000
    to 1999): its 0.5 s hold only about five independent samples of the accel noise.
    """
    refused = []
    for seed in range(50):
        rng = np.random.default_rng(seed)
        n = int(0.5 * rate_hz)
        accel = G * unit(rng) + filtered_noise(rng, n, rate_hz, cutoff_hz)
        gyro = rng.normal(0.0, 0.0009, (n, 3))
        cal = Calibration(0.5, start_s=0.0)
        for i, (g, a) in enumerate(zip(gyro.tolist(), accel.tolist())):
            assert cal.add(tuple(g), tuple(a), i / rate_hz)
        result = cal.result()
        if not result.ok:
            refused.append((seed, result.reason))
    assert refused == []


def test_batches_without_device_time_say_the_tilt_was_not_checked():
    """Stamped at arrival, a batch is one instant: three of them cannot show a slow tilt."""
    rng = np.random.default_rng(3)
    cal = Calibration(3.0, start_s=0.0)
    gyro, accel = still(rng, 300, (0.01, 0.0, 0.0), (0.0009,) * 3, 0.02)
    for i, (g, a) in enumerate(zip(gyro.tolist(), accel.tolist())):
        assert cal.add(tuple(g), tuple(a), 0.9 + i // 100)     # a batch a second
    result = cal.result()
    assert result.ok and result.note.startswith('no slow tilt check: samples in 3 of 16 parts')
    assert result.describe().endswith('(batches without device time?)'), result.describe()
    gyro, accel = still(rng, 300, (0.01, 0.0, 0.0), (0.0009,) * 3, 0.02)
    assert calibrate(gyro, accel).note == ''              # a sample each 10 ms: checked


def test_a_tilt_slower_than_the_limit_is_accepted():
    """What the limit lets through when the estimate is precise: half of it, low noise."""
    rng = np.random.default_rng(5)
    gyro, accel = tilting(rng, 3000, 0.5 * CALIBRATION_MAX_TILT_RATE, 0.01)
    assert calibrate(gyro, accel).ok


def limit_used(duration_s, rate, seed):
    """Return the tilt limit a window of MPU6050 noise (0.08 m/s^2, 100 Hz) names, rad/s."""
    rng = np.random.default_rng(seed)
    gyro, accel = tilting(rng, int(duration_s * RATE_HZ), rate, 0.08)
    cal = Calibration(duration_s, start_s=0.0)
    for i, (g, a) in enumerate(zip(gyro.tolist(), accel.tolist())):
        cal.add(tuple(g), tuple(a), i / RATE_HZ)
    found = re.search(r"gravity's direction turned at \S+ rad/s > (\S+) ", cal.result().reason)
    assert found, cal.result().reason
    return float(found[1])


def test_the_docs_say_what_a_window_resolves():
    """A tilt clearly faster than the limit (3 times), so the refusal names the limit used."""
    text = ' '.join((Path(__file__).parents[1] / 'docs' / 'gyro_bias.md').read_text().split())
    for duration_s, said in ((3.0, 0.005), (1.0, 0.03), (0.5, 0.07)):
        assert f'{duration_s:g} s' in text and f'about {said:g}' in text
        limits = [limit_used(duration_s, 3 * said, seed) for seed in range(20)]
        assert said / 1.5 <= float(np.median(limits)) <= said * 1.5, (duration_s, limits)


def test_plain_numbers():
    cal = Calibration(10.0, 10.0, 10.0, 2, max_accel_stddev=10.0, start_s=0.0)
    for i, x in enumerate([1.0, 2.0, 3.0, 4.0]):
        cal.add((x, -x, 0.5), (0.0, 0.0, G + x - 2.5), float(i))
    result = cal.result()
    assert result.ok
    assert result.bias == (2.5, -2.5, 0.5)
    assert result.samples == 4
    spread = math.sqrt(5.0 / 3.0)       # sample stddev of 1, 2, 3, 4
    assert result.stddev == pytest.approx((spread, spread, 0.0), abs=1e-15)
    assert result.accel_norm == pytest.approx(G, abs=1e-12)
    assert result.accel_stddev == pytest.approx((0.0, 0.0, spread), abs=1e-15)


def test_reasons_read_as_sentences():
    cal = Calibration(10.0, 0.01, 0.5, start_s=0.0)
    spread = 0.052 * math.sqrt(99 / 100)    # +-spread alternating: sample stddev 0.052
    for i in range(100):
        cal.add((0.0, spread if i % 2 else -spread, 0.0), (0.0, 0.0, 10.9), i / 100)
    assert cal.result().reason == ('moving: gyro stddev on y 0.052 rad/s > 0.01; '
                                   '|mean accel| 10.9 m/s^2 is 1.09 from g (tolerance 0.5)')
    assert cal.result().describe().startswith('refused: moving: gyro stddev on y')

    cal = Calibration(start_s=0.0)
    for i in range(3):
        cal.add((0.0, 0.0, 0.0), (0.0, 0.0, G), i / 100)
    assert cal.result().reason == 'too few samples: 3 < 50'


def test_accel_in_g_gets_a_hint():
    cal = Calibration(start_s=0.0)
    for i in range(60):
        cal.add((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), i / 100)
    assert 'accel_units' in cal.result().reason


def test_describe_a_success():
    cal = Calibration(start_s=0.0)
    for i in range(60):
        cal.add((0.0123, -0.00456, 0.001 * (i % 2)), (0.0, 0.0, G), i / 100)
    text = cal.result().describe()
    assert text.startswith('gyro bias x +0.01230 y -0.00456 z +0.00050 rad/s from 60 samples')


def test_max_bias_refuses_a_steady_rotation():
    cal = Calibration(max_bias=0.2, start_s=0.0)
    for i in range(60):
        cal.add((0.0, 0.0, 0.3), (0.0, 0.0, G), i / 100)
    assert cal.result().reason == 'gyro bias on z 0.3 rad/s is beyond 0.2 (a steady rotation?)'


def test_window_starts_at_the_first_sample_and_lasts_duration():
    cal = Calibration(3.0)
    assert cal.add((0.0, 0.0, 0.0), (0.0, 0.0, G), 100.0)
    assert not cal.done(102.999)
    assert cal.add((0.0, 0.0, 0.0), (0.0, 0.0, G), 102.999)
    assert cal.done(103.0)
    assert not cal.add((9.0, 9.0, 9.0), (0.0, 0.0, G), 103.0)   # after the window: not counted
    assert cal.samples == 2
    assert cal.result().bias == (0.0, 0.0, 0.0)


def test_a_silent_device_ends_the_window_too():
    cal = Calibration(3.0)
    assert not cal.done(50.0)           # the first time seen starts the window
    assert not cal.done(52.0)
    assert cal.done(53.0)
    assert cal.result().reason == 'too few samples: 0 < 50'
    assert not cal.result().ok


def test_samples_before_an_explicit_start_are_not_counted():
    cal = Calibration(3.0, start_s=10.0)
    assert not cal.add((1.0, 1.0, 1.0), (0.0, 0.0, G), 9.99)
    assert cal.add((0.0, 0.0, 0.0), (0.0, 0.0, G), 10.0)
    assert cal.samples == 1


def test_running_moments_are_stable_far_from_zero():
    """Large mean, tiny spread: a sum of squares loses every digit here, Welford keeps them."""
    rng = np.random.default_rng(7)
    x = 1e4 + rng.normal(0.0, 1e-6, 20_000)
    cal = Calibration(1e9, 1.0, 1e9, 2, max_accel_stddev=1e9, start_s=0.0)
    for value in x.tolist():
        cal.add((value, 0.1, -value), (0.0, 0.0, G), 1.0)
    result = cal.result()
    assert result.stddev[0] == pytest.approx(float(np.std(x, ddof=1)), rel=1e-3)
    assert result.stddev[1] == 0.0
    assert result.bias[0] == pytest.approx(float(np.mean(x)), rel=1e-12)
    naive = math.sqrt(max(0.0, (np.sum(x * x) - np.sum(x) ** 2 / x.size) / (x.size - 1)))
    assert naive != pytest.approx(float(np.std(x, ddof=1)), rel=0.5)     # what it avoids


def test_nan_is_refused_not_accepted():
    cal = Calibration(start_s=0.0)
    for i in range(60):
        cal.add((math.nan if i == 30 else 0.0, 0.0, 0.0), (0.0, 0.0, G), i / 100)
    assert not cal.result().ok


@pytest.mark.parametrize('kwargs', [
    {'duration_s': 0.0}, {'duration_s': math.inf}, {'max_gyro_stddev': -1.0},
    {'accel_tolerance': math.nan}, {'min_samples': 1}, {'min_samples': 50.0},
    {'max_accel_stddev': 0.0}, {'max_bias': 0.0}, {'start_s': math.nan},
    {'max_tilt_rate': 0.0},
])
def test_calibration_refuses_bad_settings(kwargs):
    with pytest.raises(ValueError):
        Calibration(**kwargs)


def test_defaults_leave_room_for_noise_and_catch_motion():
    # Refusing noise would refuse every board: the thresholds sit well above still noise.
    assert CALIBRATION_MAX_GYRO_STDDEV >= 1.5 * 0.006
    assert CALIBRATION_MAX_ACCEL_STDDEV >= 5 * 0.08
    assert CALIBRATION_ACCEL_TOLERANCE < 0.2 * G


def test_retries_wait_twice_as_long_each_time_up_to_the_longest():
    retries = Retries(1.0, 60.0)
    assert not retries.due(0.0) and retries.due_s is None
    assert retries.refuse(10.0)                         # the first of a run: warn
    assert retries.due_s == 11.0 and not retries.due(10.9) and retries.due(11.0)
    waits = []
    for _ in range(9):
        assert not retries.refuse(100.0)                # the others: counted only
        waits.append(retries.due_s - 100.0)
    assert waits == [2.0, 4.0, 8.0, 16.0, 32.0, 60.0, 60.0, 60.0, 60.0]
    assert retries.refused == 10
    for _ in range(2000):                               # no overflow however long it goes on
        retries.refuse(0.0)
    assert retries.due_s == 60.0
    retries.due_s = None
    retries.plan(5.0)
    assert retries.due_s == 65.0
    retries.plan(6.0)                                   # planned already: kept
    assert retries.due_s == 65.0
    assert retries.reset() == 2010
    assert retries.refused == 0 and retries.due_s is None
    assert retries.refuse(0.0)                          # a new run warns again
    for bad in ((0.0, 1.0), (1.0, math.inf), (2.0, 1.0)):
        with pytest.raises(ValueError):
            Retries(*bad)


# --- tracking -----------------------------------------------------------------------------------

def track(tracker, gyro, accel):
    """Feed every sample; return how many were steady."""
    update = tracker.update
    return sum(update(tuple(g), tuple(a)) for g, a in zip(gyro.tolist(), accel.tolist()))


def test_tracker_starts_from_the_given_bias():
    tracker = BiasTracker((0.01, -0.02, 0.03), 0.01)
    assert tracker.bias == (0.01, -0.02, 0.03)
    assert type(tracker.bias) is tuple
    assert tracker.version == 0
    assert BiasTracker().bias == (0.0, 0.0, 0.0)


@settings(max_examples=40, deadline=None)
@given(seeds, biases, st.tuples(*[st.floats(-0.05, 0.05)] * 3),
       st.tuples(*[st.floats(-3e-4, 3e-4)] * 3), st.floats(0.0005, 0.003),
       st.floats(0.002, 0.02))
def test_tracker_follows_a_slow_drift_while_still(seed, bias, start_error, drift, sigma, alpha):
    """
    Track a bias that drifts linearly (rad/s per s) from a start that is off by up to 0.05.

    Bound per axis: the lag of an exponential average behind a ramp, drift per sample / (alpha *
    q) with q the share of steady samples, plus 5 of its standard deviations, sigma *
    sqrt(alpha / (2 - alpha)); after 15 / alpha samples the start error is gone (e^-13).
    """
    rng = np.random.default_rng(seed)
    n = int(15 / alpha)
    t = np.arange(n) / RATE_HZ
    true = np.asarray(bias) + np.outer(t, drift)
    gyro = true + rng.normal(0.0, sigma, (n, 3))
    accel = unit(rng) * G + rng.normal(0.0, 0.01, (n, 3))
    tracker = BiasTracker(tuple(np.asarray(bias) + start_error), alpha)
    steady = track(tracker, gyro, accel)
    share = steady / n
    assert share > 0.8          # noise fails the delta rule now and then, never most of the time
    for axis in range(3):
        lag = abs(drift[axis]) / RATE_HZ / (alpha * share)
        bound = lag + 5 * sigma * math.sqrt(alpha / (2 - alpha))
        assert abs(tracker.bias[axis] - true[-1, axis]) <= bound, AXES[axis]
    assert tracker.version == steady


def test_tracker_follows_where_a_fixed_bias_would_not():
    rng = np.random.default_rng(3)
    n = 6000
    true = 0.02 + 1e-4 * np.arange(n) / RATE_HZ              # 0.006 rad/s of drift in 60 s
    gyro = np.stack([true, np.zeros(n), np.zeros(n)], axis=1) + rng.normal(0, 0.002, (n, 3))
    accel = np.tile([0.0, 0.0, G], (n, 1))
    tracker = BiasTracker((0.02, 0.0, 0.0), 0.01)
    track(tracker, gyro, accel)
    bound = 1e-4 / RATE_HZ / 0.01 / 0.8 + 5 * 0.002 * math.sqrt(0.01 / 1.99)
    assert abs(tracker.bias[0] - true[-1]) <= bound < abs(0.02 - true[-1])


def settled(bias=(0.01, -0.02, 0.005)):
    """Return a tracker that has seen still samples equal to its bias."""
    tracker = BiasTracker(bias, 0.05)
    for _ in range(3):
        tracker.update(bias, (0.0, 0.0, G))
    return tracker


def assert_held(tracker, samples):
    bias, version = tracker.bias, tracker.version
    for gyro, accel in samples:
        assert not tracker.update(gyro, accel)
        assert tracker.bias == bias          # exactly: not one bit moves
    assert tracker.version == version


def shifted(bias, axis, amount):
    return tuple(b + (amount if i == axis else 0.0) for i, b in enumerate(bias))


@pytest.mark.parametrize('accel', [(0.0, 0.0, G + 0.11), (0.0, 0.0, G - 0.11), (1.5, 0.0, G),
                                   (0.0, 0.0, 0.0), (5.0, 5.0, 5.0)])
def test_tracker_holds_when_accel_is_off_g(accel):
    """Only the acceleration rule fails: the gyro reads exactly the bias."""
    tracker = settled()
    assert_held(tracker, [(tracker.bias, accel)] * 50)


@pytest.mark.parametrize('axis', [0, 1, 2])
def test_tracker_holds_when_the_rate_jumps_between_samples(axis):
    """Only the delta rule fails: every step is 0.012 rad/s, the gyro stays near the bias."""
    tracker = settled()
    bias = tracker.bias
    step = 0.6 * TRACK_DELTA_THRESHOLD
    assert tracker.update(shifted(bias, axis, -step), (0.0, 0.0, G))
    bias = tracker.bias
    assert_held(tracker, [(shifted(bias, axis, step if i % 2 == 0 else -step), (0.0, 0.0, G))
                          for i in range(50)])


@pytest.mark.parametrize('axis', [0, 1, 2])
@pytest.mark.parametrize('sign', [1.0, -1.0])
def test_tracker_holds_during_a_steady_fast_rotation(axis, sign):
    """Only the angular rule fails (after its first sample): a constant 0.25 rad/s."""
    tracker = settled()
    rotating = shifted(tracker.bias, axis, sign * 1.25 * TRACK_ANGULAR_THRESHOLD)
    assert_held(tracker, [(rotating, (0.0, 0.0, G))] * 50)
    # Back to still: the first sample jumps (delta), the next is steady again.
    assert not tracker.update(tracker.bias, (0.0, 0.0, G))
    assert tracker.update(tracker.bias, (0.0, 0.0, G))


@settings(max_examples=50, deadline=None)
@given(seeds, st.integers(0, 2), st.floats(0.3, 5.0), st.floats(0.5, 20.0))
def test_tracker_never_moves_during_motion(seed, axis, amplitude, frequency):
    """A swing far beyond the thresholds, with a board that also accelerates."""
    rng = np.random.default_rng(seed)
    tracker = settled()
    t = np.arange(2000) / RATE_HZ
    gyro = np.tile(tracker.bias, (2000, 1)) + rng.normal(0, 0.002, (2000, 3))
    gyro[:, axis] += amplitude * np.sin(2 * math.pi * frequency * t)
    accel = np.tile([0.0, 0.0, G], (2000, 1))
    accel[:, 2] += amplitude * np.cos(2 * math.pi * frequency * t)     # along gravity
    moving = [(tuple(g), tuple(a)) for g, a in zip(gyro.tolist(), accel.tolist())
              if abs(np.linalg.norm(a) - G) > 0.1 or max(abs(np.subtract(g, tracker.bias))) > 0.2]
    assert len(moving) > 1000
    assert_held(tracker, moving)


def test_first_sample_and_after_a_gap_are_not_steady():
    tracker = BiasTracker((0.01, 0.0, 0.0), 0.1)
    assert not tracker.update((0.01, 0.0, 0.0), (0.0, 0.0, G))     # no previous sample
    assert tracker.update((0.01, 0.0, 0.0), (0.0, 0.0, G))
    tracker.forget_previous()
    assert not tracker.update((0.01, 0.0, 0.0), (0.0, 0.0, G))


def test_an_accelerometer_off_g_is_tracked_once_told_its_gravity():
    tracker = BiasTracker((0.0, 0.0, 0.0), 0.1)
    heavy = (0.0, 0.0, G + 0.15)                    # 0.15 off: beyond the 0.1 rule
    for _ in range(10):
        assert not tracker.update((0.01, 0.0, 0.0), heavy)
    assert tracker.accepted == 0 and tracker.bias == (0.0, 0.0, 0.0)
    tracker.set_gravity(G + 0.15)
    assert tracker.gravity == G + 0.15
    for _ in range(10):
        assert tracker.update((0.01, 0.0, 0.0), heavy)
    assert tracker.accepted == 10
    tracker.set_bias((0.0, 0.0, 0.0))               # a new bias is no accepted sample
    tracker.update((0.01, 0.0, 0.0), heavy)
    assert tracker.accepted == 11 and tracker.version == 12
    assert not tracker.update((0.01, 0.0, 0.0), (0.0, 0.0, G))  # standard g is 0.15 off now
    for bad in (0.0, -G, math.inf, math.nan):
        with pytest.raises(ValueError):
            tracker.set_gravity(bad)
    assert BiasTracker(gravity=9.9).gravity == 9.9


class _Interrupted(BiasTracker):
    """A tracker whose feeding thread runs between the two counters that ``accepted`` reads."""

    def __getattribute__(self, name):
        value = super().__getattribute__(name)
        if name in ('_version', '_takes') and super().__getattribute__('interrupt'):
            self.interrupt = False
            self.set_bias((0.0, 0.0, 0.0))      # the feeding thread takes it up now
            self.update((0.0, 0.0, 0.0), (0.0, 0.0, G))
        return value


def test_accepted_is_never_negative_whatever_the_feeding_thread_does_meanwhile():
    tracker = _Interrupted()
    tracker.interrupt = True
    assert tracker.accepted >= 0
    assert tracker.accepted == 0 and tracker.version == 1      # a take, not a steady sample


def test_set_bias_replaces_it_and_counts_a_change():
    tracker = settled()
    version = tracker.version
    tracker.set_bias((0.1, 0.2, 0.3))
    assert tracker.bias == (0.1, 0.2, 0.3)                      # visible at once
    assert tracker.version == version                           # counted by the next sample
    assert not tracker.update((0.1, 0.2, 0.3), (0.0, 0.0, G))   # a jump from the last sample
    assert tracker.version == version + 1
    assert tracker.bias == (0.1, 0.2, 0.3)
    assert tracker.update((0.1, 0.2, 0.3), (0.0, 0.0, G))
    with pytest.raises(ValueError):
        tracker.set_bias((0.0, math.nan, 0.0))
    tracker.set_bias((1.0, 1.0, 1.0))
    tracker.set_bias((2.0, 2.0, 2.0))                           # the last one wins
    tracker.update((0.0, 0.0, 0.0), (0.0, 0.0, G))
    assert tracker.bias == (2.0, 2.0, 2.0)


def test_each_steady_sample_takes_alpha_of_the_difference():
    tracker = BiasTracker((0.0, 0.0, 0.0), 0.25)
    tracker.update((0.008, 0.0, -0.008), (0.0, 0.0, G))        # first: no previous
    assert tracker.update((0.008, 0.0, -0.008), (0.0, 0.0, G))
    assert tracker.bias == (0.002, 0.0, -0.002)
    assert tracker.update((0.008, 0.0, -0.008), (0.0, 0.0, G))
    assert tracker.bias == pytest.approx((0.0035, 0.0, -0.0035), abs=1e-18)
    assert tracker.version == 2


def test_alpha_for_a_time_constant():
    alpha = alpha_for_time_constant(10.0, 100.0)
    assert alpha == pytest.approx(1 - math.exp(-1e-3), rel=1e-12)
    tracker = BiasTracker((0.0, 0.0, 0.0), alpha)
    tracker.update((0.008, 0.0, 0.0), (0.0, 0.0, G))
    for _ in range(1000):                                    # 10 s at 100 Hz
        tracker.update((0.008, 0.0, 0.0), (0.0, 0.0, G))
    assert tracker.bias[0] == pytest.approx(0.008 * (1 - math.exp(-1)), rel=1e-9)
    with pytest.raises(ValueError):
        alpha_for_time_constant(0.0, 100.0)


@pytest.mark.parametrize('kwargs', [
    {'alpha': -0.1}, {'alpha': 1.5}, {'alpha': math.nan}, {'accel_threshold': 0.0},
    {'delta_threshold': -1.0}, {'angular_threshold': math.inf}, {'bias': (0.0, 0.0)},
    {'bias': (0.0, math.inf, 0.0)},
])
def test_tracker_refuses_bad_settings(kwargs):
    with pytest.raises(ValueError):
        BiasTracker(**kwargs)
