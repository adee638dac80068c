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
The sections of ``make bench``, in the order they run: one function each, registered here.

A section is ``function(bench) -> dict``: whatever it measured, plus ``rows`` (records made with
:func:`imu_bridge_bench.report.row`, each figure beside its floor and target), and optionally
``notes`` and ``not_measured``. The table is built from the rows alone. A section that raises
is listed as failed and the others still run; a part of a section can fail alone
(:meth:`imu_bridge_bench.procs.Bench.part`). To add a section, write its function and add it
to :data:`SECTIONS`.
"""

from typing import Callable, Dict, NamedTuple

from . import batch, chaos, database, fleet, inproc, links, recovery, stamp, threads
from .procs import Bench


class Section(NamedTuple):
    name: str
    measure: Callable[[Bench], Dict]


SECTIONS = (
    Section('cost', inproc.cost),
    Section('stop', inproc.stop),
    Section('rclpy', links.rclpy),          # before the links: their latency floor sums use it
    Section('serial', links.serial),
    Section('mqtt', links.mqtt),
    Section('threads', threads.section),
    Section('recovery', recovery.section),
    Section('batch', batch.section),
    Section('stamp', stamp.section),
    Section('fleet', fleet.section),
    Section('database', database.section),
    Section('chaos', chaos.section),
)
