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
The tests' helpers, from the support package they share with ``make bench``.

Everything a helper starts it also ends; every wait polls a condition with a deadline instead of
sleeping a fixed time. The test files import from here; the code lives once, in
``imu_bridge_testing``.
"""

from typing import Callable

from imu_bridge_testing.mosquitto import Mosquitto
from imu_bridge_testing.processes import (bridge_command, BridgeProcess, end_process, free_port,
                                          open_fds, REPO, require_module, require_programs,
                                          wait_until)
from imu_bridge_testing.ros import RosContext as RosHarness
from imu_bridge_testing.streams import (Collector, error_lines, imu_values, mqtt_params,
                                        MqttPublisher, probe_and_settle, probe_until_received,
                                        quiet, reading_line, SEED_LINE, SEED_VALUES, settle,
                                        stamp_ns)

__all__ = ['bridge_command', 'BridgeProcess', 'Collector', 'end_process', 'error_lines',
           'free_port', 'imu_values', 'Mosquitto', 'mqtt_params', 'MqttPublisher', 'open_fds',
           'probe_and_settle', 'probe_until_received', 'quiet', 'reading_line', 'REPO',
           'require_module', 'require_programs', 'RosHarness', 'SEED_LINE', 'SEED_VALUES',
           'settle', 'stamp_ns', 'wait_until', 'defaults_getter']


def defaults_getter(specs: dict, **overrides) -> Callable[[str], object]:
    """Return a parameter getter over ``specs``' defaults, with ``a__b=v`` setting ``a.b``."""
    values = {name: spec.default for name, spec in specs.items()}
    for key, value in overrides.items():
        name = key.replace('__', '.')
        assert name in values, name
        values[name] = value
    return values.__getitem__
