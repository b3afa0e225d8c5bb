"""The example files load and validate as shipped."""

from __future__ import annotations

from pathlib import Path

import pytest

from voltsense.live.site import load_site
from voltsense.scenario import load_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize(
    "path",
    sorted(p for p in EXAMPLES.glob("*.toml") if not p.name.startswith("site")),
    ids=lambda p: p.name,
)
def test_example_scenarios_load(path):
    scenario = load_scenario(path)
    assert scenario.name == path.stem


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("site*.toml")), ids=lambda p: p.name)
def test_example_sites_load(path):
    site = load_site(path)
    assert site.pmus
