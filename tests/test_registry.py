"""The one registry of controller names and the views derived from it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import pytest

import jaxtrack as jt
from jaxtrack import evaluation, tuning
from jaxtrack.controllers import REGISTRY, registry
from jaxtrack.controllers.base import stateless_init
from jaxtrack.tracking import feed_forward, tracking_error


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
    """Adding one entry is enough: the builders (``controllers.REGISTRY`` too), the paper
    names, the structures and the tuning builders are all views of ``registry.ENTRIES``."""
    extra = registry.Entry(jt.controllers.kanayama, "Extra", "a test entry")
    monkeypatch.setitem(registry.ENTRIES, "extra", extra)
    assert registry.builders()["extra"] is jt.controllers.kanayama
    assert REGISTRY["extra"] is jt.controllers.kanayama and "extra" not in registry.STRUCTURES
    assert set(registry.STRUCTURES) == {"td3", "td3-pd", "lqr-rl", "hybrid"}
    assert registry.structure("td3").name == "td3"
    assert registry.paper_names()["extra"] == "Extra"
    raw = [name for name in tuning.GRIDS if not name.endswith(jt.pose_filter.SUFFIX)]
    assert {n: tuning.BUILDERS[n] for n in raw} == {n: registry.builders()[n] for n in raw}
    for name in set(tuning.GRIDS) - set(raw):  # NAME+filter: the registry's NAME, filtered
        assert tuning.BUILDERS[name]().name == name
        assert jt.pose_filter.base_name(name) in raw


def test_unknown_controller_name_is_one_sentence():
    with pytest.raises(ValueError, match=r"unknown controller 'nope'; choose from kanayama, "):
        evaluation.sweep(["nope"], robots=1, duration=0.1)


def toy(k: float = 1.0) -> jt.controllers.Controller:
    """A toy proportional law on the feed-forward: ``u = u_ff + k (e1, e2)``."""
    gain = jnp.float32(k)

    def apply(params, state, measurement, reference):
        error = tracking_error(measurement.pose, reference)
        return feed_forward(error, reference) + params * error[:2], state

    return jt.controllers.Controller(gain, stateless_init, apply, "toy")


@pytest.mark.slow
def test_a_new_controller_is_one_entry_and_evaluate_py_runs_it(monkeypatch, tmp_path, capsys):
    """One entry registers a fixed-gain controller: ``evaluate.py`` builds it by name, takes
    ``--gain toy.k=...`` for its builder, and reports the numbers the sweep gives for the
    same controller; without the entry the name is refused."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import evaluate

    cell = ["--robots", "2", "--duration", "1", "--references", "circle"]
    cell += ["--variants", "feasible", "--scenarios", "nominal"]
    assert evaluate.main([*cell, "--controllers", "toy"]) == 2
    assert "unknown controller 'toy'" in capsys.readouterr().err
    monkeypatch.setitem(registry.ENTRIES, "toy", registry.Entry(toy, None, "a toy law"))
    assert "toy" in REGISTRY and "toy" not in registry.STRUCTURES
    rmse = {}
    for k in ("1.0", "0.0"):
        out = tmp_path / f"toy-{k}.json"
        argv = [*cell, "--controllers", "toy", "--gain", f"toy.k={k}", "--json", str(out)]
        assert evaluate.main(argv) == 0
        (entry,) = json.loads(out.read_text())["cells"]
        rmse[k] = entry["metrics"]["rmse"]["mean"]
    assert "toy" in capsys.readouterr().out
    ours = evaluation.sweep(
        {"toy": toy(1.0)},
        references=("circle",),
        variants=("feasible",),
        scenarios=("nominal",),
        robots=2,
        duration=1.0,
    )
    assert rmse["1.0"] == pytest.approx(ours.cells[0].metrics["rmse"]["mean"], rel=1e-6)
    assert rmse["0.0"] != pytest.approx(rmse["1.0"], rel=1e-3)  # the gain reached the law


def test_evaluate_py_defaults_are_the_registries_views():
    """evaluate.py writes its defaults out (it may not import JAX before it sets the device
    count); they must be what the registries say."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import evaluate

    config = evaluate.EvaluateConfig()
    assert config.references == evaluation.PAPER_REFERENCES
    assert config.scenarios == jt.disturbances.SCENARIOS
    assert config.variants == evaluation.VARIANTS
    assert set(config.controllers) <= set(REGISTRY)
    evaluated = jt.references.named_references("paper", "stress")
    assert evaluation.REFERENCES.keys() == evaluated.keys() == {"circle", "figure_eight", "rose"}
