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

"""The suite isolates itself, whoever starts pytest: localhost discovery, a domain per test."""

import json
import os
import subprocess
import sys

import pytest


def test_discovery_is_limited_to_localhost_in_the_test_and_its_children(ros_domain):
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert 'ROS_STATIC_PEERS' not in os.environ
    child = subprocess.run(
        [sys.executable, '-c', 'import json, os; print(json.dumps(dict(os.environ)))'],
        capture_output=True, text=True, timeout=30, check=True)
    env = json.loads(child.stdout)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['ROS_DOMAIN_ID'] == str(ros_domain)


def test_the_harness_context_uses_the_tests_domain(ros, ros_domain):
    assert ros.domain_id == ros_domain
    assert ros.context.get_domain_id() == ros_domain
    assert ros.env['ROS_DOMAIN_ID'] == str(ros_domain)


_domains_seen = []


@pytest.mark.parametrize('turn', range(30))
def test_tests_that_follow_each_other_never_share_a_domain(ros_domain, turn):
    # Thirty random draws from 100 would collide nearly always; dealt in turn, never.
    assert ros_domain not in _domains_seen, _domains_seen
    _domains_seen.append(ros_domain)


PURE = ['test_bench_report.py', 'test_calibration_file.py', 'test_config.py',
        'test_device_clock.py', 'test_docs.py',
        'test_framer.py', 'test_gyro_bias.py', 'test_parser.py', 'test_protocol.py',
        'test_orientation.py', 'test_simulator.py', 'test_storage.py', 'test_transport.py',
        'test_threads.py', 'test_writer_config.py']
NO_ROS = """
import importlib.abc, sys
ROS = ('rclpy', 'rcl_interfaces', 'lifecycle_msgs', 'sensor_msgs', 'std_msgs', 'diagnostic_msgs')
class NoRos(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ROS:
            raise ImportError('a pure test imported ' + name)
sys.meta_path.insert(0, NoRos())
import pytest
sys.exit(pytest.main(['--collect-only', '-q', '-p', 'no:cacheprovider', *sys.argv[1:]]))
"""


def test_the_tests_of_the_pure_modules_import_no_ros():
    # Collected with every ROS package made unimportable: the modules, the harness helpers they
    # use and conftest must all do without it.
    here = os.path.dirname(os.path.abspath(__file__))
    result = subprocess.run([sys.executable, '-c', NO_ROS, *PURE], cwd=here,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
