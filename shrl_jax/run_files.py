"""A run directory's files: metrics.csv rows from a chunk's metrics, train_metrics.csv's
per-chunk means, the summary, the curve plot, and config.json. Writes are atomic where a
half-written file would look complete."""

from __future__ import annotations

import csv
import gzip
import json
import math
import os
from pathlib import Path

import numpy as np

from shrl_jax import configs, loop
from shrl_jax.registry import RunConfig, config_dict
from shrl_jax.sharding import is_writer

CSV_COLUMNS = (
    "seed",
    "env",
    "env_steps",
    "episode_return",
    "episode_cost",
    "episode_cost_continuous",
    "episode_violation_steps",
    "episode_length",
    "wall_time_s",
)
ADDED_COLUMNS = ("episode_violation_steps",)
"""Columns of metrics.csv that older runs lack: read as NaN there, and added (NaN) to the
rows a resume keeps."""
SUMMARY_LAST_EPISODES = 10


def _fmt(v: float) -> str:
    return f"{float(v):.9g}"


def episode_rows(
    metrics: dict, cfg: RunConfig, t0: int, chunk_start_s: float, chunk_s: float
) -> list[list]:
    """Rows of metrics.csv for the episodes that ended in a chunk (metrics [seed, step, env])."""
    done = np.asarray(metrics["episode/done"])
    rows = []
    n_steps = done.shape[1]
    ret, cost = (
        np.asarray(metrics["episode/return"]),
        np.asarray(metrics["episode/cost"]),
    )
    cost_c = np.asarray(metrics["episode/cost_continuous"])
    past = np.asarray(metrics["episode/violation_steps"])
    length = np.asarray(metrics["episode/length"])
    for step in range(n_steps):
        seeds, envs = np.nonzero(done[:, step, :] > 0)
        if not len(seeds):
            continue
        env_steps = (t0 + step + 1) * cfg.num_envs
        wall = chunk_start_s + chunk_s * (step + 1) / n_steps
        for s, e in zip(seeds, envs):
            rows.append(
                [
                    cfg.seed + int(s),
                    int(e),
                    env_steps,
                    _fmt(ret[s, step, e]),
                    _fmt(cost[s, step, e]),
                    _fmt(cost_c[s, step, e]),
                    int(past[s, step, e]),
                    int(length[s, step, e]),
                    f"{wall:.3f}",
                ]
            )
    return rows


def atomic_write(path: Path, data: str | bytes) -> None:
    """Writes text or bytes so that a reader sees the old file or the new, never half."""
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(data, bytes):
        tmp.write_bytes(data)
    else:
        tmp.write_text(data)
    os.replace(tmp, path)


def truncate_metrics(path: Path, max_env_steps: int, columns=None) -> None:
    """Keeps the complete rows up to max_env_steps (rows after the checkpoint are redone).

    Works for metrics.csv and train_metrics.csv: both have env_steps in column 2 of a
    header that fixes the number of columns. With `columns` (metrics.csv's), a file of an
    older run that lacks some of them gets the full header, its rows NaN there, so that
    the resumed run's rows fit it.
    """
    if not path.exists():
        return
    with path.open() as f:
        lines = f.read().split("\n")
    header = lines[0].split(",")
    n_cols = len(header)
    rows = [parts for parts in (line.split(",") for line in lines[1:])
            if len(parts) == n_cols and int(parts[2]) <= max_env_steps]
    if columns is not None and header != list(columns):
        unknown = set(header) - set(columns)
        if unknown or set(columns) - set(header) - set(ADDED_COLUMNS):
            raise ValueError(f"{path} has columns {','.join(header)}, not metrics.csv's")
        at = {name: i for i, name in enumerate(header)}
        rows = [[r[at[c]] if c in at else "nan" for c in columns] for r in rows]
        header = list(columns)
    atomic_write(path, "\n".join(",".join(r) for r in [header, *rows]) + "\n")


def diagnostic_keys(metrics: dict) -> list[str]:
    """The non-episode metrics of a chunk (train/, loss/, safety/, ...), sorted."""
    return sorted(k for k in metrics if not k.startswith("episode/"))


def diagnostic_rows(
    metrics: dict, keys: list[str], cfg: RunConfig, t_end: int, steps: int
) -> list[list]:
    """One train_metrics.csv row per seed: the means over the chunk's `steps` real steps.

    Update-time metrics are zero on steps without an update (warm-up, TRPO's rollout
    steps, HIRO's high level between decisions) and must not be diluted by them: a
    `loss/*` metric is averaged over its non-zero steps; any other metric with an
    update count (`loop.update_count_key`: `train/updates`, or a level's
    `train/updates_<level>` for its `*_<level>` metrics) that is zero on every step
    without an update is averaged over the update steps. The env-step metrics
    (`loop.is_env_step_metric`: reward, env health, the shield's) never are: they can
    be zero between updates by chance (safe-TRPO's `safety/box_infeasible` was
    inflated that way).
    """
    rows = []
    n_seeds = np.asarray(metrics[keys[0]]).shape[0] if keys else 0
    for s in range(n_seeds):
        row = [cfg.seed + s, math.ceil(t_end / cfg.chunk_iterations), t_end * cfg.num_envs]
        per_step = {
            k: np.asarray(metrics[k])[s, :steps].reshape(steps, -1).mean(axis=1)
            for k in keys
        }
        for k in keys:
            v = per_step[k]
            count = loop.update_count_key(k, per_step)
            if k.startswith("loss/"):
                v = v[v != 0]
            elif count is not None:
                idle = per_step[count] == 0
                if idle.any() and (~idle).any() and not np.any(v[idle]):
                    v = v[~idle]
            row.append(_fmt(v.mean()) if v.size else "0")
        rows.append(row)
    return rows


def read_metrics(path: Path, columns=CSV_COLUMNS) -> dict[str, np.ndarray]:
    """The columns of a metrics CSV as float arrays: metrics.csv's by default, every
    column of the file (train_metrics.csv's diagnostics) with columns=None. A name
    ending .gz is read through gzip (a sweep's raw copies)."""
    path = Path(path)
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        names = (reader.fieldnames or []) if columns is None else columns
    older = [c for c in names if c in ADDED_COLUMNS and c not in (reader.fieldnames or [])]
    return {c: np.full(len(rows), np.nan) if c in older else
            np.array([float(r[c]) for r in rows]) for c in names}


def _t975(n):
    """Student's t quantile 0.975 for n samples (n - 1 degrees of freedom): the 95% CI's
    factor. scipy.special's, not scipy.stats' (whose import alone costs seconds)."""
    from scipy import special

    return special.stdtrit(np.asarray(n) - 1, 0.975)


def ci95(x: np.ndarray) -> float:
    """Half-width of the 95% t confidence interval of the mean of x (0 for fewer than 2)."""
    if len(x) < 2:
        return 0.0
    return float(_t975(len(x)) * np.std(x, ddof=1) / math.sqrt(len(x)))


def summarize(m: dict[str, np.ndarray], last: int = SUMMARY_LAST_EPISODES) -> dict:
    """Per seed the mean of its last `last` episodes; then the mean and 95% CI over seeds."""
    out = {}
    seeds = np.unique(m["seed"])
    for col in ("episode_return", "episode_cost", "episode_cost_continuous",
                "episode_violation_steps"):
        per_seed = []
        for s in seeds:
            mask = m["seed"] == s
            per_seed.append(np.mean(m[col][mask][-last:]))
        per_seed = np.array(per_seed)
        out[f"final_{col}"] = float(per_seed.mean()) if len(per_seed) else float("nan")
        out[f"final_{col}ci95"] = ci95(per_seed)
    out["episodes"] = len(m["seed"])
    return out


def curve(m: dict[str, np.ndarray], col: str):
    """Per env-step value: the mean over seeds of each seed's mean `col` over its episodes
    ending there, and the 95% t CI half-width over those seeds (0 where fewer than 2).
    Returns (steps, mean, ci95)."""
    steps, at = np.unique(m["env_steps"], return_inverse=True)
    seeds, of = np.unique(m["seed"], return_inverse=True)
    shape = (len(steps), len(seeds))
    cell = at * len(seeds) + of
    count = np.bincount(cell, minlength=shape[0] * shape[1]).reshape(shape)
    total = np.bincount(cell, weights=m[col], minlength=shape[0] * shape[1]).reshape(shape)
    seen = count > 0
    per_seed = np.where(seen, total / np.maximum(count, 1), 0.0)
    n = seen.sum(axis=1)
    mean = per_seed.sum(axis=1) / n
    var = np.where(seen, (per_seed - mean[:, None]) ** 2, 0.0).sum(axis=1) / np.maximum(n - 1, 1)
    ci = np.where(n >= 2, _t975(np.maximum(n, 2)) * np.sqrt(var / n), 0.0)
    return steps, mean, ci


def plot_curve(m: dict[str, np.ndarray], path: Path, title: str) -> None:
    """Return and cost vs env steps: mean over seeds (of each seed's episodes) and 95% CI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, col, label in zip(
        axes, ("episode_return", "episode_cost"), ("return", "cost")
    ):
        steps, mean, ci = curve(m, col)
        ax.plot(steps, mean, lw=1.5)
        ax.fill_between(steps, mean - ci, mean + ci, alpha=0.3)
        ax.set_xlabel("env steps per seed")
        ax.set_ylabel(f"episode {label}")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{title} ({len(np.unique(m['seed']))} seeds, mean and 95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_config(cfg: RunConfig, out_dir: Path) -> None:
    if is_writer():
        atomic_write(
            Path(out_dir) / "config.json",
            json.dumps(config_dict(cfg), indent=2) + "\n",
        )


def read_config(out_dir: Path) -> RunConfig:
    return configs.from_dict(
        RunConfig, json.loads((Path(out_dir) / "config.json").read_text())
    )
