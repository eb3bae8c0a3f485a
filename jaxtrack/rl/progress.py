"""The training progress bar (tqdm) over all agents' environment steps."""

from __future__ import annotations

import math
import os
import sys

import numpy as np
from tqdm.auto import tqdm

from jaxtrack.rl.config import TD3Config


def progress_bar(
    cfg: TD3Config,
    agents: int,
    start_chunk: int,
    progress: bool,
    resumed: str | os.PathLike | None = None,
) -> tqdm:
    """The training progress bar over all agents' environment steps.

    It reads "compiling" until the first chunk is back (that call compiles the chunk
    program, a minute or more for the tracking environment), "training" after. With
    ``resumed`` (the run directory of a ``resume=True`` call), it first says on stderr,
    bar or no bar, where the run continues, or that no checkpoint was found and it starts
    afresh."""
    per_chunk = cfg.steps_per_chunk * cfg.num_envs * agents
    bar = tqdm(
        total=cfg.num_chunks * per_chunk,
        initial=start_chunk * per_chunk,
        unit="step",
        disable=not progress,
        dynamic_ncols=True,
        desc="compiling",
    )
    if resumed is not None:  # on stderr with or without the bar
        if start_chunk:
            bar.write(
                f"resumed {resumed} at chunk {start_chunk} of {cfg.num_chunks} "
                f"({start_chunk * per_chunk} environment steps done)",
                file=sys.stderr,
            )
        else:
            bar.write(f"no checkpoint in {resumed} yet: starting it afresh", file=sys.stderr)
    return bar


def show_rows(
    bar: tqdm, rows: list[dict[str, float]], extras: list[dict[str, float]], shown_return: str
) -> str:
    """Show a chunk's rows on ``bar``; returns the return to show next time.

    One agent: its speed, the newest mean episode return (``shown_return`` until an
    episode ends) and its extra columns; several: the best agent's mean return."""
    if len(rows) == 1:
        row, extra = rows[0], extras[0]
        ret = row["mean_episode_return"]
        shown_return = shown_return if math.isnan(ret) else f"{ret:.1f}"
        bar.set_postfix(
            steps_per_s=f"{row['env_steps_per_s']:.0f}",
            ret=shown_return,
            **{k: f"{v:.4g}" for k, v in extra.items()},
        )
        return shown_return
    returns = np.array([r["mean_episode_return"] for r in rows])
    if not np.all(np.isnan(returns)):
        bar.set_postfix(best_ret=f"{np.nanmax(returns):.1f}")
    return shown_return
