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

"""What a bridge says about itself on ``/diagnostics``, heard by the bench's own node."""

import threading
import time
from typing import Dict, List, Optional, Tuple

STATUS = 'hardware_interface: IMU link'       # a single bridge's status


class DiagnosticsWatch:
    """Every ``/diagnostics`` status heard by the bench's own node, by name, with its time."""

    def __init__(self, ros) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        self._ros = ros
        self._lock = threading.Lock()
        self._heard: Dict[str, List[Tuple[int, Dict[str, str]]]] = {}
        self._sub = ros.node.create_subscription(DiagnosticArray, '/diagnostics', self._on, 1000)

    def _on(self, array) -> None:
        now = time.time_ns()
        with self._lock:
            for status in array.status:
                values = {kv.key: kv.value for kv in status.values}
                level = status.level
                values['(level)'] = str(int.from_bytes(level, 'little')
                                        if isinstance(level, bytes) else level)
                values['(message)'] = status.message
                self._heard.setdefault(status.name, []).append((now, values))

    def clear(self) -> None:
        with self._lock:
            self._heard = {}

    def heard(self, name: str = STATUS) -> List[Tuple[int, Dict[str, str]]]:
        """Return (receive time, key-values) of every status of ``name`` since the last clear."""
        with self._lock:
            return list(self._heard.get(name, ()))

    def latest(self, name: str = STATUS) -> Dict[str, str]:
        heard = self.heard(name)
        return heard[-1][1] if heard else {}

    def close(self) -> None:
        self._ros.node.destroy_subscription(self._sub)

    def __repr__(self) -> str:
        return '<diagnostics watch>'


def number(values: Dict[str, str], key: str) -> Optional[float]:
    """Return a status value as a number, or None."""
    try:
        return float(values[key])
    except (KeyError, ValueError):
        return None
