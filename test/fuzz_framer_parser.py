#!/usr/bin/env python3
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
Fuzz the byte-stream framer and the JSON parser, coverage-guided, with atheris (libFuzzer).

Run by ``make fuzz`` for a chosen time, never in CI (pytest does not collect this file)::

    make fuzz FUZZ_ARGS='--seconds 600'
    .venv/bin/python test/fuzz_framer_parser.py --seconds 60 -- -seed=1   # after --: libFuzzer
    .venv/bin/python test/fuzz_framer_parser.py --replay build/fuzz/crashes/min-cut-differs

One fuzz input is a header, read lengths and the byte stream (see :func:`decode_case`). The
stream goes through :class:`LineFramer` with a small limit taken from the header and with the
default limit, once in one read and once cut into the reads; every line it yields, and the stream
itself when it fits in one MQTT payload (the MQTT path has no framer), goes through
:func:`parse_message`, which is what the bridge runs, and is held to an independent reference of
every outcome (samples, batches, refused samples, every error kind). A broken invariant raises
:class:`FuzzViolation`, which libFuzzer reports with the input that caused it.

libFuzzer ends its process with ``exit()``, which skips Python's exit handlers, so this script
runs it in a child process and reads its output. After a finding it restarts the child with that
finding's signature ignored, so that one bug does not hide the next, until the time is up; then it
measures line and branch coverage of the two modules over the corpus, minimises every finding and
prints a summary. Corpus, crash files, dictionary and log live in ``--workdir`` (default
``build/fuzz``, which git ignores and ``make clean`` removes). The exit code is 1 when something
was found.
"""

import argparse
import functools
from importlib.util import find_spec
import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from types import ModuleType
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_LIMIT = 65536            # imu_bridge.framer.DEFAULT_MAX_LINE_BYTES, checked at start
MAX_STREAM = 3 * DEFAULT_LIMIT   # an amplified stream is cut to this (overflow, then recovery)
MAX_READS = 4096                 # past this many reads the rest of the stream is one read
SKIP_ENV = 'IMU_FUZZ_SKIP'       # signatures the child ignores (already found)
PARSE_KINDS = frozenset({'encoding', 'too_deep', 'empty', 'not_json', 'not_object',
                         'wrong_type', 'not_finite', 'bad_time', 'batch_too_large',
                         'no_imu_data'})
MAX_BATCH = 100                  # imu_parser.DEFAULT_MAX_BATCH_SAMPLES, checked at start
WHITE = b' \t\r\n\x00\x0b\x0c'         # what the framer takes for white space

DEVICE_LINE = (b'{"accel":{"x":0.037,"y":-1.164,"z":9.775},'
               b'"gyro":{"x":-0.024,"y":-0.014,"z":-0.001},"Temp":41.01}')


# -- the fuzz input -------------------------------------------------------------------------------
class Case(NamedTuple):
    """One decoded fuzz input."""

    small_limit: int        # max_line_bytes of the second framer (the first has the default)
    lengths: List[int]      # read lengths, used in turn until the stream is consumed
    stream: bytes
    reset: bool             # also check reset() halfway through the reads


def decode_case(data: bytes) -> Case:
    """
    Read a fuzz input as ``limit, count, amplify, count read lengths, stream``.

    ``limit`` < 0xC0 gives a limit of 2 + limit bytes, above that 256 * (limit - 0xBF). ``count``
    % 32 read lengths follow, scaled up for a long stream so that reads stay few; ``count`` & 0x20
    asks for a reset() after half the reads. ``amplify`` >=
    0xF0 repeats the stream's first line (before its first newline) 2 ** (amplify - 0xEF) times,
    so that short inputs reach the 64 KiB default limit and 100,000-deep nesting.

    :param data: the bytes libFuzzer made.
    :return: the case to check.
    """
    head = data[:3].ljust(3, b'\0')
    limit_byte, count, amplify = head[0], head[1] % 32, head[2]
    small_limit = 2 + limit_byte if limit_byte < 0xC0 else 256 * (limit_byte - 0xBF)
    lengths = list(data[3:3 + count])
    stream = data[3 + count:]
    if amplify >= 0xF0:
        first, newline, rest = stream.partition(b'\n')
        if first:
            times = min(1 << (amplify - 0xEF), MAX_STREAM // len(first) + 1)
            stream = (first * times)[:MAX_STREAM] + newline + rest
    scale = 1 + len(stream) // 1024
    return Case(small_limit, [n * scale for n in lengths], stream, bool(head[1] & 0x20))


def encode_case(stream: bytes, small_limit: int = 64, lengths: Sequence[int] = (),
                amplify: int = 0, reset: bool = False) -> bytes:
    """Build the fuzz input that decodes to this stream (for seeds); lengths are unscaled."""
    if 2 <= small_limit < 0xC2:
        limit_byte = small_limit - 2
    else:
        limit_byte = min(0xFF, 0xBF + small_limit // 256)
    count = len(lengths) | (0x20 if reset else 0)
    return bytes([limit_byte, count, amplify]) + bytes(lengths) + stream


def cut_reads(stream: bytes, lengths: Sequence[int]) -> List[bytes]:
    """Cut the stream into reads of the given lengths, in turn; empty reads are kept."""
    if not any(lengths):
        return [stream] + [b''] * min(len(lengths), 1)
    reads: List[bytes] = []
    pos = 0
    turn = 0
    while pos < len(stream) and len(reads) < MAX_READS:
        size = lengths[turn % len(lengths)]
        turn += 1
        reads.append(stream[pos:pos + size])
        pos += size
    if pos < len(stream):
        reads.append(stream[pos:])
    return reads


def show(data: object, limit: int = 160) -> str:
    """Return a repr cut to about limit characters, with the full length when cut."""
    text = repr(data)
    if len(text) <= limit:
        return text
    size = f'{len(data)} bytes' if isinstance(data, (bytes, str)) else 'long'
    return f'{text[:limit]}...({size})'


# -- the invariants -------------------------------------------------------------------------------
class FuzzViolation(AssertionError):
    """A broken invariant; ``signature`` names which one, to tell findings apart."""

    def __init__(self, signature: str, detail: str) -> None:
        super().__init__(f'[{signature}] {detail}')
        self.signature = signature


class Checker:
    """
    Check one case against every invariant of the framer and the parser.

    A violation raises :class:`FuzzViolation` unless its signature is in ``skip`` (or, with
    ``only`` given, is not ``only``); then the check goes on as far as it still makes sense.
    """

    def __init__(self, framer: ModuleType, parser: ModuleType, skip: Sequence[str] = (),
                 only: Optional[str] = None) -> None:
        self.LineFramer = framer.LineFramer
        # Every key read, the board's own orientation included, so that its code is fuzzed too.
        fields = parser.Fields(orientation=('orientation',))
        self.parse_message = functools.partial(parser.parse_message, fields=fields)
        self.ParseError = parser.ParseError
        self.ImuReading = parser.ImuReading
        self.skip = frozenset(skip)
        self.only = only

    def fail(self, signature: str, detail: str) -> None:
        """Raise the violation, unless it is one to ignore."""
        if signature in self.skip or (self.only is not None and signature != self.only):
            return
        raise FuzzViolation(signature, detail)

    def check(self, case: Case) -> None:
        """Run the case through both framers, cut and uncut, and every line through the parser."""
        reads = cut_reads(case.stream, case.lengths)
        lines = set()
        for limit in (case.small_limit, DEFAULT_LIMIT):
            whole = self.frame(limit, [case.stream], 'one read')
            cut = self.frame(limit, reads, f'{len(reads)} reads')
            if whole is not None and cut is not None and whole != cut:
                at = next((i for i, (a, b) in enumerate(zip(whole, cut)) if a != b),
                          min(len(whole), len(cut)))
                self.fail('cut-differs',
                          f'max_line_bytes={limit}: {len(whole)} lines in one read, {len(cut)} '
                          f'when cut; line {at}: {show(whole[at:at + 1])} in one read, '
                          f'{show(cut[at:at + 1])} when cut')
            lines.update(whole or ())
            lines.update(cut or ())
        if case.reset:
            self.check_reset(case.small_limit, reads, len(reads) // 2)
        payloads = sorted(lines)
        if len(case.stream) <= DEFAULT_LIMIT:
            payloads.append(case.stream)    # what an MQTT message hands the parser directly
        for payload in payloads:
            self.parse(payload)

    def frame(self, limit: int, reads: Sequence[bytes], how: str) -> Optional[List[bytes]]:
        """Feed the reads to a new framer; return its lines, or None when it raised."""
        framer = self.LineFramer(limit)
        where = f'max_line_bytes={limit}, {how}'
        out: List[bytes] = []
        for number, data in enumerate(reads):
            try:
                got = framer.feed(data)
            except Exception as exc:        # the framer must never raise
                self.fail(f'framer-raised:{type(exc).__name__}',
                          f'{where}: read {number} {show(data, 60)} raised {show(exc, 300)}')
                return None
            if framer.buffered > limit:
                self.fail('over-limit', f'{where}: holds {framer.buffered} bytes after read '
                          f'{number}')
            for line in got:
                if type(line) is not bytes or line[:1] not in (b'{', b'[') \
                        or line[-1:] not in (b'}', b']'):
                    self.fail('bad-line', f'{where}: yielded {show(line)}')
                elif len(line) > limit:
                    self.fail('line-too-long', f'{where}: yielded {len(line)} bytes')
            out.extend(got)
        # A line is the bytes of the stream from a '{' to its closer, in order, never invented;
        # a batch's '[' may be followed in the stream by white space, which the line leaves out.
        stream = b''.join(reads)
        pos = 0
        for line in out:
            found = None
            if type(line) is bytes:
                pattern = re.escape(line) if line[:1] != b'[' else \
                    rb'\[[' + re.escape(WHITE) + rb']*' + re.escape(line[1:])
                found = re.compile(pattern).search(stream, pos)
            if found is None:
                self.fail('not-in-stream', f'{where}: yielded {show(line)}, not next in stream')
                break
            pos = found.end()
        return out

    def check_reset(self, limit: int, reads: Sequence[bytes], at: int) -> None:
        """After reset() the framer holds nothing and acts as a new one on what follows."""
        framer = self.LineFramer(limit)
        where = f'max_line_bytes={limit}, reset after read {at} of {len(reads)}'
        after: List[bytes] = []
        try:
            for data in reads[:at]:
                framer.feed(data)
            framer.reset()
            if framer.buffered != 0:
                self.fail('reset-keeps', f'{where}: holds {framer.buffered} bytes after reset')
            for data in reads[at:]:
                after.extend(framer.feed(data))
        except Exception as exc:
            self.fail(f'framer-raised:{type(exc).__name__}', f'{where}: {show(exc, 300)}')
            return
        fresh = self.frame(limit, [b''.join(reads[at:])], 'new framer, one read')
        if fresh is not None and after != fresh:
            self.fail('reset-differs', f'{where}: {show(after)} after reset, {show(fresh)} from '
                      'a new framer')

    def parse(self, payload: bytes) -> None:
        """
        Parse the payload as bytes and, when it is UTF-8, as str, and hold both to the reference.

        The outcome must be the same for bytes and str; a reading must be the numbers that the
        JSON holds (so ``true`` is never read as 1.0), and a plainly valid message is not refused.
        """
        as_bytes = self.parse_one(payload)
        try:
            text = payload.decode()
        except UnicodeDecodeError:
            if as_bytes is not None and as_bytes[0] == 'ok':
                self.fail('accepted-invalid', f'{show(payload)} is not UTF-8 but gave a reading')
            return
        as_str = self.parse_one(text)
        if as_bytes is not None and as_str is not None and as_bytes != as_str:
            self.fail('str-bytes-differ', f'{show(payload)}: {as_bytes} as bytes, {as_str} as str')
        if as_bytes is None:
            return
        verdict, expected = reference_message(text)
        outcome, value = as_bytes
        if outcome == 'ok' and verdict == 'invalid':
            self.fail('accepted-invalid', f'{show(payload)} gave {value}; it must be refused')
        elif outcome == 'ok' and verdict == 'valid' and value != expected:
            self.fail('wrong-values', f'{show(payload)} gave {value}, not {expected}')
        elif outcome == 'error' and verdict == 'valid' and value != 'too_deep':
            # too_deep is left out: the recursion limit depends on the stack depth of the caller.
            self.fail('refused-valid', f'{show(payload)} refused as {value}; it reads {expected}')

    def parse_one(self, payload: object) -> Optional[Tuple[str, object]]:
        """Return ('ok', (samples, refused)) or ('error', kind), or None after a violation."""
        try:
            message = self.parse_message(payload)
        except self.ParseError as exc:
            kind = getattr(exc, 'kind', None)
            if type(kind) is not str or kind not in PARSE_KINDS:
                self.fail('unknown-kind', f'{show(payload)}: ParseError kind {kind!r}')
            return ('error', kind)
        except Exception as exc:            # RecursionError and friends must become ParseError
            self.fail(f'parser-raised:{type(exc).__name__}',
                      f'{show(payload)} raised {show(exc, 300)}')
            return None
        readings, refused = message.readings, message.refused
        for reading in readings:
            if not self.reading_ok(reading):
                self.fail('bad-reading', f'{show(payload)} gave {show(reading, 300)}')
                return None
        for kind in refused:
            if type(kind) is not str or kind not in PARSE_KINDS:
                self.fail('unknown-kind', f'{show(payload)}: refused sample kind {kind!r}')
        if not readings and not message.batch:
            self.fail('bad-reading', f'{show(payload)} gave no sample and no error')
        samples = tuple(tuple(r.accel) + tuple(r.gyro) +
                        (r.temperature, r.device_time, _comparable(r.mag),
                         _comparable(r.orientation))
                        for r in readings)
        return ('ok', (samples, len(refused)))

    def reading_ok(self, reading: object) -> bool:
        """Tell whether a reading has six finite floats, Temp and a device time or None."""
        if type(reading) is not self.ImuReading:
            return False
        accel, gyro, temperature, device_time, mag, orientation = reading
        refused_field = mag is not None and all(v != v for v in mag)      # NaNs: refused
        for vector in (accel, gyro) if mag is None or refused_field else (accel, gyro, mag):
            if type(vector) is not tuple or len(vector) != 3:
                return False
            if not all(type(v) is float and math.isfinite(v) for v in vector):
                return False
        if orientation is not None and (type(orientation) is not tuple or len(orientation) != 4
                                        or not all(type(v) is float for v in orientation)):
            return False
        if device_time is not None and (type(device_time) is not int
                                        or not 0 <= device_time < 1 << 64):
            return False
        return temperature is None or (type(temperature) is float
                                       and math.isfinite(temperature))


def _comparable(values: Optional[tuple]) -> Optional[tuple]:
    # NaN (a refused field or orientation) is unequal to itself: compare the text instead.
    return None if values is None else tuple(repr(v) for v in values)


def _reference_vector(value: object) -> Tuple[str, Optional[list]]:
    if type(value) is dict:
        items = [value.get(axis) for axis in ('x', 'y', 'z')]
    elif type(value) is list and len(value) == 3:
        items = value
    else:
        return ('invalid', None)
    verdict, numbers = 'valid', []
    for item in items:
        state, number = ('valid', 0.0) if item is None else _reference_number(item)
        if state == 'invalid':
            return ('invalid', None)
        verdict = 'unsure' if state == 'unsure' else verdict
        numbers.append(number)
    return (verdict, numbers)


def _reference_orientation(value: object) -> Optional[tuple]:
    # Any number goes (NaN too: refused later, when published); anything else is no quaternion.
    nan = (math.nan,) * 4
    if type(value) is dict:
        keys = ('w', 'x', 'y', 'z') if 'w' in value else ('real', 'i', 'j', 'k')
        items = [value.get(key) for key in keys] if keys[0] in value else None
    else:
        items = value if type(value) is list and len(value) == 4 else None
    if items is None or not all(type(v) in (int, float) for v in items):
        return _comparable(nan)
    try:
        return _comparable(tuple(float(v) for v in items))
    except OverflowError:               # an integer beyond a float's range: no number at all
        return _comparable(nan)


def _reference_number(value: object) -> Tuple[str, Optional[float]]:
    if type(value) is float:    # finite and below 1e300 (docs/protocol.md); NaN is in no range
        return ('valid', value) if -1e300 < value < 1e300 else ('invalid', None)
    if type(value) is int:      # past 2**63 the parser may refuse (it does from 1e300): unsure
        return ('valid', float(value)) if abs(value) <= 2 ** 63 else ('unsure', None)
    return ('invalid', None)    # bool, str, list, dict


def reference_message(text: str) -> Tuple[str, Optional[tuple]]:
    """
    Say independently what a message must give: ('valid', result), ('invalid', None) or unsure.

    The result is what :meth:`Checker.parse_one` makes of parse_message's: the samples, each
    the six axes, Temp and the device time, and how many samples of a batch were refused.
    Written apart from the parser, on purpose; json.loads here may hit the recursion limit
    too: unsure then. NaN and Infinity refuse a lone sample, and only their sample in a batch.
    """
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError):
        return ('unsure', None)
    if type(obj) is dict and 'samples' in obj:
        obj = obj['samples']
        if type(obj) is not list:
            return ('invalid', None)
    elif type(obj) is not list:
        verdict, values = reference_sample(obj)
        return (verdict, ((values,), 0) if verdict == 'valid' else None)
    if not obj or len(obj) > MAX_BATCH:
        return ('invalid', None)
    samples = []
    refused = 0
    for item in obj:
        verdict, values = ('invalid', None) if type(item) is dict and 'samples' in item \
            else reference_sample(item)
        if verdict == 'unsure':
            return ('unsure', None)
        if verdict == 'valid':
            samples.append(values)
        else:
            refused += 1
    return ('valid', (tuple(samples), refused))


def reference_sample(obj: object) -> Tuple[str, Optional[tuple]]:
    """Say what one decoded sample must give: ('valid', values), ('invalid', None) or unsure."""
    if type(obj) is not dict:
        return ('invalid', None)
    if obj.get('accel') is None and obj.get('gyro') is None:
        return ('invalid', None)        # no IMU data: never an all-zero sample
    verdict = 'valid'
    values: List[Optional[float]] = []
    for key in ('accel', 'gyro'):
        vector = obj.get(key)
        if vector is None:
            values += [0.0, 0.0, 0.0]
            continue
        state, numbers = _reference_vector(vector)
        if state == 'invalid':
            return ('invalid', None)
        verdict = 'unsure' if state == 'unsure' else verdict
        values += numbers
    temp = obj.get('Temp')
    state, number = ('valid', None) if temp is None else _reference_number(temp)
    if state == 'invalid':
        return ('invalid', None)
    verdict = 'unsure' if state == 'unsure' else verdict
    values.append(number)
    stamp = obj.get('t')
    if stamp is not None and not (type(stamp) is int and 0 <= stamp < 1 << 64):
        return ('invalid', None)
    values.append(stamp)
    mag = obj.get('mag')
    if mag is None:
        values.append(None)
    else:                               # a field that is no vector is refused, not the sample
        state, numbers = _reference_vector(mag)
        verdict = 'unsure' if state == 'unsure' else verdict
        values.append(_comparable((math.nan,) * 3 if state == 'invalid' else tuple(numbers)))
    quaternion = obj.get('orientation')
    values.append(None if quaternion is None else _reference_orientation(quaternion))
    return (verdict, tuple(values) if verdict == 'valid' else None)


def import_targets(instrument: bool) -> Tuple[ModuleType, ModuleType]:
    """Import imu_bridge.framer and imu_bridge.imu_parser, instrumented for atheris if asked."""
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    if instrument:
        import atheris
        with atheris.instrument_imports(include=['imu_bridge']):
            from imu_bridge import framer, imu_parser
    else:
        from imu_bridge import framer, imu_parser
    if framer.DEFAULT_MAX_LINE_BYTES != DEFAULT_LIMIT:
        raise SystemExit(f'fuzz: DEFAULT_MAX_LINE_BYTES is now {framer.DEFAULT_MAX_LINE_BYTES}; '
                         f'update DEFAULT_LIMIT in {__file__}')
    if imu_parser.DEFAULT_MAX_BATCH_SAMPLES != MAX_BATCH:
        raise SystemExit(f'fuzz: DEFAULT_MAX_BATCH_SAMPLES is now '
                         f'{imu_parser.DEFAULT_MAX_BATCH_SAMPLES}; update MAX_BATCH in {__file__}')
    return framer, imu_parser


# -- seeds and dictionary -------------------------------------------------------------------------
def seeds() -> Dict[str, bytes]:
    """Return the seed corpus: device lines, good and broken, as fuzz inputs."""
    line = DEVICE_LINE + b'\n'
    good = {
        'device': encode_case(line * 3),
        'device-cut': encode_case(line * 2, lengths=[1, 7, 30, 0, 64]),
        'device-crlf': encode_case(DEVICE_LINE + b'\r\n' + DEVICE_LINE + b'\r\n'),
        'device-small-limit': encode_case(line + b'{"a":1}\n', small_limit=16, lengths=[5]),
        'partial-fields': encode_case(b'{"accel":{"x":1,"z":-2}}\n{"gyro":{"y":0.5},"Temp":null}'
                                      b'\n{}\n'),
        'split-object': encode_case(b'{"accel":{"x":0.1,\n"y":0.2},\n"Temp":20}\n',
                                    lengths=[3, 0, 11]),
        'reset': encode_case(b'{"accel":{"x":0.1,\n"y":0.2}}\n' + line, small_limit=48,
                             lengths=[9, 20], reset=True),
        'numbers': encode_case(b'{"accel":{"x":-0.0,"y":1e-3,"z":12345678901234567890},'
                               b'"Temp":9.99e299}\n'),
        'pretty': encode_case(b'{\r\n  "accel": {\r\n    "x": 0.1,\r\n    "y": 0.2\r\n  },\r\n'
                              b'  "gyro": {"x": 0, "y": 0, "z": 0},\r\n  "t": 12\r\n}\r\n',
                              lengths=[7, 1, 13]),
        'run-together': encode_case(DEVICE_LINE + DEVICE_LINE + b'\n', lengths=[50]),
        'batches': encode_case(b'[{"accel":{"x":1},"t":1},{"gyro":{"z":2},"t":2}]\n'
                               b'[ \n{"accel":{}}, {"Temp":3}, 5]\n'
                               b'{"samples":[{"accel":{"y":1}}]}\n[  12][I] boot\n'),
        'no-imu-data': encode_case(b'{"x":0,"y":0,"z":0}\n{"Temp":20,"t":5}\n{"accel":null}\n'),
        'mag-orientation': encode_case(
            b'{"accel":[0,0,9.8],"gyro":[0.1,null,0],"mag":[20,-3,-42],'
            b'"orientation":[1,0,0,0]}\n[{"gyro":{},"mag":{"z":-40},"orientation":'
            b'{"w":0.7,"x":0.7,"y":0,"z":0}},{"gyro":{},"orientation":{"real":1,"i":0,"j":0,'
            b'"k":0}}]\n'),
    }
    broken = {
        'nan': b'{"accel":{"x":NaN}}\n{"gyro":{"y":Infinity}}\n{"Temp":-Infinity}\n',
        'huge': b'{"accel":{"x":1e400}}\n{"Temp":' + b'9' * 400 + b'}\n',
        'bool': b'{"accel":{"x":true,"y":false}}\n{"Temp":true}\n',
        'strings': b'{"accel":{"x":"0.5"}}\n{"Temp":"41"}\n',
        'wrong-shapes': b'{"accel":[1,2]}\n{"gyro":5}\n{"accel":{"x":[1]}}\n[1,2]\n"x"\n'
                        b'{"gyro":{},"mag":"n"}\n{"gyro":{},"orientation":[0,0,0,0]}\n'
                        b'{"gyro":{},"orientation":{"w":1,"x":true}}\n',
        'garbage': b'\x00\xffnoise {"a":1} trailing\n}{\n{{{\n}}}\n\n \t\r\n',
        'utf8': b'{"Temp":1,"n":"\xc3\xa9"}\n{"n":"\xff\xfe"}\n{"\xed\xa0\x80":1}\n',
        'escapes': b'{"accel":{"\\u0078":1},"k":"\\ud800\\u0000"}\n',
        'nul': b'{"accel":{"x":1}\x00}\n\x00\x00{"a":1}\x00\n',
        'unclosed': b'{"accel":{"x":1}\n{"gyro":\n',
        'deep': b'{"a":' + b'[' * 3000 + b'}\n' + line,
    }
    corpus = dict(good)
    corpus.update({name: encode_case(data, small_limit=32, lengths=[2, 9])
                   for name, data in broken.items()})
    # Amplified first lines: 32,768-deep nesting as one MQTT payload, 8,192-deep as one line,
    # and 192 KiB with no newline (over the default limit), each followed by a good line.
    corpus['deep-array'] = encode_case(b'[\n' + line, amplify=0xFE)
    corpus['deep-object'] = encode_case(b'{"a":\n}\n' + line, amplify=0xFC)
    corpus['no-newline'] = encode_case(b'{"a":"xxxxxxxxxx\n' + line, amplify=0xFF,
                                       lengths=[200, 3])
    corpus['long-garbage'] = encode_case(b'\x00\xff-junk-\n' + line, amplify=0xFE)
    return {'seed-' + name: data for name, data in corpus.items()}


DICTIONARY = [b'"accel"', b'"gyro"', b'"Temp"', b'"mag"', b'"orientation"', b'"real"',
              b'"x"', b'"y"', b'"z"', b'{"x":', b'":', b'{',
              b'}', b'[', b']', b',', b':', b'"', b'\n', b'\r\n', b'\x00', b'\xff', b'\xc3\xa9',
              b'NaN', b'Infinity', b'-Infinity', b'1e400', b'-1e400', b'1e308', b'-0.0', b'true',
              b'false', b'null', b'"1.5"', b'\\u0000', b'\\ud800', b'\\"', b'9' * 40,
              b'0.037', b'-1.164', b'41.01', b'\xf0\xfe\xff']


_PLAIN = frozenset('abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 :,.-+{}[]')


def write_dictionary(path: str) -> None:
    """Write the JSON and device tokens in libFuzzer's dictionary format."""
    with open(path, 'w', encoding='ascii') as out:
        for number, token in enumerate(DICTIONARY):
            escaped = ''.join(chr(b) if chr(b) in _PLAIN else f'\\x{b:02x}' for b in token)
            out.write(f'token{number}="{escaped}"\n')


# -- the libFuzzer child --------------------------------------------------------------------------
def child_main(libfuzzer_args: List[str]) -> None:
    """Fuzz in this process; libFuzzer exits it (after a finding, or when the time is up)."""
    import atheris
    framer, parser = import_targets(instrument=True)
    skip = [s for s in os.environ.get(SKIP_ENV, '').split(',') if s]
    checker = Checker(framer, parser, skip=skip)

    def test_one_input(data: bytes) -> None:
        checker.check(decode_case(data))

    atheris.Setup([sys.argv[0]] + libfuzzer_args, test_one_input)
    atheris.Fuzz()


class ChildResult(NamedTuple):
    """What one libFuzzer run printed that matters."""

    inputs: int
    cov: Optional[int]
    ft: Optional[int]
    corpus: Optional[str]
    artifact: Optional[str]
    signature: Optional[str]
    detail: str
    returncode: int
    interrupted: bool


PROGRESS = re.compile(r'^#(\d+)\s+(INITED|NEW|REDUCE|pulse|DONE|RELOAD)\b(.*)$')
FIELD = re.compile(r'\b(cov|ft|corp): (\S+)')
EXECUTED = re.compile(r'^stat::number_of_executed_units:\s*(\d+)')
ARTIFACT = re.compile(r'Test unit written to (\S+)')
VIOLATION = re.compile(r'^FuzzViolation: \[([^\]]+)\] ?(.*)$')
UNCAUGHT = re.compile(r'^(\w[\w.]*): ?(.*)$')
LIBFUZZER_ERROR = re.compile(r'ERROR: libFuzzer: (timeout|out-of-memory|deadly signal)')


def run_child(args: List[str], skip: Sequence[str], log, echo: bool,
              wall_limit: float) -> ChildResult:
    """Run one libFuzzer child to its end and gather its figures and its finding, if any."""
    env = dict(os.environ, **{SKIP_ENV: ','.join(skip)})
    cmd = [sys.executable, os.path.abspath(__file__), '--child', '--'] + args
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                            cwd=ROOT)
    watchdog = threading.Timer(wall_limit, proc.kill)
    watchdog.start()
    inputs, last_progress = 0, 0
    fields: Dict[str, str] = {}
    artifact = signature = None
    detail = ''
    uncaught = interrupted = False
    try:
        while True:
            try:
                raw = proc.stdout.readline()
            except KeyboardInterrupt:   # the child got the SIGINT too: read its last figures
                interrupted = True
                continue
            if not raw:
                break
            text = raw.decode(errors='replace').rstrip('\n')
            log.write(text + '\n')
            if echo:
                print(text, flush=True)
            match = PROGRESS.match(text)
            if match:
                last_progress = int(match.group(1))
                fields.update(FIELD.findall(match.group(3)))
                continue
            match = EXECUTED.match(text)
            if match:
                inputs = int(match.group(1))
            match = ARTIFACT.search(text)
            if match:
                artifact = match.group(1)
            if text.strip() == '=== Uncaught Python exception: ===':
                uncaught = True
                continue
            if uncaught and signature is None:
                match = VIOLATION.match(text) or UNCAUGHT.match(text)
                if match and match.re is VIOLATION:
                    signature, detail = match.group(1), match.group(2)
                elif match:             # an exception of the harness itself
                    signature, detail = f'harness:{match.group(1)}', match.group(2)
            match = LIBFUZZER_ERROR.search(text)
            if match and signature is None:
                signature, detail = match.group(1).replace(' ', '-'), text.strip()
    finally:
        proc.wait()
        watchdog.cancel()
    if artifact is not None and signature is None:
        signature = 'crash'
    cov = int(fields['cov']) if 'cov' in fields else None
    ft = int(fields['ft']) if 'ft' in fields else None
    return ChildResult(inputs or last_progress, cov, ft, fields.get('corp'), artifact, signature,
                       detail, proc.returncode, interrupted)


# -- after fuzzing: coverage, minimising, replay --------------------------------------------------
def fails_with(checker: Checker, data: bytes, signature: str) -> bool:
    """Tell whether the input breaks the invariant named signature."""
    try:
        checker.check(decode_case(data))
    except FuzzViolation as violation:
        return violation.signature == signature
    return False


def minimise(data: bytes, signature: str, checker: Checker, seconds: float) -> bytes:
    """Remove chunks of the input, halving their size, as long as the same violation stays."""
    deadline = time.monotonic() + seconds
    size = max(1, len(data) // 2)
    while size >= 1 and time.monotonic() < deadline:
        start, progressed = 0, False
        while start < len(data) and time.monotonic() < deadline:
            candidate = data[:start] + data[start + size:]
            if fails_with(checker, candidate, signature):
                data, progressed = candidate, True
            else:
                start += size
        if not progressed:
            size //= 2
    return data


def describe(data: bytes) -> List[str]:
    """Say what an input decodes to, as a reproducer a reader can type in."""
    case = decode_case(data)
    reads = cut_reads(case.stream, case.lengths)
    return [f'input ({len(data)} bytes): {show(data, 300)}',
            f'LineFramer(max_line_bytes={case.small_limit}) and LineFramer() are fed '
            f'{len(case.stream)} bytes: {show(case.stream, 300)}',
            f'cut into {len(reads)} reads: {show(reads, 300)}']


def measure_coverage(corpus_dir: str) -> Optional[str]:
    """Replay the corpus under coverage.py; return the line and branch report of the targets."""
    if find_spec('coverage') is None:
        return None
    import coverage
    import io
    files = [os.path.join(ROOT, 'imu_bridge', name) for name in ('framer.py', 'imu_parser.py')]
    cov = coverage.Coverage(data_file=None, branch=True, include=files)
    cov.start()
    try:
        for module in ('imu_bridge.framer', 'imu_bridge.imu_parser'):
            sys.modules.pop(module, None)
        checker = Checker(*import_targets(instrument=False), only='')    # never raises
        for name in sorted(os.listdir(corpus_dir)):
            with open(os.path.join(corpus_dir, name), 'rb') as stream:
                checker.check(decode_case(stream.read()))
    finally:
        cov.stop()
    report = io.StringIO()
    cov.report(file=report, show_missing=True)
    return report.getvalue()


def replay(paths: Sequence[str]) -> int:
    """Check the given inputs without libFuzzer and say what each one breaks."""
    checker = Checker(*import_targets(instrument=False))
    broken = 0
    for path in paths:
        with open(path, 'rb') as stream:
            data = stream.read()
        print(f'{path}:')
        for text in describe(data):
            print('  ' + text)
        try:
            checker.check(decode_case(data))
            print('  all invariants hold')
        except FuzzViolation as violation:
            broken += 1
            print(f'  VIOLATION {violation}')
    return 1 if broken else 0


# -- main -----------------------------------------------------------------------------------------
def parse_args(argv: List[str]) -> Tuple[argparse.Namespace, List[str]]:
    """Split our options from the libFuzzer flags that follow ``--``."""
    extra: List[str] = []
    if '--' in argv:
        at = argv.index('--')
        argv, extra = argv[:at], argv[at + 1:]
    parser = argparse.ArgumentParser(
        description='Coverage-guided fuzzing of imu_bridge.framer and imu_bridge.imu_parser '
                    '(atheris). Flags after -- go to libFuzzer.')
    parser.add_argument('--seconds', type=int, default=60, help='fuzzing time (default 60)')
    parser.add_argument('--workdir', default=os.path.join(ROOT, 'build', 'fuzz'),
                        help='corpus, crashes and log (default build/fuzz, kept between runs)')
    parser.add_argument('--max-len', type=int, default=4096,
                        help='longest input libFuzzer makes (default 4096; the header can '
                             'amplify a stream to 192 KiB)')
    parser.add_argument('--minimise-seconds', type=float, default=60.0,
                        help='time to minimise each finding (default 60)')
    parser.add_argument('--quiet', action='store_true', help="do not echo libFuzzer's output")
    parser.add_argument('--replay', nargs='+', metavar='FILE',
                        help='check these inputs without fuzzing and say what they break')
    parser.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    opts = parser.parse_args(argv)
    if opts.seconds < 1:
        parser.error('--seconds must be at least 1')
    return opts, extra


def main(argv: Optional[List[str]] = None) -> int:
    """Fuzz for the chosen time and print what was run and found; 1 when something was found."""
    opts, extra = parse_args(sys.argv[1:] if argv is None else argv)
    if opts.child:
        child_main(extra)
        return 0
    if opts.replay:
        return replay(opts.replay)
    if find_spec('atheris') is None:
        print(f'fuzz: atheris is not installed for {sys.executable}; `make fuzz` installs '
              'requirements-fuzz.txt into .venv', file=sys.stderr)
        return 2
    from importlib.metadata import version
    corpus_dir = os.path.join(opts.workdir, 'corpus')
    crash_dir = os.path.join(opts.workdir, 'crashes')
    os.makedirs(corpus_dir, exist_ok=True)
    os.makedirs(crash_dir, exist_ok=True)
    for name, data in seeds().items():
        with open(os.path.join(corpus_dir, name), 'wb') as out:
            out.write(data)
    dict_path = os.path.join(opts.workdir, 'json.dict')
    write_dictionary(dict_path)
    log_path = os.path.join(opts.workdir, 'fuzz.log')

    started = time.monotonic()
    deadline = started + opts.seconds
    inputs, runs = 0, 0
    last: Optional[ChildResult] = None
    findings: List[ChildResult] = []
    with open(log_path, 'w', encoding='utf-8') as log:
        while True:
            remaining = int(deadline - time.monotonic())
            if remaining < 1:
                break
            args = [f'-max_total_time={remaining}', f'-max_len={opts.max_len}',
                    f'-dict={dict_path}', f'-artifact_prefix={crash_dir}/', '-timeout=30',
                    '-print_final_stats=1'] + extra + [corpus_dir]
            result = run_child(args, [f.signature for f in findings], log, not opts.quiet,
                               wall_limit=remaining + 120)
            runs += 1
            inputs += result.inputs
            last = result if result.cov is not None or last is None else last
            if result.interrupted:
                print('fuzz: interrupted', flush=True)
                break
            if result.signature is None:
                if result.returncode != 0:
                    findings.append(result._replace(signature=f'exit-{result.returncode}'))
                break
            print(f'fuzz: found [{result.signature}] {result.detail}', flush=True)
            if any(f.signature == result.signature for f in findings) or len(findings) >= 20:
                break       # cannot be skipped (timeout, crash of libFuzzer): stop here
            findings.append(result)
    elapsed = time.monotonic() - started

    print('\n=== fuzz summary ===')
    print(f'fuzzed {elapsed:.0f} s in {runs} libFuzzer run(s) (atheris {version("atheris")}, '
          f'Python {sys.version.split()[0]}); log: {log_path}')
    print(f'inputs executed: {inputs} ({inputs / max(elapsed, 1e-9):.0f}/s)')
    if last is not None:
        print(f'libFuzzer coverage: cov {last.cov} edges, ft {last.ft} features, corpus '
              f'{last.corpus} (inputs/size) in {corpus_dir}')
    report = measure_coverage(corpus_dir)
    if report:
        print('line and branch coverage of the corpus (coverage.py):')
        print(report.rstrip())
    if not findings:
        print('findings: none (every invariant held for every input)')
        return 0
    modules = import_targets(instrument=False)
    print(f'findings: {len(findings)}')
    for number, finding in enumerate(findings, 1):
        print(f'\n[{number}] {finding.signature}: {finding.detail}')
        if finding.artifact is None or not os.path.exists(finding.artifact):
            print('  no input was written')
            continue
        with open(finding.artifact, 'rb') as stream:
            data = stream.read()
        checker = Checker(*modules, only=finding.signature)
        if fails_with(checker, data, finding.signature):
            small = minimise(data, finding.signature, checker, opts.minimise_seconds)
            path = os.path.join(crash_dir, f'min-{finding.signature.replace(":", "-")}')
            with open(path, 'wb') as out:
                out.write(small)
            print(f'  minimised from {len(data)} to {len(small)} bytes: {path}')
        else:
            small, path = data, finding.artifact
            print(f'  does not reproduce in-process (timeout or crash?): {path}')
        for text in describe(small):
            print('  ' + text)
        print(f'  replay: {sys.executable} test/fuzz_framer_parser.py --replay {path}')
    return 1


if __name__ == '__main__':
    sys.exit(main())
