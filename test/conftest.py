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

"""Fixtures: each test gets its own ROS domain, pty device and broker, and ends them all."""

import itertools
import os
import random

from harness import Mosquitto, RosHarness
from imu_bridge.simulator import PtyDevice
from imu_bridge_testing.postgres import PostgresServer, require_postgres
import pytest

# Isolation must not depend on who starts pytest (make test, a bare `pytest`, `colcon test`):
# DDS discovery stays on this host, and no static peer list reaches beyond it. rcl reads these
# when a context is initialised, not at import, so this is in time for every context of the run
# and is inherited by every process a test starts.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_STATIC_PEERS', None)


def pytest_collection_modifyitems(config, items):
    """Mark every test that uses a broker, so ``-m mqtt`` reruns them under paho-mqtt 1.6."""
    for item in items:
        if 'broker' in getattr(item, 'fixturenames', ()):
            item.add_marker(pytest.mark.mqtt)


def pytest_configure(config):
    config.addinivalue_line('markers', 'mqtt: needs a mosquitto broker')
    config.addinivalue_line('markers', 'slow: long-running (soak, many rounds)')


# Domains are dealt in turn from a random start, not drawn for each test: two draws collide one
# time in a hundred, and then a process that the last test is still ending (a bridge going
# down, its DDS participant still announced) would reach into the next one.
_DOMAINS = itertools.count(random.randrange(100))


@pytest.fixture(autouse=True)
def ros_domain(monkeypatch) -> int:
    """Give each test a ROS domain of its own, for its contexts and the processes it starts."""
    domain = 1 + next(_DOMAINS) % 100
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    return domain


@pytest.fixture
def ros():
    harness = RosHarness()
    yield harness
    harness.close()


@pytest.fixture
def device(tmp_path):
    dev = PtyDevice(str(tmp_path / 'ttyIMU'))
    yield dev
    dev.close()


@pytest.fixture
def broker(tmp_path):
    mosquitto = Mosquitto(tmp_path).start()
    yield mosquitto
    mosquitto.stop()


@pytest.fixture(scope='module')
def postgres():
    """Return a PostgreSQL server of the test module's own; removed after its last test."""
    require_postgres()
    server = PostgresServer().init()
    yield server
    server.remove()


@pytest.fixture
def make_bridge(ros):
    """Create bridge nodes in the test's context, spun by its executor; destroyed at the end."""
    made = []

    def make(name: str = 'hardware_interface', namespace: str = '', **params):
        from imu_bridge.lifecycle_node import ImuBridgeNode   # ROS: only where a bridge runs
        from rclpy.parameter import Parameter
        overrides = [Parameter(key.replace('__', '.'), value=value)
                     for key, value in params.items()]
        node = ImuBridgeNode(name, namespace=namespace, context=ros.context,
                             parameter_overrides=overrides)
        made.append(node)
        ros.add_node(node)
        return node

    yield make
    for node in made:
        node.release()


@pytest.fixture(autouse=True)
def _paho_version_matches():
    """When the run asks for a paho-mqtt major version, make sure that is what was imported."""
    want = os.environ.get('IMU_BRIDGE_PAHO_MAJOR')
    if want:
        from imu_bridge.mqtt_link import PAHO_MAJOR
        assert str(PAHO_MAJOR) == want, f'expected paho-mqtt {want}.x, imported {PAHO_MAJOR}.x'
    yield
