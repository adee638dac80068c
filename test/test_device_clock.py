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
Device time to host stamps: table-driven cases, simulated boards and links, properties.

The simulated board samples on its own crystal (``skew_ppm`` fast), the link adds a delay that is
never negative, and a test compares each stamp with the true sample time. The bounds asserted,
and why they hold:

* ``floor`` link (the property tests): per message a delay up to ``max_delay_ms`` (<= 30 ms), but
  in every 0.5 s at least one message within EPS = 0.2 ms of the minimum (an idle link now and
  then). The fitted line is held below every point and so within EPS' = EPS + |slope error| *
  bucket (< 0.33 ms) of the floor at those near-floor points, at both ends of the window and
  around its middle; a straight line that close to the floor at its ends and its middle is off
  by at most about 3 EPS' at the newest end, 4 EPS' while the span is short, plus the pull of the
  rate prior early on. That pull is largest for a crystal hundreds of ppm slow, which the prior's
  typical +/- 50 ppm part holds back for its first seconds (1.5 ms at 3.5 s seen at -495 ppm, 1.3
  ms with a single +/- 300 ppm prior). Hence, from 3 s after an epoch's first sample (the start,
  or a reboot's first sample): |error| <= BOUND_3S_MS = 2.0 ms; from 10 s: <= BOUND_10S_MS =
  0.75 ms.
* ``bunch`` link (USB-serial latency timer, 16 ms): the delay floor is a sawtooth of the beat of
  16 ms against the sample period (1 ms for 200 Hz) that drifts with the skew, so after 3 s the
  error is within that quantum plus the USB jitter: <= 1.2 ms.
* dt error (stamp step minus true step): p99 <= 0.2 ms; the line moves only at refits.
* skew: after 60 s within 5 ppm: each outer third of a 60 s window holds ~40 near-floor messages,
  the lowest of them within ~EPS / 10 of the floor, so the slope is within ~2 * 0.02 ms / 40 s
  = 1 ppm. (Not on the ``bunch`` link for skews under ~30 ppm, see
  ``test_serial_quantisation_hides_a_small_skew_but_not_the_stamps``.)

``test_bounds_have_teeth`` runs the same checks on deliberately broken mappings (the mean
instead of the lower bound, no skew estimate, no unwrap) and requires each to fail.
"""

from decimal import Decimal
from fractions import Fraction
import math
import random

from hypothesis import assume, given, settings, strategies as st
from imu_bridge.device_clock import (_weigh_against_prior, DEFAULT_MAX_JUMP_S, DEFAULT_WINDOW_S,
                                     DeviceClock, MIN_SPAN_S, Stamper)
from imu_bridge_testing.streams import ListLog
import pytest

HOST0_NS = 1_700_000_000_000_000_000
UNIT_S = {'us': 1e-6, 'ms': 1e-3, 's': 1.0}
LATENCY_TIMER_S = 0.016
EPS_MS = 0.2                # the near-floor delay of the floor link
BOUND_3S_MS = 2.0
BOUND_10S_MS = 0.75
BOUND_BUNCH_MS = 1.2
DT_P99_MS = 0.2
SKEW_60S_PPM = 5.0


# -- a simulated board and link -----------------------------------------------------------------
class Stream:
    """What the bridge is given (messages) and the truth to check it against."""

    def __init__(self) -> None:
        self.messages = []      # (device_times, receive_ns) per message
        self.truth = []         # per message: [(true_ns, s since its epoch's first sample)]
        self.reboots = 0
        self.ambiguous = False  # a reboot that lands within max_jump_s of a wrapped counter


def simulate(seconds, hz=200.0, batch=1, skew_ppm=0.0, units='us', wrap_bits=0, uptime_s=5.0,
             link='floor', max_delay_ms=30.0, floor_every_s=0.5, reboots=(), seed=0,
             none_every=0):
    """
    Simulate ``seconds`` of one board behind one link.

    :param reboots: ``(at_s, first_s)``: the board resets at host time ``at_s`` (its counter
        restarts at 0) and samples again from counter value ``first_s`` on.
    :param link: ``floor`` (random delays, a near-floor message every ``floor_every_s``),
        ``mqtt`` (random delays, one connection keeps the order) or ``bunch`` (16 ms latency
        timer of a USB-serial bridge: lines wait for the next flush, one receive time for all).
    :param none_every: every n-th sample carries no device time (None).
    """
    rng = random.Random(seed)
    rate = 1.0 + skew_ppm * 1e-6            # device seconds per host second
    period = 1.0 / hz
    ends = [at for at, _ in reboots] + [seconds]
    msgs = []                               # (ready host time, [(counter, h)], epoch)
    counter_zero = -uptime_s / rate         # host time at which the first epoch's counter was 0
    first = uptime_s + rng.random() * period
    for epoch, end in enumerate(ends):
        group = []
        k = 0
        while counter_zero + (first + k * period) / rate < end:
            c = first + k * period              # not summed: no drift against the ticks
            group.append((c, counter_zero + c / rate))
            if len(group) == batch:
                msgs.append((group[-1][1], group, epoch))
                group = []
            k += 1
        if epoch < len(reboots):
            counter_zero, first = reboots[epoch]
    stream = Stream()
    stream.reboots = len(reboots)
    stream.ambiguous = bool(wrap_bits) and any(
        _ambiguous(reboots, uptime_s, rate, units, wrap_bits, i) for i in range(len(reboots)))
    if link == 'bunch':
        phase = rng.random() * LATENCY_TIMER_S
        jitter = {}
        receives = []
        for ready, _, _ in msgs:
            k = math.ceil((ready - phase) / LATENCY_TIMER_S)
            flush = phase + k * LATENCY_TIMER_S
            receives.append(flush + jitter.setdefault(k, rng.random() * 1e-4))
    else:
        receives = [ready + rng.random() * max_delay_ms * 1e-3 for ready, _, _ in msgs]
        if link == 'floor':
            slots = {}
            for i, (ready, _, _) in enumerate(msgs):
                slots.setdefault(int(ready / floor_every_s), []).append(i)
            for members in slots.values():
                i = rng.choice(members)
                receives[i] = msgs[i][0] + rng.random() * EPS_MS * 1e-3
            # a message that came through fast means the link was clear: the earlier ones are in
            for i in range(len(receives) - 2, -1, -1):
                receives[i] = min(receives[i], receives[i + 1])
    firsts = {}
    last = -math.inf
    unit = UNIT_S[units]
    n = 0
    for (ready, group, epoch), receive in zip(msgs, receives):
        last = max(last, receive)               # one connection: arrivals keep their order
        times = []
        for c, _ in group:
            n += 1
            ticks = c / unit
            if units != 's':    # a counter that ticks on the crystal that times the samples
                ticks = int(ticks + 1e-6)
            if wrap_bits:
                ticks %= 1 << wrap_bits
            times.append(None if none_every and n % none_every == 0 else ticks)
        firsts.setdefault(epoch, group[0][1])
        stream.messages.append((times, HOST0_NS + round(last * 1e9)))
        stream.truth.append([(HOST0_NS + round(h * 1e9), h - firsts[epoch]) for _, h in group])
    return stream


def _ambiguous(reboots, uptime_s, rate, units, wrap_bits, i):
    """Tell whether reboot ``i`` puts a wrapped counter within 1.5 max_jump_s of its old course."""
    at, first = reboots[i]
    zero = -uptime_s / rate if i == 0 else reboots[i - 1][0]
    old = (at - zero) * rate + first            # where the old counter would be by then
    modulus = (1 << wrap_bits) * UNIT_S[units]
    off = (first - old) % modulus
    return min(off, modulus - off) < 1.5 * DEFAULT_MAX_JUMP_S


class Run:
    """The stamps of one stream, side by side with the truth."""

    def __init__(self, stream, stamper) -> None:
        self.stamper = stamper
        self.stamps, self.trues, self.receives, self.ages = [], [], [], []
        for (times, receive_ns), truth in zip(stream.messages, stream.truth):
            out = stamper.stamps(times, receive_ns)
            assert len(out) == len(times)
            for stamp, (true_ns, age) in zip(out, truth):
                self.stamps.append(stamp)
                self.trues.append(true_ns)
                self.receives.append(receive_ns)
                self.ages.append(age)

    def errors_ms(self, after_s):
        """Return |stamp - true| (ms) of the stamped samples ``after_s`` into their epoch."""
        return [abs(s - t) / 1e6 for s, t, age in zip(self.stamps, self.trues, self.ages)
                if s is not None and age >= after_s]

    def dt_errors_ms(self, after_s):
        out = []
        for i in range(1, len(self.stamps)):
            s0, s1 = self.stamps[i - 1], self.stamps[i]
            if s0 is None or s1 is None or self.ages[i - 1] < after_s or self.ages[i] < after_s:
                continue
            out.append(abs((s1 - s0) - (self.trues[i] - self.trues[i - 1])) / 1e6)
        return out

    def check_safe(self):
        """Stamps strictly increase and are never after their receive time (unless counted)."""
        last = None
        late = 0
        for stamp, receive in zip(self.stamps, self.receives):
            if stamp is None:
                continue
            assert last is None or stamp > last
            if stamp > receive:
                late += 1
                assert stamp - receive < 1000, 'only a few ns late, where increasing needs it'
            last = stamp
        assert late == self.stamper.late_stamps


def p99(values):
    values = sorted(values)
    return values[int(0.99 * (len(values) - 1))]


def stamper_for(units='us', wrap_bits=0, source='auto', **kwargs):
    return Stamper(source, DeviceClock(units=units, wrap_bits=wrap_bits, **kwargs))


def s_to_ns(seconds):
    return HOST0_NS + round(seconds * 1e9)


# -- table-driven cases ---------------------------------------------------------------------------
def test_first_stamp_is_its_receive_time():
    for source in ('device', 'auto'):
        stamper = stamper_for(source=source)
        assert stamper.stamps([123456], s_to_ns(1.0)) == [s_to_ns(1.0)]
        assert stamper.offset_s == pytest.approx(HOST0_NS / 1e9 + 1.0 - 0.123456)
        assert stamper.skew_ppm is None


def test_a_batch_is_mapped_after_all_its_points_are_in():
    # Ten samples 2 ms apart read at once: only the last is a tight bound, so it sits at the
    # receive time and the others before it.
    stamper = stamper_for(units='ms')
    out = stamper.stamps([1000 + 2 * i for i in range(10)], s_to_ns(5.0))
    assert out == [s_to_ns(5.0) - 2_000_000 * (9 - i) for i in range(10)]


RECEIVE_CASES = [
    ('one sample', [([None], 1.0)], [[s_to_ns(1.0)]]),
    ('batch is spaced 1 ns, last at receive', [([None] * 3, 1.0)],
     [[s_to_ns(1.0) - 2, s_to_ns(1.0) - 1, s_to_ns(1.0)]]),
    ('device times are ignored', [([5, 6], 1.0)], [[s_to_ns(1.0) - 1, s_to_ns(1.0)]]),
    ('two messages of one read stay increasing', [([None], 1.0), ([None], 1.0)],
     [[s_to_ns(1.0)], [s_to_ns(1.0) + 1]]),
]


@pytest.mark.parametrize('name, calls, expected', RECEIVE_CASES, ids=[c[0] for c in RECEIVE_CASES])
def test_receive_source(name, calls, expected):
    stamper = Stamper('receive')
    assert [stamper.stamps(times, s_to_ns(at)) for times, at in calls] == expected
    assert stamper.samples == sum(len(e) for e in expected)
    assert stamper.resyncs == 0 and stamper.backwards == 0 and stamper.skew_ppm is None


def test_a_shared_receive_time_is_counted_when_stamps_must_pass_it():
    stamper = Stamper('receive')
    stamper.stamps([None], s_to_ns(1.0))
    stamper.stamps([None, None], s_to_ns(1.0))
    assert stamper.late_stamps == 2


def test_device_source_drops_samples_without_time():
    stamper = stamper_for(source='device', units='ms')
    out = stamper.stamps([1000, None, 1004], s_to_ns(1.0))
    assert out[1] is None and out[0] < out[2] <= s_to_ns(1.0)
    assert stamper.no_time == 1 and stamper.samples == 2


def test_auto_source_stamps_untimed_samples_by_receive_time():
    stamper = stamper_for(source='auto', units='ms')
    first = stamper.stamps([1000], s_to_ns(1.0))[0]
    out = stamper.stamps([None, None], s_to_ns(1.01))
    assert out == [s_to_ns(1.01) - 1, s_to_ns(1.01)] and first < out[0]
    assert stamper.no_time == 0 and stamper.samples == 3


# (device time s, receive time s) fed one per message, in units of seconds.
EVENT_CASES = [
    # name, events, stamped mask, resyncs, backwards, reason fragment
    ('repeat is out of order', [(1.0, 0.0), (1.0, 0.005)], [1, 0], 0, 1, ''),
    ('small back step is out of order', [(1.0, 0.0), (1.01, 0.01), (0.9, 0.02), (1.02, 0.02)],
     [1, 1, 0, 1], 0, 1, ''),
    ('back jump is a reboot', [(100.0, 0.0), (100.01, 0.01), (0.3, 0.5)], [1, 1, 1], 1, 0,
     'jumped back 99.710 s: device rebooted'),
    ('forward jump beyond the host time', [(1.0, 0.0), (1.01, 0.01), (50.0, 0.02)], [1, 1, 1], 1,
     0, 'jumped ahead'),
    ('forward after a silence is fine', [(1.0, 0.0), (31.0, 30.0), (31.01, 30.01)], [1, 1, 1], 0,
     0, ''),
]


@pytest.mark.parametrize('name, events, stamped, resyncs, backwards, reason', EVENT_CASES,
                         ids=[c[0] for c in EVENT_CASES])
def test_events(name, events, stamped, resyncs, backwards, reason):
    stamper = stamper_for(units='s')
    out = [stamper.stamps([t], s_to_ns(at))[0] for t, at in events]
    assert [int(o is not None) for o in out] == stamped
    assert stamper.resyncs == resyncs and stamper.backwards == backwards
    assert reason in stamper.last_resync_reason
    if resyncs:
        assert out[-1] == s_to_ns(events[-1][1]), 'the first stamp after a resync: receive time'


def _feed(stamper, pairs):
    return [stamper.stamps([t], s_to_ns(at))[0] for t, at in pairs]


def test_drops_that_go_on_are_a_reboot():
    # A board whose counter is stuck (or restarted just behind its last value) for over 1 s.
    stamper = stamper_for(units='s')
    _feed(stamper, [(5.0 + 0.01 * i, 0.01 * i) for i in range(10)])
    out = _feed(stamper, [(5.0, 0.1 + 0.01 * i) for i in range(120)])
    assert stamper.resyncs == 1 and 'out of order' in stamper.last_resync_reason
    assert out[-20:].count(None) < 20


def test_samples_taken_already_are_repeats_however_far_back():
    """
    A broker restored from a save 1.5 s old sends again what was published since (a burst).

    Their device times are among the last ones taken: dropped as repeats, the mapping kept,
    though they fall by more than max_jump_s (rule 1 took that for a reboot, and stamped one
    of them anew: stored twice).
    """
    stamper = stamper_for(units='s')
    _feed(stamper, [(5.0 + 0.01 * i, 0.01 * i + 0.001) for i in range(1000)])   # 10 s, 100 Hz
    burst = _feed(stamper, [(5.0 + 0.01 * i, 12.0 + 1e-5 * i) for i in range(850, 1000)])
    assert burst == [None] * 150 and stamper.resyncs == 0
    after = _feed(stamper, [(5.0 + 0.01 * i, 0.01 * i + 0.001) for i in range(1200, 1300)])
    errors = [abs(a - s_to_ns(0.01 * i + 0.001)) for i, a in zip(range(1200, 1300), after)]
    assert max(errors) < 100_000, 'the mapping goes on as if nothing had happened'


def test_a_reboot_is_told_at_its_first_sample_even_among_repeats():
    # A board that rebooted (counter from 0.2 s, a time it never sent) resyncs at once,
    # also right after a burst of repeats.
    stamper = stamper_for(units='s')
    _feed(stamper, [(5.0 + 0.01 * i, 0.01 * i) for i in range(1000)])
    assert _feed(stamper, [(5.0 + 0.01 * i, 12.0) for i in range(900, 1000)]) == [None] * 100
    out = _feed(stamper, [(0.2 + 0.01 * i, 12.0 + 0.01 * i) for i in range(300)])
    assert stamper.resyncs == 1 and 'jumped back' in stamper.last_resync_reason
    assert None not in out


def _sent_behind(hz, outage_s, ahead, delay_s=0.001):
    """
    Return a board's samples around an outage after which it sends fresh ones first.

    At ``hz``, the link down ``outage_s``; back, the board sends ``ahead`` fresh samples before
    its backlog (paho 1.6 may: its reconnect zeroes the in-flight count, so a publish() before
    the CONNACK goes out first), then the backlog 1 ms apart, then on in time.

    :return: (device time s, receive time s, true receive time s) per sample, in arrival order.
    """
    period = 1.0 / hz
    before = [i * period for i in range(int(10.0 * hz))]          # 10 s in time
    backlog = [before[-1] + (i + 1) * period for i in range(int(outage_s * hz))]
    up = (backlog[-1] if backlog else before[-1]) + period
    fresh = [up + i * period for i in range(ahead)]
    live = [fresh[-1] + (i + 1) * period for i in range(int(3.0 * hz))]
    back_at = fresh[-1] + delay_s + 0.002
    events = [(t, t + delay_s) for t in before + fresh]
    events += [(t, back_at + 0.001 * i) for i, t in enumerate(backlog)]
    events += [(t, max(t + delay_s, back_at + 0.001 * len(backlog))) for t in live]
    return [(5.0 + t, at, t + delay_s) for t, at in events], len(backlog)


def test_a_backlog_sent_behind_fresher_samples_keeps_its_time():
    """
    The chaos run under paho 1.6: the broker restarted, the board sent a fresh sample first.

    The backlog falls 2.7 s back to times it never sent: not a reboot (rule 1 took it for one,
    and the new epoch stamped the backlog up to 2.7 s off and its young line spoilt the next
    bridge's replay, 4.7 ms), but late arrivals in the gap the fresh sample left: each keeps its
    own time, before the last stamp. The broker's resending them is dropped as repeats.
    """
    stamper = stamper_for(units='s')
    events, n = _sent_behind(100.0, 2.69, 1)
    out = _feed(stamper, [(t, at) for t, at, _ in events])
    assert stamper.resyncs == 0, stamper.last_resync_reason
    assert stamper.late_arrivals == n == 269 and None not in out
    errors = [abs(o - s_to_ns(true)) for o, (_, _, true) in zip(out, events)]
    assert max(errors) < 20_000, 'every sample, the backlog too, within 20 us of its time'
    late = out[1001:1001 + n]
    assert late == sorted(late) and late[-1] < out[1000], 'the backlog: before the fresh one'
    again = _feed(stamper, [(t, 99.0) for t, _, _ in events[1001:1001 + n]])
    assert again == [None] * n and stamper.resyncs == 0


@settings(max_examples=30, deadline=None)
@given(st.floats(10.0, 250.0), st.floats(0.0, 8.0), st.integers(1, 5))
def test_any_backlog_sent_behind_fresher_samples_keeps_its_time(hz, outage_s, ahead):
    events, n = _sent_behind(hz, outage_s, ahead)
    assume(n >= 1)
    stamper = stamper_for(units='s')
    out = _feed(stamper, [(t, at) for t, at, _ in events])
    assert stamper.resyncs == 0, stamper.last_resync_reason
    assert stamper.late_arrivals == n and None not in out
    errors = [abs(o - s_to_ns(true)) / 1e6 for o, (_, _, true) in zip(out, events)]
    assert max(errors) < 0.05
    rest = [o for o in out if o.__class__ is int]
    assert all(a < b for a, b in zip(rest, rest[1:])), 'the others strictly increase'


def test_a_backlog_resent_among_fresh_samples_keeps_its_time():
    """
    A client that resends its backlog (3 s of 1 kHz, at 2,000/s) between fresh samples.

    More than 1,024 fresh samples are taken meanwhile, so the gap's lower edge leaves the recent
    times: the gap is kept apart. Repeats of the first late arrivals, and the message in flight
    resent before the backlog and after it, are dropped; rule 3 does not fire across them.
    """
    stamper = stamper_for(units='s')
    _feed(stamper, [(5.0 + 0.001 * i, 0.001 * i + 0.002) for i in range(10000)])
    up = 13.0
    fresh = [(up + 0.001 * i, up + 0.001 * i + 0.002) for i in range(6000)]
    backlog = [(10.0 + 0.001 * i, up + 0.0025 + i / 2000) for i in range(3000)]
    events = sorted(fresh + backlog, key=lambda e: e[1])
    events.insert(1, (9.999, up + 0.0021))                   # the message in flight, again
    truth = {t: t + 0.002 for t, _ in fresh + backlog}
    out = _feed(stamper, [(5.0 + t, at) for t, at in events])
    again = _feed(stamper, [(15.0 + 0.001 * i, up + 6.0 + 0.0001 * i) for i in range(50)])
    assert stamper.resyncs == 0, stamper.last_resync_reason
    assert stamper.late_arrivals == 3000 and again == [None] * 50
    errors = [abs(o - s_to_ns(truth[t])) for o, (t, _) in zip(out, events) if t in truth]
    assert len(errors) == 9000 and max(errors) < 20_000


@pytest.mark.parametrize('fall_s, gap_s', [(60.0, 120.0), (208.98, 300.0)])
def test_a_reboot_into_a_gap_resyncs_within_max_jump_s(fall_s, gap_s):
    """
    A counter that starts again (or steps back) into a gap of the recent times, at its pace.

    Late arrivals come faster than they were sampled; these do not: after max_jump_s of them
    without a sample taken meanwhile, a resync, as rule 4 would (not for the gap's width).
    """
    stamper = stamper_for(units='s')
    _feed(stamper, [(5.0 + 0.01 * i, 0.01 * i + 0.002) for i in range(500)])
    _feed(stamper, [(5.0 + gap_s + 0.01 * i, gap_s + 0.01 * i + 0.002) for i in range(500)])
    start = 5.0 + gap_s + 5.0 - fall_s
    host = gap_s + 6.0
    out = _feed(stamper, [(start + 0.01 * i, host + 0.01 * i + 0.002) for i in range(300)])
    assert stamper.resyncs == 1 and 'at the pace of host time' in stamper.last_resync_reason
    wrong = [i for i, o in enumerate(out) if abs(o - s_to_ns(host + 0.01 * i + 0.002)) > 1e8]
    assert len(wrong) <= 1.1 * DEFAULT_MAX_JUMP_S * 100, 'no more than max_jump_s of them'


def test_a_step_back_among_dense_times_is_still_dropped():
    # Not in a gap: a clock that stepped back 0.3 s (or a firmware bug) is dropped, as before.
    stamper = stamper_for(units='s')
    _feed(stamper, [(5.0 + 0.01 * i, 0.01 * i) for i in range(500)])
    assert _feed(stamper, [(9.6 + 0.0003, 5.0)]) == [None]
    assert stamper.late_arrivals == 0 and stamper.backwards == 1 and stamper.resyncs == 0


def test_a_short_uptime_reboot_recovers():
    # The board ran 0.6 s, rebooted and samples again from counter 0.7 s at host 1.4 s: its
    # counter is ahead of the old one, but 0.6 s later than the line allows; rule 4 resyncs it.
    stamper = stamper_for(units='s')
    _feed(stamper, [(0.3 + 0.005 * i, 0.005 * i) for i in range(60)])
    out = _feed(stamper, [(0.7 + 0.005 * i, 1.4 + 0.005 * i) for i in range(600)])
    assert stamper.resyncs == 1 and 'behind host time' in stamper.last_resync_reason
    late = [abs(o - s_to_ns(1.4 + 0.005 * i)) / 1e6 for i, o in enumerate(out)]
    assert max(late[int(1.3 / 0.005):]) < 0.1, 'after the resync, stamps are right again'


def test_a_short_uptime_reboot_of_a_sparse_board_recovers():
    # As above, one sample every 2.5 s (0.4 Hz): the gaps between arrivals are host and device
    # time alike, so rule 4's count goes on across them (it restarts only when host time ran
    # ahead of device time: a replay cut short).
    stamper = stamper_for(units='s')
    _feed(stamper, [(0.3 + 2.5 * i, 2.5 * i) for i in range(8)])            # 17.5 s
    out = _feed(stamper, [(18.0 + 2.5 * i, 18.4 + 2.5 * i) for i in range(6)])  # 0.6 s late
    assert stamper.resyncs == 1 and 'behind host time' in stamper.last_resync_reason
    assert abs(out[-1] - s_to_ns(18.4 + 2.5 * 5)) < 1_000_000


def test_host_clock_stepping_back_restarts_the_stamps():
    stamper = stamper_for(units='s')
    _feed(stamper, [(1.0 + 0.01 * i, 0.01 * i) for i in range(100)])
    out = _feed(stamper, [(2.0, -100.0)])
    assert stamper.resyncs == 1 and 'host clock stepped back' in stamper.last_resync_reason
    assert out == [s_to_ns(-100.0)]


def test_a_reboot_inside_a_batch():
    stamper = stamper_for(units='s')
    _feed(stamper, [(100.0 + 0.01 * i, 0.01 * i) for i in range(10)])
    out = stamper.stamps([100.1, 100.11, 0.3, 0.31], s_to_ns(0.4))
    assert stamper.resyncs == 1
    assert all(o is not None for o in out) and out == sorted(set(out)) and out[-1] <= s_to_ns(0.4)


@pytest.mark.parametrize('value', [math.nan, math.inf, -math.inf, 10 ** 400, -5, True, 1e300,
                                   2 ** 64, 0.5, Fraction(7, 3), Decimal('12.5'), 1j])
def test_odd_numbers_do_not_crash(value):
    for source in ('device', 'auto'):
        stamper = stamper_for(source=source, wrap_bits=32)
        stamper.stamps([1000], s_to_ns(0.0))
        out = stamper.stamps([value, 2000], s_to_ns(0.001))
        assert len(out) == 2
        stamper.stamps([value], s_to_ns(0.002))
        assert stamper.stamps([3000], s_to_ns(0.003))[0] is not None or stamper.backwards


def test_non_finite_times_are_no_times():
    stamper = stamper_for(source='device')
    stamper.stamps([1000], s_to_ns(0.0))
    assert stamper.stamps([math.nan, math.inf], s_to_ns(0.001)) == [None, None]
    assert stamper.no_time == 2


def test_a_short_wrapping_counter_unwraps_by_signed_difference():
    # An 8-bit millisecond counter wraps every 256 ms; at 200 Hz each step is 5 ms.
    stream = simulate(5.0, hz=200, units='ms', wrap_bits=8, uptime_s=0.2, link='floor',
                      max_delay_ms=5.0, seed=3)
    stamper = stamper_for(units='ms', wrap_bits=8)
    run = Run(stream, stamper)
    run.check_safe()
    assert stamper.resyncs == 0 and stamper.backwards == 0 and None not in run.stamps
    assert max(run.errors_ms(3.0)) < BOUND_3S_MS


def test_a_silence_longer_than_the_wrap_period_keeps_the_count():
    # A 16-bit millisecond counter (65.5 s) and a link silent for 100 s: the difference is taken
    # around the device time the line predicts, so whole periods are not lost.
    stamper = stamper_for(units='ms', wrap_bits=16)
    _ticks(stamper, 0, 4000, 16)            # 20 s at 200 Hz
    errors = _ticks(stamper, 24000, 25000, 16)
    assert stamper.resyncs == 0 and stamper.backwards == 0
    assert max(errors[-100:]) < 1.0


def _ticks(stamper, start, end, bits):
    """Feed samples ``start`` to ``end`` (5 ms apart) of a counter; return their errors (ms)."""
    errors = []
    for i in range(start, end):
        true_ns = s_to_ns(0.005 * i)
        stamp = stamper.stamps([(30_000 + 5 * i) % (1 << bits)], true_ns + 500_000)[0]
        errors.append(abs(stamp - true_ns) / 1e6)
    return errors


def test_memory_stays_bounded():
    stamper = stamper_for(window_s=10.0)
    for i in range(60_000):                 # 5 minutes at 200 Hz
        stamper.stamps([i * 5000], HOST0_NS + i * 5_000_000 + (i * 7919) % 3_000_000)
    clock = stamper.clock
    assert len(clock._buckets) <= 241 and len(stamper._delays) <= 4096
    assert stamper.resyncs == 0 and stamper.samples == 60_000


def test_transport_delay_is_the_median_excess_over_the_floor():
    stamper = stamper_for(units='ms')
    now = 0.0
    for i in range(2000):                   # 200 Hz, delays 0, 1, 2, 3, 4 ms in turn
        now = 0.005 * i + 0.001 * (i % 5)
        stamper.stamps([5 * i], s_to_ns(now))
    assert stamper.transport_delay_ms(s_to_ns(now)) == pytest.approx(2.0, abs=0.05)
    assert stamper.transport_delay_ms(s_to_ns(now + 5.0)) is None
    assert Stamper('receive').transport_delay_ms(s_to_ns(now)) is None


def test_skew_and_offset_are_what_they_say():
    stream = simulate(20.0, hz=200, skew_ppm=-300.0, uptime_s=50.0, link='floor',
                      max_delay_ms=10.0, seed=1)
    stamper = stamper_for()
    Run(stream, stamper)
    # the device runs 300 ppm slow: each device second is 1/(1 - 300e-6) host seconds
    assert stamper.skew_ppm == pytest.approx(-300.0, abs=5.0)
    # host time at device time 0: 50 device seconds before the stream's host start
    assert stamper.offset_s == pytest.approx(HOST0_NS / 1e9 - 50.0 / (1 - 300e-6), abs=1e-3)


@pytest.mark.parametrize('kwargs', [{'units': 'ns'}, {'wrap_bits': 7}, {'wrap_bits': 65},
                                    {'window_s': 0}, {'max_jump_s': -1.0}, {'wrap_bits': True}])
def test_bad_configuration_is_refused(kwargs):
    with pytest.raises(ValueError):
        DeviceClock(**kwargs)


def test_bad_source_is_refused():
    with pytest.raises(ValueError):
        Stamper('gps', DeviceClock())
    with pytest.raises(ValueError):
        Stamper('device')


def test_defaults_are_exported():
    assert DEFAULT_WINDOW_S == 60.0 and DEFAULT_MAX_JUMP_S == 1.0
    clock = DeviceClock()
    assert clock.window_s == DEFAULT_WINDOW_S and clock.max_jump_s == DEFAULT_MAX_JUMP_S


# -- the targets the project is aimed at --------------------------------------------------------
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_serial_200hz_bunched_by_a_16ms_latency_timer(seed):
    stream = simulate(60.0, hz=200, skew_ppm=80.0, uptime_s=100.0 + seed, link='bunch', seed=seed)
    stamper = stamper_for()
    run = Run(stream, stamper)
    run.check_safe()
    errors = run.errors_ms(3.0)
    assert p99(run.errors_ms(0.0)) <= 1.0
    assert max(errors) <= BOUND_BUNCH_MS
    assert p99(run.dt_errors_ms(3.0)) <= DT_P99_MS
    assert abs(stamper.skew_ppm - 80.0) <= SKEW_60S_PPM


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_mqtt_500hz_batches_of_10_with_random_30ms_delays(seed):
    stream = simulate(60.0, hz=500, batch=10, skew_ppm=80.0, uptime_s=100.0 + seed, link='mqtt',
                      max_delay_ms=30.0, seed=seed)
    stamper = stamper_for()
    run = Run(stream, stamper)
    run.check_safe()
    assert p99(run.errors_ms(3.0)) <= 1.0
    assert max(run.errors_ms(3.0)) <= 3.0
    assert p99(run.dt_errors_ms(3.0)) <= DT_P99_MS
    assert abs(stamper.skew_ppm - 80.0) <= SKEW_60S_PPM


# -- the prior a fitted slope is weighed against ------------------------------------------------
@given(st.floats(-2e-3, 2e-3), st.floats(1e-7, 1e-2), st.floats(-1e-3, 1e-3))
def test_the_prior_only_pulls_a_fit_towards_itself(fit, noise, prior):
    slope = _weigh_against_prior(fit, noise, prior)
    assert min(fit, prior) - 1e-15 <= slope <= max(fit, prior) + 1e-15


def test_a_noisy_fit_near_the_prior_is_held_and_a_clear_far_one_followed():
    # 100 ppm off +/- 60 ppm, as fits were 10-30 s into the bench's MQTT runs: held nearer the
    # prior than a single 300 ppm spread would (96 ppm)
    assert abs(_weigh_against_prior(100e-6, 60e-6, 0.0)) < 60e-6
    # 500 ppm off +/- 50 ppm (a poor crystal): followed nearly all the way
    assert _weigh_against_prior(500e-6, 50e-6, 0.0) > 450e-6
    assert _weigh_against_prior(-500e-6, 50e-6, 20e-6) < -450e-6
    # a precise fit is followed wherever the prior is
    assert _weigh_against_prior(80e-6, 2e-6, 0.0) == pytest.approx(80e-6, rel=0.01)
    assert _weigh_against_prior(-900e-6, 1e-6, 0.0) == pytest.approx(-900e-6, rel=0.001)


# -- properties over simulated boards -----------------------------------------------------------
COUNTERS = st.sampled_from([('us', 0), ('ms', 0), ('s', 0), ('us', 32), ('ms', 16)])


@st.composite
def boards(draw, reboots=True):
    """Draw the parameters of a board and its ``floor`` link."""
    units, wrap_bits = draw(COUNTERS)
    if wrap_bits:   # start a few seconds before the wrap, so that it wraps mid-run
        uptime = (1 << wrap_bits) * UNIT_S[units] - draw(st.floats(0.5, 8.0))
    else:
        uptime = draw(st.floats(0.5, 5e5))
    events = []
    at = 0.0
    for _ in range(draw(st.integers(0, 2) if reboots else st.just(0))):
        at += draw(st.floats(4.0, 8.0))
        first = draw(st.floats(0.3, 3.0))
        events.append((at, first))
        at += first
    return {'seconds': at + draw(st.floats(11.0, 14.0)),
            'hz': draw(st.sampled_from([100, 200, 500])),
            'batch': draw(st.sampled_from([1, 5, 10])),
            'skew_ppm': draw(st.floats(-500, 500)),
            'units': units, 'wrap_bits': wrap_bits, 'uptime_s': uptime,
            'max_delay_ms': draw(st.floats(1.0, 30.0)),
            'reboots': tuple(events),
            'seed': draw(st.integers(0, 2 ** 32))}


def check_floor_run(stream, stamper):
    run = Run(stream, stamper)
    run.check_safe()
    assert max(run.errors_ms(3.0)) <= BOUND_3S_MS
    assert max(run.errors_ms(10.0), default=0.0) <= BOUND_10S_MS
    assert p99(run.dt_errors_ms(3.0)) <= DT_P99_MS
    return run


@settings(max_examples=40, deadline=None)
@given(boards())
def test_any_board_is_stamped_within_the_bounds(board):
    stream = simulate(link='floor', **board)
    assume(not stream.ambiguous)
    stamper = stamper_for(units=board['units'], wrap_bits=board['wrap_bits'])
    run = check_floor_run(stream, stamper)
    assert stamper.resyncs == len(board['reboots']), stamper.last_resync_reason
    # only samples of a rebooted board that came before the reboot was detected (at most
    # max_jump_s of receive time) may be dropped: their counter was behind its last value
    assert stamper.backwards == run.stamps.count(None)
    assert stamper.backwards <= 1.1 * DEFAULT_MAX_JUMP_S * board['hz'] * len(board['reboots'])


@settings(max_examples=15, deadline=None)
@given(boards(reboots=False), st.sampled_from([('us', 32), ('ms', 16), ('ms', 8)]),
       st.floats(0.05, 0.95))
def test_wraps_cost_no_resync_and_no_sample(board, counter, before_wrap):
    units, bits = counter
    period = (1 << bits) * UNIT_S[units]
    board.update(units=units, wrap_bits=bits, uptime_s=period - min(before_wrap * period, 5.0))
    if bits == 8:       # a 256 ms period: only short steps can be told apart
        board.update(hz=200, batch=1, max_delay_ms=min(board['max_delay_ms'], 20.0))
    stream = simulate(link='floor', **board)
    stamper = stamper_for(units=units, wrap_bits=bits)
    check_floor_run(stream, stamper)
    assert stamper.resyncs == 0 and stamper.backwards == 0
    assert stamper.samples == sum(len(times) for times, _ in stream.messages)


@settings(max_examples=15, deadline=None)
@given(boards(reboots=False), st.integers(2, 7))
def test_device_source_drops_exactly_the_untimed_samples(board, every):
    stream = simulate(link='floor', none_every=every, **board)
    stamper = stamper_for(source='device', units=board['units'], wrap_bits=board['wrap_bits'])
    run = Run(stream, stamper)
    run.check_safe()
    untimed = [t is None for times, _ in stream.messages for t in times]
    assert [s is None for s in run.stamps] == untimed
    assert stamper.no_time == sum(untimed) and stamper.resyncs == 0


@settings(max_examples=15, deadline=None)
@given(boards(reboots=False), st.lists(st.integers(0, 10 ** 6), min_size=1, max_size=20))
def test_out_of_order_messages_are_dropped_and_counted(board, picks):
    # A broker redelivers some messages (QoS 1): each comes again right after the next one.
    stream = simulate(link='floor', **board)
    n = len(stream.messages)
    again = sorted({p % (n - 2) + 1 for p in picks})
    messages = list(stream.messages)
    truth = list(stream.truth)
    for i in reversed(again):
        messages.insert(i + 2, (messages[i][0], messages[i + 1][1]))
        truth.insert(i + 2, truth[i])
    stream.messages, stream.truth = messages, truth
    stamper = stamper_for(units=board['units'], wrap_bits=board['wrap_bits'])
    run = Run(stream, stamper)
    run.check_safe()
    dropped = sum(len(messages[i + 2 + k][0]) for k, i in enumerate(again))
    assert stamper.backwards == dropped == run.stamps.count(None)
    assert stamper.resyncs == 0
    assert max(run.errors_ms(3.0)) <= BOUND_3S_MS


@settings(max_examples=6, deadline=None)
@given(st.floats(-500, 500), st.sampled_from([(500, 10), (200, 1)]), st.integers(0, 2 ** 32))
def test_skew_is_within_5ppm_after_60s(skew_ppm, rate, seed):
    hz, batch = rate
    stream = simulate(61.0, hz=hz, batch=batch, skew_ppm=skew_ppm, link='floor', seed=seed)
    stamper = stamper_for()
    Run(stream, stamper)
    assert abs(stamper.skew_ppm - skew_ppm) <= SKEW_60S_PPM


@pytest.mark.parametrize('skew_ppm', [5.0, 10.0, 20.0])
def test_serial_quantisation_hides_a_small_skew_but_not_the_stamps(skew_ppm):
    # The latency timer flushes on the host's clock: the lowest delay is the phase of the 5 ms
    # samples against the 16 ms flushes, and it drifts by exactly the skew until it wraps (every
    # 1 ms / skew: 50-200 s here). Until then a lower bound cannot tell the drift from the skew,
    # so the skew estimate may be off by up to the skew itself; the stamps stay within 1.2 ms.
    stream = simulate(61.0, hz=200, skew_ppm=skew_ppm, link='bunch', seed=1)
    stamper = stamper_for()
    run = Run(stream, stamper)
    run.check_safe()
    assert max(run.errors_ms(3.0)) <= BOUND_BUNCH_MS
    assert abs(stamper.skew_ppm - skew_ppm) <= 1.5 * skew_ppm


# -- the checks must be able to fail --------------------------------------------------------------
class MeanStamper(Stamper):
    """A broken mapping: the mean offset of all points, not their lower bound."""

    def __init__(self) -> None:
        super().__init__('receive')
        self._sum = 0.0
        self._n = 0

    def stamps(self, device_times, receive_ns):
        for t in device_times:
            self._sum += receive_ns - t * 1000
            self._n += 1
        mean = self._sum / self._n
        out = []
        for t in device_times:
            stamp = max(min(int(t * 1000 + mean), receive_ns), self._last + 1)
            self.late_stamps += stamp > receive_ns
            self._last = stamp
            out.append(stamp)
        return out


class RateOneClock(DeviceClock):
    """A broken clock that never estimates the skew."""

    def _refit(self) -> None:
        super()._refit()
        self._s = 0.0
        self._a = min(py for _, py in self._buckets) if self._buckets else self._by


def test_bounds_have_teeth():
    # Each broken mapping passes the safety checks (increasing, not after receive) but breaks
    # the bound that the real one keeps on the same stream.
    stream = simulate(20.0, hz=500, batch=10, skew_ppm=80.0, link='floor', max_delay_ms=30.0)
    good = Run(stream, stamper_for())
    mean = Run(stream, MeanStamper())
    mean.check_safe()
    assert max(good.errors_ms(3.0)) <= BOUND_3S_MS < max(mean.errors_ms(3.0))
    skewed = simulate(20.0, hz=200, skew_ppm=-500.0, link='floor', max_delay_ms=10.0)
    good = Run(skewed, stamper_for())
    rate_one = Run(skewed, Stamper('auto', RateOneClock()))
    rate_one.check_safe()
    assert max(good.errors_ms(10.0)) <= BOUND_10S_MS < max(rate_one.errors_ms(10.0))
    assert abs(good.stamper.skew_ppm - (-500.0)) <= SKEW_60S_PPM
    wrapped = simulate(15.0, hz=200, uptime_s=(1 << 32) * 1e-6 - 5.0, wrap_bits=32, link='floor')
    stamper = stamper_for(wrap_bits=32)
    check_floor_run(wrapped, stamper)
    assert stamper.resyncs == 0
    unwrapped = stamper_for(wrap_bits=0)
    Run(wrapped, unwrapped)
    assert unwrapped.resyncs == 1, 'without unwrapping, the wrap looks like a reboot'
    assert MIN_SPAN_S < 3.0, 'the 3 s bounds assume a fitted slope by then'


class Sent(list):
    """A publisher that keeps what it is given."""

    publish = list.append


def stream_of(log, temps=None):
    """Return an ImuStream of a device clock in seconds (its Temperature into ``temps``)."""
    from imu_bridge.imu_stream import ImuStream
    from imu_bridge.messages import ImuMessageBuilder, TemperatureMessageBuilder
    if temps is None:
        return ImuStream(Sent(), ImuMessageBuilder('imu_link'), stamper_for(units='s'), log)
    return ImuStream(Sent(), ImuMessageBuilder('imu_link'), stamper_for(units='s'), log, temps,
                     TemperatureMessageBuilder('imu_link'), temp_period_ns=10**9)


def feed(stream, uptimes, period_ns=10_000_000, temperature=None, after=None, start_s=0.0):
    """Publish one sample a message with these device times, ``period_ns`` apart."""
    from imu_bridge.imu_parser import ImuReading
    host0 = s_to_ns(1000.0 + start_s)
    for i, uptime_s in enumerate(uptimes):
        stream.publish([ImuReading((0.0, 0.0, 9.8), (0.0, 0.0, 0.0), temperature, uptime_s)],
                       host0 + i * period_ns)
        if after is not None:
            after(i)


def rebooting(count):
    """Return device times at 100 Hz of a board that reboots at 1 s and 4 s."""
    return [100.0 + i * 0.01 if i < 100 else (i - 100) * 0.01 if i < 400 else (i - 400) * 0.01
            for i in range(count)]


def test_a_clock_that_keeps_resyncing_is_said_once_then_counted_every_few_seconds():
    """
    Two boards with the same firmware on one topic: their counters alternate, each a resync.

    200 Hz for 12 s is 2,400 resyncs: the first said at once, then a warning with the count at
    most every 5 s (more than one a second is no reboot), never a line per message.
    """
    log = ListLog()
    stream = stream_of(log)
    feed(stream, [(500.0 if i % 2 else 20.0) + i * 0.005 for i in range(2400)], 5_000_000)
    assert stream.stamper.resyncs >= 2000
    assert len(log.lines) <= 3, log.lines
    assert log.lines[0][0] == 'info' and '(1 so far)' in log.lines[0][1], log.lines
    assert [level for level, _ in log.lines[1:]] == ['warning', 'warning'], log.lines
    assert 'more than once a second' in log.lines[1][1], log.lines


def test_a_resync_now_and_then_is_said_each_time():
    """Reboots minutes apart: one INFO line each, as before."""
    log = ListLog()
    stream = stream_of(log)
    for reboot, uptime_s in enumerate((100.0, 50.0, 10.0)):
        feed(stream, [uptime_s + i * 0.01 for i in range(100)], start_s=reboot * 60.0)
    assert stream.stamper.resyncs == 2
    assert [level for level, _ in log.lines] == ['info', 'info'], log.lines
    assert '(1 so far)' in log.lines[0][1] and '1 more in 60.0 s (2 so far)' in log.lines[1][1]


def test_a_resync_waiting_to_be_said_keeps_the_temperature_rate():
    """Reboots at 1 s and 4 s, 100 Hz, a Temperature at most each second: no flood after 4 s."""
    temps = Sent()
    stream = stream_of(ListLog(), temps)
    feed(stream, rebooting(700), temperature=41.0)
    assert stream.stamper.resyncs == 2
    assert len(temps) <= 9, f'{len(temps)} temperatures in 7 s'    # 7, and one per resync


def test_an_untimed_sample_in_a_batch_leaves_the_device_times_after_it():
    """
    auto: 200 Hz in batches of 10, 5 ms after the last, the first of each batch without ``t``.

    Stamped at its receive time, it lifted the floor: the nine after it, each earlier than
    that, were bumped to it, 45 ms off their device time. Just before the next timed one, they
    are as exact as when all carry ``t``: the link delay, 5 ms.
    """
    def worst_ms(untimed_first: bool) -> float:
        stamper = stamper_for(units='s')
        worst = 0.0
        for b in range(200):
            times = [(b * 10 + k) * 0.005 for k in range(10)]
            given = [None if k == 0 and untimed_first else t for k, t in enumerate(times)]
            stamps = stamper.stamps(given, s_to_ns(times[-1] + 0.005))
            assert stamps == sorted(set(stamps)), stamps       # increasing, none dropped
            if b >= 40:                 # the mapping has settled
                worst = max([worst] + [abs(stamp - s_to_ns(t)) / 1e6 for t, stamp, g
                                       in zip(times, stamps, given) if g is not None])
        return worst

    assert worst_ms(False) == pytest.approx(5.0, abs=0.01)
    assert worst_ms(True) == pytest.approx(5.0, abs=0.01)


def test_a_resync_soon_after_another_is_said_when_its_quiet_time_ends():
    """Reboots 3 s apart: the second is not said at once, but with the messages after 5 s."""
    log = ListLog()
    stream = stream_of(log)

    def not_yet(i: int) -> None:
        if i == 598:
            assert len(log.lines) == 1, log.lines      # 4.98 s after the first line: not yet
    feed(stream, rebooting(1000), after=not_yet)       # 100 Hz for 10 s
    assert stream.stamper.resyncs == 2
    assert [level for level, _ in log.lines] == ['info', 'info'], log.lines
    assert '1 more in 5.0 s (2 so far)' in log.lines[1][1], log.lines
