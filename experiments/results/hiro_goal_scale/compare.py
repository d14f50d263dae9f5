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


GOAL_FIGURES = {"goal norm (m)": ("hiro/goal_norm", 10.0),
                "fresh goals at the x bound": ("hiro/new_goal_x_at_bound", None),
                "fresh goals at the y bound": ("hiro/new_goal_y_at_bound", None)}
"""train_metrics.csv's goal diagnostics: the norm of the goals in use (x 10: metres) and
the share of fresh goals with |g_i| within 1% of the range (per window: / hiro/windows)."""


def goal_figures(path: Path) -> dict[str, list[float]] | None:
    """Per seed, the mean over the last tenth of its logged chunks (train_metrics.csv
    beside the metrics file), or None if there is none."""
    tm = path.with_name(path.name.replace("metrics", "train_metrics", 1))
    if not tm.exists():
        return None
    opener = gzip.open if tm.suffix == ".gz" else open
    with opener(tm, "rt") as f:
        rows = list(csv.DictReader(f))
    out = {name: [] for name in GOAL_FIGURES}
    for s in sorted({r["seed"] for r in rows}):
        mine = [r for r in rows if r["seed"] == s]
        last = mine[-max(1, math.ceil(len(mine) * 0.1)):]
        windows = np.mean([float(r["hiro/windows"]) for r in last])
        for name, (col, scale) in GOAL_FIGURES.items():
            v = np.mean([float(r[col]) for r in last])
            out[name].append(float(v * scale if scale else v / windows))
    return out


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
              f"{f'{diff:+.1f}' if name != 'cost < 0' else f'{100 * diff:+.0f} points'} | {p:.4f} "
              f"(of {splits} splits) |")
    ga, gb = goal_figures(a_path), goal_figures(b_path)
    if ga and gb:
        print("\nGoals, last tenth of each seed's logged chunks (train_metrics.csv):\n")
        print("| figure | A (per seed) | B (per seed) |\n|---|---|---|")
        for name in GOAL_FIGURES:
            fmt = (lambda v: f"{v:.1f}") if name.startswith("goal norm") else (
                lambda v: f"{100 * v:.0f}%")
            print(f"| {name} | {fmt(np.mean(ga[name]))} ({', '.join(map(fmt, ga[name]))}) | "
                  f"{fmt(np.mean(gb[name]))} ({', '.join(map(fmt, gb[name]))}) |")
    print(f"\nseeds A {sorted(a['return'])}, B {sorted(b['return'])}; episodes per seed "
          f"A {sorted(set(a['episodes'].values()))}, B {sorted(set(b['episodes'].values()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
