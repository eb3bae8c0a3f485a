"""train.py: a tiny run end to end, exact resume after kill -9, bad input, loading runs.

The runs are subprocesses of ``train.py`` on a tiny ``td3``-structure config (its
environment compiles fastest); they share a persistent JAX compilation cache, so only
the first one pays for most of the compilation.
"""

from __future__ import annotations

import csv
import dataclasses
import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import train  # noqa: E402
from jaxtrack import learned  # noqa: E402
from jaxtrack.learned import driver  # noqa: E402

CHUNKS = 12
TINY = [
    "--controller",
    "td3",
    "--num-envs",
    "4",
    "--total-steps",
    str(CHUNKS * 10 * 4),
    "--td3.learning-starts",
    "40",
    "--td3.batch-size",
    "16",
    "--td3.buffer-size",
    "1000",
    "--td3.hidden-sizes",
    "16",
    "16",
    "--td3.steps-per-chunk",
    "10",
    "--td3.checkpoint-every",
    "1",
    "--td3.keep-checkpoints",
    "2",
    "--validate-every",
    "6",
    "--validation-references",
    "2",
    "--validation-duration",
    "1",
    "--env.episode-seconds",
    "2",
    # a history in the observation and randomised plants, so that every tiny-run test
    # (resume after kill -9 included) runs through them
    "--env.history",
    "2",
    "--env.plant.actuator-lag",
    "0",
    "0.1",
    "--env.plant.latency-steps",
    "0",
    "3",
    "--no-progress",
]
FINAL = ["--eval-robots", "2", "--eval-duration", "1", "--baselines", "smc"]


@pytest.fixture(scope="module")
def env_vars() -> dict[str, str]:
    cache = ROOT / ".jax_cache"  # as tests/conftest.py
    return {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "JAX_COMPILATION_CACHE_DIR": str(cache),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }


def run_train(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, env_vars) -> tuple[Path, str]:
    """One uninterrupted tiny run with the final comparison (against smc)."""
    out = tmp_path_factory.mktemp("runs") / "tiny"
    proc = run_train([*TINY, *FINAL, "--out", str(out)], env_vars)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stdout


def rows_of(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_tiny_run_writes_the_run_directory(tiny_run):
    run, stdout = tiny_run
    config = learned.TrainConfig.from_dict(json.loads((run / "train_config.json").read_text()))
    assert (config.controller, config.num_envs, config.td3.hidden_sizes) == ("td3", 4, (16, 16))
    assert config.env.episode_seconds == 2.0
    # the history and the plant ranges are recorded and restored
    assert config.env.history == 2
    assert config.env.plant.actuator_lag == (0.0, 0.1)
    assert config.env.plant.latency_steps == (0, 3)
    rows = rows_of(run)
    assert [int(r["chunk"]) for r in rows] == list(range(1, CHUNKS + 1))
    assert set(learned.VALIDATION_FIELDS) <= set(rows[0])
    validated = [int(r["chunk"]) for r in rows if r["val_rmse"]]
    assert validated == [6, 12]  # every --validate-every chunks and after the last
    for r in rows:
        if r["val_rmse"]:
            parts = [float(r[f"val_rmse_{s}"]) for s in learned.VALIDATION_SCENARIOS]
            assert float(r["val_rmse"]) == pytest.approx(np.mean(parts), rel=1e-6)
            assert all(0 < p < 10 for p in parts)
    png = (run / "learning_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    summary = json.loads((run / "summary.json").read_text())
    # model selection: the validated chunk with the lowest validation RMSE
    best = min((r for r in rows if r["val_rmse"]), key=lambda r: float(r["val_rmse"]))
    assert summary["selected"]["chunk"] == int(best["chunk"])
    assert summary["selected"]["val_rmse"] == pytest.approx(float(best["val_rmse"]), rel=1e-6)
    assert (run / learned.BEST_FILE).is_file()
    assert summary["env_steps"] == CHUNKS * 10 * 4 == int(rows[-1]["env_steps"])
    assert summary["updates"] == int(rows[-1]["updates"]) > 0
    zero = summary["zero_action_validation"]  # the dashed line of the learning curve
    assert set(zero) == set(learned.VALIDATION_FIELDS) and 0 < zero["val_rmse"] < 10
    cells = {(c["reference"], c["scenario"]) for c in summary["comparison"]}
    # trained on randomised plants: compared in the stress cells too
    scenarios = ("nominal", "noise", "lag", "latency-5", "heavy")
    assert cells == {(r, s) for r in ("circle", "figure_eight") for s in scenarios}
    for cell in summary["comparison"]:
        assert set(cell["rmse"]) == {"td3", "smc"} and set(cell["ratio"]) == {"smc"}
        assert cell["ratio"]["smc"]["n"] == 2
        entry = cell["ratio_of_means"]["smc"]
        assert entry["n"] == 2 and entry["ratio"] == pytest.approx(
            cell["rmse"]["td3"]["mean"] / cell["rmse"]["smc"]["mean"], rel=1e-9
        )
        assert cell["best_baseline"] == "smc"
    assert "ratio of mean RMSE [95 % CI]" in stdout and "A ratio below 1 means" in stdout
    # the last line before where the run is: one sentence of verdict, also in summary.json
    assert summary["verdict"].startswith("Verdict: td3 is ")
    assert summary["verdict"] in stdout.splitlines()
    assert f"run: {run}" in stdout and f"summary: {run / 'summary.json'}" in stdout


@pytest.mark.slow
def test_load_run_gives_the_selected_actor_and_evaluate_py_runs_it(tiny_run, tmp_path, capsys):
    run, _ = tiny_run
    loaded, last = learned.load_run(run), learned.load_run(run, checkpoint="last")
    selected = json.loads((run / "summary.json").read_text())["selected"]
    assert loaded.step == selected["chunk"] and last.step == CHUNKS
    assert loaded.config.controller == "td3"
    if selected["chunk"] != CHUNKS:  # an earlier chunk's actor, not the last one
        with pytest.raises(AssertionError):
            chex.assert_trees_all_equal(loaded.actor_params, last.actor_params)
    with pytest.raises(ValueError, match="checkpoint must be one of best, last, got 'first'"):
        learned.load_run(run, checkpoint="first")
    controller = learned.load_controller(run)
    assert controller.name.startswith("policy")
    import evaluate

    out = tmp_path / "sweep.json"
    args = ["--controllers", str(run), "smc", "--references", "circle", "--variants", "feasible"]
    args += ["--robots", "2", "--duration", "1", "--json", str(out), "--baseline", "best"]
    assert evaluate.main(args) == 0, capsys.readouterr().err
    printed = capsys.readouterr()
    # progress names the cells and counts the compiled rollouts
    assert f"[1/2] {run}: circle feasible: nominal, force, params, noise, combined (5 cells" in (
        printed.err
    )
    assert "[2/2] smc: circle feasible:" in printed.err
    # the ratios are explained once, and the output ends with the run's verdict
    assert printed.out.count("How to read the ratios") == 1
    last = printed.out.strip().splitlines()[-1]
    assert last.startswith(f"Verdict: {run} is ") and "vs smc" in last
    cells = json.loads(out.read_text())["cells"]
    assert {c["controller"] for c in cells} == {str(run), "smc"}
    # evaluate.py's draws are the final comparison's: the same RMSE for the loaded run
    summary = json.loads((run / "summary.json").read_text())
    for scenario in ("nominal", "noise"):
        ours = next(
            c
            for c in summary["comparison"]
            if (c["reference"], c["scenario"]) == ("circle", scenario)
        )
        theirs = next(c for c in cells if c["controller"] == str(run) and c["scenario"] == scenario)
        assert theirs["metrics"]["rmse"]["mean"] == pytest.approx(
            ours["rmse"]["td3"]["mean"], rel=1e-4
        )


@pytest.mark.slow
def test_the_selected_model_is_the_best_validation_not_the_last(tmp_path, monkeypatch):
    """Model selection (docs/HYBRID.md, "Model selection"): a validator that scores chunk 6
    better than chunk 12 makes chunk 6's actor the selected model: in summary.json, in
    best_actor.msgpack, in what load_run returns and what the run returns."""
    import tyro

    argv = [*TINY, "--no-final-evaluation", "--out", str(tmp_path / "run")]
    plan = driver.prepare(tyro.cli(learned.TrainConfig, args=argv))
    seen: dict[int, object] = {}
    scores = iter([0.30, 0.20, 0.50])  # the zero action, chunk 6, chunk 12

    def validate(actor_params):
        seen[len(seen)] = jax.tree_util.tree_map(np.asarray, actor_params)
        rmse = next(scores)
        return {"val_rmse": rmse, "val_rmse_nominal": rmse, "val_rmse_noise": rmse}

    plan = dataclasses.replace(plan, validate=validate)
    result = driver.run_plan(plan, log=lambda _: None)
    assert result.summary["selected"] == {"chunk": 6, "val_rmse": 0.20}
    chex.assert_trees_all_equal(result.actor_params, seen[1])
    loaded = learned.load_run(result.run_dir)
    assert loaded.step == 6
    chex.assert_trees_all_equal(loaded.actor_params, seen[1])
    last = learned.load_run(result.run_dir, checkpoint="last")
    assert last.step == CHUNKS
    chex.assert_trees_all_equal(last.actor_params, seen[2])


#: A tiny run of the analytic-gradient trainer: 6 updates of 4 robots x 3 decisions.
TINY_APG = [
    "--algorithm",
    "apg",
    "--num-envs",
    "4",
    "--apg.iterations",
    "6",
    "--apg.horizon",
    "3",
    "--validate-every",
    "2",
    "--validation-references",
    "2",
    "--validation-duration",
    "1.0",
    "--no-progress",
]


@pytest.mark.slow
def test_an_apg_run_selects_its_best_validation_and_loads_like_a_td3_run(tmp_path):
    """``--algorithm apg``: a validator that scores update 4 best makes its actor the
    selected model (summary.json, best_actor.msgpack, load_run), metrics.csv has one row
    per update with the validations where they ran, the actor moved from its start, and
    the run is a controller of its structure."""
    import tyro

    argv = [*TINY_APG, "--no-final-evaluation", "--out", str(tmp_path / "apg")]
    plan = driver.prepare(tyro.cli(learned.TrainConfig, args=argv))
    seen: dict[int, object] = {}
    scores = iter([0.30, 0.25, 0.20, 0.40])  # the zero action, updates 2, 4, 6

    def validate(actor_params):
        seen[len(seen)] = jax.tree_util.tree_map(np.asarray, actor_params)
        rmse = next(scores)
        return {"val_rmse": rmse, "val_rmse_nominal": rmse, "val_rmse_noise": rmse}

    result = driver.run_plan(dataclasses.replace(plan, validate=validate), log=lambda _: None)
    assert result.summary["algorithm"] == "apg"
    assert result.summary["selected"] == {"chunk": 4, "val_rmse": 0.20}
    assert result.summary["env_steps"] == 6 * 4 * 3
    rows = rows_of(result.run_dir)
    assert [int(r["chunk"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [r["val_rmse"] != "" for r in rows] == [False, True, False, True, False, True]
    assert all(float(r["grad_norm"]) > 0 for r in rows)
    chex.assert_trees_all_equal(result.actor_params, seen[2])
    loaded = learned.load_run(result.run_dir)
    assert loaded.step == 4 and loaded.config.algorithm == "apg"
    chex.assert_trees_all_equal(loaded.actor_params, seen[2])
    moved = jax.tree_util.tree_map(lambda a, b: np.max(np.abs(a - b)), seen[1], seen[3])
    assert max(jax.tree_util.tree_leaves(moved)) > 0  # the updates changed the actor
    controller = learned.load_controller(result.run_dir)
    assert controller.name.endswith("hybrid")
    with pytest.raises(ValueError, match="apg run, whose only actor is its selected one"):
        learned.load_run(result.run_dir, checkpoint="last")


def test_apg_options_that_do_not_apply_are_refused_in_one_sentence(tmp_path, capsys):
    """--seeds and --resume with --algorithm apg, and an unknown algorithm: exit 2, one
    sentence, nothing written."""
    out = tmp_path / "run"
    cases = [
        (["--algorithm", "apg", "--seeds", "2"], "trains one seed per run"),
        (["--algorithm", "apg", "--resume"], "does not resume"),
        (["--algorithm", "ppo"], "unknown algorithm 'ppo'; choose from td3, apg."),
    ]
    for args, message in cases:
        assert train.main([*args, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert not out.exists()


@pytest.mark.slow
def test_resume_after_kill_9_ends_with_the_uninterrupted_parameters(tiny_run, tmp_path, env_vars):
    reference, _ = tiny_run
    out = tmp_path / "killed"
    args = [*TINY, "--no-final-evaluation", "--out", str(out)]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *args],
        cwd=ROOT,
        env=env_vars,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 900
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "metrics.csv").exists() and len(rows_of(out)) >= 3:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    done = len(rows_of(out))
    assert 3 <= done < CHUNKS
    resumed = run_train([*args, "--resume"], env_vars)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    # it continued from the last checkpoint before the kill, not from scratch
    start = json.loads((out / "summary.json").read_text())["start_chunk"]
    assert 1 <= start <= done
    assert f"resumed {out} at chunk {start} of {CHUNKS} " in resumed.stderr
    a, b = (learned.load_run(r, checkpoint="last") for r in (reference, out))
    assert a.step == b.step == CHUNKS
    chex.assert_trees_all_equal(a.actor_params, b.actor_params)
    a, b = learned.load_run(reference), learned.load_run(out)  # the same selected model
    assert a.step == b.step
    chex.assert_trees_all_equal(a.actor_params, b.actor_params)
    keep = ("env_steps", "updates", "critic_loss", "actor_loss", "mean_q", "val_rmse")
    assert [{k: r[k] for k in keep} for r in rows_of(out)] == [
        {k: r[k] for k in keep} for r in rows_of(reference)
    ]


# --------------------------------------------------------------------------------------
# Bad input: one sentence, exit code 2, nothing a user wrote is touched
# --------------------------------------------------------------------------------------


def fingerprint(path: Path) -> dict[str, str]:
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def fails(argv: list[str], message: str, capsys) -> None:
    assert train.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "no error message"
    assert err[-1].startswith("error: ") and message in err[-1], err
    assert not any("Traceback" in line for line in err)


@pytest.fixture(scope="module")
def seeds_run(tmp_path_factory, env_vars) -> tuple[Path, str]:
    """``--seeds 2`` with ``--batching loop``: seed 0 must be the tiny run, bit for bit."""
    out = tmp_path_factory.mktemp("runs") / "group"
    proc = run_train(
        [*TINY, *FINAL, "--seeds", "2", "--batching", "loop", "--out", str(out)], env_vars
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stdout


def without_wall_time(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "env_steps_per_s")} for r in rows]


@pytest.mark.slow
def test_seeds_trains_each_agent_as_its_own_run(tiny_run, seeds_run, tmp_path, capsys):
    group, stdout = seeds_run
    single = tiny_run[0]
    assert json.loads((group / "train_group.json").read_text())["seeds"] == 2
    first, second = (learned.load_run(group / f"seed-{s}") for s in (0, 1))
    assert (first.config.seed, second.config.seed, first.config.seeds) == (0, 1, 1)
    # one agent of the group is its single run: the same actor and metrics, bit for bit
    chex.assert_trees_all_equal(first.actor_params, learned.load_run(single).actor_params)
    assert without_wall_time(rows_of(group / "seed-0")) == without_wall_time(rows_of(single))
    gap = jax.tree_util.tree_map(
        lambda a, b: float(jnp.max(jnp.abs(a - b))), first.actor_params, second.actor_params
    )
    assert min(jax.tree_util.tree_leaves(gap)) > 0  # the other seed trained otherwise
    summaries = [json.loads((group / f"seed-{s}" / "summary.json").read_text()) for s in (0, 1)]
    ours = json.loads((single / "summary.json").read_text())["comparison"]
    for row, theirs in zip(summaries[0]["comparison"], ours, strict=True):  # one sweep for both
        assert row["rmse"]["td3-seed0"] == theirs["rmse"]["td3"]
        assert row["rmse"]["smc"] == theirs["rmse"]["smc"]
    assert summaries[1]["group"] == {"run_dir": str(group), "seeds": 2, "batching": "loop"}
    assert (group / "seed-1" / "learning_curve.png").is_file()
    for s in (0, 1):
        assert f"run: {group / f'seed-{s}'}" in stdout
        assert f"\nVerdict: td3-seed{s} is " in stdout
    with pytest.raises(ValueError, match="holds 2 runs trained together .* e.g. .*seed-0"):
        learned.load_run(group)
    # the group's own directory is what --resume and --overwrite check (the batch resume
    # itself is tests/rl/test_rl_many.py's); nothing is written by a refused command
    copy = tmp_path / "group"
    shutil.copytree(group, copy)
    before = fingerprint(copy)
    args = [*TINY, "--seeds", "2", "--batching", "loop", "--no-final-evaluation"]
    fails([*args, "--seeds", "3", "--out", str(copy), "--resume"], "seeds: 2 vs 3", capsys)
    fails([*args, "--out", str(copy)], "already holds a training run; pass --resume", capsys)
    fails([*TINY, "--out", str(copy), "--resume"], "holds no training run (no train_config", capsys)
    assert fingerprint(copy) == before
    stored = learned.TrainConfig.from_dict(json.loads((copy / "train_group.json").read_text()))
    plan = learned.prepare(dataclasses.replace(stored, out=copy, resume=True))
    assert plan.trainer.num_agents == 2 and plan.run_dir == copy  # every agent's checkpoint fits


@pytest.mark.slow
def test_seeds_that_the_devices_do_not_divide_are_refused(env_vars, tmp_path):
    env = {**env_vars, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    proc = run_train([*TINY, "--seeds", "3", "--out", str(tmp_path / "g")], env)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "error: --seeds 3 cannot be split evenly over the 2 local devices (the agents are "
        "sharded over them); use a multiple of 2 or --batching loop."
    )
    assert not (tmp_path / "g").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["--controller", "pid"],
            "unknown controller 'pid'; choose from td3, td3-pd, lqr-rl, hybrid.",
        ),
        (["--seeds", "0"], "--seeds must be a positive integer, got 0."),
        (
            ["--seeds", "2", "--batching", "scan"],
            "--batching must be one of vmap, loop, got 'scan'.",
        ),
        (["--resume", "--overwrite"], "--resume and --overwrite exclude each other"),
        (["--baselines", "pid"], "unknown baseline 'pid'; choose from"),
    ],
)
def test_bad_options_are_one_sentence(argv, message, capsys, tmp_path):
    fails([*argv, "--out", str(tmp_path / "new")], message, capsys)
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--num-envs", "0"], "num_envs must be a positive integer, got 0."),
        (["--total-steps", "-5"], "total_steps must be a positive integer, got -5."),
        (["--td3.batch-size", "0"], "batch_size must be a positive integer, got 0."),
        (
            ["--env.plant.actuator-lag", "0.2", "0.1"],
            "plant range actuator_lag has low 0.2 > high 0.1.",
        ),
        (["--env.plant.actuator-lag", "-1", "0.1"], "plant range actuator_lag must be >= 0"),
        (["--env.history", "0"], "history must be None (eq. 13 alone)"),
    ],
)
def test_bad_engine_options_are_one_sentence_in_tyros_box(argv, message, capsys, tmp_path):
    """The engine's config refuses these when it is made; tyro shows that sentence."""
    assert train.main([*argv, "--out", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert not (tmp_path / "new").exists()


def test_resume_needs_a_run(tmp_path, capsys):
    fails(["--resume", "--out", str(tmp_path / "nothing")], "is missing", capsys)
    (tmp_path / "empty").mkdir()
    fails(["--resume", "--out", str(tmp_path / "empty")], "is empty", capsys)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    fails(["--resume", "--out", str(tmp_path / "other")], "holds no training run", capsys)


@pytest.mark.slow
def test_an_occupied_out_is_never_overwritten_by_mistake(tiny_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    before = fingerprint(run)
    fails([*TINY, "--out", str(run)], "already holds a training run; pass --resume", capsys)
    fails([*TINY, "--seed", "1", "--out", str(run), "--resume"], "seed: 0 vs 1", capsys)
    assert train.main([*TINY, "--num-envs", "0", "--out", str(run), "--overwrite"]) == 2
    assert "num_envs must be a positive integer, got 0." in capsys.readouterr().err
    assert fingerprint(run) == before
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    fails([*TINY, "--out", str(mine), "--overwrite"], "holds no training run", capsys)
    assert (mine / "thesis.tex").read_text() == "years of work"


@pytest.mark.slow
def test_missing_corrupt_or_foreign_checkpoints_are_refused(tiny_run, tmp_path, capsys):
    import evaluate

    tiny = tiny_run[0]
    missing = tmp_path / "missing"
    shutil.copytree(tiny, missing)
    shutil.rmtree(missing / "checkpoints")
    fails([*TINY, "--out", str(missing), "--resume"], "holds no checkpoint", capsys)
    with pytest.raises(ValueError, match="holds no checkpoint"):
        learned.load_run(missing, checkpoint="last")
    assert learned.load_run(missing).step == learned.load_run(tiny).step  # the selected model
    (missing / learned.BEST_FILE).unlink()
    with pytest.raises(ValueError, match="holds no checkpoint"):
        learned.load_run(missing)

    foreign = tmp_path / "foreign"
    shutil.copytree(tiny, foreign)
    stored = json.loads((foreign / "train_config.json").read_text())
    stored["controller"] = "hybrid"  # the checkpoint holds a td3-structure actor
    (foreign / "train_config.json").write_text(json.dumps(stored))
    before = fingerprint(foreign)
    hybrid_args = [a if a != "td3" else "hybrid" for a in TINY]
    fails([*hybrid_args, "--out", str(foreign), "--resume"], "does not fit a 'hybrid' run", capsys)
    assert evaluate.main(["--controllers", str(foreign), "--robots", "2", "--duration", "1"]) == 2
    assert "does not fit a 'hybrid' run" in capsys.readouterr().err
    assert fingerprint(foreign) == before  # nothing was set aside or rewritten

    corrupt = tmp_path / "corrupt"
    shutil.copytree(tiny, corrupt)
    for step in (corrupt / "checkpoints").iterdir():
        for f in (step / "state").rglob("*"):
            if f.is_file() and f.stat().st_size > 100:
                data = bytearray(f.read_bytes())
                data[len(data) // 2] ^= 0xFF
                f.write_bytes(bytes(data))
    with pytest.warns(RuntimeWarning, match="truncated or corrupt"):
        with pytest.raises(ValueError, match="no valid checkpoint is left"):
            learned.load_run(corrupt, checkpoint="last")
    # the selected model is its own file: damaged checkpoints leave it loadable
    chex.assert_trees_all_equal(
        learned.load_run(corrupt).actor_params, learned.load_run(tiny).actor_params
    )


def test_help_lists_each_option_once():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--help"],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0
    assert proc.stdout.count("--num-envs") == 1 and proc.stdout.count("--total-steps") == 1
    assert "--td3.num-envs" not in proc.stdout and "--td3.batch-size" in proc.stdout


def test_checkpoints_keep_zero_size_leaves(tmp_path):
    """A zero-latency actuator has an empty delay line: orbax cannot store such an array."""
    from jaxtrack.rl import Checkpointer, TD3Config

    config = TD3Config(
        num_envs=1, total_steps=100, learning_starts=10, batch_size=8, steps_per_chunk=10
    )
    state = {"a": jnp.arange(3.0), "empty": jnp.zeros((2, 0, 2)), "n": jnp.int32(7)}
    ckpt = Checkpointer(tmp_path, config)
    ckpt.save(1, state)
    step, restored = ckpt.restore_latest(jax.eval_shape(lambda: state))
    ckpt.close()
    assert step == 1
    chex.assert_trees_all_equal(jax.tree_util.tree_map(jnp.asarray, restored), state)


@pytest.mark.slow
def test_an_exported_model_loads_like_its_run_and_refuses_damage(tiny_run, tmp_path, capsys):
    from jaxtrack import export

    run = tiny_run[0]
    model = tmp_path / "model"
    assert export.main([str(run), str(model)]) == 0, capsys.readouterr().err
    assert sorted(p.name for p in model.iterdir()) == ["actor.msgpack", "train_config.json"]
    loaded, original = learned.load_run(model), learned.load_run(run)
    chex.assert_trees_all_equal(loaded.actor_params, original.actor_params)
    assert loaded.config == dataclasses.replace(original.config, out=None)
    selected = json.loads((run / "summary.json").read_text())["selected"]["chunk"]
    assert loaded.step == original.step == selected  # the selected model is exported
    assert export.main([str(run), str(model)]) == 2  # never over an existing model
    assert "is not empty" in capsys.readouterr().err

    damaged = tmp_path / "damaged"
    shutil.copytree(model, damaged)
    (damaged / "actor.msgpack").write_bytes((model / "actor.msgpack").read_bytes()[:100])
    with pytest.raises(ValueError, match="is not a readable actor of this run"):
        learned.load_run(damaged)
    foreign = tmp_path / "foreign"
    shutil.copytree(model, foreign)
    stored = json.loads((foreign / "train_config.json").read_text())
    stored["td3"]["hidden_sizes"] = [8, 8]
    (foreign / "train_config.json").write_text(json.dumps(stored))
    with pytest.raises(ValueError, match="does not fit a 'td3' run"):
        learned.load_run(foreign)
    cut = tmp_path / "cut"  # a run whose selected model is damaged
    shutil.copytree(run, cut)
    (cut / learned.BEST_FILE).write_bytes((run / learned.BEST_FILE).read_bytes()[:50])
    with pytest.raises(ValueError, match="is not a readable selected model of this run"):
        learned.load_run(cut)


@pytest.mark.slow
def test_a_run_for_another_robot_is_refused_by_evaluate(tiny_run, tmp_path, capsys):
    import evaluate

    other = tmp_path / "heavier"
    shutil.copytree(tiny_run[0], other)
    stored = json.loads((other / "train_config.json").read_text())
    assert stored["env"]["robot"]["mass"] == 1.8  # the run records the robot it trained for
    stored["env"]["robot"]["mass"] = 2.4
    (other / "train_config.json").write_text(json.dumps(stored))
    assert learned.load_run(other).config.env.robot_params().mass == 2.4
    args = ["--controllers", str(other), "smc", "--robots", "2", "--duration", "1"]
    assert evaluate.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"error: {other} was trained for another robot configuration (mass 2.4 vs 1.8) than "
        "the one simulated here; evaluate it on its own robot."
    )


# --------------------------------------------------------------------------------------
# CLI-level failures: one sentence before any JAX work, or what a user would expect
# --------------------------------------------------------------------------------------


@pytest.fixture
def no_jax_work(monkeypatch):
    """Fails the test if train.py gets as far as building the environment (JAX setup)."""

    def too_far(*args, **kwargs):
        raise AssertionError("the check came after the JAX setup")

    monkeypatch.setattr(driver, "make_env", too_far)


def test_an_out_that_cannot_be_created_is_refused_before_jax(
    tmp_path, capsys, monkeypatch, no_jax_work
):
    """Tests run as root, for whom a chmod 0o555 directory blocks nothing, so: a path under
    a regular file, which the system refuses to root too (ENOTDIR), and a read-only file
    system or missing permission, simulated at each of the two places the check asks the
    system (``os.access``, then a probe directory), with the errno a read-only mount gives."""
    (tmp_path / "afile").write_text("not a directory")
    out = tmp_path / "afile" / "run"
    fails(
        [*TINY, "--out", str(out)],
        f"cannot create --out {out}: {tmp_path / 'afile'} is a file, not a directory",
        capsys,
    )
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    out = tmp_path / "ro" / "run"
    fails(
        [*TINY, "--out", str(out)], f"cannot create --out {out}: {tmp_path} is not writable", capsys
    )
    monkeypatch.undo()
    monkeypatch.setattr(driver, "make_env", lambda *a: pytest.fail("after the JAX setup"))

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(tempfile, "mkdtemp", read_only)
    fails(
        [*TINY, "--out", str(out)],
        f"cannot create --out {out}: {tmp_path} refuses new files (Read-only file system)",
        capsys,
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # no probe left behind


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seed", "-1"], "--seed must be an integer from 0 to 4294967295, got -1."),
        (["--seed", "4294967296"], "--seed must be an integer from 0 to 4294967295, got"),
        (["--seed", "4294967295", "--seeds", "2"], "the last seed must be at most 4294967295."),
        (["--eval-seed", "-2"], "--eval-seed must be an integer from 0 to 4294967295, got -2."),
    ],
)
def test_seeds_follow_evaluate_py_rule(argv, message, capsys, tmp_path, no_jax_work):
    """train.py, evaluate.py and the API share one rule (jaxtrack.seeds.check_seed)."""
    fails([*argv, "--out", str(tmp_path / "new")], message, capsys)
    assert not (tmp_path / "new").exists()


@pytest.mark.slow
def test_json_files_have_the_mode_of_the_other_files(tiny_run, tmp_path):
    """summary.json and train_config.json are written through a temporary file (0600 by
    tempfile): they get 0o666 less the umask, as metrics.csv and learning_curve.png."""
    run = tiny_run[0]
    umask = os.umask(0)
    os.umask(umask)
    mode = 0o666 & ~umask
    for name in ("summary.json", "train_config.json", "metrics.csv", "learning_curve.png"):
        assert (run / name).stat().st_mode & 0o777 == mode, name
    os.umask(0o027)  # another umask, in this process: export writes with it
    try:
        learned.write_json_atomic(tmp_path / "x.json", {"a": 1})
    finally:
        os.umask(umask)
    assert (tmp_path / "x.json").stat().st_mode & 0o777 == 0o640


def cut_metrics(run: Path, keep_rows: int) -> None:
    """metrics.csv cut in the middle of row ``keep_rows + 1`` (as by a full disk or a
    copy that stopped)."""
    lines = (run / "metrics.csv").read_text().splitlines(keepends=True)
    row = lines[1 + keep_rows]
    (run / "metrics.csv").write_text("".join(lines[: 1 + keep_rows]) + row[: len(row) // 3])


@pytest.mark.slow
def test_resume_with_a_cut_metrics_csv_is_refused_and_changes_nothing(
    tiny_run, tmp_path, capsys, no_jax_work
):
    """A finished run (checkpoint at chunk 12) whose metrics.csv ends in the middle of row
    8: the rows of chunks 8-12 are in no checkpoint, so the resume is refused before any
    JAX work and summary.json keeps its true final row."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    cut_metrics(run, 7)
    before = fingerprint(run)
    fails(
        [*TINY, "--out", str(run), "--resume"],
        f"{run / 'metrics.csv'} is damaged (row 8 is cut short): it has complete rows for "
        f"chunks 1-7 only but the checkpoint resumes after chunk {CHUNKS}, and the rows of "
        f"chunks 8-{CHUNKS} cannot be rebuilt from a checkpoint; nothing was changed: put "
        "back an intact metrics.csv, or train the run again into a new --out.",
        capsys,
    )
    assert fingerprint(run) == before
    assert json.loads((run / "summary.json").read_text())["final"]["env_steps"] == CHUNKS * 40


@pytest.mark.slow
def test_a_row_cut_after_the_checkpoint_is_dropped_and_one_before_it_refused(tiny_run, tmp_path):
    """The engine's own guard (jaxtrack.rl.metrics): a kill while writing the row of a chunk
    after the resumed checkpoint is repaired (the row is written again), a cut row that the
    checkpoint already holds raises DamagedMetricsError and leaves the file as it was."""
    from jaxtrack.rl import metrics as engine

    fields = engine.METRIC_FIELDS + learned.VALIDATION_FIELDS
    path = tmp_path / "metrics.csv"
    shutil.copy(tiny_run[0] / "metrics.csv", path)
    cut_metrics(tmp_path, CHUNKS - 1)  # row 12 cut short
    text = path.read_text()
    with pytest.raises(engine.DamagedMetricsError, match=r"\(row 12 is cut short\)"):
        engine.rewrite_metrics(path, CHUNKS, fields)
    assert path.read_text() == text
    assert engine.metrics_damage(path, CHUNKS - 1) is None
    engine.rewrite_metrics(path, CHUNKS - 1, fields)
    assert [int(r["chunk"]) for r in rows_of(tmp_path)] == list(range(1, CHUNKS))
    assert rows_of(tmp_path) == rows_of(tiny_run[0])[: CHUNKS - 1]


def corrupt_every_checkpoint(run: Path) -> None:
    for step in (run / "checkpoints").iterdir():
        for f in (step / "state").rglob("*"):
            if f.is_file() and f.stat().st_size > 100:
                data = bytearray(f.read_bytes())
                data[len(data) // 2] ^= 0xFF
                f.write_bytes(bytes(data))


@pytest.mark.slow
def test_resume_with_every_checkpoint_damaged_is_refused_before_jax(
    tiny_run, tmp_path, capsys, no_jax_work
):
    """Checked against the manifests (sha256, no orbax): one sentence, nothing moved; a
    run whose checkpoints were all quarantined already says so."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    corrupt_every_checkpoint(run)
    before = fingerprint(run)
    fails(
        [*TINY, "--out", str(run), "--resume"],
        f"every checkpoint in {run / 'checkpoints'} is truncated or corrupt (step {CHUNKS}: file ",
        capsys,
    )
    assert (
        "nothing was moved: start the run again with train.py --overwrite"
        in str(capsys.readouterr())
        or fingerprint(run) == before
    )
    assert fingerprint(run) == before
    aside = run / "corrupt_checkpoints"
    aside.mkdir()
    for step in sorted((run / "checkpoints").iterdir()):
        os.replace(step, aside / f"{step.name}-1700000000")
    fails(
        [*TINY, "--out", str(run), "--resume"],
        f"{run} holds no checkpoint: every one was found corrupt and quarantined as "
        f"{aside / f'{CHUNKS - 1}-1700000000'}, {aside / f'{CHUNKS}-1700000000'}; start it "
        "again with train.py --overwrite or train into another --out.",
        capsys,
    )


@pytest.mark.slow
def test_what_is_wrong_with_a_run_or_a_model_is_named_right(tiny_run, tmp_path, capsys):
    """evaluate.py and export name what is really wrong, and train.py when they suggest
    its flags."""
    import evaluate
    from jaxtrack import export

    run = tiny_run[0]
    note = tmp_path / "file.txt"
    note.write_text("notes")
    cell = ["--robots", "2", "--duration", "1", "--references", "circle"]
    assert evaluate.main(["--controllers", str(note), *cell]) == 2
    assert capsys.readouterr().err.strip() == f"error: {note} is a file, not a run directory."
    with pytest.raises(ValueError, match=r"file.txt is a file, not a run directory\.$"):
        learned.load_run(note)
    assert export.main([str(run), str(note)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {note} is a file; choose a new directory for the model."
    )
    # a run stopped before its first checkpoint has no selected model either
    # the run's history travels into the NumPy export (tests/test_numpy_export.py runs one)
    numpy_out = tmp_path / "numpy"
    assert export.main([str(run), str(numpy_out), "--format", "numpy"]) == 0
    assert int(np.load(numpy_out / "controller.npz")["history"]) == 2
    missing = tmp_path / "stopped"
    shutil.copytree(run, missing, ignore=shutil.ignore_patterns("checkpoints", learned.BEST_FILE))
    with pytest.raises(ValueError, match=r"before its first one\); start it again with train.py"):
        learned.load_run(missing)

    model = tmp_path / "model"
    assert export.main([str(run), str(model)]) == 0, capsys.readouterr().err
    (model / "actor.msgpack").unlink()
    assert evaluate.main(["--controllers", str(model), *cell]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {model} is an exported model without its actor.msgpack; export it again "
        f"(python -m jaxtrack.export RUN {model})."
    )
    bad = tmp_path / "bad"
    shutil.copytree(run, bad)
    stored = json.loads((bad / "train_config.json").read_text())
    stored["num_envs"] = 0
    (bad / "train_config.json").write_text(json.dumps(stored))
    assert evaluate.main(["--controllers", str(bad), *cell]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {bad / 'train_config.json'}: num_envs must be a positive integer, got 0."
    )


@pytest.mark.slow
def test_a_controller_listed_twice_is_evaluated_once_and_said(tiny_run, tmp_path, capfd):
    """A run directory by its resolved path (with or without a trailing slash), a registry
    controller by its name: one rule, one note each on stderr. Loading the run prints no
    orbax lines (capfd: absl writes to the file descriptor)."""
    import evaluate

    run = tiny_run[0]
    out = tmp_path / "sweep.json"
    argv = ["--controllers", str(run), f"{run}/", "smc", "smc", "--references", "circle"]
    argv += ["--variants", "feasible", "--scenarios", "nominal", "--robots", "2"]
    # --baseline names the run by another spelling: the same run
    argv += ["--baseline", f"{run}/"]
    assert evaluate.main([*argv, "--duration", "1", "--json", str(out)]) == 0
    err = capfd.readouterr().err
    assert "absl" not in err and "Metadata file does not exist" not in err, err
    assert f"note: --controllers lists {run} twice; evaluating it once" in err
    assert "note: --controllers lists smc twice; evaluating it once" in err
    payload = json.loads(out.read_text())
    assert sorted(c["controller"] for c in payload["cells"]) == sorted([str(run), "smc"])
    assert payload["ratios"]["baseline"] == str(run)
