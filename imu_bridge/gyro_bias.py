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
Estimate the gyro bias: a calibration while the board is still, and tracking afterwards.

Pure code: no ROS, no I/O and no clock reads; times are passed in. Every input is SI after units
and axes (accelerations in m/s^2, rates in rad/s, each a 3-tuple of finite floats, which is what
the parser guarantees), so the bias found is the one to subtract from the published
``angular_velocity``. A bias is always a plain 3-tuple, cheap to read and to subtract.

- :class:`Calibration` collects a window of samples (``calibration.duration_s``) and accepts their
  mean gyro as the bias only if the board was still: per axis the gyro's standard deviation is
  below ``max_gyro_stddev``, the mean acceleration has the norm of gravity (within
  ``accel_tolerance``), the acceleration did not wander (per axis standard deviation below
  ``max_accel_stddev``) and gravity's direction did not turn (a slow tilt, below
  ``max_tilt_rate``). Running moments (Welford) and block sums, O(1) per sample, a fixed amount
  of memory.
- :class:`BiasTracker` follows a slowly changing bias while the board is still, with the rules of
  imu_complementary_filter, and never moves the bias on a sample that fails them.

A :class:`Calibration` belongs to one thread. A :class:`BiasTracker` is fed by one thread, the
only one that changes its state; any thread may read its ``bias`` and ``version`` or call
:meth:`BiasTracker.set_bias` (e.g. a parameter change on the executor), which hands the new bias
to the feeding thread in one assignment, so no lock is taken per sample and no change is lost.
The three axes of the bias are three attributes, written by one statement of the feeding thread
but not at once: another thread's ``bias`` may mix the axes of two consecutive steady samples
(which differ by at most ``alpha * angular_threshold`` per axis); one tuple instead would cost
the per-sample path a new tuple per steady sample.
"""

import math
from typing import NamedTuple, Optional, Tuple

Vector = Tuple[float, float, float]
STANDARD_GRAVITY = 9.80665      # m/s^2 per g (messages.py and simulator.py use this one)
AXES = ('x', 'y', 'z')

# Defaults of the calibration.* parameters. Sensor figures are datasheet noise densities; the
# rms noise is density * sqrt(1.57 * bandwidth) for the usual low-pass filters.
#
# 3 s (the figure): at 100 Hz that is 300 samples, a standard error of the bias of
# sigma / 17, about 1e-4 rad/s for an MPU6050; a person can keep a board still that long.
CALIBRATION_DURATION_S = 3.0
# The gyro's noise when still: MPU6050 0.005 deg/s/sqrt(Hz) -> 0.0009 rad/s rms at 100 Hz
# bandwidth, 0.0018 at 256 Hz (filter off); BMI270 0.007 -> 0.0033 rad/s at 750 Hz; ICM-20948
# 0.015 -> 0.006 rad/s at 361 Hz. 0.01 rad/s (0.57 deg/s) is 1.6 to 10 times that, and a stddev
# estimated from 50 or more samples is within 10 % of the truth, so noise alone is not refused;
# a hand holding a board, or a wobble of 0.015 rad/s amplitude, is. A noisier configuration (an
# ICM-20948 with its filter off, 0.03 rad/s) is refused with a reason that gives the figure.
CALIBRATION_MAX_GYRO_STDDEV = 0.01
# The norm of the *mean* acceleration, not of every sample (see Calibration): noise averages out,
# so what is left is the accelerometer's own error when still. An uncalibrated MPU6050 may be off
# by its zero-g offset (up to 80 mg, 0.8 m/s^2, datasheet) plus 3 % scale; 1.0 m/s^2 (0.1 g) does
# not refuse such a board forever. Linear acceleration does not change a gyro's bias, so a wider
# tolerance costs little: this check catches free fall, spinning (centripetal) and wrong units.
CALIBRATION_ACCEL_TOLERANCE = 1.0
# The acceleration wanders when the board tilts or is shaken, even at a constant rotation rate
# that the gyro's stddev cannot see. Still accelerometer noise is 0.08 m/s^2 per axis for an
# MPU6050 at 256 Hz bandwidth (400 ug/sqrt(Hz)), less for ICM-20948 and BMI270; 0.5 m/s^2 is six
# times that and refuses a steady tilt of more than about 10 degrees over the window.
CALIBRATION_MAX_ACCEL_STDDEV = 0.5
# A slow tilt about a level axis reads as a bias of its rate, and hides below the stddev rules
# (0.05 rad/s over 3 s is an accel stddev of 0.4 m/s^2). The rate gravity's direction turns at
# is the slope of the acceleration (a least-squares line through the window) across gravity,
# divided by g. 0.005 rad/s (0.3 deg/s) is about what a table does not do and a hand does; its
# noise at the defaults is small: an MPU6050's 0.08 m/s^2 over 300 samples in 3 s gives a
# standard error of 0.0005 rad/s. A shorter or noisier window refuses only above what noise
# alone reaches as rarely as 5 standard errors would with a known error (a two-sided 5.7e-7):
# the error is estimated from few part means (below), so that is Student's t quantile for their
# degrees of freedom, TILT_T[parts with samples - 2] standard errors (8.6 for all 16 parts).
CALIBRATION_MAX_TILT_RATE = 0.005
TILT_T = {4: 56.85, 5: 31.85, 6: 22.02, 7: 17.1, 8: 14.25, 9: 12.42, 10: 11.17, 11: 10.26,
          12: 9.57, 13: 9.04, 14: 8.61}
# The line goes through the means of TILT_BLOCKS equal parts of the window, not through every
# sample: an accelerometer's low-pass filter (an MPU6050's DLPF, 5 to 260 Hz) makes consecutive
# samples alike, so a per-sample regression takes them for independent and underestimates its
# error (a still board at 100 Hz for 0.5 s behind a 10 Hz DLPF was refused one time in ten).
# The means of parts longer than the filter's memory are nearly independent, and what the line
# leaves of them carries the correlated noise. 16 parts lose nothing of the slope's precision
# (a factor 1 - 1/16^2); the error from what they leave has 14 degrees of freedom, and fewer
# than TILT_MIN_BLOCKS parts with samples (a link that lost most of the window) cannot tell.
TILT_BLOCKS = 16
TILT_MIN_BLOCKS = 6
# At least 50 samples: their stddev is then within 10 % (1/sqrt(2N)) and the mean within
# sigma / 7; fewer means the link lost most of the window.
CALIBRATION_MIN_SAMPLES = 50
# calibration.on_activate tries again after a refusal: first after 1 s (the board was just
# touched), then each wait twice the last, up to a minute, so a board that stays on a moving
# robot costs a 3 s window a minute, not a window and a warning after another.
RETRY_FIRST_S = 1.0
RETRY_MAX_S = 60.0
# Tracking rate, per sample as imu_complementary_filter's bias_alpha: the time constant is
# 1 / (alpha * rate), 10 s at 100 Hz (what a 115200 baud link carries of ~95-byte JSON messages).
# That follows the thermal drift of a warming board (lag = drift rate * 10 s) while a slow
# rotation the stillness rules miss needs seconds, not milliseconds, to leak into the bias; the
# estimate's own noise is sigma * sqrt(alpha / (2 - alpha)) = sigma / 45, better than a 3 s
# calibration at 100 Hz. At other rates use alpha_for_time_constant(10.0, rate_hz).
TRACK_ALPHA = 0.001

# imu_complementary_filter's steady-state thresholds (CCNYRoboticsLab/imu_tools,
# imu_complementary_filter/src/complementary_filter.cpp, kAccelerationThreshold,
# kDeltaAngularVelocityThreshold, kAngularVelocityThreshold).
TRACK_ACCEL_THRESHOLD = 0.1             # m/s^2, | |accel| - g |
TRACK_DELTA_THRESHOLD = 0.01            # rad/s, |gyro - previous gyro| per axis
TRACK_ANGULAR_THRESHOLD = 0.2           # rad/s, |gyro - bias| per axis


def alpha_for_time_constant(time_constant_s: float, rate_hz: float) -> float:
    """
    Return the per-sample tracking rate that gives a time constant at a sample rate.

    :param time_constant_s: how long the tracker takes to follow 63 % of a bias step, in s.
    :param rate_hz: the samples per second that reach the tracker.
    :return: ``alpha`` for :class:`BiasTracker`, in (0, 1).
    :raises ValueError: unless both are positive and finite.
    """
    _positive('time_constant_s', time_constant_s)
    _positive('rate_hz', rate_hz)
    return -math.expm1(-1.0 / (time_constant_s * rate_hz))


class CalibrationResult(NamedTuple):
    """The verdict on a window of samples; ``bias`` is only to be used when ``ok``."""

    ok: bool
    bias: Vector                # rad/s, the mean gyro per axis
    samples: int
    stddev: Vector              # rad/s, the gyro's sample standard deviation per axis
    reason: str                 # why it was refused; '' when ok
    accel_norm: float           # m/s^2, the norm of the mean acceleration
    accel_stddev: Vector        # m/s^2, per axis
    note: str = ''              # what could not be checked, though accepted

    def describe(self) -> str:
        """Return one sentence for an operator: the bias found, or why it was refused."""
        if not self.ok:
            return f'refused: {self.reason}'
        bias = ' '.join(f'{name} {value:+.5f}' for name, value in zip(AXES, self.bias))
        spread = ' '.join(f'{value:.2g}' for value in self.stddev)
        note = f'; {self.note}' if self.note else ''
        return f'gyro bias {bias} rad/s from {self.samples} samples (stddev {spread} rad/s){note}'


class Calibration:
    """
    Collect one calibration window and judge whether the board was still.

    The window is ``[start, start + duration_s)`` in the caller's time (seconds, on a monotonic
    clock: a node's wall-clock stamps may step). It starts at ``start_s`` or else at the first
    time that :meth:`add` or :meth:`done` sees, so a silent device still ends the window (and is
    refused for too few samples). Samples outside the window are not counted.

    Stillness is judged on the window's statistics, not on each sample: a check of every sample
    refuses a still board more often the more samples there are (at 30 kHz, 3 s hold 90 000
    samples and their extremes reach 4.5 sigma) and on any single glitch, while a mean and a
    standard deviation converge. Motion that averages out in the mean (a shake, a tilt at a
    constant rate) shows in the per-axis acceleration stddev instead.

    A rotation at a constant rate about the vertical is not detectable by any of these (the gyro
    is steady and gravity does not change): it reads as a bias. ``max_bias`` bounds what is
    accepted; the default accepts any.
    """

    def __init__(self, duration_s: float = CALIBRATION_DURATION_S,
                 max_gyro_stddev: float = CALIBRATION_MAX_GYRO_STDDEV,
                 accel_tolerance: float = CALIBRATION_ACCEL_TOLERANCE,
                 min_samples: int = CALIBRATION_MIN_SAMPLES, *,
                 max_accel_stddev: float = CALIBRATION_MAX_ACCEL_STDDEV,
                 max_bias: float = math.inf,
                 max_tilt_rate: float = CALIBRATION_MAX_TILT_RATE,
                 gravity: float = STANDARD_GRAVITY,
                 start_s: Optional[float] = None) -> None:
        """
        Set the window and the thresholds.

        :param duration_s: length of the window, s.
        :param max_gyro_stddev: largest gyro standard deviation per axis that counts as still.
        :param accel_tolerance: largest distance of the mean acceleration's norm from ``gravity``.
        :param min_samples: fewest samples a window needs (at least 2).
        :param max_accel_stddev: largest acceleration standard deviation per axis, m/s^2.
        :param max_bias: largest accepted bias per axis, rad/s (inf: any).
        :param max_tilt_rate: largest rate gravity's direction may turn at, rad/s.
        :param gravity: the norm of the acceleration when still, m/s^2.
        :param start_s: when the window starts; None: at the first time seen.
        :raises ValueError: for a threshold that is not positive or a ``min_samples`` below 2.
        """
        for name, value in (('duration_s', duration_s), ('max_gyro_stddev', max_gyro_stddev),
                            ('accel_tolerance', accel_tolerance),
                            ('max_accel_stddev', max_accel_stddev),
                            ('max_tilt_rate', max_tilt_rate), ('gravity', gravity)):
            _positive(name, value)
        if not max_bias > 0:
            raise ValueError(f'max_bias must be positive, not {max_bias}')
        if type(min_samples) is not int or min_samples < 2:
            raise ValueError(f'min_samples must be an integer of at least 2, not {min_samples!r}')
        if start_s is not None and not math.isfinite(start_s):
            raise ValueError(f'start_s must be finite, not {start_s}')
        self.duration_s = duration_s
        self.max_gyro_stddev = max_gyro_stddev
        self.accel_tolerance = accel_tolerance
        self.min_samples = min_samples
        self.max_accel_stddev = max_accel_stddev
        self.max_bias = max_bias
        self.max_tilt_rate = max_tilt_rate
        self.gravity = gravity
        self._start = start_s
        self._end = math.inf if start_s is None else start_s + duration_s
        self._n = 0
        # Welford's running mean and sum of squared deviations, gyro then accel, per axis.
        self._mean = [0.0] * 6
        self._m2 = [0.0] * 6
        # Per part of the window (TILT_BLOCKS): its samples, the sum of their times since the
        # start and of their accel per axis, for the slope of the acceleration over time.
        self._block_s = duration_s / TILT_BLOCKS
        self._block_n = [0] * TILT_BLOCKS
        self._block_t = [0.0] * TILT_BLOCKS
        self._block_a = [[0.0, 0.0, 0.0] for _ in range(TILT_BLOCKS)]

    def add(self, gyro: Vector, accel: Vector, t_s: float) -> bool:
        """
        Count one sample taken at ``t_s``, if it falls in the window.

        :param gyro: rad/s per axis.
        :param accel: m/s^2 per axis.
        :param t_s: the sample's time, s.
        :return: whether it was counted.
        """
        if self._start is None:
            self._start, self._end = t_s, t_s + self.duration_s
        if not self._start <= t_s < self._end:
            return False
        n = self._n + 1
        self._n = n
        k = 1.0 / n
        mean, m2 = self._mean, self._m2
        u = t_s - self._start
        block = min(int(u / self._block_s), TILT_BLOCKS - 1)   # min: u / block_s may round up
        self._block_n[block] += 1
        self._block_t[block] += u
        sums = self._block_a[block]
        # Runs only inside a calibration window: a plain loop (an unrolled one is 0.4 us faster).
        for i, x in enumerate((*gyro, *accel)):
            m = mean[i]
            d = x - m
            m += d * k
            mean[i] = m
            m2[i] += d * (x - m)
            if i >= 3:
                sums[i - 3] += x
        return True

    def done(self, t_s: float) -> bool:
        """
        Tell whether the window is over at ``t_s``.

        :param t_s: the current time, on the clock of the samples' times, s.
        :return: True once ``t_s`` reaches the end of the window.
        """
        if self._start is None:
            self._start, self._end = t_s, t_s + self.duration_s
        return t_s >= self._end

    @property
    def samples(self) -> int:
        """Return how many samples have been counted."""
        return self._n

    def result(self) -> CalibrationResult:
        """
        Judge the samples counted so far.

        :return: ``ok`` with the mean gyro as ``bias``, or not ``ok`` with every reason found.
        """
        n = self._n
        mean = tuple(self._mean)
        if n >= 2:
            spread = tuple(math.sqrt(max(m2, 0.0) / (n - 1)) for m2 in self._m2)
        else:
            spread = (0.0,) * 6
        bias, gyro_stddev = mean[:3], spread[:3]
        accel_norm = math.sqrt(mean[3] ** 2 + mean[4] ** 2 + mean[5] ** 2)
        accel_stddev = spread[3:]
        reasons = []
        if n < self.min_samples:
            reasons.append(f'too few samples: {n} < {self.min_samples}')
        else:
            # Written as `not value <= limit` so that a NaN is refused too.
            reasons.extend(f'gyro stddev on {name} {value:.3g} rad/s > {self.max_gyro_stddev:g}'
                           for name, value in zip(AXES, gyro_stddev)
                           if not value <= self.max_gyro_stddev)
            off = accel_norm - self.gravity
            if not abs(off) <= self.accel_tolerance:
                units = '; that is about 1 g: is accel_units right?' \
                    if abs(accel_norm - 1.0) < 0.2 else ''
                reasons.append(f'|mean accel| {accel_norm:.3g} m/s^2 is {abs(off):.3g} from g '
                               f'(tolerance {self.accel_tolerance:g}){units}')
            reasons.extend(f'accel stddev on {name} {value:.3g} m/s^2 > '
                           f'{self.max_accel_stddev:g}'
                           for name, value in zip(AXES, accel_stddev)
                           if not value <= self.max_accel_stddev)
            tilt, note = self._tilt(mean[3:], accel_norm)
            if tilt:
                reasons.append(tilt)
            if reasons:
                reasons[0] = 'moving: ' + reasons[0]
            reasons.extend(f'gyro bias on {name} {value:.3g} rad/s is beyond {self.max_bias:g} '
                           '(a steady rotation?)'
                           for name, value in zip(AXES, bias) if not abs(value) <= self.max_bias)
        note = '' if reasons or n < self.min_samples else note
        return CalibrationResult(not reasons, bias, n, gyro_stddev, '; '.join(reasons),
                                 accel_norm, accel_stddev, note)

    def _tilt(self, accel_mean: Vector, accel_norm: float) -> Tuple[str, str]:
        """Return why gravity's direction turned too fast ('' if not), and what it cannot tell."""
        parts = list(zip(self._block_n, self._block_t, self._block_a))
        line = _line(parts, accel_mean)
        if line is None or not accel_norm > 0.0:
            # Most of the window lost, no gravity to measure a turn by, or batches stamped at
            # their arrival (no device time), each of which is one instant.
            filled = sum(1 for count in self._block_n if count)
            return '', (f'no slow tilt check: samples in {filled} of {TILT_BLOCKS} parts of the '
                        f'window, {TILT_MIN_BLOCKS} needed (batches without device time?)')
        slope, error, freedom = line
        unit = [m / accel_norm for m in accel_mean]
        along = sum(s * u for s, u in zip(slope, unit))
        across = math.sqrt(sum((s - along * u) ** 2 for s, u in zip(slope, unit)))
        rate = across / accel_norm
        limit = max(self.max_tilt_rate, TILT_T[freedom] * error / accel_norm)
        if rate <= limit:
            return '', ''
        return f"gravity's direction turned at {rate:.3g} rad/s > {limit:.2g} (a slow tilt?)", ''


def _line(parts, accel_mean: Vector):
    """
    Fit a line through the accel means of the parts of a window that have samples.

    :param parts: (samples, sum of their times, sums of their accel per axis) per part.
    :param accel_mean: the window's mean accel per axis.
    :return: the slope per axis (m/s^3), the largest standard error of it and that error's
        degrees of freedom, or None.
    """
    blocks = [(count, t / count, [a / count for a in sums]) for count, t, sums in parts
              if count]
    if len(blocks) < TILT_MIN_BLOCKS:
        return None
    # Each part weighs as many samples as it holds.
    t_mean = sum(count * t for count, t, _ in blocks) / sum(count for count, _, _ in blocks)
    t_m2 = sum(count * (t - t_mean) ** 2 for count, t, _ in blocks)
    if not t_m2 > 0.0:
        return None
    slope = [sum(count * (t - t_mean) * (a[i] - accel_mean[i]) for count, t, a in blocks) / t_m2
             for i in range(3)]
    residual = max(sum(count * (a[i] - accel_mean[i] - slope[i] * (t - t_mean)) ** 2
                       for count, t, a in blocks) for i in range(3))
    return slope, math.sqrt(residual / (len(blocks) - 2) / t_m2), len(blocks) - 2


class Retries:
    """
    When to try an automatic calibration again after a run of refusals: waits that double.

    Times are the caller's, in seconds on a monotonic clock.
    """

    def __init__(self, first_s: float = RETRY_FIRST_S, max_s: float = RETRY_MAX_S) -> None:
        """
        Set the first wait and the longest.

        :param first_s: the wait after the first refusal of a run, s.
        :param max_s: the longest wait, s (at least ``first_s``).
        :raises ValueError: unless both are positive and finite and ``max_s >= first_s``.
        """
        _positive('first_s', first_s)
        _positive('max_s', max_s)
        if max_s < first_s:
            raise ValueError(f'max_s {max_s} is below first_s {first_s}')
        self.first_s, self.max_s = first_s, max_s
        self.refused = 0                        # in this run: since the last success or reset
        self.due_s: Optional[float] = None      # when to try again; None: nothing planned

    def wait_s(self) -> float:
        """Return the wait after the refusals counted so far (the first wait before any)."""
        return min(self.first_s * 2.0 ** min(max(self.refused - 1, 0), 64), self.max_s)

    def refuse(self, now_s: float) -> bool:
        """
        Count a refusal and plan the next try.

        :param now_s: when it was refused.
        :return: True for the first refusal of a run (the one to warn about).
        """
        self.refused += 1
        self.due_s = now_s + self.wait_s()
        return self.refused == 1

    def plan(self, now_s: float) -> None:
        """Plan a try after the current wait, unless one is planned (e.g. after a pause)."""
        if self.due_s is None:
            self.due_s = now_s + self.wait_s()

    def due(self, now_s: float) -> bool:
        """Tell whether a planned try is due at ``now_s``."""
        return self.due_s is not None and now_s >= self.due_s

    def reset(self) -> int:
        """End the run (a success, a deactivate): nothing planned; return its refusals."""
        refused, self.refused, self.due_s = self.refused, 0, None
        return refused


class BiasTracker:
    """
    Follow a slowly changing gyro bias while the board is still.

    The rules are imu_complementary_filter's (CCNYRoboticsLab/imu_tools,
    ``ComplementaryFilter::checkState`` and ``updateBiases`` in complementary_filter.cpp). A sample
    is steady when all of these hold:

    - ``| |accel| - g | <= accel_threshold``      (kAccelerationThreshold = 0.1 m/s^2)
    - ``|gyro - previous gyro| <= delta_threshold`` per axis
      (kDeltaAngularVelocityThreshold = 0.01 rad/s)
    - ``|gyro - bias| <= angular_threshold`` per axis  (kAngularVelocityThreshold = 0.2 rad/s)

    and then ``bias += alpha * (gyro - bias)`` per axis (their ``bias_alpha``, default 0.01). The
    previous gyro is remembered on every sample, steady or not. Two differences: g is
    ``gravity``, by default standard gravity 9.80665 (theirs is 9.81), better the norm a
    calibration measured (:meth:`set_gravity`), and the first sample, or the first after
    :meth:`forget_previous`, has no previous one and is never steady (theirs compares with zero).

    What the rules cannot tell from a bias: a rotation slower than ``angular_threshold`` whose rate
    changes by less than ``delta_threshold`` between samples (smooth turning at a high sample
    rate) passes them and leaks into the bias with the time constant ``1 / (alpha * rate)``.
    """

    def __init__(self, bias: Vector = (0.0, 0.0, 0.0), alpha: float = TRACK_ALPHA, *,
                 accel_threshold: float = TRACK_ACCEL_THRESHOLD,
                 delta_threshold: float = TRACK_DELTA_THRESHOLD,
                 angular_threshold: float = TRACK_ANGULAR_THRESHOLD,
                 gravity: float = STANDARD_GRAVITY) -> None:
        """
        Start from ``bias``.

        :param bias: the bias to start from, rad/s per axis (a calibration's, or the parameter).
        :param alpha: the share of each steady sample's difference taken into the bias, [0, 1].
        :param accel_threshold: largest | |accel| - gravity | of a steady sample, m/s^2.
        :param delta_threshold: largest change of the gyro from the previous sample, rad/s.
        :param angular_threshold: largest distance of the gyro from the bias, rad/s.
        :param gravity: the acceleration norm when still, m/s^2 (e.g. a calibration's measured
            ``accel_norm``, for an accelerometer whose scale is off).
        :raises ValueError: for an ``alpha`` outside [0, 1] or a threshold that is not positive.
        """
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f'alpha must be in [0, 1], not {alpha}')
        for name, value in (('accel_threshold', accel_threshold),
                            ('delta_threshold', delta_threshold),
                            ('angular_threshold', angular_threshold), ('gravity', gravity)):
            _positive(name, value)
        self.alpha = alpha
        self.delta_threshold = delta_threshold
        self.angular_threshold = angular_threshold
        self.accel_threshold = accel_threshold
        self.set_gravity(gravity)
        # step() runs for every published sample while tracking is on, right after a DDS
        # publish has left the CPU's caches and branch predictors cold for the interpreter:
        # there, each bytecode costs several times what it costs in a tight loop, so step()
        # is written in few of them (the bench's <= 1.1 x cost figure).
        self.bias_x, self.bias_y, self.bias_z = _vector('bias', bias)
        self._previous = (math.inf, math.inf, math.inf)    # the previous sample's gyro
        self._version = 0
        self._takes = 0             # the versions that were a set_bias, not a steady sample
        # set_bias from any thread: a new bias tuple, taken up by the next step, which
        # remembers the tuple it took (by identity: each set_bias makes a new one).
        self._request = self._taken = (self.bias_x, self.bias_y, self.bias_z)

    @property
    def bias(self) -> Vector:
        """Return the current bias, rad/s per axis (one set by :meth:`set_bias` at once)."""
        request = self._request
        return request if request is not self._taken \
            else (self.bias_x, self.bias_y, self.bias_z)

    @property
    def version(self) -> int:
        """
        Return a counter that grows on every change of the bias, counted by :meth:`update`.

        A publisher that remembers the version it last sent knows whether there is news (and can
        publish at most once a second), without comparing floats. A :meth:`set_bias` counts when
        the next sample takes it up.
        """
        return self._version

    @property
    def accepted(self) -> int:
        """
        Return how many samples were steady, so moved the bias (none: the rules never hold).

        From any thread: ``_takes`` is read first and ``_take`` counts the version first, so
        the feeding thread's counting in between can only make it one too many for a moment,
        never below zero.
        """
        takes = self._takes
        return self._version - takes

    @property
    def gravity(self) -> float:
        """Return the acceleration norm a steady sample is compared with, m/s^2."""
        return self._gravity

    def set_gravity(self, gravity: float) -> None:
        """
        Compare samples with the norm ``gravity`` from now on, e.g. a calibration's ``accel_norm``.

        An accelerometer 0.15 m/s^2 off standard gravity fails the 0.1 m/s^2 rule on every
        sample, and the tracker never moves. From any thread: a sample judged meanwhile may see
        one bound of the old window and one of the new.

        :param gravity: m/s^2.
        :raises ValueError: unless it is positive and finite.
        """
        _positive('gravity', gravity)
        self._gravity = float(gravity)
        # | |a| - g | <= t compared as squares, to spare a square root per sample.
        self._norm2_low = max(gravity - self.accel_threshold, 0.0) ** 2
        self._norm2_high = (gravity + self.accel_threshold) ** 2

    def set_bias(self, bias: Vector) -> None:
        """
        Replace the bias, e.g. after a calibration or a parameter change; from any thread.

        :attr:`bias` returns it at once; the next :meth:`update` takes it up before it judges its
        sample, and counts a version. The previous sample stays: the gyro's signal goes on.

        :param bias: rad/s per axis.
        :raises ValueError: unless it is three finite numbers.
        """
        self._request = _vector('bias', bias)        # a new tuple: step sees it by identity

    def forget_previous(self) -> None:
        """
        Forget the previous sample (after a gap: a reconnect, lost messages).

        Meant for the feeding thread; from another thread, a sample being judged at that moment
        may still be compared with the old one, or the next one with none (then not steady).
        """
        self._previous = (math.inf, math.inf, math.inf)

    def update(self, gyro: Vector, accel: Vector) -> bool:
        """
        Take one sample; move the bias towards it if the board is steady.

        :param gyro: rad/s per axis.
        :param accel: m/s^2 per axis.
        :return: whether the sample was steady, so the bias took ``alpha`` of its difference
            (False: the board moves, the bias is unchanged).
        """
        return self.step(gyro[0], gyro[1], gyro[2], accel[0], accel[1], accel[2])

    def step(self, gx: float, gy: float, gz: float, ax: float, ay: float, az: float) -> bool:
        """
        Do what :meth:`update` does, for one sample given as six numbers.

        Afterwards ``bias_x``, ``bias_y`` and ``bias_z`` hold the bias to subtract from this
        sample (a :meth:`set_bias` is taken up first). The feeding thread's per-sample call.
        """
        request = self._request
        if request is not self._taken:
            self._take(request)
        px, py, pz = self._previous
        self._previous = gx, gy, gz
        d = self.delta_threshold
        # Each test is written so that NaN fails it (a comparison with NaN is False).
        if not (self._norm2_low <= ax * ax + ay * ay + az * az <= self._norm2_high
                and abs(gx - px) <= d and abs(gy - py) <= d and abs(gz - pz) <= d):
            return False
        bx, by, bz = self.bias_x, self.bias_y, self.bias_z
        ex, ey, ez = gx - bx, gy - by, gz - bz
        w = self.angular_threshold
        if not (abs(ex) <= w and abs(ey) <= w and abs(ez) <= w):
            return False
        a = self.alpha
        self.bias_x, self.bias_y, self.bias_z = bx + a * ex, by + a * ey, bz + a * ez
        self._version += 1
        return True

    def _take(self, request: tuple) -> None:
        self.bias_x, self.bias_y, self.bias_z = request
        self._taken = request
        self._version += 1          # before _takes: never fewer versions than takes
        self._takes += 1


def _positive(name: str, value: float) -> None:
    if not (0.0 < value < math.inf):
        raise ValueError(f'{name} must be positive and finite, not {value}')


def _vector(name: str, value: Vector) -> Vector:
    if len(value) != 3 or not all(math.isfinite(v) for v in value):
        raise ValueError(f'{name} must be three finite numbers, not {value!r}')
    return (float(value[0]), float(value[1]), float(value[2]))
