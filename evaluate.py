"""Evaluate controllers on the paper's references and disturbance scenarios.

One jitted sweep over controllers x references (``paper`` and ``feasible`` variants) x
scenarios x robots; prints Tables 4, 5 and 6 as Markdown (mean ± 95 % CI over robots,
the paper's numbers beside ours), and optionally writes the JSON (schema in
docs/EVALUATION.md) and figures.

    python evaluate.py --robots 1024
    python evaluate.py --controllers smc lqr --references circle --scenarios nominal noise \
        --robots 256 --duration 30 --json results/sweep.json --figures results/figures
    python evaluate.py --gain kanayama.kx=2.0 --gain smc.eta=0.05,0.5
    python evaluate.py --references circle rose --variants feasible \
        --scenarios nominal latency-2 latency-5 lag heavy
    python evaluate.py --controllers runs/hybrid-seed0 kanayama smc lqr nnfz hybrid-fixed \
        --variants feasible --baseline best
    python evaluate.py --controllers runs/hybrid-seed0 smc kanayama --report results/RESULTS.md
    python evaluate.py --controllers kanayama smc --scenarios noise --pose-filter both \
        --baseline best
    python -m jaxtrack.launch --processes 2 -- evaluate.py --robots 1024   # 2 processes

Several processes (docs/EVALUATION.md, "Several processes"): the robots are sharded over
the devices of all of them and only process 0 prints and writes.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from jaxtrack import compile_cache, distributed
from jaxtrack.paths import write_atomic
from jaxtrack.seeds import check_seed

#: Most control samples per episode: time indices are 32-bit integers.
MAX_SAMPLES = 2**31 - 1


@dataclass
class EvaluateConfig:
    """Command-line options of ``evaluate.py``. Lists take space- or comma-separated names.

    The default names are written out because this module may not import JAX before it
    sets the device count; tests/test_registry.py checks them against the registries."""

    controllers: tuple[str, ...] = ("kanayama", "smc", "lqr", "nnfz")
    """Controllers to evaluate: registry names (jaxtrack.controllers.REGISTRY) or run
    directories of train.py (e.g. runs/hybrid-seed0); one listed twice (a run by its
    resolved path) is evaluated once, with a note."""
    references: tuple[str, ...] = ("circle", "figure_eight")
    """Evaluation references: circle (eq. 41), figure_eight (eq. 42), and rose, a stress
    cell that no controller was trained or tuned on (docs/EVALUATION.md, "Stress cells")."""
    variants: tuple[str, ...] = ("paper", "feasible")  # evaluation.VARIANTS
    """paper: eq. 41-42 exactly (infeasible for the Waffle Pi); feasible: time-scaled."""
    scenarios: tuple[str, ...] = ("nominal", "force", "params", "noise", "combined")
    """Disturbance scenarios of section 5.4, and the stress cells latency-2, latency-5, lag
    and heavy (docs/EVALUATION.md, "Stress cells")."""
    robots: int = 256
    """Robots per cell (random initial offsets: disc of 0.3 m, heading +-0.3 rad)."""
    duration: float = 60.0
    """Episode length in seconds."""
    seed: int = 0
    """Root seed, 0 to 4294967295; the same seed gives bitwise-identical results."""
    baseline: str | None = None
    """Also print each controller's paired per-robot RMSE ratio (95 % CI) against this
    controller of --controllers, or against the best other registry controller per cell
    ('best'; trained runs are never the baseline), and the paper's improvement over SMC
    (docs/EVALUATION.md, "Paired ratios")."""
    gain: tuple[str, ...] = ()
    """Gain overrides CONTROLLER.PARAM=VALUE[,VALUE...], e.g. smc.eta=0.05,0.5."""
    pose_filter: Literal["off", "on", "both"] = "off"  # jaxtrack.pose_filter.PIPELINES
    """Let the controllers see the pose filter's estimate (the measured pose fused with the
    odometry; docs/DESIGN.md, "Pose filter") instead of the raw measurement: off, on (each
    NAME is evaluated as NAME+filter) or both (each twice). With --baseline best, a
    controller is compared with the best baseline that sees what it sees."""
    json: Path | None = None
    """Write the results as JSON here."""
    per_robot: bool = False
    """Also write every robot's metrics into the JSON (cells[].per_robot)."""
    figures: Path | None = None
    """Write figures (PNG) into this directory."""
    markdown: Path | None = None
    """Also write the tables as Markdown here."""
    report: Path | None = None
    """Write the results document here (e.g. docs/RESULTS.md): the command, the paper's
    claims against our numbers, the tables, the ratios, the oracle plan, the certified floor
    and figures (into <report>_figures/; docs/EVALUATION.md, "The results report")."""
    floor_robots: int = 16
    """With --report: robots per (reference, variant) (the first ones, shared by its
    scenarios) whose certified RMSE floor is computed; 0 leaves the floor out (it costs
    about 0.1 s per robot and distance budget of a 60 s feasible cell, 0.5 s on the paper
    variants; docs/BOUNDS.md)."""
    transient: float = 10.0
    """Seconds after which the steady-state RMSE is taken (docs/EVALUATION.md, "Metrics");
    an episode that ends before it gives the last sample's error."""
    oracle_robots: int = 0
    """With --report: robots (the first ones) of each nominal cell whose oracle plan is
    computed (about 0.8 s per robot of a 60 s cell; docs/BOUNDS.md); 0 leaves it out. It
    needs --floor-robots above 0: at most --floor-robots robots are compared."""
    overwrite: bool = False
    """Allow replacing existing output files."""
    distributed: Annotated[distributed.DistributedConfig, tyro.conf.OmitArgPrefixes] = (
        distributed.DistributedConfig()
    )
    """Joining a multi-process run (docs/EVALUATION.md, "Several processes")."""


def split_names(values: tuple[str, ...]) -> list[str]:
    """Accept both ``a b`` and ``a,b``."""
    return [name for value in values for name in value.split(",") if name]


def parse_gains(items: list[str], controllers: list[str]) -> dict[str, dict]:
    """``["smc.eta=0.05,0.5"]`` -> ``{"smc": {"eta": (0.05, 0.5)}}``."""
    gains: dict[str, dict] = {}
    for item in items:
        name, sep, value = item.partition("=")
        controller, dot, param = name.partition(".")
        if not (sep and dot and controller and param and value):
            raise ValueError(f"gain override {item!r} must look like CONTROLLER.PARAM=VALUE.")
        if controller not in controllers:
            raise ValueError(
                f"gain override {item!r} names controller {controller!r}, which "
                "is not being evaluated."
            )
        try:
            numbers = tuple(float(x) for x in value.split(","))
        except ValueError:
            raise ValueError(f"gain override {item!r} has a value that is not a number.") from None
        if not all(math.isfinite(x) for x in numbers):
            raise ValueError(f"gain {controller}.{param} must be finite, got {value}.")
        gains.setdefault(controller, {})[param] = numbers[0] if len(numbers) == 1 else numbers
    return gains


def _unwritable_reason(target: Path, error: OSError) -> str:
    """Why ``target`` cannot be written, in words that match what the user sees: a
    directory that exists but refuses new files (``/proc``) reports ENOENT, which alone
    reads as if the directory were missing."""
    existing = next((p for p in (target, *target.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        return f"{existing} is a file, not a directory"
    if error.errno == errno.ENOENT and existing is not None:
        return f"{existing} exists but does not accept new files (read-only or virtual)"
    return error.strerror or str(error)


def check_output(path: Path | None, overwrite: bool, directory: bool = False) -> None:
    """Fail before any work if ``path`` cannot be written or would overwrite a result."""
    if path is None:
        return
    target = path if directory else path.parent
    try:
        target.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=target):
            pass
    except OSError as error:
        reason = _unwritable_reason(target, error)
        raise ValueError(f"cannot write to {target}: {reason}.") from None
    if not directory and path.is_dir():
        raise ValueError(f"output path {path} is a directory; give a file name.")
    if not directory and path.exists() and not path.is_file():
        # write_atomic renames over the target: never over a device such as /dev/null.
        raise ValueError(f"output path {path} is not a regular file; give a file name.")
    exists = any(path.iterdir()) if directory else path.exists()
    if exists and not overwrite:
        raise ValueError(f"{path} already exists; pass --overwrite to replace it.")


def unique_controllers(names: list[str]) -> list[str]:
    """``names`` without repeats, the first spelling kept: a run directory is the same
    whatever the path's spelling (``runs/a``, ``runs/a/``, ``./runs/a``), a registry
    controller the same name. Says so on stderr for each one listed more than once."""
    seen: dict[str, str] = {}
    counts: dict[str, int] = {}
    for name in names:
        key = str(Path(name).resolve()) if is_run(name) else name
        seen.setdefault(key, name)
        counts[key] = counts.get(key, 0) + 1
    for key, count in counts.items():
        if count > 1 and distributed.is_main_process():
            times = "twice" if count == 2 else f"{count} times"
            print(
                f"note: --controllers lists {seen[key]} {times}; evaluating it once",
                file=sys.stderr,
            )
    return list(seen.values())


def is_run(name: str) -> bool:
    """A controller name that is an existing directory (and not a registry name) is a
    training run of train.py."""
    from jaxtrack.controllers import REGISTRY

    return name not in REGISTRY and Path(name).is_dir()


def is_learned(name: str) -> bool:
    """A trained run, raw or through the pose filter (``runs/x+filter``)."""
    from jaxtrack.pose_filter import base_name

    return is_run(base_name(name))


def build_controllers(names: list[str], gains: dict[str, dict]):
    """``{name: Controller}``: registry names with their ``gains``, run directories loaded,
    ``NAME+filter`` as ``NAME`` through the pose filter (its tuned gains)."""
    from jaxtrack.controllers import REGISTRY
    from jaxtrack.learned import load_controller
    from jaxtrack.pose_filter import base_name, with_pose_filter
    from jaxtrack.robot import RobotParams

    built = {}
    for name in names:
        base = base_name(name)
        if is_run(base):
            if base in gains:
                raise ValueError(f"{base} is a trained run; its gains cannot be overridden.")
            controller = load_controller(base, RobotParams())  # the robot the sweep simulates
        else:
            try:
                controller = REGISTRY[base](**gains.get(base, {}))
            except TypeError as error:
                raise ValueError(
                    f"controller {base!r} does not take those gains ({error})."
                ) from None
        built[name] = controller if base == name else with_pose_filter(controller)
    return built


def run(config: EvaluateConfig, argv: list[str] | None = None) -> int:
    from jaxtrack import comparison, evaluation, plotting
    from jaxtrack.controllers import REGISTRY
    from jaxtrack.disturbances import ALL_SCENARIOS
    from jaxtrack.pose_filter import base_name, pipeline_names
    from jaxtrack.robot import RobotParams

    controllers = unique_controllers(split_names(config.controllers))
    references, variants = split_names(config.references), split_names(config.variants)
    scenarios = split_names(config.scenarios)
    named = [base_name(c) for c in controllers if not is_learned(c)]  # the rest are runs
    for name in named:
        if name not in REGISTRY and Path(name).exists():
            raise ValueError(f"{name} is a file, not a run directory.")
    if named or not controllers:
        evaluation.validate_names("controllers", named, tuple(REGISTRY))
    evaluation.validate_names("references", references, tuple(evaluation.REFERENCES))
    evaluation.validate_names("variants", variants, evaluation.VARIANTS)
    evaluation.validate_names("scenarios", scenarios, ALL_SCENARIOS)
    if config.baseline is not None and is_run(config.baseline):  # spelt as --controllers
        same = [
            c
            for c in controllers
            if is_run(c) and Path(c).resolve() == Path(config.baseline).resolve()
        ]
        config = dataclasses.replace(config, baseline=same[0] if same else config.baseline)
    raw_names = [base_name(c) for c in controllers]
    controllers = pipeline_names(controllers, config.pose_filter)
    named = [c for c in controllers if not is_learned(c)]
    comparison.check_baseline(config.baseline, controllers)
    if config.robots < 1:
        raise ValueError(f"--robots must be a positive integer, got {config.robots}.")
    if not (math.isfinite(config.duration) and config.duration > 0):
        raise ValueError(f"--duration must be a positive number of seconds, got {config.duration}.")
    longest = MAX_SAMPLES * RobotParams().ts
    if config.duration > longest:
        raise ValueError(
            f"--duration must be at most {longest:.0f} s ({MAX_SAMPLES} samples), "
            f"got {config.duration:g}."
        )
    check_seed(config.seed, "--seed")
    if not (math.isfinite(config.transient) and config.transient > 0):
        raise ValueError(
            f"--transient must be a positive number of seconds, got {config.transient}."
        )
    for name in ("floor_robots", "oracle_robots"):
        if getattr(config, name) < 0:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag} must be 0 or more, got {getattr(config, name)}.")
    if config.oracle_robots and not config.floor_robots:
        raise ValueError(
            "--oracle-robots needs --floor-robots above 0: the oracle plan is set beside the "
            "floor on the floor's robots."
        )
    main_process = distributed.is_main_process()  # the only one that prints and writes

    def check_outputs() -> None:
        check_output(config.json, config.overwrite)
        check_output(config.markdown, config.overwrite)
        check_output(config.figures, config.overwrite, directory=True)
        check_output(config.report, config.overwrite)
        if config.report is not None:
            check_output(report_figures(config.report), config.overwrite, directory=True)

    distributed.agree(check_outputs)  # process 0 checks; the others stop with it
    built = build_controllers(controllers, parse_gains(list(config.gain), raw_names))

    started = time.perf_counter()
    for reference in references:
        if "paper" in variants and main_process:
            report = evaluation.check_feasibility(evaluation.REFERENCES[reference]())
            if not report.feasible:
                print(
                    f"WARNING: the paper's {reference} is infeasible for the TurtleBot3 Waffle "
                    f"Pi ({report.describe()}); its 'paper' rows saturate the actuators.",
                    file=sys.stderr,
                )
    cells = len(built) * len(references) * len(variants) * len(scenarios)
    bar = CellBar(main_process, cells)
    result = evaluation.sweep(
        built,
        references,
        variants,
        scenarios,
        robots=config.robots,
        duration=config.duration,
        seed=config.seed,
        transient=config.transient,
        progress=(
            (lambda line: bar.write(f"  {line}; {time.perf_counter() - started:.0f} s elapsed"))
            if main_process
            else None
        ),
        cells_done=lambda done, total: bar.update_to(done, total),
    )
    bar.close()
    wall = time.perf_counter() - started
    if not main_process:
        return 0
    tables = evaluation.markdown_tables(result)
    if config.baseline is not None:
        tables += "\n" + comparison.READING + "\n\n"
        tables += comparison.ratio_tables(result, config.baseline, named or None)
    print(tables)
    print(
        f"{len(result.cells)} cells x {config.robots} robots x {config.duration:g} s in "
        f"{wall:.1f} s wall (compilation included)."
    )
    learned = [c for c in controllers if is_learned(c)]
    if learned and named:  # one sentence per trained controller, against the fixed gains
        print()
        for name in learned:
            print(comparison.sweep_verdict(result, name, named))
    if config.json:
        payload = evaluation.to_json(result, per_robot=config.per_robot)
        payload["wall_seconds"] = wall
        if config.baseline is not None:
            payload["ratios"] = {
                "baseline": config.baseline,
                "rows": evaluation.strict_json(
                    comparison.ratio_rows(result, config.baseline, named or None)
                ),
            }
        write_atomic(config.json, json.dumps(payload, indent=1))
    if config.markdown:
        write_atomic(config.markdown, tables)
    if config.figures:
        plotting.use_file_backend()
        plotting.sweep_figures(result, config.figures)
    if config.report:
        write_report(config, result, built, named, argv or [], started)
    return 0


def report_figures(path: Path) -> Path:
    """The figure directory of a ``--report`` file: ``<stem>_figures`` beside it."""
    return path.with_name(f"{path.stem}_figures")


def paper_names(controllers: list[str]) -> dict[str, str]:
    """The paper's row name of each controller: a run's by its policy structure."""
    from jaxtrack.evaluation import PAPER_NAMES
    from jaxtrack.learned import RUN_FILE

    names = {}
    for c in controllers:
        structure = json.loads((Path(c) / RUN_FILE).read_text())["controller"] if is_run(c) else c
        if structure in PAPER_NAMES:
            names[c] = PAPER_NAMES[structure]
    return names


def training_note(run: str, paper: str | None) -> str:
    """How a trained run of the report was trained, from its ``train_config.json``."""
    from jaxtrack.learned import RUN_FILE

    c = json.loads((Path(run) / RUN_FILE).read_text())
    row = f"the paper's {paper} row" if paper else "no row of the paper"
    origin = c.get("exported_from")
    return (
        f"{run} ({row}): the {c['controller']} structure trained here by train.py, "
        f"{c['total_steps'] / 1e6:g} M environment steps over {c['num_envs']} environments, "
        f"seed {c['seed']}, on random references with the paper's five scenarios drawn per "
        f"episode, the model selected by its validation RMSE"
        + (f" (exported from {origin})" if origin else "")
        + ". The paper does not give enough of its own training to repeat it, so the row "
        "measures our training of that structure, not the paper's controller."
    )


def write_report(
    config: EvaluateConfig, result, built: dict, named, argv: list[str], started: float
) -> None:
    """``--report``: the floor and the oracle plan on the first robots, the figures, then
    the document (its wall time is the whole command's after the import, compilation
    included)."""
    from jaxtrack import comparison, plotting, report, report_bounds
    from jaxtrack import report_figures as figure_writers  # beside this module's report_figures

    controllers = list(built)
    floor_cells, floors, scale = [], [], ""
    if config.floor_robots:
        print(f"  certified floor: {config.floor_robots} robots", file=sys.stderr)
        floor_cells = report_bounds.floor_cells(result, config.floor_robots)
        floors = report_bounds.floor_rows(result, floor_cells)
    if config.oracle_robots:
        print(f"  oracle plan: {config.oracle_robots} robots per nominal cell", file=sys.stderr)
        oracles = report_bounds.oracle_cells(result, config.oracle_robots)
        scale = report_bounds.scale_table(
            report_bounds.scale_rows(result, floor_cells, oracles, named or None)
        )
    figures = report_figures(config.report)
    plotting.use_file_backend()
    written = plotting.sweep_figures_with_captions(result, figures)
    rows = comparison.ratio_rows(result, config.baseline or comparison.BEST, named or None)
    written += figure_writers.ratio_figures(rows, figures)
    names = paper_names(controllers)
    hybrids = [c for c, paper in names.items() if paper == "Hybrid"]
    if hybrids:  # the gains the first hybrid run chose: nominal, noise, its weakest cell
        written += figure_writers.gain_figures_with_captions(
            built[hybrids[0]], hybrids[0], result, figures, pool=named or None
        )
    text = report.results_markdown(
        result,
        command=" ".join(["python evaluate.py", *(shlex.quote(a) for a in argv)]),
        paper_names=names,
        baseline=config.baseline or comparison.BEST,
        pool=named or None,
        floors=floors,
        scale=scale,
        figures=[(f"{figures.name}/{p.name}", caption) for p, caption in written],
        notes=[training_note(c, names.get(c)) for c in controllers if is_run(c)],
        wall_s=time.perf_counter() - started,
    )
    write_atomic(config.report, text)


class CellBar:
    """The sweep's progress over cells on stderr: a tqdm bar with the time left, shown on a
    terminal only (elsewhere, as in a log file, the per-rollout lines alone)."""

    def __init__(self, shown: bool, total: int) -> None:
        from tqdm.auto import tqdm

        disable = None if shown else True  # None: tqdm's own test for a terminal
        self.bar = tqdm(total=total, unit="cell", file=sys.stderr, disable=disable)
        self.shown = shown

    def write(self, line: str) -> None:
        if self.shown:
            self.bar.write(line, file=sys.stderr)
            sys.stderr.flush()

    def update_to(self, done: int, total: int) -> None:
        self.bar.total = total
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self.bar.close()


def use_all_cores() -> None:
    """One XLA CPU device per core, so the robot axis is sharded over all cores
    (docs/DESIGN.md, "Scale").
    Must run before jax is imported; an ``XLA_FLAGS`` set by the user wins."""
    if "jax" not in sys.modules and "XLA_FLAGS" not in os.environ:
        cores = os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={cores}"


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(EvaluateConfig, args=argv, description=__doc__.split("\n\n")[0])
    use_all_cores()
    try:
        distributed.join(config.distributed)  # before anything else uses JAX
        compile_cache.enable()
        return run(config, sys.argv[1:] if argv is None else argv)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:  # jax.errors.JaxRuntimeError, without importing jax here
        if "RESOURCE_EXHAUSTED" not in str(error):
            raise
        print(
            f"error: {config.robots} robots x {config.duration:g} s per cell do not fit in "
            "memory; use fewer --robots or a shorter --duration.",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
