"""Two cells' final figures side by side and an exact permutation test on their per-seed
final returns (and costs).

    .venv/bin/python experiments/results/hiro_goal_scale/compare.py A.csv.gz B.csv.gz

Each argument is a cell's metrics.csv (gzipped or not). A seed's final figure is the mean
of its last tenth of episodes (experiments.sweep's rule: ceil(n / 10) episodes). The test:
every split of the pooled per-seed figures into groups of the two sizes (C(10, 5) = 252
for 5 + 5 seeds), two-sided, p = the share of splits whose |difference of means| is at
least the observed one (the observed split counts). Prints markdown rows.
"""

from __future__ import annotations

import csv
import gzip
import itertools
import math
import sys
from pathlib import Path

import numpy as np

COLUMNS = {"return": "episode_return", "0/1 cost": "episode_cost",
           "continuous cost": "episode_cost_continuous"}


def per_seed(path: Path) -> dict[str, dict[int, float]]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        rows = list(csv.DictReader(f))
    seeds = sorted({int(float(r["seed"])) for r in rows})
    out = {name: {} for name in COLUMNS}
    out["episodes"] = {}
    out["cost < 0"] = {}
    for s in seeds:
        mine = [r for r in rows if int(float(r["seed"])) == s]
        last = mine[-max(1, math.ceil(len(mine) * 0.1)):]
        out["episodes"][s] = len(mine)
        for name, col in COLUMNS.items():
            out[name][s] = float(np.mean([float(r[col]) for r in last]))
        out["cost < 0"][s] = float(np.mean([float(r["episode_cost_continuous"]) < 0
                                            for r in last]))
    return out


def permutation_test(a: np.ndarray, b: np.ndarray) -> tuple[float, float, int]:
    """(difference of means b - a, exact two-sided p, number of splits)."""
    pooled = np.concatenate([a, b])
    observed = b.mean() - a.mean()
    n, k = len(pooled), len(b)
    count = total = 0
    for idx in itertools.combinations(range(n), k):
        mask = np.zeros(n, bool)
        mask[list(idx)] = True
        diff = pooled[mask].mean() - pooled[~mask].mean()
        count += abs(diff) >= abs(observed) - 1e-9
        total += 1
    return float(observed), count / total, total


def ci95(x: np.ndarray) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / math.sqrt(len(x)))


def main(argv: list[str]) -> int:
    a_path, b_path = map(Path, argv)
    a, b = per_seed(a_path), per_seed(b_path)
    print(f"A = {a_path}\nB = {b_path}\n")
    print("| figure | A: mean ± 95% CI (per seed) | B: mean ± 95% CI (per seed) | B - A | "
          "exact permutation p (two-sided) |")
    print("|---|---|---|---|---|")
    for name in (*COLUMNS, "cost < 0"):
        xa = np.array(list(a[name].values()))
        xb = np.array(list(b[name].values()))
        diff, p, splits = permutation_test(xa, xb)
        fmt = (lambda v: f"{100 * v:.0f}%") if name == "cost < 0" else (lambda v: f"{v:.1f}")
        print(f"| {name} | {fmt(xa.mean())} ± {fmt(ci95(xa))} ({', '.join(map(fmt, xa))}) | "
              f"{fmt(xb.mean())} ± {fmt(ci95(xb))} ({', '.join(map(fmt, xb))}) | "
              f"{diff:+.1f}{'' if name != 'cost < 0' else ' (share)'} | {p:.4f} "
              f"(of {splits} splits) |")
    print(f"\nseeds A {sorted(a['return'])}, B {sorted(b['return'])}; episodes per seed "
          f"A {sorted(set(a['episodes'].values()))}, B {sorted(set(b['episodes'].values()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
