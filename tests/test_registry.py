"""The one registry of controller names and the views derived from it."""

from __future__ import annotations

import pytest

import jaxtrack as jt
from jaxtrack import evaluation, tuning
from jaxtrack.controllers import REGISTRY, registry


def test_every_builder_builds_the_controller_of_its_name():
    assert set(REGISTRY) == {"kanayama", "smc", "lqr", "nnfz", "pd", "hybrid-fixed"}
    for name, build in REGISTRY.items():
        controller = build()
        assert isinstance(controller, jt.controllers.Controller)
        assert controller.name == name


def test_paper_names_cover_the_paper_rows_once_each():
    """Every row of the paper's Tables 4-5 has exactly one of our names, including the
    trained runs that have no builder (td3, lqr-rl, hybrid)."""
    names = evaluation.PAPER_NAMES
    assert sorted(names.values()) == sorted(evaluation.PAPER_TABLE4)
    assert sorted(names.values()) == sorted(evaluation.PAPER_TABLE5)
    assert {names["td3"], names["lqr-rl"], names["hybrid"]} == {"TD3", "LQR+RL", "Hybrid"}
    for name in ("td3", "lqr-rl", "hybrid"):
        assert registry.ENTRIES[name].builder is None and name not in REGISTRY


def test_derived_views_follow_the_entries(monkeypatch):
    """Adding one entry is enough: the builders, the paper names and the tuning builders
    are all views of ``registry.ENTRIES``."""
    extra = registry.Entry(jt.controllers.kanayama, "Extra", "a test entry")
    monkeypatch.setitem(registry.ENTRIES, "extra", extra)
    assert registry.builders()["extra"] is jt.controllers.kanayama
    assert registry.paper_names()["extra"] == "Extra"
    assert tuning.BUILDERS == {name: registry.builders()[name] for name in tuning.GRIDS}


def test_unknown_controller_name_is_one_sentence():
    with pytest.raises(ValueError, match=r"unknown controller 'nope'; choose from kanayama, "):
        evaluation.sweep(["nope"], robots=1, duration=0.1)
