"""The README's configuration table is the settings' own (it cannot drift from the code)."""

from __future__ import annotations

from service.settings import Settings, markdown_table

from .conftest import ROOT


def test_the_readme_lists_every_setting_as_the_code_defines_it():
    readme = (ROOT / "README.md").read_text()
    start = readme.index("<!-- settings-table: python -m service.settings -->\n")
    end = readme.index("<!-- /settings-table -->")
    assert readme[start:end].split("\n", 1)[1].strip() == markdown_table()
    assert markdown_table().count("\n| `DENSITRACK_") == len(Settings.model_fields)
