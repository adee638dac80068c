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

"""The reassembly buffer: table-driven cases, then properties over any cut of the stream."""

from hypothesis import given, settings, strategies as st
from imu_bridge.framer import LineFramer
import pytest

CASES = [
    ('one line', [b'{"a":1}\n'], [b'{"a":1}']),
    ('two in one read', [b'{"a":1}\n{"b":2}\n'], [b'{"a":1}', b'{"b":2}']),
    ('fragments', [b'{"a"', b':1', b'}\n'], [b'{"a":1}']),
    ('garbage before {', [b'\x00\xffnoise {"a":1}\n'], [b'{"a":1}']),
    ('garbage after }', [b'{"a":1} trailing\n'], [b'{"a":1}']),
    ('CRLF', [b'{"a":1}\r\n{"b":2}\r\n'], [b'{"a":1}', b'{"b":2}']),
    ('line without } kept', [b'{"a":\n', b'1}\n'], [b'{"a":\n1}']),
    ('late } in next read', [b'{"a":1', b'}\n'], [b'{"a":1}']),
    ('no newline yet', [b'{"a":1}'], []),
    ('blank lines', [b'\n\n  \n{"a":1}\n'], [b'{"a":1}']),
    ('only garbage', [b'hello world\n'], []),
    ('nested braces', [b'{"a":{"b":{"c":1}}}\n'], [b'{"a":{"b":{"c":1}}}']),
    ('a batch', [b'[{"a":1},{"b":2}]\n'], [b'[{"a":1},{"b":2}]']),
    ('a batch with spaces', [b'noise [ \t{"a":1} ] tail\n'], [b'[ \t{"a":1} ]']),
    ('a batch in fragments', [b'[{"a"', b':1},', b'{"b":2}]\n'], [b'[{"a":1},{"b":2}]']),
    ('a batch over two lines', [b'[{"a":1},\n', b'{"b":2}]\n'], [b'[{"a":1},\n{"b":2}]']),
    ('a batch lacking ] kept', [b'[{"a":1}\n', b']\n'], [b'[{"a":1}\n]']),
    ('log line with brackets', [b'[  1234][I][main.cpp:12] boot\n{"a":1}\n'], [b'{"a":1}']),
    ('brackets before an object', [b'[W] x {"a":1}\n'], [b'{"a":1}']),
    ('an object holding an array', [b'{"samples":[{"a":1}]}\n'], [b'{"samples":[{"a":1}]}']),
    ('an empty batch is garbage', [b'[]\n{"a":1}\n'], [b'{"a":1}']),
]


@pytest.mark.parametrize('name, reads, expected', CASES, ids=[c[0] for c in CASES])
def test_cases(name, reads, expected):
    framer = LineFramer()
    out = []
    for data in reads:
        out += framer.feed(data)
    assert out == expected


def test_garbage_is_counted():
    framer = LineFramer()
    framer.feed(b'xyz{"a":1}\nhello\n')
    assert framer.bytes_discarded == len(b'xyz') + len(b'hello')


def test_overflow_is_bounded_counted_and_recovers():
    framer = LineFramer(max_line_bytes=100)
    for _ in range(1000):
        assert framer.feed(b'{' + b'x' * 50) == []
        assert framer.buffered <= 100
    assert framer.overflows == 1
    assert framer.feed(b'junk}\n{"ok":1}\n') == [b'{"ok":1}']
    assert framer.buffered == 0


def test_overlong_complete_line_is_dropped():
    framer = LineFramer(max_line_bytes=64)
    assert framer.feed(b'{"a":"' + b'y' * 100 + b'"}\n{"b":2}\n') == [b'{"b":2}']
    assert framer.overflows == 1


def test_reset_forgets_partial_message():
    framer = LineFramer()
    framer.feed(b'{"a":')
    framer.reset()
    assert framer.buffered == 0
    assert framer.feed(b'{"b":2}\n') == [b'{"b":2}']


# -- properties ---------------------------------------------------------------------------------
messages = st.builds(lambda k, v: b'{"%s":%d}' % (k.encode(), v),
                     st.text('abcxyz', min_size=1, max_size=8), st.integers(-10**6, 10**6))
# Garbage has no braces, and does not end in a '[' (which before a '{' opens a batch).
garbage = st.binary(max_size=40).map(
    lambda b: b.replace(b'{', b'').replace(b'}', b'')).map(
    lambda b: b + b'x' if b.rstrip(b' \t\r\n\x00\x0b\x0c').endswith(b'[') else b)
batches = st.lists(messages, min_size=1, max_size=5).map(lambda ms: b'[' + b','.join(ms) + b']')
pieces = st.one_of(messages.map(lambda m: m + b'\n'), garbage,
                   st.sampled_from([b'\n', b'\r\n', b'\x00', b'{', b'}', b'{"a":', b'1}\n']))


def feed_all(framer, stream, cuts):
    out = []
    start = 0
    for cut in sorted(set(cuts)) + [len(stream)]:
        out += framer.feed(stream[start:cut])
        start = cut
    return out


@settings(max_examples=300, deadline=None)
@given(st.lists(pieces, max_size=30), st.data(), st.sampled_from([16, 64, 65536]))
def test_any_cut_gives_the_same_messages(parts, data, limit):
    stream = b''.join(parts)
    cuts = data.draw(st.lists(st.integers(0, len(stream)), max_size=20))
    whole = LineFramer(limit)
    expected = whole.feed(stream)
    cut = LineFramer(limit)
    got = []
    start = 0
    for point in sorted(set(cuts)) + [len(stream)]:
        got += cut.feed(stream[start:point])
        assert cut.buffered <= limit
        start = point
    assert got == expected
    assert cut.overflows == whole.overflows


def survive_garbage_and_cuts(msgs, noise, data):
    parts = []
    for i, msg in enumerate(msgs):
        parts.append(noise[i] if i < len(noise) else b'')
        parts.append(msg + b'\n')
    stream = b''.join(parts)
    cuts = data.draw(st.lists(st.integers(0, len(stream)), max_size=30))
    assert feed_all(LineFramer(), stream, cuts) == msgs


@settings(max_examples=200, deadline=None)
@given(st.lists(messages, min_size=1, max_size=20), st.lists(garbage, max_size=20), st.data())
def test_messages_survive_garbage_lines_and_cuts(msgs, noise, data):
    survive_garbage_and_cuts(msgs, noise, data)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(messages, batches), min_size=1, max_size=20),
       st.lists(garbage, max_size=20), st.data())
def test_batches_and_objects_survive_garbage_and_cuts(msgs, noise, data):
    survive_garbage_and_cuts(msgs, noise, data)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=20))
def test_never_raises_and_stays_bounded(reads):
    framer = LineFramer(max_line_bytes=128)
    for data in reads:
        for line in framer.feed(data):
            assert (line.startswith(b'{') and line.endswith(b'}')
                    or line.startswith(b'[') and line.endswith(b']'))
            assert len(line) <= 128
        assert framer.buffered <= 128
