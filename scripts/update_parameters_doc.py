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

"""Rewrite the table in docs/parameters.md from imu_bridge/parameters.py (the one source)."""

from pathlib import Path
import re
import sys

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from imu_bridge.parameters import markdown_table  # noqa: E402

BEGIN, END = '<!-- parameters:begin -->\n', '<!-- parameters:end -->'


def main() -> int:
    readme = Path(__file__).resolve().parents[1] / 'docs' / 'parameters.md'
    text = readme.read_text()
    new = re.sub(re.escape(BEGIN) + '.*?' + re.escape(END), BEGIN + markdown_table() + END,
                 text, flags=re.S)
    readme.write_text(new)
    print('docs/parameters.md table', 'updated' if new != text else 'already current')
    return 0


if __name__ == '__main__':
    sys.exit(main())
