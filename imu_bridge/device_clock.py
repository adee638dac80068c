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
Turn device sample times into host stamps: unwrap, lower-bound offset and skew, reboot resync.

Pure arithmetic, no I/O and no ROS: every time is passed in. One :class:`DeviceClock` and one
:class:`Stamper` per device.

``host = offset + rate * device``, fitted to the *lower* boundary of the (device time, receive
time) points, since a receive time is the sample time plus a delay that is never negative. A
point is ``(x, y = h - x)`` in seconds from the first sample of the epoch, the line
``y = a + s * x`` (``s = rate - 1``), refitted from the lower convex hull of bucket minima and
weighed against a prior rate.

Resync, each counted with a sentence in ``last_resync_reason``, a new epoch starting at the
sample that triggered it: (1) device time went back by more than ``max_jump_s`` to a time
that is not one of the last :data:`RECENT_SAMPLES` of the epoch taken (those are repeats: what
a broker restored from its last save sends again) and not in a gap between them (a late
arrival: the board sent it after later ones; mapped on the line, not a point of it); (2) it
went forward more than the receive time allows; (3) samples were dropped as out of order for
more than ``max_jump_s``; (4) every sample for more than ``max_jump_s`` was later than the line
by more than ``max_jump_s / 4``, and device time did not run ahead of host time meanwhile (a
replayed backlog catching up does; a gap in arrivals in which host time ran ahead of device
time by over ``2 * max_jump_s`` starts the count again); (5) the host clock went back by more
than ``max_jump_s``.

Stamps are never later than their receive time and the stamps of one :class:`Stamper` strictly
increase; where both cannot hold, increasing wins (counted in ``late_stamps``). A late arrival
keeps its own, earlier, stamp (a :class:`Late`; counted in the stamper's ``late_arrivals``).

docs/device_clock.md gives the whole model, why each rule is there, the measurements behind the
prior and the defaults, and what no estimator that sees only receive times can remove.
"""

from bisect import bisect_left, bisect_right, insort
from collections import deque
from enum import Enum
import math
from operator import itemgetter
from typing import List, Optional, Sequence, Union

DEFAULT_WINDOW_S = 60.0
DEFAULT_MAX_JUMP_S = 1.0

UNITS = {'us': 1e-6, 'ms': 1e-3, 's': 1.0}
SOURCES = ('receive', 'device', 'auto')
MAX_RATE_ERROR = 1e-3       # the rate is clamped to 1 +/- 1000 ppm
MIN_SPAN_S = 2.0            # device time the points must span before a slope is fitted
BUCKETS_PER_WINDOW = 240
MIN_BUCKET_S = 0.05
REFIT_EVERY = 4             # buckets between refits once the window is a third full
HULL_GAP_S = 2.0            # the hull edge that gives the slope is at least this long
PRIOR_SKEW = 300e-6         # spread of rates before any data, for any board ...
TYPICAL_SKEW = 50e-6        # ... and for most (an ESP32's crystal: within 10 ppm, tens with age)
TYPICAL_SHARE = 0.8         # the share of boards that the typical spread is for
SLOPE_NOISE = 2.0           # slope uncertainty = SLOPE_NOISE * floor spread / baseline
REBASE_S = 0.05             # a point this far below the line discards the points above it
LATE_FRACTION = 0.25        # rule 4: late by more than max_jump_s * LATE_FRACTION
CATCH_UP = 1.5              # rule 4 waits while device time runs this much faster than host
DELAY_HISTORY = 4096        # samples kept for transport_delay_ms (the last second, at most these)
RECENT_SAMPLES = 1024       # the epoch's last times taken (unwrapped): a fall to one is a repeat
HOLE_SPACINGS = 1.5         # a gap this many mean spacings wide between them: a late arrival's

Number = Union[int, float]
_BIG = 1e15                 # seconds: beyond this a device time is not a time (and floats lose ns)
_BIG_NS = 1 << 64           # a kept integer (ns, ticks, raw time) beyond 64 bits is not one
_NEVER = -(1 << 63)         # "no stamp yet": below any stamp
_first = itemgetter(0)


class Unmapped(Enum):
    """Why :meth:`DeviceClock.map_batch` gives a sample no host time."""

    DROPPED = 'out of order: a repeat or a small step back'
    NO_TIME = 'no usable device time'


DROPPED, NO_TIME = Unmapped.DROPPED, Unmapped.NO_TIME


class Late(int):
    """A mapped host time (ns) of a sample that came after later ones: kept, out of order."""

    __slots__ = ()


class DeviceClock:
    """
    The mapping of one device's clock to host time, with unwrap and reboot detection.

    Used through :class:`Stamper`; see the module docstring for the rules.
    """

    def __init__(self, units: str = 'us', wrap_bits: int = 0,
                 window_s: float = DEFAULT_WINDOW_S,
                 max_jump_s: float = DEFAULT_MAX_JUMP_S) -> None:
        if units not in UNITS:
            raise ValueError(f'units must be one of {", ".join(UNITS)}, not {units!r}')
        if type(wrap_bits) is not int or not (wrap_bits == 0 or 8 <= wrap_bits <= 64):
            raise ValueError(f'wrap_bits must be 0 (no wrap) or 8 to 64, not {wrap_bits!r}')
        if not (isinstance(window_s, (int, float)) and 0 < window_s < 1e6):
            raise ValueError(f'window_s must be a positive number of seconds, not {window_s!r}')
        if not (isinstance(max_jump_s, (int, float)) and 0 < max_jump_s < 1e6):
            raise ValueError(
                f'max_jump_s must be a positive number of seconds, not {max_jump_s!r}')
        self.units = units
        self.wrap_bits = wrap_bits
        self.window_s = float(window_s)
        self.max_jump_s = float(max_jump_s)
        self._scale = UNITS[units]
        self._modulus = 1 << wrap_bits if wrap_bits else 0
        self._centred = bool(wrap_bits) and self._modulus * self._scale > 4 * self.max_jump_s
        self._late_s = self.max_jump_s * LATE_FRACTION
        self._jump_ns = int(self.max_jump_s * 1e9)
        self._bucket_s = max(self.window_s / BUCKETS_PER_WINDOW, MIN_BUCKET_S)
        self.resyncs = 0
        self.backwards = 0
        self.invalid = 0
        self.last_resync_reason = ''
        self._messages = 0
        self._prior_s = 0.0
        self._typical_share = TYPICAL_SHARE     # 0 once the prior is this board's own estimate
        self._recent: deque = deque(maxlen=RECENT_SAMPLES)    # x of the epoch's last samples
        self._remember = self._recent.append
        self._clear()

    # -- what diagnostics read ------------------------------------------------------------------
    @property
    def offset_s(self) -> Optional[float]:
        """
        Return the host time (s since the Unix epoch) at which the device time read 0.

        For a counter that starts at power-on this is the board's boot time in host time. With a
        wrapping counter, 0 is the unwrapped zero: the raw counter's last 0 before the first
        sample of the epoch. ``None`` before the first sample of an epoch.
        """
        if self._origin_raw is None:
            return None
        x0 = -self._origin_raw * self._scale
        return self._origin_ns * 1e-9 + self._a + (1.0 + self._s) * x0

    @property
    def skew_ppm(self) -> Optional[float]:
        """
        Return how fast the device clock runs, in ppm: device seconds per host second, minus one.

        Positive when the device clock runs fast (as a crystal's tolerance is quoted, and as the
        simulator's ``skew_ppm``); ``rate`` is its inverse. ``None`` until this epoch's points
        span ``MIN_SPAN_S`` of device time.
        """
        return (1.0 / (1.0 + self._s) - 1.0) * 1e6 if self._fitted else None

    @property
    def rate(self) -> float:
        """Return the host seconds per device second in use (1.0 before any estimate)."""
        return 1.0 + self._s

    def restart(self, reason: str) -> None:
        """
        Forget the history and count a resync; the next sample starts a new epoch.

        :param reason: a sentence for the log, e.g. why the device is thought to have rebooted.
        """
        if self._fitted:
            self._keep_rate()
        self.resyncs += 1
        self.last_resync_reason = reason
        self._clear()

    def state(self) -> Optional[dict]:
        """
        Return what continues this mapping in another process, as JSON-able numbers.

        The epoch (origin, last device time, unwrap position), the line and its prior, and the
        window's bucket points: a clock given it by :meth:`restore` maps the samples that follow
        as this one would. ``None`` before the first sample of an epoch. Counters are not kept.
        """
        if self._origin_raw is None:
            return None
        return {
            'units': self.units, 'wrap_bits': self.wrap_bits,
            'origin_raw': self._origin_raw, 'origin_ns': self._origin_ns,
            'raw_last': self._raw_last, 'ticks_last': self._ticks_last,
            'x_last': self._x_last, 'h_last': self._h_last, 'a': self._a, 's': self._s,
            'fitted': self._fitted, 'prior_s': self._prior_s,
            'typical_share': self._typical_share,
            'buckets': [list(b) for b in self._buckets], 'bucket_k': self._bucket_k,
            'bx': self._bx, 'by': self._by, 'bq': self._bq, 'refit_wait': self._refit_wait,
            'x_points': self._x_points, 'quiet_until': self._quiet_until,
            'late_since': self._late_since, 'late_x': self._late_x,
            'drop_since': self._drop_since,
        }

    def restore(self, state: dict) -> None:
        """
        Continue the mapping that :meth:`state` gave (from this process or an earlier one).

        :raises ValueError: ``state`` is not one, or it was kept with other ``units`` or
            ``wrap_bits`` (its device times would mean something else here).
        """
        try:
            if (state['units'], state['wrap_bits']) != (self.units, self.wrap_bits):
                raise ValueError(
                    f'it was kept with device_time.units {state["units"]!r} and wrap_bits '
                    f'{state["wrap_bits"]!r}, not {self.units!r} and {self.wrap_bits!r}')
            ints = [state[k] for k in ('origin_raw', 'origin_ns', 'raw_last', 'ticks_last',
                                       'bucket_k', 'refit_wait')]
            floats = [float(state[k]) for k in (
                'x_last', 'h_last', 'a', 's', 'prior_s', 'typical_share', 'bx', 'by', 'bq',
                'x_points', 'quiet_until', 'late_x')]
            optional = [state[k] for k in ('late_since', 'drop_since')]
            buckets = [(float(x), float(y)) for x, y in state['buckets']]
            fitted = state['fitted']
        except (KeyError, TypeError, ValueError, ArithmeticError) as exc:
            if isinstance(exc, ValueError) and 'was kept with' in str(exc):
                raise
            raise ValueError(f'not a device clock state ({exc!r})') from None
        x_last, h_last, a, s, prior, share, bx = floats[:7]
        if any(type(v) is not int or not -_BIG_NS < v < _BIG_NS for v in ints) \
                or any(v is not None and (type(v) is not int or not -_BIG_NS < v < _BIG_NS)
                       for v in optional) \
                or type(fitted) is not bool \
                or not all(-_BIG < v < _BIG for v in floats + [v for b in buckets for v in b]) \
                or any(b[0] >= c[0] for b, c in zip(buckets, buckets[1:])) \
                or buckets and buckets[-1][0] > bx or not 0.0 <= bx <= x_last \
                or h_last < 0.0 or not 0.0 <= share <= 1.0 \
                or abs(s) > MAX_RATE_ERROR or abs(prior) > MAX_RATE_ERROR or abs(a) > 1e6:
            raise ValueError('not a device clock state (a value of the wrong kind or range)')
        self._clear()
        (self._origin_raw, self._origin_ns, self._raw_last, self._ticks_last, self._bucket_k,
         self._refit_wait) = ints
        (self._x_last, self._h_last, self._a, self._s, self._prior_s, self._typical_share,
         self._bx, self._by, self._bq, self._x_points, self._quiet_until,
         self._late_x) = floats
        self._late_since, self._drop_since = optional
        self._buckets.extend(buckets)
        self._fitted = fitted

    def published_through(self, t: Number) -> bool:
        """
        Take device time ``t`` as published already: it and earlier ones are repeats, dropped.

        For a restored clock, whose state is a few seconds older than the last sample the
        process before published (the broker redelivers the message that was in flight).
        Nothing is done (False) before an epoch, or when ``t`` is not within a window after
        the last sample taken (it is of another epoch: the board rebooted).
        """
        if self._origin_raw is None:
            return False
        try:
            if self._modulus:
                ticks = self._ticks_last + (t - self._raw_last) % self._modulus
            else:
                ticks = t - self._origin_raw
            x = float(ticks * self._scale)
        except (ArithmeticError, TypeError, ValueError):
            return False
        if not self._x_last <= x <= self._x_last + self.window_s:
            return False
        self._x_last = x
        if self._modulus:
            self._raw_last = t
            self._ticks_last = ticks
        return True

    @property
    def last_host_ns(self) -> Optional[int]:
        """Return the receive time (ns) of the last sample taken, ``None`` before any."""
        if self._origin_raw is None:
            return None
        return self._origin_ns + int(self._h_last * 1e9)

    def _keep_rate(self) -> None:
        """Make the rate estimated so far the prior of the fits to come, with the wide spread."""
        self._prior_s = self._s
        self._typical_share = 0.0       # it may come from a short epoch: no typical spread

    def _clear(self) -> None:
        self._origin_raw: Optional[Number] = None   # raw device time of the epoch's first sample
        self._origin_ns = 0                         # its receive time
        self._raw_last: Number = 0                  # raw and unwrapped device time (ticks from
        self._ticks_last: Number = 0                # the origin) of the last accepted sample
        self._x_last = 0.0
        self._h_last = 0.0
        self._a = 0.0
        self._s = self._prior_s
        self._fitted = False
        self._buckets: deque = deque()
        self._bucket_k = 0
        self._bx = 0.0
        self._by = 0.0
        self._bq = 0.0
        self._refit_wait = 0
        self._late_since: Optional[int] = None
        self._late_x = 0.0                          # device time (x) at _late_since
        self._quiet_until = -1.0                    # x before which points stay out (a tail)
        self._late_message = -1                     # self._messages when the late run began
        self._x_points = 0.0                        # x of the last point taken into a bucket
        self._drop_since: Optional[int] = None
        self._recent.clear()
        self._late_taken: List[float] = []          # x of the late arrivals taken, sorted
        self._fill_since: Optional[int] = None      # receive time when late arrivals began,
        self._fill_x = 0.0                          # their x then, and the last x taken
        self._fill_x_last = 0.0                     # then (another taken ends the run)
        self._gap_lo = math.inf                     # the gap late arrivals last fell into
        self._gap_hi = -math.inf

    # -- the per-sample work --------------------------------------------------------------------
    def map_batch(self, times: Sequence[Optional[Number]], receive_ns: int) -> list:
        """
        Add the samples of one message and return their mapped host times.

        :param times: device times of the samples, in order; ``None`` for a sample without one.
        :param receive_ns: host time (ns) when the message was read.
        :return: per sample an int (ns), or why it has none: ``DROPPED`` (out of order) or
            ``NO_TIME``. Not yet made increasing (:class:`Stamper` does).
        """
        out: list = []
        pending: list = []          # index in out, x, ... of accepted samples, mapped at the end
        self._messages += 1
        if len(times) == 1:         # the common case, without the batch bookkeeping
            t = times[0]
            x = NO_TIME if t is None else self._add(t, receive_ns, out, pending)
            if x.__class__ is float:
                return [self._origin_ns + int((self._a + (1.0 + self._s) * x) * 1e9)]
            return [x]
        add = self._add
        for t in times:
            if t is None:
                out.append(NO_TIME)
                continue
            x = add(t, receive_ns, out, pending)
            if x.__class__ is float:
                pending.append(len(out))
                pending.append(x)
                out.append(None)
            else:
                out.append(x)
        if pending:
            self._flush(out, pending)
        return out

    def _flush(self, out: list, pending: list) -> None:
        a, rate, origin = self._a, 1.0 + self._s, self._origin_ns
        for j in range(0, len(pending), 2):
            out[pending[j]] = origin + int((a + rate * pending[j + 1]) * 1e9)
        pending.clear()

    def _add(self, t: Number, receive_ns: int, out: list, pending: list):
        """Classify one sample and add its point; return its x, ``DROPPED`` or ``NO_TIME``."""
        origin_raw = self._origin_raw
        if origin_raw is None:
            return self._start(t, receive_ns)
        try:
            ticks = self._unwrap(t, receive_ns) if self._modulus else t - origin_raw
            x = float(ticks * self._scale)
            if not -_BIG < x < _BIG:        # also false for NaN
                raise OverflowError
        except (ArithmeticError, TypeError, ValueError):
            self.invalid += 1
            return NO_TIME
        h = (receive_ns - self._origin_ns) * 1e-9
        y = h - x
        q = y - self._s * x                 # y detrended by the current slope
        r = q - self._a                     # how far this point lies above the line
        late = low = False
        if x <= self._x_last:
            return self._behind(t, receive_ns, x, r, out, pending)
        if r < 0.0:
            slack = MAX_RATE_ERROR * (h - self._h_last)
            if r < -(self.max_jump_s + slack):
                return self._resync(t, receive_ns, out, pending,
                                    f'device time jumped ahead {-r:.3f} s more than host time: '
                                    f'device clock reset or device rebooted')
            self._a += r                    # a new lowest point: the line goes below it
            self._late_since = None
            low = True                      # no backlog's: it joins the points, quiet or not
            if r < -(REBASE_S + slack):
                self._rebase(x, y, q)
        elif r > self._late_s:
            if self._late_too_long(receive_ns, x):
                return self._resync(
                    t, receive_ns, out, pending,
                    f'device time fell {r:.3f} s behind host time and stayed behind for over '
                    f'{self.max_jump_s:g} s: device rebooted after a short uptime (or the host '
                    f'clock jumped ahead)')
            late = True
        elif self._late_since is not None:
            # A late run ends. If it spanned messages, it was a backlog catching up, and the
            # samples right after it are the backlog's last, less late and less each (their
            # receive times bunched): none is at the floor, and a line through them would
            # tilt. Leave them out a while. (Within one message it was a batch's older
            # samples, late only by the batch's own span.)
            if self._messages != self._late_message:
                self._quiet_until = x + 2.0 * self._late_s
            self._late_since = None
        self._drop_since = None
        self._x_last = x
        self._h_last = h
        self._remember(x)
        if self._modulus:
            self._raw_last = t
            self._ticks_last = ticks
        if late or x < self._quiet_until and not low:   # a backlog's: it says nothing of
            return x                                      # where the floor is
        gap = x - self._x_points
        self._x_points = x
        k = int(x / self._bucket_s)
        if k != self._bucket_k:
            self._close_bucket(k, x, y, gap)
        elif q < self._bq:                  # the bucket keeps its least delayed point
            self._bx = x
            self._by = y
            self._bq = q
        return x

    def _behind(self, t: Number, receive_ns: int, x: float, r: float, out: list,
                pending: list) -> Union[float, int, Unmapped]:
        """Handle a device time at or before the last one: late, a reboot, or one to drop."""
        back = self._x_last - x
        recent = self._recent
        i = bisect_left(recent, x)
        if not (i < len(recent) and recent[i] == x) and not self._taken_late(x):
            if self._in_gap(i):                 # kept apart: its edges may leave the recent
                self._gap_lo, self._gap_hi = recent[i - 1], recent[i]
            if self._gap_lo < x < self._gap_hi:
                return self._late_arrival(t, receive_ns, x, out, pending)
            if back > self.max_jump_s:
                return self._resync(t, receive_ns, out, pending,
                                    f'device time jumped back {back:.3f} s: device rebooted')
        if self._drop_since is None:
            self._drop_since = receive_ns
        elif receive_ns - self._drop_since > self._jump_ns:
            return self._resync(
                t, receive_ns, out, pending,
                f'device time stayed behind its last value for '
                f'{(receive_ns - self._drop_since) * 1e-9:.3f} s (samples dropped as out of '
                f'order): device rebooted after a short uptime')
        if r > self._late_s:
            self._late_too_long(receive_ns, x)
        else:
            self._late_since = None
        self.backwards += 1
        return DROPPED

    def _in_gap(self, i: int) -> bool:
        """
        Return True if a time before recent[i] and after recent[i - 1] falls in a gap.

        A gap is one wider than :data:`HOLE_SPACINGS` times the recent times' mean spacing: a
        stretch the board sampled but whose samples came later than the ones after it.
        """
        recent = self._recent
        n = len(recent)
        return 0 < i < n and \
            recent[i] - recent[i - 1] > HOLE_SPACINGS * (recent[-1] - recent[0]) / (n - 1)

    def _taken_late(self, x: float) -> bool:
        taken = self._late_taken
        j = bisect_left(taken, x)
        return j < len(taken) and taken[j] == x

    def _late_arrival(self, t: Number, receive_ns: int, x: float, out: list,
                      pending: list) -> Union[int, float]:
        """
        Map a sample that came after later ones on the line; it is no point of the line.

        A backlog comes faster than it was sampled. Late arrivals for more than ``max_jump_s``
        without a sample taken meanwhile, whose device time runs at the host's pace, are a
        rebooted board or a clock stepped back that fell into the gap: a resync, as rule 4.
        """
        since = self._fill_since
        if since is None or self._x_last != self._fill_x_last:
            self._fill_since = receive_ns
            self._fill_x = x
            self._fill_x_last = self._x_last
        elif receive_ns - since > self._jump_ns:
            if x - self._fill_x <= CATCH_UP * (receive_ns - since) * 1e-9:
                return self._resync(
                    t, receive_ns, out, pending,
                    f'device time stayed {self._x_last - x:.3f} s behind its last value for '
                    f'over {self.max_jump_s:g} s at the pace of host time (late arrivals into '
                    f'a gap): device rebooted or its clock stepped back')
            self._fill_since = receive_ns
            self._fill_x = x
        self._drop_since = None             # the stream goes on (rule 3 is for a stuck one)
        taken = self._late_taken
        floor = min(self._recent[0], self._gap_lo)
        if taken and taken[0] < floor:      # below the recent times and the gap: no repeat
            del taken[:bisect_left(taken, floor)]       # of one would fall into a gap
        insort(taken, x)
        return Late(min(receive_ns, self._origin_ns
                        + int((self._a + (1.0 + self._s) * x) * 1e9)))

    def _rebase(self, x: float, y: float, q: float) -> None:
        """Drop the points above a far lower new one: they were not at the floor."""
        if self._fitted:
            self._keep_rate()
        self._buckets.clear()
        self._bucket_k = int(x / self._bucket_s)
        self._bx = x
        self._by = y
        self._bq = q

    def _late_too_long(self, receive_ns: int, x: float) -> bool:
        """
        Rule 4, for a late sample: return True once samples have been late for too long.

        Late samples whose device time runs ahead of host time by half again or more are
        catching up, not behind: a backlog being replayed (a broker's queue after a restart
        that kept the mapping). Then the rule's clock starts again; so it does when host time
        ran ahead of device time by more than twice ``max_jump_s`` since the last sample taken:
        a gap in which none came (a replay cut short by a kill or a lost link, resumed later),
        not a sparse stream, whose device time moves on with host time.
        """
        since = self._late_since
        if since is None or (receive_ns - self._origin_ns) * 1e-9 - self._h_last \
                - (x - self._x_last) > 2.0 * self.max_jump_s:
            self._late_since = receive_ns
            self._late_x = x
            self._late_message = self._messages
            return False
        if receive_ns - since <= self._jump_ns:
            return False
        if x - self._late_x > CATCH_UP * (receive_ns - since) * 1e-9:
            self._late_since = receive_ns
            self._late_x = x
            return False
        return True

    def _unwrap(self, t: Number, receive_ns: int) -> Number:
        modulus = self._modulus
        centre = 0
        if self._centred:
            # the device time the line gives for this receive time, as ticks after the last sample
            h = (receive_ns - self._origin_ns) * 1e-9
            centre = round(((h - self._a) / (1.0 + self._s) - self._x_last) / self._scale)
        d = (t - self._raw_last - centre) % modulus
        if d >= modulus >> 1:
            d -= modulus
        return self._ticks_last + centre + d

    def _start(self, t: Number, receive_ns: int) -> Union[float, Unmapped]:
        try:
            if not -_BIG < t * self._scale < _BIG:
                raise OverflowError
        except (ArithmeticError, TypeError, ValueError):
            self.invalid += 1
            return NO_TIME
        self._origin_raw = t
        self._origin_ns = receive_ns
        self._raw_last = t
        self._remember(0.0)
        self._ticks_last = 0
        self._x_last = 0.0
        self._h_last = 0.0
        self._a = 0.0
        self._bucket_k = 0
        self._bx = 0.0
        self._by = 0.0
        self._bq = 0.0
        self._x_points = 0.0
        return 0.0

    def _resync(self, t: Number, receive_ns: int, out: list, pending: list,
                reason: str) -> Union[float, Unmapped]:
        self._flush(out, pending)           # this batch's earlier samples belong to the old epoch
        self.restart(reason)
        return self._start(t, receive_ns)

    def _close_bucket(self, k: int, x: float, y: float, gap: float = 0.0) -> None:
        buckets = self._buckets
        buckets.append((self._bx, self._by))
        oldest = x - self.window_s
        while buckets and buckets[0][0] < oldest:
            buckets.popleft()
        if self._fitted and (not buckets or gap > HULL_GAP_S):
            # A silence longer than the window, or a gap in the points (a silence, or a late
            # backlog, which adds none): the few points after it cannot tell a slope yet, so
            # the one fitted before it is their prior.
            self._keep_rate()
        self._bucket_k = k
        self._bx = x
        self._by = y
        # Refit at every bucket while the window fills (the slope is still settling), then at
        # every REFIT_EVERY-th: a full window's line moves little, and new low points lower it
        # at once anyway.
        self._refit_wait -= 1
        if self._refit_wait <= 0 or len(buckets) < BUCKETS_PER_WINDOW // 3:
            self._refit_wait = REFIT_EVERY
            self._refit()
        self._bq = y - self._s * x

    def _refit(self) -> None:
        points = list(self._buckets)
        points.append((self._bx, self._by))
        s = self._s
        span = points[-1][0] - points[0][0]
        if span >= MIN_SPAN_S:
            s = _hull_slope(points)
            # Weigh the fitted slope against the prior by their uncertainties: early on, with
            # few points near the floor, a fitted slope can be off by hundreds of ppm.
            noise = _slope_noise(points, s, span)
            s = _weigh_against_prior(s, noise, self._prior_s, self._typical_share)
            if s > MAX_RATE_ERROR:
                s = MAX_RATE_ERROR
            elif s < -MAX_RATE_ERROR:
                s = -MAX_RATE_ERROR
            self._fitted = True
        self._s = s
        self._a = min([py - s * px for px, py in points])


def _weigh_against_prior(fit: float, noise: float, prior: float,
                         typical_share: float = TYPICAL_SHARE) -> float:
    """
    Return the slope given a fitted ``fit`` +/- ``noise`` and the ``prior`` slope.

    The prior is a mixture of two normal spreads around ``prior``: most boards' crystals are
    within tens of ppm (``TYPICAL_SKEW``, a share ``typical_share`` of boards), any board within
    hundreds (``PRIOR_SKEW``). The result is the posterior mean: each part pulls the fit towards
    the prior by its weight ``p**2 / (p**2 + noise**2)``, and the parts count by how likely each
    makes the fit. A fit far outside the typical spread (a crystal 500 ppm off) is thus left to
    the wide part, while a noisy early fit near the prior is held close to it. With
    ``typical_share`` 0 only the wide spread is left: the prior is then the rate of an epoch
    before, which may have been too short to be known to tens of ppm.
    """
    d = fit - prior
    pulled = total = 0.0
    for spread, share in ((TYPICAL_SKEW, typical_share), (PRIOR_SKEW, 1.0 - typical_share)):
        v = spread * spread + noise * noise
        likely = share * math.exp(-0.5 * d * d / v) / math.sqrt(v)
        pulled += likely * d * spread * spread / v
        total += likely
    return prior + pulled / total if total > 0.0 else fit


def _slope_noise(points: List[tuple], s: float, span: float) -> float:
    """
    Estimate how far off a slope fitted to ``points`` may be.

    The slope rests on the lowest points of the older and the newer part of the window, whose own
    delays are unknown; but how far the second-lowest point of each outer third lies above the
    line tells how sparse the points near the floor are there (for any delay distribution, the
    lowest of n points lies above the floor by about the gap to the next one). An outer third
    with a single point (the first after a gap) has no second: the slope is then unknown.

    :param points: the bucket points ``(x, y)``, increasing x.
    :param s: the fitted slope.
    :param span: their span of x.
    :return: the uncertainty of ``s`` (dimensionless, like ``s``).
    """
    third = span / 3.0
    q = [py - s * px for px, py in points]
    xs = list(map(_first, points))
    older = bisect_right(xs, points[0][0] + third)
    newer = bisect_left(xs, points[-1][0] - third)
    if older < 2 or len(points) - newer < 2:
        return 1.0      # a third of one point (after a gap) tells nothing of its spread
    a = min(q)
    spread = sorted(q[:older])[:2][-1] + sorted(q[newer:])[:2][-1] - 2.0 * a
    return SLOPE_NOISE * (spread / 2.0) / (2.0 * third)


def _hull_slope(points: List[tuple]) -> float:
    """
    Return the slope of the lower-hull edge that crosses the mean x of ``points``.

    The points within ``HULL_GAP_S`` (at most a third of their span) around the mean are left
    out of the hull, so that the edge is at least that long: Zhang's edge, but never a short
    one between two close points whose delays happen to differ.

    :param points: ``(x, y)`` with strictly increasing x, at least two.
    :return: dy/dx of that edge.
    """
    first, last = points[0][0], points[-1][0]
    xs = list(map(_first, points))
    mean_x = sum(xs) / len(xs)
    gap = min((last - first) / 3.0, HULL_GAP_S)
    lo = max(mean_x - gap / 2.0, first)
    hi = min(mean_x + gap / 2.0, last)
    hull: List[tuple] = []          # the lower hull, by monotone chain
    pop = hull.pop
    push = hull.append
    for p in points[:bisect_right(xs, lo)] + points[bisect_left(xs, hi):]:
        px, py = p
        while len(hull) > 1:
            ox, oy = hull[-2]
            qx, qy = hull[-1]
            if (qx - ox) * (py - oy) > (qy - oy) * (px - ox):
                break
            pop()
        push(p)
    x1, y1 = hull[0]
    for x2, y2 in hull:
        if x2 >= hi and x2 > x1:
            return (y2 - y1) / (x2 - x1)
        x1, y1 = x2, y2
    return 0.0      # not reached: the last point is in the hull, at or beyond hi


class Stamper:
    """
    The stamps of one device's samples: receive times, mapped device times, or both.

    Counters, read by diagnostics from another thread: ``no_time`` (dropped in ``'device'`` mode
    for lack of a device time), ``backwards`` (dropped as out of order), ``resyncs``, ``samples``
    (stamped), ``last_stamped_ns`` (receive time of the last message with a sample stamped: 0
    before one), ``late_stamps`` (stamped a few ns after their receive time to stay increasing)
    and ``late_arrivals`` (stamped before the last stamp: they came after later samples).
    """

    def __init__(self, source: str = 'auto', clock: Optional[DeviceClock] = None) -> None:
        if source not in SOURCES:
            raise ValueError(f'source must be one of {", ".join(SOURCES)}, not {source!r}')
        if source != 'receive' and clock is None:
            raise ValueError(f'source {source!r} needs a DeviceClock')
        self.source = source
        self.clock = clock if source != 'receive' else None
        self.no_time = 0
        self.late_arrivals = 0
        self.samples = 0
        self.last_stamped_ns = 0        # receive time of the last message with a stamped sample
        self.late_stamps = 0
        self._own_resyncs = 0
        self._own_reason = ''
        self._last = _NEVER
        self._last_receive: Optional[int] = None
        self._step_back_ns = int((clock.max_jump_s if clock else DEFAULT_MAX_JUMP_S) * 1e9)
        self._delays: deque = deque(maxlen=DELAY_HISTORY)

    @property
    def backwards(self) -> int:
        """Return how many samples were dropped because their device time went back."""
        return self.clock.backwards if self.clock else 0

    @property
    def resyncs(self) -> int:
        """Return how many times the mapping was started again (reboots, clock steps)."""
        return self._own_resyncs + (self.clock.resyncs if self.clock else 0)

    @property
    def last_resync_reason(self) -> str:
        """Return why the last resync happened, as a sentence ('' if none yet)."""
        return self.clock.last_resync_reason if self.clock else self._own_reason

    @property
    def offset_s(self) -> Optional[float]:
        """Return the host time (s) at device time 0 (see :attr:`DeviceClock.offset_s`)."""
        return self.clock.offset_s if self.clock else None

    @property
    def skew_ppm(self) -> Optional[float]:
        """Return how fast the device clock runs, in ppm (see :attr:`DeviceClock.skew_ppm`)."""
        return self.clock.skew_ppm if self.clock else None

    def transport_delay_ms(self, now_ns: int) -> Optional[float]:
        """
        Return the median receive time minus stamp of the last second's device-stamped samples.

        :param now_ns: host time now (ns).
        :return: milliseconds, or ``None`` without such samples in the last second.
        """
        for _ in range(3):
            try:
                recent = tuple(self._delays)
                break
            except RuntimeError:            # appended to by the stamping thread meanwhile
                continue
        else:
            return None
        since = now_ns - 1_000_000_000
        delays = sorted(d for at, d in recent if at >= since)
        if not delays:
            return None
        mid = len(delays) // 2
        median = delays[mid] if len(delays) % 2 else (delays[mid - 1] + delays[mid]) / 2
        return median * 1e-6

    def stamps(self, device_times: Sequence[Optional[Number]], receive_ns: int) -> list:
        """
        Stamp the samples of one message.

        :param device_times: the device time of each sample in order (``None`` if it has none).
        :param receive_ns: host time (``time.time_ns()``) when the message's bytes were read.
        :return: per sample its stamp (int ns), or ``None`` to drop it.
        """
        if receive_ns.__class__ is not int:
            receive_ns = int(receive_ns)
        last_receive = self._last_receive
        self._last_receive = receive_ns
        if last_receive is not None and last_receive - receive_ns > self._step_back_ns:
            self._host_stepped_back((last_receive - receive_ns) * 1e-9)
        n = len(device_times)
        clock = self.clock
        mapped = [NO_TIME] * n if clock is None else clock.map_batch(device_times, receive_ns)
        last = self._last
        out: list = []
        append = out.append
        record = self._delays.append
        after = 0                       # the next sample with its own time (see below)
        for i, m in enumerate(mapped):
            device_time = m.__class__ is int
            if not device_time:
                if m.__class__ is Late:         # its own time, though before the last stamp
                    self.late_arrivals += 1
                    append(m)
                    record((receive_ns, receive_ns - m))
                    continue
                if m is DROPPED or self.source == 'device':
                    if m is NO_TIME:
                        self.no_time += 1
                    append(None)
                    continue
                m = receive_ns - (n - 1 - i)             # receive-based, the last at receive_ns
                if i + 1 < n:
                    # A later sample of this message has its own time: just before it, so as
                    # not to lift the floor above the device times that follow (they would all
                    # be bumped to it, near the receive time). Found once for all the untimed
                    # ones before it: one pass over a message, whatever its size.
                    if after <= i:
                        after = i + 1
                        while after < n and mapped[after].__class__ is not int:
                            after += 1
                    if after < n:
                        m = min(m, mapped[after] - (after - i))
            if m <= last:                                # stamps strictly increase
                m = last + 1
            if m > receive_ns:
                self.late_stamps += 1
            last = m
            append(m)
            if device_time:
                record((receive_ns, receive_ns - m))
        stamped = n - out.count(None)
        if stamped:
            self.samples += stamped
            self.last_stamped_ns = receive_ns       # diagnostics: when samples were last usable
        self._last = last
        return out

    def state(self) -> Optional[dict]:
        """
        Return what continues these stamps in another process, as JSON-able numbers.

        The clock's :meth:`DeviceClock.state`, the last stamp (stamps keep increasing) and the
        receive time of the last sample (``last_sample_ns``, how old the state is). ``None``
        without a device clock or before its first sample. Call it from the stamping thread.
        """
        clock = self.clock.state() if self.clock is not None else None
        if clock is None:
            return None
        return {'clock': clock, 'last_stamp': self._last,
                'last_sample_ns': self.clock.last_host_ns}

    def restore(self, state: dict) -> None:
        """
        Continue from :meth:`state` (of this process or an earlier one); before any sample.

        :raises ValueError: it is not one, or not one for this clock's settings.
        """
        if self.clock is None:
            raise ValueError('this stream stamps receive times: it has no device clock')
        last = state.get('last_stamp') if isinstance(state, dict) else None
        if type(last) is not int or not _NEVER <= last < _BIG_NS \
                or not isinstance(state.get('clock'), dict):
            raise ValueError('not a device clock state')
        self.clock.restore(state['clock'])
        self._last = state['last_stamp']

    def _host_stepped_back(self, step_s: float) -> None:
        reason = f'host clock stepped back {step_s:.3f} s: stamps restart from the new host time'
        if self.clock:
            self.clock.restart(reason)
        else:
            self._own_resyncs += 1
            self._own_reason = reason
        self._last = _NEVER
