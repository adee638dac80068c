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

"""The README is a front door: short, and every document it or a document links to is there."""

import importlib.util
import json
import re

from harness import REPO

DOCUMENTS = [REPO / 'README.md'] + sorted((REPO / 'docs').glob('*.md'))
LINK = re.compile(r'\]\(([^)#\s]+)(?:#[^)]*)?\)')


def test_every_relative_link_points_to_a_file():
    broken = []
    for doc in DOCUMENTS:
        for target in LINK.findall(doc.read_text()):
            if '://' not in target and not (doc.parent / target).exists():
                broken.append(f'{doc.relative_to(REPO)} -> {target}')
    assert not broken, broken


def test_the_readme_links_every_document():
    readme = (REPO / 'README.md').read_text()
    linked = set(LINK.findall(readme))
    assert {f'docs/{doc.name}' for doc in DOCUMENTS[1:]} <= linked


def test_the_readme_stays_a_front_door():
    assert len((REPO / 'README.md').read_text()) < 8000


def test_the_performance_table_is_generated_from_its_bench_json():
    spec = importlib.util.spec_from_file_location(
        'update_performance_doc', REPO / 'scripts' / 'update_performance_doc.py')
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    bench = json.loads((REPO / 'docs' / 'performance.json').read_text())
    doc = (REPO / 'docs' / 'performance.md').read_text()
    generated = doc[doc.index(script.BEGIN) + len(script.BEGIN):doc.index(script.END)]
    assert generated == script.table(bench), 'run: scripts/update_performance_doc.py'
    assert bench['date'] in generated and bench['machine']['commit'] in generated
