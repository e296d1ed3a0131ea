"""The README's configuration reference is what `reloc config` generates from the settings."""
from __future__ import annotations

from service.config_cmd import README, reference, rewritten
from service.settings import Settings


def test_readme_configuration_reference_is_current():
    text = README.read_text()
    assert rewritten(text) == text, "the README's configuration reference is stale: run `reloc config`"


def test_reference_names_every_setting_and_method():
    table = reference()
    for name in Settings.model_fields:
        assert f"`RELOC_{name.upper()}`" in table
    for method in ("views", "paper", "gatsloc", "hybrid"):
        assert f"| `{method}` |" in table
