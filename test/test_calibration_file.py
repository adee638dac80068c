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

"""The calibration file: round trips, atomic writes, and every way a file can be wrong."""

import errno
import math
import os
import stat
import textwrap

from hypothesis import example, given, settings, strategies as st
from imu_bridge import calibration_file
from imu_bridge.calibration_file import (axes_refusal, CalibrationFileError,
                                         format_calibration, parse_calibration,
                                         read_calibration, StoredCalibration,
                                         write_calibration)
from imu_bridge.gyro_bias import CALIBRATION_ACCEL_TOLERANCE, STANDARD_GRAVITY
import pytest

GOOD = StoredCalibration((0.01234, -0.00456, 0.00089), 1778312171.123456, 300,
                         (0.0011, 0.0012, 0.001), 'imu_link', ('+x', '-y', '-z'), 9.79)

finite = st.floats(allow_nan=False, allow_infinity=False)
vectors = st.tuples(finite, finite, finite)
calibrations = st.builds(
    StoredCalibration, vectors,
    st.none() | st.floats(0.0, 4e9),
    st.none() | st.integers(0, 10 ** 12),
    st.none() | st.tuples(*[st.floats(0.0, 1e300)] * 3),
    st.none() | st.text(st.characters(blacklist_categories=('Cs',)), max_size=40),
    st.none() | st.tuples(st.permutations('xyz'), st.tuples(*[st.sampled_from('+-')] * 3)).map(
        lambda drawn: tuple(sign + name for sign, name in zip(drawn[1], drawn[0]))),
    # gravity: what a calibration accepts, within its accel tolerance of standard gravity.
    st.none() | st.floats(STANDARD_GRAVITY - CALIBRATION_ACCEL_TOLERANCE,
                          STANDARD_GRAVITY + CALIBRATION_ACCEL_TOLERANCE))


def same(a: StoredCalibration, b: StoredCalibration) -> bool:
    """Equal, with the time to the microsecond (ISO 8601 as written)."""
    if (a.calibrated_at is None) != (b.calibrated_at is None):
        return False
    if a.calibrated_at is not None and abs(a.calibrated_at - b.calibrated_at) > 1e-6:
        return False
    return a._replace(calibrated_at=None) == b._replace(calibrated_at=None)


def listing(directory) -> list:
    return sorted(os.listdir(directory))


@settings(max_examples=300, deadline=None)
@given(calibrations)
@example(StoredCalibration((0.0, 0.0, 0.0), frame_id='\x85'))        # YAML line breaks
@example(StoredCalibration((0.0, 0.0, 0.0), frame_id='a\u2028b\u2029'))
@example(StoredCalibration((0.0, 0.0, 0.0), frame_id=' \ufeff\x00\ttrail \r\n'))
@example(StoredCalibration((0.0, 0.0, 0.0), frame_id='imu_link: {x}  # not a comment'))
@example(StoredCalibration((5e-324, -1.7976931348623157e308, 1e-5), 0.0, 0, (0.0, 0.0, 0.0), ''))
def test_text_round_trip_is_exact(calibration):
    back = parse_calibration(format_calibration(calibration))
    assert same(back, calibration), (back, calibration)
    assert all(type(v) is float for v in back.gyro_bias)


def test_file_round_trip(tmp_path):
    path = tmp_path / 'gyro_bias.yaml'
    write_calibration(path, GOOD)
    assert same(read_calibration(path), GOOD)
    assert listing(tmp_path) == ['gyro_bias.yaml']
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o644
    minimal = StoredCalibration((0.0, -0.0, 1e-300))
    write_calibration(str(path), minimal)                     # str or PathLike, replacing
    assert read_calibration(str(path)) == minimal


def test_the_documented_example_reads_as_documented():
    doc = calibration_file.__doc__
    example = textwrap.dedent(doc.split('::\n\n', 1)[1].split('\n\n', 1)[0])
    assert example.startswith(calibration_file.HEADER)
    assert same(parse_calibration(example), GOOD)
    for key in ('gyro_bias', 'calibrated_at', 'samples', 'gyro_stddev', 'frame_id', 'format',
                'axes', 'gravity'):
        assert f'``{key}``' in doc                        # each key is explained


def test_written_text_is_the_documented_format():
    text = format_calibration(GOOD)
    assert text.splitlines() == [
        calibration_file.HEADER.rstrip('\n'),
        'format: 1',
        'gyro_bias: [0.01234, -0.00456, 0.00089]',
        "calibrated_at: '2026-05-09T07:36:11.123456+00:00'",
        'samples: 300',
        'gyro_stddev: [0.0011, 0.0012, 0.001]',
        'frame_id: imu_link',
        'axes: [+x, -y, -z]',
        'gravity: 9.79',
    ]


@pytest.mark.parametrize('text, expected', [
    ('gyro_bias: [1, 2, 3]\n', StoredCalibration((1.0, 2.0, 3.0))),
    ('gyro_bias: [0.1, 0.2, 0.3]\ncalibrated_at: 1700000000\n',
     StoredCalibration((0.1, 0.2, 0.3), 1700000000.0)),
    ('gyro_bias: [0, 0, 0]\ncalibrated_at: 2026-01-01T00:00:00Z\n',
     StoredCalibration((0.0, 0.0, 0.0), 1767225600.0)),
    ('gyro_bias: [0, 0, 0]\ncalibrated_at: 2026-01-01 02:00:00+02:00\n',
     StoredCalibration((0.0, 0.0, 0.0), 1767225600.0)),
    ("gyro_bias: [0, 0, 0]\ncalibrated_at: '2026-01-01T00:00:00'\n",     # no zone: UTC
     StoredCalibration((0.0, 0.0, 0.0), 1767225600.0)),
    ('gyro_bias: [0, 0, 0]\ncalibrated_at: 2026-01-01\n',
     StoredCalibration((0.0, 0.0, 0.0), 1767225600.0)),
    ('gyro_bias:\n- 0.5\n- -0.5\n- 0\nsamples: 0\nfuture_key: {any: thing}\n',
     StoredCalibration((0.5, -0.5, 0.0), None, 0)),
    # PyYAML reads an exponent without a dot as text: float() reads it as people mean it.
    ('gyro_bias: [1e-3, -2E-4, 0]\ngyro_stddev: [1e-3, 1e-3, "0.002"]\n',
     StoredCalibration((0.001, -0.0002, 0.0), gyro_stddev=(0.001, 0.001, 0.002))),
    ('format: 1\ngyro_bias: [0, 0, 0]\ncalibrated_at: null\nframe_id: null\n',
     StoredCalibration((0.0, 0.0, 0.0))),
    ('gyro_bias: [0, 0, 0]\naxes: [y, "-X", +z]\ngravity: 9.9\n',
     StoredCalibration((0.0, 0.0, 0.0), axes=('+y', '-x', '+z'), gravity=9.9)),
])
def test_hand_written_files_read(text, expected):
    assert parse_calibration(text) == expected


@pytest.mark.parametrize('stored, current, refused', [
    (('+x', '+y', '+z'), ['x', 'y', 'z'], False),
    (('+x', '-y', '-z'), ['+x', '-y', '-z'], False),
    (('+x', '-y', '-z'), ['x', ' -Y', '-z'], False),
    (('+x', '-y', '-z'), ['x', 'y', 'z'], True),        # turned over since: signs differ
    (('+y', '+x', '-z'), ['x', 'y', '-z'], True),       # axes swapped
    (None, ['x', 'y', 'z'], False),                     # an old file: the identity, as before
    (None, ['+x', '+y', '+z'], False),
    (None, ['x', '-y', '-z'], True),                    # an old file, a mapping: cannot tell
])
def test_a_bias_is_used_only_under_the_axes_it_was_taken_with(stored, current, refused):
    reason = axes_refusal(stored, current)
    assert bool(reason) == refused
    if refused:
        shown = '[' + ', '.join(('+' + a.strip().lower()).replace('+-', '-').replace('++', '+')
                                for a in current) + ']'
        assert shown in reason, reason
        assert (stored is None and 'has no axes' in reason) or f'[{", ".join(stored)}]' in reason


def test_missing_file_is_none(tmp_path):
    assert read_calibration(tmp_path / 'absent.yaml') is None
    assert read_calibration(tmp_path / 'no' / 'such' / 'dir.yaml') is None


CORRUPT = [
    ('not yaml', b'gyro_bias: [1, 2\n', 'not valid YAML'),
    ('tab indentation', b'a:\n\tb: 1\n', 'not valid YAML'),
    ('empty', b'', 'is empty'),
    ('only a comment', b'# nothing\n', 'is empty'),
    ('a list', b'- 1\n- 2\n', 'mapping'),
    ('a number', b'42\n', 'mapping'),
    ('no bias', b'samples: 3\n', 'has no gyro_bias'),
    ('two values', b'gyro_bias: [1, 2]\n', 'gyro_bias must be 3 finite numbers'),
    ('four values', b'gyro_bias: [1, 2, 3, 4]\n', 'gyro_bias must be 3'),
    ('a mapping', b'gyro_bias: {x: 1, y: 2, z: 3}\n', 'gyro_bias must be 3'),
    ('text', b'gyro_bias: [a, b, c]\n', 'gyro_bias must be 3'),
    ('text nan', b'gyro_bias: [nan, "inf", 0]\n', 'gyro_bias must be 3 finite'),
    ('bool', b'gyro_bias: [true, 0, 0]\n', 'gyro_bias must be 3'),
    ('null bias', b'gyro_bias:\n', 'gyro_bias must be 3'),
    ('nan', b'gyro_bias: [.nan, 0, 0]\n', 'gyro_bias must be 3 finite'),
    ('inf', b'gyro_bias: [0, .inf, 0]\n', 'gyro_bias must be 3 finite'),
    ('-inf', b'gyro_bias: [0, 0, -.Inf]\n', 'gyro_bias must be 3 finite'),
    ('overflow', b'gyro_bias: [1e999, 0, 0]\n', 'gyro_bias must be 3 finite'),
    ('huge int', b'gyro_bias: [1' + b'0' * 400 + b', 0, 0]\n', 'gyro_bias must be 3 finite'),
    ('stddev nan', b'gyro_bias: [0, 0, 0]\ngyro_stddev: [.nan, 0, 0]\n', 'gyro_stddev'),
    ('stddev < 0', b'gyro_bias: [0, 0, 0]\ngyro_stddev: [-1, 0, 0]\n', 'negative'),
    ('samples float', b'gyro_bias: [0, 0, 0]\nsamples: 3.5\n', 'samples'),
    ('samples < 0', b'gyro_bias: [0, 0, 0]\nsamples: -1\n', 'samples'),
    ('samples bool', b'gyro_bias: [0, 0, 0]\nsamples: yes\n', 'samples'),
    ('time text', b'gyro_bias: [0, 0, 0]\ncalibrated_at: yesterday\n', 'calibrated_at'),
    ('time nan', b'gyro_bias: [0, 0, 0]\ncalibrated_at: .nan\n', 'calibrated_at'),
    ('time < 1970', b'gyro_bias: [0, 0, 0]\ncalibrated_at: -5\n', 'calibrated_at'),
    ('time list', b'gyro_bias: [0, 0, 0]\ncalibrated_at: [1]\n', 'calibrated_at'),
    ('bad date', b'gyro_bias: [0, 0, 0]\ncalibrated_at: 2026-02-30T00:00:00Z\n',
     'not valid YAML'),
    ('frame number', b'gyro_bias: [0, 0, 0]\nframe_id: 7\n', 'frame_id'),
    ('axes twice', b'gyro_bias: [0, 0, 0]\naxes: [x, -x, z]\n', 'axes must name'),
    ('axes two', b'gyro_bias: [0, 0, 0]\naxes: [x, y]\n', 'axes must name'),
    ('axes bool', b'gyro_bias: [0, 0, 0]\naxes: [x, true, z]\n', 'axes must name'),
    ('axes text', b'gyro_bias: [0, 0, 0]\naxes: xyz\n', 'axes must name'),
    ('gravity 0', b'gyro_bias: [0, 0, 0]\ngravity: 0\n', 'gravity must be'),
    ('gravity nan', b'gyro_bias: [0, 0, 0]\ngravity: .nan\n', 'gravity must be'),
    ('gravity huge', b'gyro_bias: [0, 0, 0]\ngravity: 1e200\n', 'more than 1 from standard'),
    ('gravity in g', b'gyro_bias: [0, 0, 0]\ngravity: 1\n', 'about 1 g: it must be in m/s^2'),
    ('gravity far', b'gyro_bias: [0, 0, 0]\ngravity: 11.0\n', 'not an accelerometer at rest'),
    ('newer format', b'format: 2\ngyro_bias: [0, 0, 0]\n', 'format 2'),
    ('format bool', b'format: true\ngyro_bias: [0, 0, 0]\n', 'format True'),
    ('not utf-8', b'gyro_bias: [0, 0, 0]\nframe_id: \xff\xfe\n', 'not UTF-8'),
    ('binary', bytes(range(256)), 'not UTF-8'),
    ('python tag', b'gyro_bias: !!python/object/apply:os.system [echo hi]\n', 'not valid YAML'),
    ('deep', b'[' * 20000 + b']' * 20000, 'nesting depth'),
]


@pytest.mark.parametrize('name, data, detail', CORRUPT, ids=[c[0] for c in CORRUPT])
def test_corrupt_file_names_the_path(tmp_path, name, data, detail):
    path = tmp_path / 'gyro_bias.yaml'
    path.write_bytes(data)
    with pytest.raises(CalibrationFileError) as info:
        read_calibration(path)
    assert str(info.value).startswith(f'calibration file {path}: ')
    assert detail in info.value.detail
    assert info.value.path == str(path)


def test_a_billion_laughs_file_is_refused_with_a_short_preview(tmp_path):
    """
    Nested aliases: about 550 bytes that hold 9 ** 9 entries, a repr() of gigabytes.

    Before the preview was bounded, building it hung configure (this test did not end).
    """
    lines = ['l0: &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]']
    for level in range(1, 9):
        lines.append(f'l{level}: &l{level} [' + ', '.join([f'*l{level - 1}'] * 9) + ']')
    lines.append('gyro_bias: [*l8, *l8, *l8]')
    path = tmp_path / 'gyro_bias.yaml'
    path.write_text('\n'.join(lines) + '\n')
    assert path.stat().st_size < 600
    with pytest.raises(CalibrationFileError, match='gyro_bias must be 3 finite') as info:
        read_calibration(path)
    assert len(str(info.value)) < len(str(path)) + 200


def test_too_large_a_file(tmp_path):
    path = tmp_path / 'gyro_bias.yaml'
    path.write_bytes(b'gyro_bias: [0, 0, 0]\n' + b'#' * calibration_file.MAX_FILE_BYTES)
    with pytest.raises(CalibrationFileError, match='larger than'):
        read_calibration(path)


def test_a_directory_or_a_fifo_is_refused_without_blocking(tmp_path):
    with pytest.raises(CalibrationFileError, match='is a directory'):
        read_calibration(tmp_path)
    fifo = tmp_path / 'fifo'
    os.mkfifo(fifo)
    with pytest.raises(CalibrationFileError, match=f'{fifo}: is not a regular file'):
        read_calibration(fifo)
    with pytest.raises(CalibrationFileError, match='not a regular file'):
        read_calibration('/dev/zero')


def test_a_path_through_a_file_is_refused(tmp_path):
    (tmp_path / 'plain').write_text('x')
    with pytest.raises(CalibrationFileError, match='cannot be read'):
        read_calibration(tmp_path / 'plain' / 'gyro_bias.yaml')


@pytest.mark.skipif(os.geteuid() == 0, reason='root reads any file')
def test_unreadable_file(tmp_path):
    path = tmp_path / 'gyro_bias.yaml'
    write_calibration(path, GOOD)
    path.chmod(0)
    with pytest.raises(CalibrationFileError, match='cannot be read'):
        read_calibration(path)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300) | st.text(st.sampled_from('gyro_bias:[]{}, -.0123e\n\t#&*!|>\'"'),
                                         max_size=300))
def test_any_content_reads_or_raises_the_one_error(data):
    try:
        result = parse_calibration(data, 'fuzz.yaml')
    except CalibrationFileError as exc:
        assert str(exc).startswith('calibration file fuzz.yaml: ')
    else:
        assert all(math.isfinite(v) for v in result.gyro_bias)


# --- writing: all of the new file, or the old one untouched ----------------------------------

@pytest.fixture
def old_file(tmp_path):
    path = tmp_path / 'gyro_bias.yaml'
    write_calibration(path, StoredCalibration((1.0, 2.0, 3.0), 1.0, 1))
    return path, path.read_bytes()


def fail_with(errno_code):
    def fail(*args, **kwargs):
        raise OSError(errno_code, os.strerror(errno_code))
    return fail


@pytest.mark.parametrize('step', ['write', 'fsync', 'replace'])
def test_a_failed_write_leaves_the_old_file_and_no_temporary(monkeypatch, old_file, step):
    path, before = old_file
    monkeypatch.setattr(os, step, fail_with(errno.ENOSPC))
    with pytest.raises(CalibrationFileError) as info:
        write_calibration(path, GOOD)
    monkeypatch.undo()
    assert str(info.value).startswith(f'calibration file {path}: cannot be written')
    assert 'No space left on device' in str(info.value)
    assert path.read_bytes() == before
    assert listing(path.parent) == ['gyro_bias.yaml']


def test_a_write_cut_half_way_leaves_the_old_file(monkeypatch, old_file):
    path, before = old_file
    real_write = os.write

    def half_then_fail(fd, data):
        if len(data) > 10:
            return real_write(fd, bytes(data[:len(data) // 2]))
        raise OSError(errno.EIO, os.strerror(errno.EIO))
    monkeypatch.setattr(os, 'write', half_then_fail)
    with pytest.raises(CalibrationFileError, match='Input/output error'):
        write_calibration(path, GOOD)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert listing(path.parent) == ['gyro_bias.yaml']


def test_an_interrupt_leaves_no_temporary(monkeypatch, old_file):
    path, before = old_file

    def interrupted(fd):
        raise KeyboardInterrupt
    monkeypatch.setattr(os, 'fsync', interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_calibration(path, GOOD)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert listing(path.parent) == ['gyro_bias.yaml']


def test_the_data_is_on_disk_before_the_rename_in_the_same_directory(monkeypatch, tmp_path):
    path = tmp_path / 'gyro_bias.yaml'
    calls = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        calls.append(('fsync', os.readlink(f'/proc/self/fd/{fd}')))
        real_fsync(fd)

    def replace(src, dst):
        calls.append(('replace', src, dst))
        assert parse_calibration(open(src, 'rb').read()) == GOOD._replace(
            calibrated_at=parse_calibration(open(src, 'rb').read()).calibrated_at)
        real_replace(src, dst)
    monkeypatch.setattr(os, 'fsync', fsync)
    monkeypatch.setattr(os, 'replace', replace)
    write_calibration(path, GOOD)
    monkeypatch.undo()
    temporary = calls[1][1]
    assert calls[0] == ('fsync', temporary)             # the file's data first
    assert calls[1] == ('replace', temporary, str(path))
    assert os.path.dirname(temporary) == str(tmp_path)
    assert calls[2] == ('fsync', str(tmp_path))         # then the directory entry
    assert same(read_calibration(path), GOOD)


def test_a_directory_nobody_may_write_to(tmp_path):
    """/proc refuses new files even to root: a real unwritable directory, not a simulation."""
    path = '/proc/imu_bridge_gyro_bias.yaml'
    with pytest.raises(CalibrationFileError, match=f'calibration file {path}: cannot be written'):
        write_calibration(path, GOOD)
    assert not os.path.exists(path)


@pytest.mark.skipif(os.geteuid() == 0, reason='root writes into any directory')
def test_a_read_only_directory(old_file):
    path, before = old_file
    path.parent.chmod(0o555)
    try:
        with pytest.raises(CalibrationFileError, match='Permission denied'):
            write_calibration(path, GOOD)
    finally:
        path.parent.chmod(0o755)
    assert path.read_bytes() == before
    assert listing(path.parent) == ['gyro_bias.yaml']


def test_a_missing_directory_is_not_created(tmp_path):
    path = tmp_path / 'missing' / 'gyro_bias.yaml'
    with pytest.raises(CalibrationFileError, match=f'{path}: cannot be written'):
        write_calibration(path, GOOD)
    assert listing(tmp_path) == []


def test_a_directory_in_the_way_is_left_alone(tmp_path):
    path = tmp_path / 'gyro_bias.yaml'
    path.mkdir()
    with pytest.raises(CalibrationFileError, match='cannot be written'):
        write_calibration(path, GOOD)
    assert path.is_dir()
    assert listing(tmp_path) == ['gyro_bias.yaml']


def test_a_replaced_file_keeps_its_mode(old_file):
    path, _ = old_file
    path.chmod(0o640)
    write_calibration(path, GOOD)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o640


def test_writing_through_a_link_replaces_the_target(tmp_path):
    (tmp_path / 'store').mkdir()
    target = tmp_path / 'store' / 'gyro_bias.yaml'
    link = tmp_path / 'gyro_bias.yaml'
    link.symlink_to(target)
    write_calibration(link, GOOD)
    assert link.is_symlink()
    assert same(read_calibration(target), GOOD)
    assert listing(tmp_path / 'store') == ['gyro_bias.yaml']


@pytest.mark.parametrize('calibration', [
    StoredCalibration((math.nan, 0.0, 0.0)),
    StoredCalibration((0.0, math.inf, 0.0)),
    StoredCalibration((0.0, 0.0)),
    StoredCalibration((0.0, 0.0, 0.0), calibrated_at=math.nan),
    StoredCalibration((0.0, 0.0, 0.0), calibrated_at=-1.0),
    StoredCalibration((0.0, 0.0, 0.0), samples=-1),
    StoredCalibration((0.0, 0.0, 0.0), samples=2.0),
    StoredCalibration((0.0, 0.0, 0.0), gyro_stddev=(-1.0, 0.0, 0.0)),
    StoredCalibration((0.0, 0.0, 0.0), frame_id=7),
    StoredCalibration((0.0, 0.0, 0.0), axes=('x', 'x', 'z')),
    StoredCalibration((0.0, 0.0, 0.0), gravity=-9.8),
    StoredCalibration((0.0, 0.0, 0.0), gravity=math.inf),
])
def test_values_that_do_not_fit_are_refused_before_writing(tmp_path, calibration):
    path = tmp_path / 'gyro_bias.yaml'
    with pytest.raises(ValueError):
        write_calibration(path, calibration)
    assert listing(tmp_path) == []


def test_gravity_is_judged_by_the_accel_tolerance_a_calibration_applied():
    text = 'gyro_bias: [0, 0, 0]\ngravity: 11.5\n'
    assert parse_calibration(text, accel_tolerance=2.0).gravity == 11.5
    with pytest.raises(CalibrationFileError):
        parse_calibration(text)                          # the default tolerance, 1 m/s^2
    assert parse_calibration('gyro_bias: [0, 0, 0]\ngravity: 8.9\n').gravity == 8.9
