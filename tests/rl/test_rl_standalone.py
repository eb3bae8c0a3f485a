"""The engine stands alone: ``import jaxtrack.rl`` loads no part of the tracking stack.

``jaxtrack/__init__.py`` loads its public names lazily (PEP 562), so importing the package
for ``jaxtrack.rl`` costs nothing else; ``import jaxtrack as jt; jt.simulate`` still works.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _python(code: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_import_jaxtrack_rl_loads_nothing_of_the_tracking_stack() -> None:
    # the command of docs/RL.md, "What it is", then every jaxtrack module it loaded
    out = _python(
        "import jaxtrack.rl, sys, json; print('jaxtrack.controllers' in sys.modules); "
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('jaxtrack'))))"
    )
    first, second = out.splitlines()
    assert first == "False"
    loaded = json.loads(second)
    assert loaded[0] == "jaxtrack"
    # besides the engine, only the standard-library (and NumPy) utilities it shares with the CLIs
    shared = {"jaxtrack.checks", "jaxtrack.paths", "jaxtrack.seeds"}
    assert all(m.startswith("jaxtrack.rl") or m in shared for m in loaded[1:]), loaded


def test_lazy_package_keeps_its_public_names() -> None:
    report = json.loads(
        _python(
            "import jaxtrack as jt, sys, json; "
            "before = 'jaxtrack.rollout' in sys.modules; "
            "names = dir(jt); "
            "sim = jt.simulate; "
            "from jaxtrack import RobotParams, controllers; "
            "import jaxtrack.rollout; "
            "print(json.dumps(dict(before=before, names=names, all=jt.__all__, "
            "same=sim is jaxtrack.rollout.simulate, "
            "robot=RobotParams.__module__, ctl=controllers.__name__)))"
        )
    )
    assert report["before"] is False  # nothing loaded by ``import jaxtrack``
    assert report["same"] is True
    assert report["robot"] == "jaxtrack.robot" and report["ctl"] == "jaxtrack.controllers"
    public = {
        "RobotParams",
        "Rollout",
        "check_feasibility",
        "controllers",
        "disturbances",
        "evaluate_metrics",
        "metrics",
        "references",
        "simulate",
    }
    assert set(report["all"]) == public
    assert public <= set(report["names"])


def test_lazy_attributes_resolve_to_the_real_objects() -> None:
    import jaxtrack as jt
    from jaxtrack import references, robot, rollout

    assert jt.simulate is rollout.simulate and jt.Rollout is rollout.Rollout
    assert jt.RobotParams is robot.RobotParams
    assert jt.check_feasibility is references.check_feasibility
    for name in ("controllers", "disturbances", "metrics", "references"):
        assert isinstance(getattr(jt, name), types.ModuleType)
        assert getattr(jt, name).__name__ == f"jaxtrack.{name}"
    assert jt.tracking.__name__ == "jaxtrack.tracking"  # any submodule, as before
    with pytest.raises(AttributeError, match="^module 'jaxtrack' has no attribute 'no_such'$"):
        jt.no_such  # noqa: B018
