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
Names of the package's threads as the system shows them (``top -H``, ``ps -L``, /proc).

Python 3.12 gives a thread's name to Python only; every thread of the process shows as
``python`` to the system, so a breakdown of the bridge's CPU by thread could not tell the serial
reader from the executor. DDS names its own threads (``dds.*``). Each thread names itself, first
thing (paho's network thread in its first callback): naming another thread from outside races
with its end.
"""

import ctypes

_PR_SET_NAME = 15
try:
    _prctl = ctypes.CDLL(None).prctl
except (OSError, AttributeError):        # not Linux: the names stay Python's
    _prctl = None


def name_this_thread(name: str) -> None:
    """Give the calling thread the system name ``name`` (15 bytes at most)."""
    if _prctl is not None:
        _prctl(_PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)
