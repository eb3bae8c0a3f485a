"""The notebooks run top to bottom (nbclient, a fresh kernel), and every cell that draws
shows its figure (an inline PNG with something on it)."""

import base64
import io
import re
from pathlib import Path

import matplotlib.image
import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
#: A cell draws if it calls pyplot (``plt.plot(...)``) or a jaxtrack.plotting function.
DRAWS = re.compile(r"\b(?:plt|plotting)\.\w+\(")


def draws(cell) -> bool:
    return cell.cell_type == "code" and bool(DRAWS.search(cell.source))


def images(cell) -> list[np.ndarray]:
    """The PNGs a cell displayed, decoded to pixel arrays."""
    return [
        matplotlib.image.imread(io.BytesIO(base64.b64decode(o.data["image/png"])), format="png")
        for o in cell.outputs
        if o.output_type in ("display_data", "execute_result") and "image/png" in o.get("data", {})
    ]


def test_drawing_cells_are_detected():
    """The detector sees pyplot and jaxtrack.plotting calls, not their imports."""
    code = nbformat.v4.new_code_cell
    assert draws(code("plotting.trajectory_figure(run, robots=8);"))
    assert draws(code("x = 1\nplt.plot(etas, rmse, 'o-')"))
    assert not draws(code("import matplotlib.pyplot as plt\nfrom jaxtrack import plotting"))
    assert not draws(nbformat.v4.new_markdown_cell("plt.plot(x)"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
@pytest.mark.slow
def test_notebook_executes_and_shows_its_figures(path, monkeypatch):
    # The kernel inherits our environment; an MPLBACKEND set for headless runs (Agg)
    # would replace the inline backend that Jupyter gives a user.
    monkeypatch.delenv("MPLBACKEND", raising=False)
    # learned_gains.ipynb shrinks its robot counts, durations and fallback training
    monkeypatch.setenv("JAXTRACK_NOTEBOOK_TINY", "1")
    # the kernel shares the suite's persistent compilation cache (tests/conftest.py)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(path.parent.parent / ".jax_cache"))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    ).execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    drawing = [i for i, cell in enumerate(nb.cells) if draws(cell)]
    assert drawing, f"{path.name} has no cell that draws"
    for i in drawing:
        shown = images(nb.cells[i])
        assert shown, f"{path.name} cell {i} draws but displays no image:\n{nb.cells[i].source}"
        # Something drawn: more than the background colour.
        assert all(len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 10 for img in shown)
