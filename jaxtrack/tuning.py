"""Vectorised gain search for the fixed-gain baselines (docs/TUNING.md), and a check of
the tuned gains on the evaluation cells.

``search``: every point of a controller's gain grid is simulated on the same robots at
once (one ``vmap`` over gain points x robots, in chunks of fixed shape), each robot on
its own TRAINING reference (:func:`jaxtrack.references.training_reference`, never an
evaluation curve) with its own initial offset and disturbance draws, the same for every
point (paired), on the dynamic plant; the score is the mean RMSE over robots and
scenarios. The defaults of :mod:`jaxtrack.controllers` come from it.

``check`` (:mod:`jaxtrack.gain_check`): the tuned gains on the evaluation's cells.

    python -m jaxtrack.tuning search          # the table in docs/TUNING.md
    python -m jaxtrack.tuning check --robots 1024
"""

from __future__ import annotations

import itertools
import math
import sys
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import Annotated, Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from jaxtrack import compile_cache, metrics
from jaxtrack import disturbances as dist
from jaxtrack.checks import positive_int
from jaxtrack.controllers.base import Controller
from jaxtrack.evaluation import validate_names
from jaxtrack.gain_check import (  # noqa: F401  (the check, importable from here)
    LOST_THRESHOLD,
    CheckConfig,
    CheckRow,
    check,
    check_table,
    run_check,
    split_names,
)
from jaxtrack.references import TRAINING_FAMILIES, Reference, sample, training_reference
from jaxtrack.rollout import random_offsets, simulate
from jaxtrack.tuning_grids import (  # noqa: F401  (the grids, importable from here)
    BUILDERS,
    FILTER_GRID,
    FILTERED,
    GRIDS,
    PHYSICAL_EDGES,
)

#: Robots simulated per compiled call of the search (padded to this shape).
CHUNK = 2048
#: Relative score margin by which a grid point must beat the shipped defaults to replace
#: them: on the ridges of these grids (e.g. SMC's ``eta2/phi2``) many points tie to 0.1 %.
TIE = 0.005


@dataclass
class SearchResult:
    """A two-stage search: every grid point screened on ``screen_robots`` draws, the
    best ``finalists`` (and the shipped defaults) scored again on ``robots_per_point``
    other draws at their largest feasible time scale. ``scores``, ``steady`` and
    ``lost`` are final-stage values per ``finalists`` entry (``lost``: runs, robots x
    scenarios, with a steady-state RMSE above :data:`LOST_THRESHOLD`);
    ``default_score``/``default_lost`` those of the shipped defaults on the same draws. The
    scores are the mean of ``metric`` (:data:`SCORE_METRICS`) over robots and scenarios;
    ``rmse`` is the mean RMSE of each finalist whatever the metric."""

    name: str
    points: list[dict]
    screen_scores: np.ndarray
    finalists: np.ndarray
    scores: np.ndarray
    steady: np.ndarray
    lost: np.ndarray
    default_score: float
    default_lost: int
    best: dict
    best_score: float
    keep_default: bool
    seconds: float
    metric: str = "rmse"
    rmse: np.ndarray | None = None

    def chosen(self) -> dict:
        """The gains to ship: the shipped defaults if they stay, else the best point."""
        if not self.keep_default:
            return self.best
        default = BUILDERS[self.name]().params
        default = getattr(default, "filter", default)  # a filtered name: the filter's gains
        return {k: _plain(getattr(default, k)) for k in self.best}


def _plain(value) -> float | tuple[float, ...]:
    array = np.asarray(value, np.float64)
    return float(array) if array.ndim == 0 else tuple(float(x) for x in array)


def grid_points(name: str) -> list[dict]:
    """Every gain point of ``GRIDS[name]``: ``{argument: value or tuple}``."""
    grid = GRIDS[name]
    slots = [(arg, i) for arg, comps in grid.items() for i in range(len(comps))]
    points = []
    for values in itertools.product(*(grid[arg][i] for arg, i in slots)):
        point: dict[str, list[float]] = {}
        for (arg, _), value in zip(slots, values, strict=True):
            point.setdefault(arg, []).append(value)
        points.append({a: v[0] if len(grid[a]) == 1 else tuple(v) for a, v in point.items()})
    return points


def grid_edges(name: str, best: dict) -> list[str]:
    """The searched components of ``best`` that sit on an edge of their grid and are not
    :data:`PHYSICAL_EDGES`, as ``"arg[i]=value (low|high)"``."""
    edges = []
    for arg, comps in GRIDS[name].items():
        values = np.atleast_1d(best[arg])
        for i, candidates in enumerate(comps):
            if len(candidates) == 1:
                continue
            for side, edge in (("low", min(candidates)), ("high", max(candidates))):
                on_edge = np.isclose(values[i], edge, rtol=1e-6, atol=0.0)
                if on_edge and (name, arg, i, side) not in PHYSICAL_EDGES:
                    edges.append(f"{arg}[{i}]={edge:g} ({side})")
    return edges


def stack_controllers(controllers: list[Controller], repeat: int) -> Controller:
    """One controller whose parameter leaves carry a leading axis: each of
    ``controllers`` repeated ``repeat`` times (gain point major)."""
    params = jax.tree_util.tree_map(
        lambda *xs: jnp.repeat(jnp.stack(xs), repeat, axis=0), *[c.params for c in controllers]
    )
    return controllers[0].replace(params=params)


def training_references(key: jax.Array, count: int, at_limit: bool = False) -> Reference:
    """``count`` draws of :func:`~jaxtrack.references.training_reference` (one batched
    pytree), at their largest feasible time scale with ``at_limit``."""
    return _DRAW[at_limit](jax.random.split(key, count))


_DRAW = {
    False: jax.jit(jax.vmap(training_reference)),
    True: jax.jit(jax.vmap(partial(training_reference, at_limit=True))),
}


def _tag(key: jax.Array, what: str) -> jax.Array:
    """Search keys by name: disjoint from the evaluation's cell keys by construction of
    their tags (``tuning/...`` here, ``REFERENCE/VARIANT/SCENARIO`` there)."""
    return jax.random.fold_in(key, zlib.crc32(f"tuning/{what}".encode()))


def _validate_search(
    names: Sequence[str], robots_per_point: int, duration: float, scenarios: Sequence[str]
) -> None:
    validate_names("controllers", names, tuple(GRIDS))
    validate_names("scenarios", scenarios, dist.SCENARIOS)
    positive_int(robots_per_point, "robots per point")
    if not (math.isfinite(duration) and duration > metrics.TRANSIENT):
        raise ValueError(
            f"duration must be a number of seconds above the {metrics.TRANSIENT:g} s transient "
            f"that the steady-state RMSE leaves out, got {duration}."
        )


def _take(tree, index: np.ndarray):
    """Rows ``index`` of every leaf of ``tree``."""
    return jax.tree_util.tree_map(lambda x: x[index], tree)


def score(
    controllers: list[Controller],
    robots: int,
    duration: float,
    scenarios: Sequence[str],
    key: jax.Array,
    chunk: int = CHUNK,
    at_limit: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-robot RMSE and steady-state RMSE, ``(scenarios, controllers, robots)``, of
    every controller (one gain point each) on the same ``robots`` training draws from
    ``key`` (references, offsets, disturbances: paired), at their largest feasible time
    scale with ``at_limit``. Diverged robots get infinity."""
    n_points = len(controllers)
    refs = training_references(_tag(key, "references"), robots, at_limit)
    offsets = random_offsets(_tag(key, "offsets"), robots)
    robot_keys = jax.random.split(_tag(key, "robots"), robots)
    total = n_points * robots
    chunk = min(chunk, total)
    padded = -(-total // chunk) * chunk
    # Flat robot i is gain point i // robots on draw i % robots; the padding repeats the last.
    flat = np.minimum(np.arange(padded), total - 1)
    point_of, draw_of = flat // robots, flat % robots
    params = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[c.params for c in controllers])
    template = dist.union_flags([dist.scenario(s) for s in scenarios])
    rmse = np.zeros((len(scenarios), padded))
    steady = np.zeros((len(scenarios), padded))
    for si, scenario in enumerate(scenarios):
        for lo in range(0, padded, chunk):
            pick_point, pick_draw = point_of[lo : lo + chunk], draw_of[lo : lo + chunk]
            rollout = simulate(
                controllers[0].replace(params=_take(params, pick_point)),
                _take(refs, pick_draw),
                duration=duration,
                scenario=dist.as_superset(dist.scenario(scenario), template),
                robots=chunk,
                initial_offset=offsets[pick_draw],
                robot_keys=robot_keys[pick_draw],
                batched_controller=True,
                batched_reference=True,
            )
            summary = metrics.summarize(rollout)
            diverged = np.asarray(summary["diverged"])
            rmse[si, lo : lo + chunk] = np.where(diverged, np.inf, summary["rmse"])
            steady[si, lo : lo + chunk] = np.where(diverged, np.inf, summary["steady_rmse"])
    shape = (len(scenarios), n_points, robots)
    return rmse[:, :total].reshape(shape), steady[:, :total].reshape(shape)


def pick_best(scores: np.ndarray, lost: np.ndarray) -> int:
    """Index of the lowest score among the points with the fewest lost robots."""
    return int(np.lexsort((scores, lost))[0])


def keeps_default(
    best_score: float, best_lost: int, default_score: float, default_lost: int
) -> bool:
    """Whether the shipped defaults stay: they lose no more robots than the best point and
    score within :data:`TIE` of it (a smaller gain is below what a search resolves)."""
    return default_lost <= best_lost and default_score <= (1 + TIE) * best_score


#: What a search may minimise: the RMSE over the whole episode (the gains: the transient
#: from the initial offset dominates it), or the steady-state RMSE after the transient (the
#: pose filter: what it changes is the error that measurement noise leaves).
SCORE_METRICS = {"rmse": "RMSE", "steady_rmse": "steady RMSE"}


@dataclass(frozen=True)
class SearchOptions:
    """The keyword options of :func:`search`: ``chunk``, the robots simulated per compiled
    call (padded to this shape); ``metric``, the score (:data:`SCORE_METRICS`)."""

    chunk: int = CHUNK
    metric: str = "rmse"


def search(
    name: str,
    robots_per_point: int = 128,
    duration: float = 30.0,
    scenarios: Sequence[str] = ("nominal", "noise"),
    seed: int = 0,
    screen_robots: int = 24,
    finalists: int = 8,
    final_duration: float = 60.0,
    **options: Any,
) -> SearchResult:
    """Two-stage grid search of ``GRIDS[name]`` (see :class:`SearchResult`): screening on
    the training mixture for ``duration`` s, the final stage on draws at their largest
    feasible time scale for ``final_duration`` s. The best point has the lowest mean RMSE
    among the finalists that lose no robot (the fewest lost if every one loses some).
    ``options`` are the fields of :class:`SearchOptions` (``chunk``, ``metric``)."""
    chunk, metric = SearchOptions(**options).chunk, SearchOptions(**options).metric
    if metric not in SCORE_METRICS:
        raise ValueError(f"metric must be one of {', '.join(SCORE_METRICS)}, got {metric!r}.")
    _validate_search([name], robots_per_point, duration, scenarios)
    _validate_search([name], robots_per_point, final_duration, scenarios)
    positive_int(screen_robots, "screen robots")
    positive_int(finalists, "finalists")
    start = time.perf_counter()
    points = grid_points(name)
    controllers = [BUILDERS[name](**p) for p in points]
    key = jax.random.key(seed)
    screen = score(controllers, screen_robots, duration, scenarios, _tag(key, "screen"), chunk)
    screen_scores = screen[metric == "steady_rmse"].mean(axis=(0, 2))
    chosen = np.argsort(screen_scores, kind="stable")[:finalists]
    final = [controllers[i] for i in chosen] + [BUILDERS[name]()]
    rmse, steady = score(
        final, robots_per_point, final_duration, scenarios, _tag(key, "final"), chunk, True
    )
    chosen_metric = steady if metric == "steady_rmse" else rmse
    scores, lost = chosen_metric.mean(axis=(0, 2)), (~(steady <= LOST_THRESHOLD)).sum(axis=(0, 2))
    best = pick_best(scores[:-1], lost[:-1])
    keep = keeps_default(scores[best], lost[best], scores[-1], lost[-1])
    return SearchResult(
        name=name,
        points=points,
        screen_scores=screen_scores,
        finalists=chosen,
        scores=scores[:-1],
        steady=steady.mean(axis=(0, 2))[:-1],
        lost=lost[:-1],
        default_score=float(scores[-1]),
        default_lost=int(lost[-1]),
        best=points[chosen[best]],
        best_score=float(scores[best]),
        keep_default=bool(keep),
        seconds=time.perf_counter() - start,
        metric=metric,
        rmse=rmse.mean(axis=(0, 2))[:-1],
    )


def _fmt_point(point: dict) -> str:
    return ", ".join(
        f"{k}={v:g}" if np.ndim(v) == 0 else f"{k}=({', '.join(f'{x:g}' for x in v)})"
        for k, v in point.items()
    )


def describe_training(key: jax.Array, count: int, at_limit: bool = False) -> str:
    """Peaks of the ``count`` training draws that :func:`score` uses with ``key``:
    families and speed ranges."""
    refs = training_references(_tag(key, "references"), count, at_limit)

    def peaks(ref):
        times = jnp.linspace(0.0, 2 * jnp.pi / ref.time_scale, 512)
        s = jax.vmap(sample, in_axes=(None, 0))(ref, times)
        return jnp.stack([jnp.max(s.v), jnp.max(jnp.abs(s.w)), jnp.max(jnp.abs(s.w) / s.v)])

    p = np.asarray(jax.jit(jax.vmap(peaks))(refs))
    counts = np.bincount(np.asarray(refs.params["family"]), minlength=len(TRAINING_FAMILIES))
    families = ", ".join(f"{f} {c}" for f, c in zip(TRAINING_FAMILIES, counts, strict=True))
    return (
        f"{count} training references ({families}): peak speed {p[:, 0].min():.3f}-"
        f"{p[:, 0].max():.3f} m/s (median {np.median(p[:, 0]):.3f}), peak |w| "
        f"{p[:, 1].min():.3f}-{p[:, 1].max():.3f} rad/s, peak curvature "
        f"{p[:, 2].min():.2f}-{p[:, 2].max():.2f} 1/m"
    )


def search_table(results: list[SearchResult]) -> str:
    """The Markdown table of docs/TUNING.md (final-stage values; the defaults' column gives
    the score, the metric the search minimised)."""
    label = SCORE_METRICS[results[0].metric] if results else "RMSE"
    lines = [
        "| controller | grid points | best final point | RMSE (m) | steady RMSE (m) | lost "
        f"| shipped defaults: {label}, lost | chosen | chosen on a grid edge | time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        b = pick_best(r.scores, r.lost)
        chosen = r.chosen()
        edges = ", ".join(grid_edges(r.name, chosen)) or "none"
        rmse = r.best_score if r.rmse is None else r.rmse[b]
        lines.append(
            f"| {r.name} | {len(r.points)} | {_fmt_point(r.best)} | {rmse:.4f} "
            f"| {r.steady[b]:.4f} | {r.lost[b]} | {r.default_score:.4f}, {r.default_lost} "
            f"| {'shipped defaults' if r.keep_default else 'best point'}: "
            f"{_fmt_point(chosen)} | {edges} | {r.seconds:.0f} |"
        )
    return "\n".join(lines)


def finalist_table(results: list[SearchResult]) -> str:
    """Every finalist: screening and final score (how flat the optimum is)."""
    label = SCORE_METRICS[results[0].metric] if results else "RMSE"
    lines = [
        f"| controller | gains | screening {label} (m) | final {label} (m) | lost robots |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        for j in np.lexsort((r.scores, r.lost)):
            i = r.finalists[j]
            lines.append(
                f"| {r.name} | {_fmt_point(r.points[i])} | {r.screen_scores[i]:.4f} "
                f"| {r.scores[j]:.4f} | {r.lost[j]} |"
            )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


@dataclass
class SearchConfig:
    """Grid search of the fixed-gain baselines on the training references."""

    controllers: tuple[str, ...] = ("kanayama", "smc", "lqr")
    """Controllers to tune (keys of jaxtrack.tuning.GRIDS)."""
    robots_per_point: int = 128
    """Robots per finalist in the final stage, each on its own training reference, offset
    and noise draw."""
    screen_robots: int = 24
    """Robots per grid point in the screening stage (other draws than the final's)."""
    finalists: int = 8
    """Best screened points scored again in the final stage."""
    final_duration: float = 60.0
    """Episode length of the final stage (s), whose draws run at their largest feasible
    time scale."""
    duration: float = 30.0
    """Episode length in seconds (above the 10 s transient of the steady-state RMSE)."""
    seed: int = 0
    """Root seed of the references, offsets and disturbance draws."""
    scenarios: tuple[str, ...] = ("nominal", "noise")
    """Disturbance scenarios the score averages over."""
    metric: Literal["rmse", "steady_rmse"] = "rmse"  # SCORE_METRICS
    """The score: the RMSE over the episode, or the steady-state RMSE after the 10 s
    transient (how the pose filter's gains, NAME+filter, are searched)."""


def run_search(config: SearchConfig) -> str:
    """Run the search of ``config`` and return its report (Markdown)."""
    names = split_names(config.controllers)
    scenarios = split_names(config.scenarios)
    _validate_search(names, config.robots_per_point, config.duration, scenarios)
    start = time.perf_counter()
    results = [
        search(
            n,
            config.robots_per_point,
            config.duration,
            scenarios,
            config.seed,
            config.screen_robots,
            config.finalists,
            config.final_duration,
            metric=config.metric,
        )
        for n in names
    ]
    key = jax.random.key(config.seed)
    parts = [
        "Screening: " + describe_training(_tag(key, "screen"), config.screen_robots),
        "Final stage: " + describe_training(_tag(key, "final"), config.robots_per_point, True),
        search_table(results),
        finalist_table(results),
        f"total wall time {time.perf_counter() - start:.0f} s",
    ]
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    """``python -m jaxtrack.tuning {search,check} [options]``."""
    config = tyro.cli(
        Annotated[SearchConfig, tyro.conf.subcommand("search")]
        | Annotated[CheckConfig, tyro.conf.subcommand("check")],
        args=argv,
        default=SearchConfig(),
        prog="python -m jaxtrack.tuning",
        description=__doc__.split("\n\n")[0],
    )
    try:
        compile_cache.enable()
        text = run_search(config) if isinstance(config, SearchConfig) else run_check(config)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
