"""The table of this folder's README from its committed files: per run and seed, the
high-level critic's mean Q on its update batches (`train/q_high`), the training return and
the mean window reward (`hiro/high_reward`), each over fifths of the run.

    python experiments/results/hiro_truncation/table.py
"""

from __future__ import annotations

import csv
import gzip
import io
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RUNS = {"base": "HIRO, bootstrapped at the time limit (default)",
        "notrunc": "HIRO, hiro.high_bootstraps_truncation=false",
        "notrunc750": "HIRO, hiro.high_bootstraps_truncation=false, the paper's span",
        "safe_notrunc750": "safe-HIRO, hiro.high_bootstraps_truncation=false, the paper's span"}
FIFTHS = 5


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO(gzip.decompress(path.read_bytes()).decode())))


def _fifth(steps: int, last: int) -> int:
    return min(FIFTHS - 1, FIFTHS * (steps - 1) // last)


def table(run: str) -> list[str]:
    train = _rows(HERE / "raw" / f"{run}.train_metrics.csv.gz")
    episodes = _rows(HERE / "raw" / f"{run}.metrics.csv.gz")
    last = max(int(r["env_steps"]) for r in train)
    lines = [f"{run} ({RUNS[run]}), {last:,} env steps per seed:", "",
             "| seed | q_high per fifth | return per fifth | window reward per fifth |",
             "|---|---|---|---|"]
    for seed in sorted({int(r["seed"]) for r in train}):
        q, ret, wr = ([[] for _ in range(FIFTHS)] for _ in range(3))
        for r in train:
            if int(r["seed"]) == seed:
                b = _fifth(int(r["env_steps"]), last)
                if float(r["train/updates_high"]) > 0:  # 0 on chunks without an update
                    q[b].append(float(r["train/q_high"]))
                wr[b].append(float(r["hiro/high_reward"]))
        for e in episodes:
            if int(e["seed"]) == seed and int(e["env_steps"]) <= last:
                ret[_fifth(int(e["env_steps"]), last)].append(float(e["episode_return"]))
        cols = [" ".join(f"{np.mean(x):{w}}" for x in xs) for xs, w in
                ((q, ".0f"), (ret, ".0f"), (wr, ".2f"))]
        lines.append(f"| {seed} | " + " | ".join(cols) + " |")
    return lines


if __name__ == "__main__":
    for run in RUNS:
        if (HERE / "raw" / f"{run}.train_metrics.csv.gz").exists():
            print("\n".join(table(run)) + "\n")
