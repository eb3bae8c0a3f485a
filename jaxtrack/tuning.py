"""Vectorised gain search for the fixed-gain baselines (SPEC §10: tuned fairly).

Every grid point of a controller's gains is simulated on the same robots at once (one
``vmap`` over gain points x robots), on the TRAINING references (the random smooth
family, never the evaluation circle or figure-eight), under the ``nominal`` and
``noise`` scenarios on the dynamic plant; the score is the mean RMSE over both. The
defaults of :mod:`jaxtrack.controllers` come from this search:

    python -m jaxtrack.tuning            # prints the table in docs/TUNING.md
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import metrics
from jaxtrack.controllers import kanayama, lqr, smc
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.hybrid import hybrid_fixed
from jaxtrack.references import random_smooth
from jaxtrack.rollout import random_offsets, simulate

#: Gain grids searched per controller: ``{argument: candidate values}``.
GRIDS = {
    "kanayama": {
        "kx": [2.0, 4.0, 8.0],
        "ky": [16.0, 32.0, 64.0, 128.0],
        "ktheta": [3.0, 5.0, 8.0, 12.0],
    },
    "smc": {
        "lam": [(a, b) for a in (1.0, 2.0, 4.0) for b in (0.5, 1.0, 2.0)],
        "eta": [(a, b) for a in (0.0, 0.02, 0.05) for b in (0.5, 1.0, 2.0)],
        "phi": [(a, b) for a in (0.2, 0.5) for b in (0.05, 0.1, 0.2)],
    },
    "lqr": {
        "q": [
            (a, b, c)
            for a in (8.0, 16.0, 32.0)
            for b in (8.0, 16.0, 32.0, 64.0)
            for c in (0.0625, 0.25, 1.0)
        ],
        "r": [(1.0, a) for a in (0.0625, 0.25, 1.0)],
    },
    # lam, eta stay at the tuned SMC's (each new pair re-trains the NNFZ offline).
    "hybrid-fixed": {
        "kp": [
            (a, b, c) for a in (4.0, 8.0, 16.0) for b in (4.0, 8.0, 16.0) for c in (2.0, 4.0, 8.0)
        ],
        "logits": [(0.0, 0.0, 0.0), (0.0, 2.0, 0.0), (0.0, 0.0, 2.0), (0.0, 0.0, 4.0)],
    },
}
BUILDERS = {"kanayama": kanayama, "smc": smc, "lqr": lqr, "hybrid-fixed": hybrid_fixed}


@dataclass
class SearchResult:
    """Scores of every grid point and the best one."""

    name: str
    points: list[dict]
    scores: np.ndarray
    best: dict
    best_score: float
    seconds: float


def stack_controllers(controllers: list[Controller], repeat: int) -> Controller:
    """One controller whose parameter leaves carry a leading axis: each of
    ``controllers`` repeated ``repeat`` times (gain point major)."""
    params = jax.tree_util.tree_map(
        lambda *xs: jnp.repeat(jnp.stack(xs), repeat, axis=0), *[c.params for c in controllers]
    )
    return controllers[0].replace(params=params)


def training_references(key: jax.Array, count: int):
    """``count`` random smooth training references (batched pytree)."""
    return jax.vmap(random_smooth)(jax.random.split(key, count))


def search(
    name: str,
    robots_per_point: int = 16,
    duration: float = 30.0,
    scenarios: tuple[str, ...] = ("nominal", "noise"),
    seed: int = 0,
) -> SearchResult:
    """Grid search of ``GRIDS[name]``; every point sees the same references, offsets and
    noise draws (paired)."""
    grid = GRIDS[name]
    points = [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())]
    controllers = [BUILDERS[name](**p) for p in points]
    n = len(points) * robots_per_point
    key = jax.random.key(seed)
    controller = stack_controllers(controllers, robots_per_point)
    tile = lambda x: jnp.tile(x, (len(points),) + (1,) * (x.ndim - 1))  # noqa: E731
    offsets = tile(random_offsets(jax.random.fold_in(key, 2), robots_per_point))
    robot_keys = tile(jax.random.split(jax.random.fold_in(key, 3), robots_per_point))
    refs = jax.tree_util.tree_map(tile, training_references(key, robots_per_point))
    start = time.perf_counter()
    scores = np.zeros(len(points))
    for scenario in scenarios:
        rollout = simulate(
            controller,
            refs,
            duration=duration,
            scenario=scenario,
            robots=n,
            initial_offset=offsets,
            robot_keys=robot_keys,
            batched_controller=True,
            batched_reference=True,
        )
        rmse = np.array(metrics.summarize(rollout)["rmse"]).reshape(len(points), -1)
        rmse[np.asarray(rollout.diverged).reshape(len(points), -1)] = np.inf
        scores += rmse.mean(axis=1) / len(scenarios)
    best = int(np.argmin(scores))
    return SearchResult(
        name, points, scores, points[best], float(scores[best]), time.perf_counter() - start
    )


def main() -> None:
    print("| controller | grid points | best gains | mean RMSE (m) | search time (s) |")
    print("|---|---|---|---|---|")
    for name in GRIDS:
        result = search(name)
        default = BUILDERS[name]()
        default_point = [
            i
            for i, c in enumerate(result.points)
            if all(
                np.allclose(np.asarray(getattr(default.params, k)), np.asarray(v))
                for k, v in c.items()
            )
        ]
        note = f" (defaults: {result.scores[default_point[0]]:.4f})" if default_point else ""
        print(
            f"| {name} | {len(result.points)} | {result.best} | {result.best_score:.4f}{note} "
            f"| {result.seconds:.1f} |"
        )


if __name__ == "__main__":
    main()
