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
Keep a gyro calibration in a YAML file (``calibration.file``) across restarts.

The file, as written after a successful calibration::

    # Gyro bias of an imu_bridge node: written after ~/calibrate, read at configure.
    format: 1
    gyro_bias: [0.01234, -0.00456, 0.00089]
    calibrated_at: '2026-05-09T07:36:11.123456+00:00'
    samples: 300
    gyro_stddev: [0.0011, 0.0012, 0.001]
    frame_id: imu_link
    axes: [+x, -y, -z]
    gravity: 9.79

- ``gyro_bias`` (required): rad/s, x y z of the published frame (after units and axes), the
  bias subtracted from every ``angular_velocity``.
- ``calibrated_at``: when, as an ISO 8601 time (without a zone: UTC; a date: its midnight)
  or as unix seconds.
- ``samples``: how many samples the bias is the mean of.
- ``gyro_stddev``: rad/s per axis, the gyro's standard deviation during the calibration.
- ``frame_id``: the frame the bias belongs to (a node can warn when it is not its own).
- ``axes``: the ``axes`` mapping the bias was measured under, each entry with its sign. The
  bias is in published axes, so it belongs to that mapping: :func:`axes_refusal` says why a
  node with another mapping must not use it. A file without ``axes`` (written before they were
  kept, or by hand) belongs to the identity mapping ``[+x, +y, +z]``, the default.
- ``gravity``: m/s^2, the norm of the mean acceleration during the calibration: the
  accelerometer's own g, which the bias tracker compares samples with. Like a calibration, a
  file refuses one farther from standard gravity than the accel tolerance (``1`` written in g,
  say, or ``1e200``, which would leave the tracker nothing or overflow it).
- ``format``: 1; a file without it is read as format 1 (a hand-written one, say).

A vector's entry may also be a text that Python's ``float()`` reads as a finite number: PyYAML
reads an exponent without a dot (``1e-3``) as text, and a hand-written file may well have one.
Other keys are ignored, so a later version may add some. A missing file is normal
(:func:`read_calibration` returns None); anything else that is not such a file raises
:class:`CalibrationFileError` naming the path, the one error a caller has to catch.

A write never leaves a partial file: the text goes to a temporary file in the same directory
(so the rename cannot cross file systems), is flushed to the disk (``fsync``), and replaces the
old file in one ``os.replace``; on any failure the temporary file is removed and the old file is
untouched.
"""

import datetime
import math
import os
import reprlib
import stat
import tempfile
from typing import NamedTuple, Optional, Tuple, Union

import yaml

from .gyro_bias import CALIBRATION_ACCEL_TOLERANCE, STANDARD_GRAVITY

Vector = Tuple[float, float, float]
PathLike = Union[str, 'os.PathLike[str]']
FORMAT = 1
MAX_FILE_BYTES = 64 * 1024      # a calibration is ~300 bytes; anything this big is another file
HEADER = '# Gyro bias of an imu_bridge node: written after ~/calibrate, read at configure.\n'
_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
_LATEST_S = 253402300799.0      # 9999-12-31T23:59:59Z, the last time an ISO 8601 year can carry
# A value shown in an error, bounded while it is built: YAML aliases make a 500-byte file hold
# a structure whose full repr() is billions of characters long ("billion laughs").
_PREVIEW = reprlib.Repr()
_PREVIEW.maxlevel, _PREVIEW.maxlist, _PREVIEW.maxdict = 3, 4, 4
_PREVIEW.maxstring = _PREVIEW.maxother = _PREVIEW.maxlong = 60


class CalibrationFileError(RuntimeError):
    """A calibration file that cannot be read, parsed or written; the message names the path."""

    def __init__(self, path: PathLike, detail: str) -> None:
        super().__init__(f'calibration file {os.fspath(path)}: {detail}')
        self.path = os.fspath(path)
        self.detail = detail


class StoredCalibration(NamedTuple):
    """What a calibration file holds; only ``gyro_bias`` is required."""

    gyro_bias: Vector                       # rad/s, x y z of the published frame
    calibrated_at: Optional[float] = None   # unix seconds
    samples: Optional[int] = None
    gyro_stddev: Optional[Vector] = None    # rad/s
    frame_id: Optional[str] = None
    axes: Optional[Tuple[str, str, str]] = None     # e.g. ('+x', '-y', '-z')
    gravity: Optional[float] = None         # m/s^2, the measured norm of the acceleration


def read_calibration(path: PathLike, accel_tolerance: float = CALIBRATION_ACCEL_TOLERANCE
                     ) -> Optional[StoredCalibration]:
    """
    Read the calibration file at ``path``.

    :param path: the file (``calibration.file``).
    :param accel_tolerance: how far ``gravity`` may be from standard gravity, m/s^2
        (``calibration.accel_tolerance``, the rule the calibration that wrote it applied).
    :return: what it holds, or None when there is no such file.
    :raises CalibrationFileError: when it exists but cannot be read or is not a calibration.
    """
    try:
        # O_NONBLOCK: a FIFO put there by mistake must not block the configure transition.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise CalibrationFileError(path, f'cannot be read ({exc.strerror or exc})') from None
    try:
        info = os.fstat(fd)
        if stat.S_ISDIR(info.st_mode):
            raise CalibrationFileError(path, 'is a directory, not a file')
        if not stat.S_ISREG(info.st_mode):
            raise CalibrationFileError(path, 'is not a regular file')
        chunks, size = [], 0
        while size <= MAX_FILE_BYTES:
            chunk = os.read(fd, MAX_FILE_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise CalibrationFileError(path, f'cannot be read ({exc.strerror or exc})') from None
    finally:
        os.close(fd)
    if size > MAX_FILE_BYTES:
        raise CalibrationFileError(path, f'is larger than {MAX_FILE_BYTES} bytes: not a '
                                         'calibration file')
    return parse_calibration(b''.join(chunks), path, accel_tolerance)


def parse_calibration(data: Union[bytes, str], path: PathLike = '<text>',
                      accel_tolerance: float = CALIBRATION_ACCEL_TOLERANCE) -> StoredCalibration:
    """
    Parse and check the text of a calibration file.

    :param data: the file's bytes (UTF-8) or text.
    :param path: the name to give in errors.
    :param accel_tolerance: how far ``gravity`` may be from standard gravity, m/s^2.
    :return: what it holds.
    :raises CalibrationFileError: for anything that is not a calibration in the format above.
    """
    try:
        text = data.decode('utf-8') if isinstance(data, bytes) else data
        doc = yaml.load(text, Loader=_LOADER)
    except UnicodeDecodeError as exc:
        raise CalibrationFileError(path, f'is not UTF-8 text ({exc.reason})') from None
    except yaml.YAMLError as exc:
        where = getattr(exc, 'problem_mark', None)
        at = f' at line {where.line + 1}, column {where.column + 1}' if where else ''
        problem = getattr(exc, 'problem', None) or type(exc).__name__
        raise CalibrationFileError(path, f'is not valid YAML ({problem}{at})') from None
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        # e.g. a timestamp such as 2026-02-30T00:00:00, which PyYAML hands to datetime.
        raise CalibrationFileError(path, f'is not valid YAML ({exc})') from None
    if doc is None:
        raise CalibrationFileError(path, 'is empty')
    if not isinstance(doc, dict):
        raise CalibrationFileError(path, f'must be a YAML mapping with gyro_bias, not a '
                                         f'{type(doc).__name__}')
    version = doc.get('format', FORMAT)
    if version != FORMAT or type(version) is not int:
        raise CalibrationFileError(path, f'has format {_show(version)}; this version reads '
                                         f'format {FORMAT}')
    if 'gyro_bias' not in doc:
        raise CalibrationFileError(path, 'has no gyro_bias')
    gyro_bias = _vector(path, doc, 'gyro_bias', 'rad/s')
    stddev = None
    if doc.get('gyro_stddev') is not None:
        stddev = _vector(path, doc, 'gyro_stddev', 'rad/s')
        if min(stddev) < 0:
            raise CalibrationFileError(path, f'gyro_stddev must not be negative: {list(stddev)}')
    samples = doc.get('samples')
    if samples is not None and (type(samples) is not int or samples < 0):
        raise CalibrationFileError(path, f'samples must be a whole number >= 0, not '
                                         f'{_show(samples)}')
    frame_id = doc.get('frame_id')
    if frame_id is not None and not isinstance(frame_id, str):
        raise CalibrationFileError(path, f'frame_id must be a string, not {_show(frame_id)}')
    axes = doc.get('axes')
    if axes is not None:
        try:
            axes = canonical_axes(axes)
        except ValueError as exc:
            raise CalibrationFileError(path, str(exc)) from None
    gravity = doc.get('gravity')
    if gravity is not None:
        gravity = _number_or_text(gravity)
        if gravity is None or not gravity > 0:
            raise CalibrationFileError(path, 'gravity must be a positive number (m/s^2), not '
                                             f'{_show(doc["gravity"])}')
        if not abs(gravity - STANDARD_GRAVITY) <= accel_tolerance:
            units = '; that is about 1 g: it must be in m/s^2' if abs(gravity - 1.0) < 0.2 \
                else ''
            raise CalibrationFileError(
                path, f'gravity {gravity:.6g} m/s^2 is more than {accel_tolerance:g} from '
                      f'standard gravity {STANDARD_GRAVITY}: not an accelerometer at rest{units}')
    return StoredCalibration(gyro_bias, _time(path, doc.get('calibrated_at')), samples, stddev,
                             frame_id, axes, gravity)


def canonical_axes(axes: object) -> Tuple[str, str, str]:
    """
    Return an ``axes`` mapping with every entry signed: ``['x', '-y', '+Z']`` -> ``+x -y +z``.

    :param axes: three of x, y, z, each once, each with an optional sign (the parameter's form).
    :return: the same mapping, in the one form two mappings can be compared in.
    :raises ValueError: for anything else.
    """
    entries = []
    if isinstance(axes, (list, tuple)) and len(axes) == 3:
        for entry in axes:
            text = entry.strip().lower() if isinstance(entry, str) else ''
            name = text.lstrip('+-')
            if name in ('x', 'y', 'z') and len(text) - len(name) <= 1:
                entries.append(('-' if text.startswith('-') else '+') + name)
    if len(entries) != 3 or sorted(e[1] for e in entries) != ['x', 'y', 'z']:
        raise ValueError(f'axes must name each of x, y, z once, each with an optional sign, '
                         f'not {_show(axes)}')
    return tuple(entries)


IDENTITY_AXES = ('+x', '+y', '+z')


def axes_refusal(stored: Optional[Tuple[str, str, str]], current: object) -> str:
    """
    Tell why a bias stored under the mapping ``stored`` must not be used under ``current``.

    The bias is in published axes: under another mapping it would be subtracted from the wrong
    axes, or with the wrong sign. A file without axes counts as the identity mapping.

    :param stored: a file's ``axes`` (canonical), or None when it has none.
    :param current: the node's ``axes`` parameter.
    :return: the reason, naming both mappings; '' when they are the same.
    :raises ValueError: for a ``current`` that is no mapping.
    """
    now = canonical_axes(current)
    if stored is None:
        if now == IDENTITY_AXES:
            return ''
        return (f'has no axes (written before they were kept: it counts as [+x, +y, +z]) and '
                f'this node maps axes [{", ".join(now)}]')
    if tuple(stored) != now:
        return (f'was taken with axes [{", ".join(stored)}], this node maps axes '
                f'[{", ".join(now)}]')
    return ''


def format_calibration(calibration: StoredCalibration) -> str:
    """
    Return the text of a calibration file (the format above), floats in full precision.

    :param calibration: what to store.
    :return: YAML text that :func:`parse_calibration` reads back to the same values.
    :raises ValueError: for values that do not fit the format (non-finite, wrong types).
    """
    doc = {'format': FORMAT, 'gyro_bias': _checked_vector('gyro_bias', calibration.gyro_bias)}
    when = calibration.calibrated_at
    if when is not None:
        if type(when) not in (int, float) or not 0.0 <= when <= _LATEST_S:
            raise ValueError(f'calibrated_at must be unix seconds in 0 .. {_LATEST_S:.0f}, '
                             f'not {when!r}')
        doc['calibrated_at'] = datetime.datetime.fromtimestamp(
            when, tz=datetime.timezone.utc).isoformat(timespec='microseconds')
    if calibration.samples is not None:
        if type(calibration.samples) is not int or calibration.samples < 0:
            raise ValueError(f'samples must be an int >= 0, not {calibration.samples!r}')
        doc['samples'] = calibration.samples
    if calibration.gyro_stddev is not None:
        stddev = _checked_vector('gyro_stddev', calibration.gyro_stddev)
        if min(stddev) < 0:
            raise ValueError(f'gyro_stddev must not be negative, not {stddev}')
        doc['gyro_stddev'] = stddev
    if calibration.frame_id is not None:
        if not isinstance(calibration.frame_id, str):
            raise ValueError(f'frame_id must be a str, not {calibration.frame_id!r}')
        doc['frame_id'] = calibration.frame_id
    if calibration.axes is not None:
        doc['axes'] = list(canonical_axes(calibration.axes))
    if calibration.gravity is not None:
        gravity = _finite(calibration.gravity)
        if gravity is None or not gravity > 0:
            raise ValueError(f'gravity must be positive and finite, not {calibration.gravity!r}')
        doc['gravity'] = gravity
    # allow_unicode=False: PyYAML writes U+0085 and U+2028 raw, and reads them back as line
    # breaks (a space); escaped, every text comes back exactly.
    return HEADER + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None,
                                   allow_unicode=False, width=120)


def write_calibration(path: PathLike, calibration: StoredCalibration) -> None:
    """
    Write the calibration file at ``path`` atomically: all of it or, on failure, no change.

    Through a symbolic link, the file it points to is replaced, not the link. A new file gets
    mode 0644, a replaced one keeps its mode.

    :param path: the file (``calibration.file``); its directory must exist.
    :param calibration: what to store.
    :raises ValueError: for values that do not fit the format (nothing is written).
    :raises CalibrationFileError: when the file cannot be written (the old one is unchanged).
    """
    data = format_calibration(calibration).encode('utf-8')
    target = os.path.realpath(path)
    directory = os.path.dirname(target)
    try:
        fd, temporary = tempfile.mkstemp(prefix=f'.{os.path.basename(target)}.', suffix='.tmp',
                                         dir=directory)
    except OSError as exc:
        raise CalibrationFileError(path, f'cannot be written in {directory} '
                                         f'({exc.strerror or exc})') from None
    try:
        try:
            try:
                mode = stat.S_IMODE(os.stat(target).st_mode)
            except OSError:
                mode = 0o644
            os.fchmod(fd, mode)
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(temporary, target)
    except BaseException as exc:
        try:
            os.unlink(temporary)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise CalibrationFileError(path, f'cannot be written ({exc.strerror or exc}); the '
                                             'previous file, if any, is unchanged') from None
        raise
    # The rename is durable once the directory is on disk too. Some file systems refuse to sync
    # a directory; the file is complete either way, so that is not an error.
    try:
        dir_fd = os.open(directory, os.O_RDONLY | os.O_CLOEXEC)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass


def _show(value: object) -> str:
    text = _PREVIEW.repr(value)
    return text if len(text) <= 60 else text[:57] + '...'


def _finite(value: object) -> Optional[float]:
    """Return a YAML number as a finite float, or None (bool, text, inf, NaN, 10**400)."""
    if type(value) not in (int, float):         # bool is an int, but `true` is not a number
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def _number_or_text(value: object) -> Optional[float]:
    """Return ``_finite(value)``, or a text that float() reads finite: PyYAML takes ``1e-3``."""
    if isinstance(value, str) and len(value) <= 100:
        try:
            value = float(value)
        except ValueError:
            return None
    return _finite(value)


def _vector(path: PathLike, doc: dict, key: str, units: str) -> Vector:
    value = doc.get(key)
    numbers = [_number_or_text(v) for v in value] if isinstance(value, list) else []
    if len(numbers) != 3 or None in numbers:
        raise CalibrationFileError(path, f'{key} must be 3 finite numbers ({units}, x y z), '
                                         f'not {_show(value)}')
    return tuple(numbers)


def _checked_vector(key: str, value: Vector) -> list:
    numbers = [_finite(float(v)) if isinstance(v, (int, float)) else None for v in value]
    if len(numbers) != 3 or None in numbers:
        raise ValueError(f'{key} must be 3 finite numbers, not {value!r}')
    return numbers


def _time(path: PathLike, value: object) -> Optional[float]:
    if value is None:
        return None
    when = _finite(value)
    moment = value
    if isinstance(moment, str):
        try:
            moment = datetime.datetime.fromisoformat(moment.strip())
        except ValueError:
            pass
    if isinstance(moment, datetime.date) and not isinstance(moment, datetime.datetime):
        moment = datetime.datetime(moment.year, moment.month, moment.day)   # midnight
    if isinstance(moment, datetime.datetime):
        if moment.tzinfo is None:
            moment = moment.replace(tzinfo=datetime.timezone.utc)
        try:
            when = moment.timestamp()
        except (OverflowError, ValueError, OSError):
            when = None
    if when is None or not 0.0 <= when <= _LATEST_S:
        raise CalibrationFileError(path, 'calibrated_at must be an ISO 8601 time or unix '
                                         f'seconds, not {_show(value)}')
    return when
