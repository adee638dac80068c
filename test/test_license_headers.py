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
Every Python file of the repository starts with a copyright line and the Apache-2.0 notice.

``test_copyright.py`` runs ament_copyright, which has no wheel and so is skipped outside a ROS
workspace; this test checks the same header everywhere, CI included. The files are the ones git
knows (tracked, or new and not ignored), so a new module, script or launch file is checked as
soon as it exists; in a copy without ``.git`` (the colcon workspace of ``test_packaging.py``) the
tree is walked instead.
"""

from pathlib import Path
import re
import subprocess
from typing import List

from harness import REPO

COPYRIGHT = re.compile(r'# Copyright (\d{4})(-\d{4})? \S.*$')
NOTICE = """\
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
""".splitlines()
NOT_OURS = {'.venv', '.git', 'build', 'install', 'log', '__pycache__', '.pytest_cache',
            '.hypothesis'}


def python_files() -> List[Path]:
    """Return the repository's Python files: what git knows, or else what the tree holds."""
    try:
        listed = subprocess.run(
            ['git', 'ls-files', '--cached', '--others', '--exclude-standard', '-z', '--',
             '*.py'], cwd=REPO, capture_output=True, check=True, timeout=60).stdout
        paths = [REPO / name for name in listed.decode().split('\0') if name]
    except (OSError, subprocess.CalledProcessError):
        paths = [path for path in REPO.rglob('*.py')
                 if not NOT_OURS & set(path.relative_to(REPO).parts)]
    return sorted(path for path in paths if path.is_file())   # a deleted file is not checked


def header_problem(text: str) -> str:
    """Return what is wrong with the header of ``text``, or '' when it is right."""
    lines = text.splitlines()
    if lines and lines[0].startswith('#!'):                  # a script's interpreter line
        lines = lines[1:]
    if not lines or not COPYRIGHT.match(lines[0]):
        return 'does not start with "# Copyright <year> <holder>"'
    for number, (want, have) in enumerate(zip(NOTICE, lines[1:] + [''] * len(NOTICE)), 2):
        if have.rstrip() != want:
            return f'line {number} should be {want!r}, is {have!r}'
    return ''


def test_every_python_file_has_the_apache_header():
    files = python_files()
    assert REPO / 'imu_bridge' / 'lifecycle_node.py' in files and \
        Path(__file__).resolve() in files, 'the file list missed the repository'
    problems = [f'{path.relative_to(REPO)}: {problem}' for path in files
                for problem in [header_problem(path.read_text(encoding='utf-8'))] if problem]
    assert not problems, '\n'.join(problems)


def test_the_check_refuses_what_it_should():
    good = '# Copyright 2026 imu_bridge developers\n' + '\n'.join(NOTICE) + '\n\n"""Doc."""\n'
    assert header_problem(good) == ''
    assert header_problem('#!/usr/bin/env python3\n' + good) == ''
    assert header_problem('"""No header."""\n') != ''
    assert header_problem(good.replace('Version 2.0', 'Version 3.0')) != ''
    assert header_problem(good.replace('# limitations under the License.\n', '')) != ''
    assert header_problem('# Copyright imu_bridge developers\n' + '\n'.join(NOTICE)) != ''
