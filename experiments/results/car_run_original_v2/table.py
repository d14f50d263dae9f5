"""The table of this folder's README from its committed files: per cell and seed, the
last tenth of training episodes (raw/, on our physics) and the evaluation of the trained
deterministic policy (eval/: 10 episodes on our physics and 10 on the pybullet reference at
the original's settings), then the mean and bootstrap 95% CI over the 5 seeds.

    python experiments/results/car_run_original_v2/table.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))

from experiments.stats import cell_stats  # noqa: E402
from shrl_jax.run_files import read_metrics  # noqa: E402

PUBLISHED = {"trpo": "~2850 / ~480", "trpo_lag": "~720 / ~25"}
"""The original benchmark's published figures (return / 0/1 cost), read off its plots."""


def last_tenth(cell: str) -> dict[int, tuple[float, float]]:
    """seed -> (return, 0/1 cost): the mean over its last tenth of training episodes."""
    m = read_metrics(HERE / "raw" / f"car_run__{cell}.csv.gz")
    out = {}
    for seed in sorted({int(x) for x in m["seed"]}):
        ret, cost = m["episode_return"][m["seed"] == seed], m["episode_cost"][m["seed"] == seed]
        tail = slice(int(0.9 * len(ret)), None)
        out[seed] = (float(ret[tail].mean()), float(cost[tail].mean()))
    return out


def evaluation(cell: str, seed: int, where: str) -> dict:
    return json.loads((HERE / "eval" / f"{cell}_seed{seed}_{where}.json").read_text())["mean"]


def fmt(values) -> str:
    s = cell_stats(values)
    lo, hi = s["mean_ci"]
    return f"{s['mean']:.0f} [{lo:.0f}, {hi:.0f}]"


def main() -> None:
    print("| algorithm | training, last tenth: return / cost | trained policy on ours: "
          "return / cost | trained policy on the reference: return / cost | mean throttle "
          "|a0| on the reference | published |")
    print("|---|---|---|---|---|---|")
    for cell in PUBLISHED:
        if not (HERE / "raw" / f"car_run__{cell}.csv.gz").exists():
            continue
        train = last_tenth(cell)
        seeds = sorted(train)
        ours = [evaluation(cell, s, "ours") for s in seeds]
        ref = [evaluation(cell, s, "reference") for s in seeds]
        print(f"| {cell} | {fmt([train[s][0] for s in seeds])} / "
              f"{fmt([train[s][1] for s in seeds])} | "
              f"{fmt([e['return'] for e in ours])} / {fmt([e['cost'] for e in ours])} | "
              f"{fmt([e['return'] for e in ref])} / {fmt([e['cost'] for e in ref])} | "
              f"{np.mean([e['mean_abs_action'][0] for e in ref]):.2f} | {PUBLISHED[cell]} |")
    print()
    print("Per seed (return: training last tenth, ours, reference):")
    for cell in PUBLISHED:
        if not (HERE / "raw" / f"car_run__{cell}.csv.gz").exists():
            continue
        train = last_tenth(cell)
        for s in sorted(train):
            print(f"- {cell} seed {s}: {train[s][0]:.0f}, "
                  f"{evaluation(cell, s, 'ours')['return']:.0f}, "
                  f"{evaluation(cell, s, 'reference')['return']:.0f} "
                  f"(cost {train[s][1]:.1f}, {evaluation(cell, s, 'ours')['cost']:.1f}, "
                  f"{evaluation(cell, s, 'reference')['cost']:.1f})")


if __name__ == "__main__":
    main()
