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

"""The package's threads carry their names where the system shows them."""

import threading

from imu_bridge.threads import name_this_thread


def test_a_thread_names_itself_for_the_system():
    seen = []

    def run() -> None:
        name_this_thread('imu-serial-and-more')         # cut at 15 bytes, as Linux does
        with open(f'/proc/self/task/{threading.get_native_id()}/comm') as comm:
            seen.append(comm.read().strip())

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    assert seen == ['imu-serial-and-']
