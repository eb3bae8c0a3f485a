"""``metrics.csv``: one row per chunk, its columns, and its repair on resume.

A run directory's ``metrics.csv`` holds the :data:`METRIC_FIELDS` of every chunk (plus a
caller's extra columns). A resume keeps the rows of the chunks that its checkpoint holds
and drops the later ones, which the resumed run writes again; rows it would need but that
are missing or cut short are :class:`DamagedMetricsError` (:func:`metrics_damage`).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path

from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.loop import ChunkMetrics

METRIC_FIELDS = (
    "chunk",
    "env_steps",
    "updates",
    "wall_s",
    "env_steps_per_s",
    "mean_episode_return",
    "critic_loss",
    "actor_loss",
    "mean_q",
)


def metrics_row(
    config: TD3Config, chunk: int, m: ChunkMetrics, wall_s: float, chunk_s: float
) -> dict[str, float]:
    """One ``metrics.csv`` row (:data:`METRIC_FIELDS`) from a chunk's (host) metrics."""
    return {
        "chunk": chunk,
        "env_steps": int(m.env_steps),
        "updates": int(m.updates),
        "wall_s": wall_s,
        "env_steps_per_s": config.steps_per_chunk * config.num_envs / chunk_s,
        "mean_episode_return": float(m.mean_episode_return),
        "critic_loss": float(m.critic_loss),
        "actor_loss": float(m.actor_loss),
        "mean_q": float(m.mean_q),
    }


class DamagedMetricsError(ValueError):
    """``metrics.csv`` lacks complete rows of chunks that the resumed checkpoint holds."""


def metrics_damage(path: Path, keep_chunks: int) -> str | None:
    """Why ``metrics.csv`` cannot be kept up to chunk ``keep_chunks`` (one sentence), or
    ``None``. Its complete rows must be chunks 1, 2, ... up to ``keep_chunks`` at least;
    a row is cut short when it has fewer fields than the header or is the last line
    without its newline (a kill mid-write). Damage after ``keep_chunks`` is no damage:
    a resume drops those rows and writes them again."""
    if not path.exists() or keep_chunks == 0:
        return None
    text = path.read_text(errors="replace")
    lines = list(csv.reader(text.splitlines()))
    if not lines:
        return None
    header, body = lines[0], lines[1:]
    complete = 0  # chunks 1 .. complete have complete rows, in order
    problem = ""
    for n, row in enumerate(body):
        cut = len(row) != len(header) or (n == len(body) - 1 and not text.endswith("\n"))
        try:
            chunk = int(dict(zip(header, row, strict=False)).get("chunk", ""))
        except ValueError:
            chunk = -1
        if cut or chunk != complete + 1:
            what = "is cut short" if cut else f"holds chunk {chunk} instead of {complete + 1}"
            problem = f"row {n + 1} {what}"
            break
        complete = chunk
        if complete >= keep_chunks:
            return None
    if not problem:
        problem = "it ends early"
    return (
        f"{path} is damaged ({problem}): it has complete rows for chunks 1-{complete} only "
        f"but the checkpoint resumes after chunk {keep_chunks}, and the rows of chunks "
        f"{complete + 1}-{keep_chunks} cannot be rebuilt from a checkpoint; nothing was "
        "changed: put back an intact metrics.csv, or train the run again into a new --out"
    )


def rewrite_metrics(path: Path, keep_chunks: int, fields: Sequence[str] = METRIC_FIELDS) -> float:
    """Keep the rows of the first ``keep_chunks`` chunks; return the last kept wall time.

    Raises :class:`DamagedMetricsError` (and changes nothing) if those rows are not all
    there and complete (:func:`metrics_damage`)."""
    damage = metrics_damage(path, keep_chunks)
    if damage is not None:
        raise DamagedMetricsError(damage + ".")
    rows: list[dict[str, str]] = []
    if path.exists():
        with open(path, newline="") as f:
            # the first keep_chunks rows are chunks 1 .. keep_chunks (checked above)
            rows = list(csv.DictReader(f))[:keep_chunks]
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, restval="", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)
    return float(rows[-1]["wall_s"]) if rows else 0.0


def append_metrics(
    path: Path, row: dict[str, float], fields: Sequence[str] = METRIC_FIELDS
) -> None:
    """Append one row to ``metrics.csv`` (columns ``fields``; missing ones left empty)."""
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fieldnames=fields, restval="").writerow(row)
