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

Missing vectors or axes read as 0.0; a missing ``Temp`` reads as ``None``.
"""

import json
import math
from typing import NamedTuple, Optional, Tuple, Union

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


def _refuse_constant(name: str) -> float:
    raise ParseError('not_finite', f'{name} is not a finite number')


# One decoder for all messages: json.loads with keyword arguments builds a new one per call.
_decode = json.JSONDecoder(parse_constant=_refuse_constant).decode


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


def _vector(obj: dict, key: str) -> Vector:
    value = obj.get(key)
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


def parse_reading(text: Union[bytes, str]) -> ImuReading:
    """
    Parse and validate one message.

    :param text: the JSON object, as bytes (UTF-8) or str.
    :return: the reading; absent fields are 0.0 (``temperature`` is ``None``).
    :raises ParseError: for anything that is not such an object.
    """
    try:
        if type(text) is not str:
            text = text.decode()
        obj = _decode(text)
    except ParseError:
        raise
    except UnicodeDecodeError as exc:
        raise ParseError('encoding', f'not UTF-8 ({exc.reason})') from None
    except RecursionError:
        raise ParseError('too_deep', 'nested too deeply') from None
    except ValueError as exc:           # json.JSONDecodeError is a ValueError
        if not text.strip():
            raise ParseError('empty', 'empty message') from None
        raise ParseError('not_json', str(exc)) from None
    if type(obj) is not dict:
        raise ParseError('not_object', f'a JSON {type(obj).__name__}, not an object')
    temp = obj.get('Temp')
    return ImuReading(_vector(obj, 'accel'), _vector(obj, 'gyro'),
                      None if temp is None else _number(temp, 'Temp'))
