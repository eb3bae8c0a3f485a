"""evaluate.py: bad input ends with one sentence and exit code 2; a tiny sweep works."""

import errno
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from jaxtrack import evaluation
from jaxtrack.controllers import REGISTRY

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402

#: One tiny cell (2 robots, 1 s); TINY adds one controller.
CELL = ["--robots", "2", "--duration", "1", "--references", "circle", "--scenarios", "nominal"]
TINY = [*CELL, "--controllers", "smc"]
PROC = Path("/proc/self")


def error_line(capsys) -> str:
    """The last stderr line, checked to be an ``error:`` sentence with no traceback."""
    err = capsys.readouterr().err.strip().splitlines()
    assert err and not any("Traceback" in line for line in err), err
    assert err[-1].startswith("error: "), err
    return err[-1]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--controllers", "pid"], "unknown controller 'pid'; choose from"),
        (["--controllers", "pid+filter"], "unknown controller 'pid'; choose from"),
        (["--controllers", ""], "no controllers selected; choose from"),
        (["--references", "spiral"], "unknown reference 'spiral'; choose from"),
        (["--variants", "exact"], "unknown variant 'exact'; choose from paper, feasible."),
        (["--scenarios", "storm"], "unknown scenario 'storm'; choose from"),
        (
            ["--scenarios", "latency-3"],
            "unknown scenario 'latency-3'; choose from nominal, force, params, noise, "
            "combined, latency-2, latency-5, lag, heavy.",
        ),
        (["--robots", "0"], "--robots must be a positive integer, got 0"),
        (["--robots", "-3"], "--robots must be a positive integer, got -3"),
        (["--duration", "-5"], "--duration must be a positive number of seconds, got -5.0"),
        (["--duration", "0"], "--duration must be a positive number of seconds, got 0.0"),
        (["--duration", "nan"], "--duration must be a positive number of seconds, got nan"),
        (["--duration", "inf"], "--duration must be a positive number of seconds, got inf"),
        (["--duration", "1e30"], "--duration must be at most 21474836 s (2147483647 samples)"),
        (
            ["--seed", "99999999999999999999"],
            "--seed must be an integer from 0 to 4294967295, got 99999999999999999999.",
        ),
        (["--seed", "-1"], "--seed must be an integer from 0 to 4294967295, got -1."),
        (["--seed", "4294967296"], "--seed must be an integer from 0 to 4294967295"),
        (["--gain", "smc.eta"], "gain override 'smc.eta' must look like CONTROLLER.PARAM=VALUE."),
        (["--gain", "smc.eta=abc"], "has a value that is not a number."),
        (["--gain", "smc.bogus=1"], "controller 'smc' does not take those gains"),
        (
            ["--controllers", "smc", "--gain", "lqr.q=1"],
            "names controller 'lqr', which is not being evaluated.",
        ),
        (["--controllers", "kanayama", "--gain", "kanayama.kx=nan"], "gain kanayama.kx must be"),
        (
            ["--baseline", "lqr"],
            "--baseline 'lqr' is not one of the evaluated controllers (smc); name one of them",
        ),
        (["--baseline", "best"], "--baseline best needs at least two --controllers."),
        (
            ["--controllers", str(ROOT / "docs"), "smc"],
            "docs is not a training run (it has no train_config.json).",
        ),
        (["--gain", "smc.eta=0.1,-1"], "smc: eta must be 2 numbers (or one for all) >= 0"),
        (
            ["--gain", "smc.eta=1e30"],
            "smc: eta must be 2 numbers (or one for all) >= 0 and at most (26, 182) (m/s, "
            "rad/s), got 1e+30.",
        ),
        pytest.param(
            ["--json", "/proc/self/out.json"],
            "cannot write to /proc/self: /proc/self exists but does not accept new files",
            marks=pytest.mark.skipif(not PROC.is_dir(), reason="needs Linux's /proc"),
            id="json-into-proc",
        ),
        pytest.param(
            ["--figures", "/proc/self/figures"],
            "cannot write to /proc/self/figures: /proc/self exists but does not accept new",
            marks=pytest.mark.skipif(not PROC.is_dir(), reason="needs Linux's /proc"),
            id="figures-under-proc",
        ),
    ],
)
def test_bad_input_is_one_sentence_and_exit_code_2(argv, message, capsys):
    """After TINY (later flags win), so a check that broke runs one tiny cell, not a sweep."""
    assert evaluate.main([*TINY, *argv]) == 2
    assert message in error_line(capsys)


def test_output_under_a_file_says_it_is_a_file(tmp_path, capsys):
    (tmp_path / "notes").write_text("a file")
    assert evaluate.main([*TINY, "--json", str(tmp_path / "notes" / "out.json")]) == 2
    line = error_line(capsys)
    assert f"cannot write to {tmp_path / 'notes'}: {tmp_path / 'notes'} is a file, not a" in line
    assert evaluate.main([*TINY, "--markdown", str(tmp_path)]) == 2
    assert f"output path {tmp_path} is a directory; give a file name." in error_line(capsys)


def test_output_that_is_not_a_regular_file_is_refused_even_with_overwrite(tmp_path, capsys):
    """Writing renames a temporary file over the target: over a device (/dev/null) or a
    FIFO that would replace it by a plain file."""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    assert evaluate.main([*TINY, "--json", str(fifo), "--overwrite"]) == 2
    assert f"output path {fifo} is not a regular file; give a file name." in error_line(capsys)
    assert fifo.is_fifo()


def test_read_only_directory_gives_the_reason_the_system_gives(tmp_path, monkeypatch, capsys):
    """Root can write into a chmod 0500 directory, so the refusal is simulated: the
    message carries the errno's own reason (here EROFS), not a guess."""

    def refuse(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(evaluate.tempfile, "NamedTemporaryFile", refuse)
    assert evaluate.main([*TINY, "--json", str(tmp_path / "out.json")]) == 2
    assert error_line(capsys) == f"error: cannot write to {tmp_path}: Read-only file system."


def test_out_of_memory_is_one_sentence(monkeypatch, capsys):
    def too_big(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 6e11 bytes.")

    monkeypatch.setattr(evaluation, "sweep", too_big)
    assert evaluate.main(TINY) == 2
    assert error_line(capsys) == (
        "error: 2 robots x 1 s per cell do not fit in memory; use fewer --robots or a "
        "shorter --duration."
    )


def test_other_runtime_errors_are_not_disguised(monkeypatch):
    def broken(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("INTERNAL: something else")

    monkeypatch.setattr(evaluation, "sweep", broken)
    with pytest.raises(jax.errors.JaxRuntimeError, match="INTERNAL"):
        evaluate.main(TINY)


def test_existing_output_is_not_overwritten_without_the_flag(tmp_path, capsys):
    out = tmp_path / "sweep.json"
    out.write_text("keep me")
    assert evaluate.main([*TINY, "--json", str(out)]) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err
    assert out.read_text() == "keep me"


@pytest.mark.slow
def test_tiny_sweep_of_every_registered_controller_writes_json_and_figures(tmp_path):
    """A real process: every name in the registry (README: any of them, pd included) runs;
    exit code 0, Markdown tables, the JSON schema, the figures."""
    out, figures = tmp_path / "sweep.json", tmp_path / "figures"
    names = sorted(REGISTRY)
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "evaluate.py"),
            *CELL,
            "--controllers",
            *names,
            "--variants",
            "paper",
            "--baseline",
            "best",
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
    assert "### Table 4: circle" in proc.stdout
    assert all(f"| {name} |" in proc.stdout for name in names), proc.stdout
    assert "WARNING: the paper's circle is infeasible" in proc.stderr
    data = json.loads(out.read_text())
    assert data["schema"] == "jaxtrack.sweep/1"
    assert sorted(c["controller"] for c in data["cells"]) == names
    for cell in data["cells"]:
        assert (cell["reference"], cell["variant"], cell["scenario"]) == (
            "circle",
            "paper",
            "nominal",
        )
        assert cell["metrics"]["rmse"]["n"] == 2
    assert data["feasibility"]["circle"]["paper"]["feasible"] is False
    assert "### Ratio of mean RMSE against the best other baseline of the cell" in proc.stdout
    assert "### Ratio of mean Steady-state RMSE against the best other" in proc.stdout
    assert "### Improvement over SMC (%)" in proc.stdout
    (row,) = data["ratios"]["rows"]
    assert data["ratios"]["baseline"] == "best" and sorted(row["ratio"]) == names
    means = {c: row["values"][c]["mean"] for c in names}
    for c in names:  # each against the best of the others, two robots paired
        others = {o: m for o, m in means.items() if o != c}
        assert row["baseline"][c] == min(others, key=others.get)
        assert row["ratio"][c]["n"] == 2
    assert sorted(p.name for p in figures.iterdir()) == [
        f"circle_paper_nominal_{k}.png"
        for k in ("effort", "orientation_error", "position_error", "trajectories")
    ]


@pytest.mark.slow
def test_the_pose_filter_runs_each_controller_both_ways_and_compares_like_with_like(
    tmp_path, capsys
):
    """``--pose-filter both``: each controller raw and as NAME+filter on the same robots;
    with ``--baseline best`` a filtered controller's baseline is filtered, a raw one's raw
    (docs/EVALUATION.md, "The pose filter")."""
    out = tmp_path / "sweep.json"
    argv = ["--controllers", "kanayama", "smc", "lqr", "--references", "circle", "--variants"]
    argv += ["feasible", "--scenarios", "noise", "--robots", "3", "--duration", "2"]
    argv += ["--pose-filter", "both", "--baseline", "best", "--json", str(out)]
    assert evaluate.main(argv) == 0
    assert "| kanayama+filter |" in capsys.readouterr().out
    data = json.loads(out.read_text())
    names = ["kanayama", "kanayama+filter", "smc", "smc+filter", "lqr", "lqr+filter"]
    assert [c["controller"] for c in data["cells"]] == names
    (row,) = data["ratios"]["rows"]
    for name in names:
        filtered = name.endswith("+filter")
        same = [o for o in names if o != name and o.endswith("+filter") == filtered]
        means = {o: row["values"][o]["mean"] for o in same}
        assert row["baseline"][name] == min(means, key=means.get)
    rmse = {c["controller"]: c["metrics"]["rmse"]["mean"] for c in data["cells"]}
    assert all(rmse[n] != rmse[n + "+filter"] for n in ("kanayama", "smc", "lqr"))


class Terminal(io.StringIO):
    """A stderr that says it is a terminal (tqdm shows its bar only on one)."""

    def isatty(self) -> bool:
        return True


@pytest.mark.slow
def test_stress_cells_and_the_unseen_reference_are_accepted(capsys, monkeypatch):
    """docs/EVALUATION.md, "Stress cells": the stress scenarios and the rose reference run
    in the same Table 6 as the paper's scenarios, as segments of the controller's one
    compiled rollout (each with its own true plant). On a terminal, a bar counts the cells
    under the line that names the rollout."""
    terminal = Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    argv = ["--controllers", "kanayama", "--references", "rose", "--variants", "feasible"]
    argv += ["--scenarios", "nominal", "latency-5", "heavy", "--robots", "2", "--duration", "1"]
    assert evaluate.main(argv) == 0
    out = capsys.readouterr().out
    table = out.split("### Table 6: RMSE (m) by scenario, rose, feasible variant")[1]
    for scenario in ("nominal", "latency-5", "heavy"):
        assert f"| {scenario} |" in table
    shown = terminal.getvalue()
    assert "[1/1] kanayama: rose feasible: nominal, latency-5, heavy (3 cells" in shown
    assert " 0/3 " in shown and " 3/3 " in shown and "cell" in shown


def test_unknown_flag_is_rejected_by_the_parser():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "evaluate.py"), "--robot", "3"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr


def test_importing_evaluate_py_leaves_jax_unimported() -> None:
    """evaluate.py chooses the XLA device count (one per core) before jax is imported, so
    its module-level imports must not import jax (docs/DESIGN.md, "Scale")."""
    code = "import sys, evaluate; print('jax' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert out.stdout.strip() == "False"
