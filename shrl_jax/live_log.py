"""Live logs of a run, beside its CSVs, and the progress line's bar and time left.

The sinks (`LiveLogs` opens them, one place for all): TensorBoard event files, always
(one run per seed under `<run>/tensorboard/seed_<n>/`, written by tensorboardX, no
TensorFlow needed), and Weights & Biases with `wandb=true` (the `wandb` extra; one wandb
run per seed, grouped by the run directory's name, as TensorBoard has them).

After each chunk every seed gets the chunk's means of the episode columns of metrics.csv
(`episode/return`, `episode/cost`, `episode/cost_continuous`, `episode/length`, over the
episodes that ended in the chunk) and every column of train_metrics.csv, at the chunk's
last env step per seed. A resumed run purges what the killed one wrote after its last
checkpoint from TensorBoard, as the CSVs are truncated; wandb cannot rewind a run, so a
resumed one starts new wandb runs (same group, `resumed_at` in their config).

    tensorboard --logdir runs/<run>/tensorboard
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

EPISODE_COLUMNS = ("episode_return", "episode_cost", "episode_cost_continuous",
                   "episode_violation_steps", "episode_length")
"""The columns of metrics.csv that TensorBoard shows, as `episode/<name>`."""


WANDB_INSTALL = "pip install 'wandb==0.31.0' (or make wandb)"
"""What installs the wandb sink (the `wandb` extra's pin)."""


def chunk_scalars(seeds: list[int], episode_rows: list[list], columns: tuple,
                  train_rows: list[list], train_keys: list[str]) -> dict[int, dict]:
    """{seed: {tag: value}} of one chunk: `episode_rows` as metrics.csv has them
    (`columns`), `train_rows` as train_metrics.csv has them (seed, chunk, env_steps,
    *train_keys)."""
    index = {c: i for i, c in enumerate(columns)}
    rows = np.asarray([[float(x) for x in r] for r in episode_rows]).reshape(
        -1, len(columns)
    )
    out = {}
    for seed in seeds:
        scalars = {}
        mine = rows[rows[:, index["seed"]] == seed]
        if len(mine):
            for col in EPISODE_COLUMNS:
                tag = "episode/" + col.removeprefix("episode_")
                scalars[tag] = float(mine[:, index[col]].mean())
        for row in train_rows:
            if int(row[0]) == seed:
                for key, value in zip(train_keys, row[3:], strict=True):
                    scalars[key] = float(value)
        out[seed] = scalars
    return out


class TensorBoardLog:
    """One tensorboardX writer per seed of a run."""

    def __init__(self, out: Path, seeds: list[int], purge_step: int | None = None):
        from tensorboardX import SummaryWriter

        self.writers = {
            s: SummaryWriter(str(Path(out) / "tensorboard" / f"seed_{s}"),
                             purge_step=purge_step, flush_secs=30)
            for s in seeds
        }

    def write(self, seed: int, scalars: dict, env_steps: int) -> None:
        writer = self.writers[seed]
        for tag, value in scalars.items():
            writer.add_scalar(tag, value, env_steps)
        writer.flush()

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()


def check_wandb() -> None:
    """Raises ValueError (one line) when wandb=true cannot be honoured: before the
    run directory is made."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ValueError(f"wandb=true needs wandb, not installed: {WANDB_INSTALL}") from None


class WandbLog:
    """One wandb run per seed (so wandb's own run comparison shows the seeds, as
    TensorBoard does), grouped by the run directory's name; env steps on the x axis.

    Its files go under WANDB_DIR if set, else the run directory; WANDB_MODE=offline
    keeps them local (`wandb sync` uploads them later)."""

    def __init__(self, out: Path, seeds: list[int], project: str, config: dict,
                 resumed_at: int | None = None):
        import os

        import wandb

        out = Path(out)
        directory = os.environ.get("WANDB_DIR") or str(out)
        self.runs = {}
        for s in seeds:
            run = wandb.init(
                project=project, group=out.name, name=f"{out.name}/seed_{s}",
                dir=directory, reinit="create_new",
                config={**config, "seed": s, "run_dir": str(out), "resumed_at": resumed_at},
            )
            run.define_metric("env_steps")
            run.define_metric("*", step_metric="env_steps")
            self.runs[s] = run

    def write(self, seed: int, scalars: dict, env_steps: int) -> None:
        self.runs[seed].log({"env_steps": env_steps, **scalars})

    def close(self) -> None:
        for run in self.runs.values():
            run.finish()


class LiveLogs:
    """Every live log sink of a run, fed the same scalars after each chunk."""

    def __init__(self, out: Path, seeds: list[int], resumed_at: int | None = None,
                 wandb: bool = False, wandb_project: str = "shrl-jax",
                 config: dict | None = None):
        self.seeds = seeds
        purge = resumed_at + 1 if resumed_at else None
        self.sinks = [TensorBoardLog(out, seeds, purge_step=purge)]
        if wandb:
            check_wandb()
            self.sinks.append(WandbLog(out, seeds, wandb_project, config or {}, resumed_at))

    def chunk(self, env_steps: int, episode_rows: list[list], columns: tuple,
              train_rows: list[list], train_keys: list[str]) -> None:
        """Writes one chunk's scalars (see `chunk_scalars`) to every sink."""
        per_seed = chunk_scalars(self.seeds, episode_rows, columns, train_rows, train_keys)
        for sink in self.sinks:
            for seed, scalars in per_seed.items():
                sink.write(seed, scalars, env_steps)

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()


def progress_bar(done: int, total: int, width: int = 20) -> str:
    """`[######--------------]  30%` for `done` of `total`."""
    frac = min(1.0, done / max(total, 1))
    filled = round(frac * width)
    return f"[{'#' * filled}{'-' * (width - filled)}] {frac:4.0%}"


def time_left(done: int, total: int, seconds_per_unit: float) -> str:
    """The time the rest takes at `seconds_per_unit`, as 1h02m, 3m05s or 42s."""
    s = max(0.0, (total - done) * seconds_per_unit)
    h, rest = divmod(round(s), 3600)
    m, sec = divmod(rest, 60)
    if h:
        return f"{h}h{m:02d}m"
    return f"{m}m{sec:02d}s" if m else f"{sec}s"
