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
Turn one device message (JSON text) into a validated IMU reading.

Pure functions, no I/O and no ROS: everything that comes from the device is untrusted, so any
message that is not exactly what we expect raises :class:`ParseError` with a short ``kind`` that
callers count, and never anything else.

The device format::

    {"accel":{"x":0.037,"y":-1.164,"z":9.775},"gyro":{"x":-0.024,"y":-0.014,"z":-0.001},"Temp":41.01}

A missing axis, or a missing one of the two vectors, reads as 0.0; an object with neither
``accel`` nor ``gyro`` is no sample (``no_imu_data``); a missing ``Temp`` reads as ``None``.
A sample may carry its device time (a non-negative integer under ``time_field``, ``t`` by
default), and a message may be a batch of samples: a JSON array of sample objects, or
``{"samples": [...]}``. See ``docs/protocol.md``.
"""

import json
import math
from typing import List, NamedTuple, Optional, Tuple, Union

Vector = Tuple[float, float, float]
_ZERO: Vector = (0.0, 0.0, 0.0)
_isfinite = math.isfinite


class ParseError(ValueError):
    """A message that cannot be used; ``kind`` names the reason for counting."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f'{kind}: {detail}')
        self.kind = kind
        self.detail = detail


class ImuReading(NamedTuple):
    """One validated sample, in the units the device sent."""

    accel: Vector
    gyro: Vector
    temperature: Optional[float]
    device_time: Optional[int] = None    # the device's counter, in its units; None: not sent


class Message(NamedTuple):
    """The usable samples of one message, in order, and the kinds of the samples refused."""

    readings: List[ImuReading]
    refused: List[str]
    batch: bool                          # sent as a batch (array or ``{"samples": [...]}``)


DEFAULT_MAX_BATCH_SAMPLES = 100
TIME_LIMIT = 1 << 64                     # a device counter never reaches this


# One decoder for all messages: json.loads with keyword arguments builds a new one per call.
# NaN and Infinity decode to floats that no field accepts, so a batch refuses only the sample.
_decode = json.JSONDecoder().decode


def _number(value: object, where: str) -> float:
    # bool is an int in Python, but `true` is not a measurement.
    if type(value) is float:
        if math.isfinite(value):
            return value
        raise ParseError('not_finite', f'{where} is not a finite number')
    if type(value) is int:
        number = float(value) if abs(value) < 1e300 else math.inf
        if math.isfinite(number):
            return number
        raise ParseError('not_finite', f'{where} is out of range')
    raise ParseError('wrong_type', f'{where} must be a number, not {type(value).__name__}')


def _vector(value: object, key: str) -> Vector:
    if value is None:
        return _ZERO
    if type(value) is not dict:
        raise ParseError('wrong_type', f'{key!r} must be an object, not {type(value).__name__}')
    get = value.get
    x, y, z = get('x', 0.0), get('y', 0.0), get('z', 0.0)
    # The common case, three floats, in one test: a sum of finite floats is finite (or, for
    # values near 1e308, overflows and takes the slow path below, which accepts them).
    if type(x) is float and type(y) is float and type(z) is float and _isfinite(x + y + z):
        return x, y, z
    return (0.0 if x is None else _number(x, key + '.x'),
            0.0 if y is None else _number(y, key + '.y'),
            0.0 if z is None else _number(z, key + '.z'))


def _device_time(value: object, field: str, limit: int) -> int:
    # The board's counter: an integer (bool is an int in Python, but not a time).
    if type(value) is int:
        if 0 <= value < limit:
            return value
        raise ParseError('bad_time', f'{field} {value} is not in [0, {limit})')
    raise ParseError('wrong_type', f'{field} must be an integer, not {type(value).__name__}')


def _sample(obj: object, time_field: str, time_limit: int) -> ImuReading:
    if type(obj) is not dict:
        raise ParseError('not_object', f'a JSON {type(obj).__name__}, not an object')
    accel = obj.get('accel')
    gyro = obj.get('gyro')
    if accel is None and gyro is None:
        # Not a sample: all zeros would be free fall, which a filter would believe.
        raise ParseError('no_imu_data', 'neither accel nor gyro')
    temp = obj.get('Temp')
    stamp = obj.get(time_field)
    return ImuReading(_vector(accel, 'accel'), _vector(gyro, 'gyro'),
                      None if temp is None else _number(temp, 'Temp'),
                      None if stamp is None else _device_time(stamp, time_field, time_limit))


def _decode_text(text: Union[bytes, str]) -> object:
    try:
        if type(text) is not str:
            text = text.decode()
        return _decode(text)
    except UnicodeDecodeError as exc:
        raise ParseError('encoding', f'not UTF-8 ({exc.reason})') from None
    except RecursionError:
        raise ParseError('too_deep', 'nested too deeply') from None
    except ValueError as exc:           # json.JSONDecodeError is a ValueError
        if not text.strip():
            raise ParseError('empty', 'empty message') from None
        raise ParseError('not_json', str(exc)) from None


def parse_reading(text: Union[bytes, str], time_field: str = 't',
                  time_limit: int = TIME_LIMIT) -> ImuReading:
    """
    Parse and validate one message that holds one sample.

    :param text: the JSON object, as bytes (UTF-8) or str.
    :param time_field: the key of the device time.
    :param time_limit: device times must be below this (``2**wrap_bits`` for a wrapping counter).
    :return: the reading; absent axes are 0.0 (``temperature`` and ``device_time`` None).
    :raises ParseError: for anything that is not such an object.
    """
    return _sample(_decode_text(text), time_field, time_limit)


def parse_message(text: Union[bytes, str], time_field: str = 't',
                  max_samples: int = DEFAULT_MAX_BATCH_SAMPLES,
                  time_limit: int = TIME_LIMIT) -> Message:
    """
    Parse one message: a sample object, a JSON array of them, or ``{"samples": [...]}``.

    A bad sample inside a batch is refused alone (its kind is listed in ``refused``) and the
    other samples are kept; a message that is not valid JSON is refused whole.

    :param text: the JSON text, as bytes (UTF-8) or str.
    :param time_field: the key of the device time in each sample.
    :param max_samples: the largest batch accepted.
    :param time_limit: device times must be below this.
    :return: the usable samples, in order, and the kinds of those refused.
    :raises ParseError: when the message as a whole is unusable (including ``batch_too_large``).
    """
    obj = _decode_text(text)
    if type(obj) is dict:
        if 'samples' not in obj:
            return Message([_sample(obj, time_field, time_limit)], [], False)
        obj = obj['samples']
        if type(obj) is not list:
            raise ParseError('wrong_type', f"'samples' must be an array, not {type(obj).__name__}")
    elif type(obj) is not list:
        raise ParseError('not_object', f'a JSON {type(obj).__name__}, not an object or array')
    if len(obj) > max_samples:
        raise ParseError('batch_too_large', f'a batch of {len(obj)} samples '
                                            f'(max_batch_samples is {max_samples})')
    if not obj:
        raise ParseError('empty', 'an empty batch')
    readings: List[ImuReading] = []
    refused: List[str] = []
    for item in obj:
        try:
            if type(item) is dict and 'samples' in item:
                raise ParseError('wrong_type', 'a batch inside a batch')
            readings.append(_sample(item, time_field, time_limit))
        except ParseError as exc:
            refused.append(exc.kind)
    return Message(readings, refused, True)
