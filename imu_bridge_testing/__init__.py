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
What the tests and ``make bench`` both start and wait on; a tool of this repository, not installed.

* :mod:`.processes`: ``free_port``, ``wait_until``, program lookup, ending processes and process
  groups, the bridge executable in a process of its own;
* :mod:`.mosquitto`: a broker of its own on a free loopback port, from a written config;
* :mod:`.streams`: device lines, a collecting subscription, probe-and-settle, an MQTT publisher;
* :mod:`.ros`: an rclpy context on the run's domain, spun on a thread, that drives lifecycle
  nodes through their services.

Nothing here imports ROS at module level: the tests of the pure modules use these helpers and
import no ROS at all.
"""
