"""The installed package is found wherever a user's script runs.

A user who clones the repository as ``jaxtrack/`` and runs a script from the clone's parent
directory has, first on ``sys.path``, a folder ``jaxtrack/`` without ``__init__.py``. With
setuptools' import-hook editable install, Python takes that folder as an empty namespace
package and ``jaxtrack.references`` does not exist; the path-entry install configured in
``pyproject.toml`` (``package-dir``) makes the real package win.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def test_a_folder_named_jaxtrack_beside_a_script_does_not_shadow_the_package(tmp_path) -> None:
    (tmp_path / "jaxtrack").mkdir()  # the clone's folder, as seen from its parent
    (tmp_path / "jaxtrack" / "README.md").write_text("a clone\n")
    script = tmp_path / "mine.py"
    script.write_text(
        "import importlib.util\nspec = importlib.util.find_spec('jaxtrack')\nprint(spec.origin)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    # the installed package (this checkout's with the README's editable install; a namespace
    # package has no origin and prints None)
    origin = out.stdout.strip()
    assert origin.endswith(str(Path("jaxtrack") / "__init__.py")), origin
    assert Path(origin).parent != tmp_path / "jaxtrack"
