"""Live logs of a run, beside its CSVs: TensorBoard event files (one run per seed under
`<run>/tensorboard/seed_<n>/`, written by tensorboardX, no TensorFlow needed) and the
progress line's bar and time left.

After each chunk every seed gets the chunk's means of the episode columns of metrics.csv
(`episode/return`, `episode/cost`, `episode/cost_continuous`, `episode/length`, over the
episodes that ended in the chunk) and every column of train_metrics.csv, at the chunk's
last env step per seed. A resumed run purges what the killed one wrote after its last
checkpoint, as the CSVs are truncated.

    tensorboard --logdir runs/<run>/tensorboard
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

EPISODE_COLUMNS = ("episode_return", "episode_cost", "episode_cost_continuous",
                   "episode_length")
"""The columns of metrics.csv that TensorBoard shows, as `episode/<name>`."""


class TensorBoardLog:
    """One tensorboardX writer per seed of a run."""

    def __init__(self, out: Path, seeds: list[int], purge_step: int | None = None):
        from tensorboardX import SummaryWriter

        self.writers = {
            s: SummaryWriter(str(Path(out) / "tensorboard" / f"seed_{s}"),
                             purge_step=purge_step, flush_secs=30)
            for s in seeds
        }

    def chunk(self, env_steps: int, episode_rows: list[list], columns: tuple,
              train_rows: list[list], train_keys: list[str]) -> None:
        """Writes one chunk: `episode_rows` as metrics.csv has them (`columns`), and
        `train_rows` as train_metrics.csv has them (seed, chunk, env_steps, *train_keys)."""
        index = {c: i for i, c in enumerate(columns)}
        rows = np.asarray([[float(x) for x in r] for r in episode_rows]).reshape(
            -1, len(columns)
        )
        for seed, writer in self.writers.items():
            mine = rows[rows[:, index["seed"]] == seed]
            if len(mine):
                for col in EPISODE_COLUMNS:
                    tag = "episode/" + col.removeprefix("episode_")
                    writer.add_scalar(tag, float(mine[:, index[col]].mean()), env_steps)
            for row in train_rows:
                if int(row[0]) == seed:
                    for key, value in zip(train_keys, row[3:], strict=True):
                        writer.add_scalar(key, float(value), env_steps)
            writer.flush()

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()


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
