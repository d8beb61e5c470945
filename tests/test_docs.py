"""The docs' configuration table is the settings' own, and the README stays a front door."""

from __future__ import annotations

import re

from service.settings import Settings, markdown_table
from tests.conftest import ROOT


def test_the_deployment_doc_lists_every_setting_as_the_code_defines_it():
    doc = (ROOT / "docs" / "deployment.md").read_text()
    start = doc.index("<!-- settings-table: python -m service.settings -->\n")
    end = doc.index("<!-- /settings-table -->")
    assert doc[start:end].split("\n", 1)[1].strip() == markdown_table()
    assert markdown_table().count("\n| `DENSITRACK_") == len(Settings.model_fields)


def test_the_readme_is_short_and_every_relative_link_resolves():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.encode()) <= 12 * 1024
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", page.read_text()):
            assert (page.parent / target).exists(), (page.name, target)


def test_the_benchmarks_page_is_tables_not_a_log():
    assert len((ROOT / "docs" / "benchmarks.md").read_text().encode()) <= 25_000


def test_the_readme_names_every_endpoint():
    from service.endpoints import ENDPOINTS

    readme = (ROOT / "README.md").read_text()
    for ep in ENDPOINTS.values():
        assert f"`POST {ep.path}`" in readme, ep.path
