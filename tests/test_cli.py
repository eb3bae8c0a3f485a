"""evaluate.py: bad input ends with one sentence and exit code 2; a tiny sweep works."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402

TINY = [
    "--robots",
    "2",
    "--duration",
    "1",
    "--controllers",
    "smc",
    "--references",
    "circle",
    "--scenarios",
    "nominal",
]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--controllers", "pid"], "unknown controller 'pid'; choose from"),
        (["--references", "spiral"], "unknown reference 'spiral'; choose from"),
        (["--scenarios", "storm"], "unknown scenario 'storm'; choose from"),
        (["--robots", "0"], "--robots must be a positive integer, got 0"),
        (["--duration", "-5"], "--duration must be a positive number of seconds, got -5.0"),
        (["--gain", "kanayama.kx=nan"], "gain kanayama.kx must be finite"),
        (["--gain", "smc.eta=0.1,-1"], "gain eta must be finite and >= 0"),
        (["--json", "/etc/hostname/out.json"], "cannot write to /etc/hostname"),
    ],
)
def test_bad_input_is_one_sentence_and_exit_code_2(argv, message, capsys):
    assert evaluate.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and message in err[-1], err
    assert not any("Traceback" in line for line in err)


def test_existing_output_is_not_overwritten_without_the_flag(tmp_path, capsys):
    out = tmp_path / "sweep.json"
    out.write_text("keep me")
    assert evaluate.main([*TINY, "--json", str(out)]) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err
    assert out.read_text() == "keep me"


def test_tiny_sweep_writes_json_and_figures(tmp_path):
    """A real process: exit code 0, Markdown tables, the JSON schema, the figures."""
    out, figures = tmp_path / "sweep.json", tmp_path / "figures"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "evaluate.py"),
            *TINY,
            "--variants",
            "paper",
            "--json",
            str(out),
            "--figures",
            str(figures),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "### Table 4: circle" in proc.stdout and "| smc |" in proc.stdout
    assert "WARNING: the paper's circle is infeasible" in proc.stderr
    data = json.loads(out.read_text())
    assert data["schema"] == "jaxtrack.sweep/1"
    (cell,) = data["cells"]
    assert (cell["controller"], cell["reference"], cell["variant"], cell["scenario"]) == (
        "smc",
        "circle",
        "paper",
        "nominal",
    )
    assert cell["metrics"]["rmse"]["n"] == 2
    assert data["feasibility"]["circle"]["paper"]["feasible"] is False
    assert sorted(p.name for p in figures.iterdir()) == [
        f"circle_paper_nominal_{k}.png"
        for k in ("effort", "orientation_error", "position_error", "trajectories")
    ]


def test_unknown_flag_is_rejected_by_the_parser():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "evaluate.py"), "--robot", "3"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
