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

"""Rewrite the tables in docs/parameters.md from the parameter declarations (the one source)."""

from pathlib import Path
import re
import sys

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from imu_bridge.parameters import markdown_table, PARAMETERS  # noqa: E402
from imu_bridge.writer_config import WRITER_PARAMETERS  # noqa: E402

# The marker name of each table, and the declarations it is generated from.
TABLES = {'parameters': PARAMETERS, 'writer-parameters': WRITER_PARAMETERS}


def markers(name: str):
    """Return the lines that open and close the table ``name`` in docs/parameters.md."""
    return f'<!-- {name}:begin -->\n', f'<!-- {name}:end -->'


def main() -> int:
    readme = Path(__file__).resolve().parents[1] / 'docs' / 'parameters.md'
    text = new = readme.read_text()
    for name, table in TABLES.items():
        begin, end = markers(name)
        new = re.sub(re.escape(begin) + '.*?' + re.escape(end),
                     lambda _: begin + markdown_table(table) + end, new, flags=re.S)
    readme.write_text(new)
    print('docs/parameters.md tables', 'updated' if new != text else 'already current')
    return 0


if __name__ == '__main__':
    sys.exit(main())
