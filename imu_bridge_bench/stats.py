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

"""Percentiles, the distribution of a sum of two floors, and what /proc says about a process."""

import os
import random
import statistics
import time
from typing import Dict, List, Optional, Sequence

CLOCK_TICK = os.sysconf('SC_CLK_TCK')


def percentile(values: Sequence[float], q: float) -> Optional[float]:
    """Return the ``q``-th percentile, ``q`` in 0..100, interpolated; None if empty."""
    if not values:
        return None
    ordered = sorted(values)
    pos = (len(ordered) - 1) * q / 100.0
    low = int(pos)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (pos - low)


def summary(values: Sequence[float]) -> Dict[str, Optional[float]]:
    """Return count, p50, p90, p99 and max."""
    return {'n': len(values), 'p50': percentile(values, 50), 'p90': percentile(values, 90),
            'p99': percentile(values, 99), 'max': max(values) if values else None}


def sum_of(first: Sequence[float], second: Sequence[float], samples: int = 50000,
           seed: int = 5) -> List[float]:
    """
    Sample the distribution of ``a + b``, ``a`` from ``first`` and ``b`` from ``second``.

    Two stages measured apart (the bare wire, then a bare publish -> subscribe) add up to a
    floor of the whole path; pairing them at random treats them as independent.
    """
    if not first or not second:
        return []
    rng = random.Random(seed)
    return [rng.choice(first) + rng.choice(second) for _ in range(samples)]


def median(values: Sequence[float]) -> Optional[float]:
    """Return the median of the values that are not None, or None."""
    present = [v for v in values if v is not None]
    return statistics.median(present) if present else None


def stat_cpu_seconds(pid: int) -> float:
    """Return utime + stime of a process (all its threads, dead ones too), in seconds."""
    with open(f'/proc/{pid}/stat', encoding='ascii') as stream:
        fields = stream.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICK      # fields 14 and 15 of stat(5)


def cpu_seconds(pid: int) -> float:
    """
    Return the CPU time of a process (all its threads, dead ones too), in seconds.

    The same time as utime + stime in /proc/<pid>/stat, but read from the process's CPU clock
    (``clock_gettime``, nanoseconds) rather than counted in 10 ms ticks: at 100 Hz a bridge uses
    a few ticks per second, too coarse for a ratio. Falls back to /proc/<pid>/stat.
    """
    try:
        return time.clock_gettime_ns(((~pid) << 3) | 2) / 1e9       # MAKE_PROCESS_CPUCLOCK
    except OSError:
        return stat_cpu_seconds(pid)


def rss_bytes(pid: int) -> int:
    """Return the resident set size of a process."""
    with open(f'/proc/{pid}/status', encoding='ascii') as stream:
        for text in stream:
            if text.startswith('VmRSS:'):
                return int(text.split()[1]) * 1024
    raise ValueError(f'no VmRSS for {pid}')
