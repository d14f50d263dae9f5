"""Statistics of per-seed final figures: what a reviewer asks of a results table.

Per cell (one algorithm on one task, n seeds, one final value per seed): the mean and the
interquartile mean (IQM), each with a stratified bootstrap 95% CI. Per comparison of two
cells: an exact permutation test on the per-seed finals, the effect size and the
probability of improvement.

The definitions follow rliable (Agarwal et al., "Deep RL at the edge of the statistical
precipice", NeurIPS 2021): the IQM is `scipy.stats.trim_mean(x, 0.25)` (a quarter of the
seeds cut from each end, as rliable's `aggregate_iqm`); the CI is the percentile interval
of a bootstrap that resamples seeds with replacement within each task (stratified; here a
cell is one task, so within the cell); the probability of improvement is P(X > Y) + 0.5
P(X = Y) over all seed pairs (rliable's, the normalised Mann-Whitney U). They are computed
here with numpy and scipy, not with the `rliable` package: pip resolves rliable 1.2.0
against this project's numpy 2.4.6 / scipy 1.17.1 (a dry run), but it pulls arch,
statsmodels, pandas and seaborn in for two one-line estimators and a resampling loop, and
it has no permutation test. Every
random draw uses a fixed seed, so a report regenerated from the same data is the same.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

ALPHA = 0.05
"""The significance level of the verdicts."""
BOOTSTRAP_REPS = 50_000
"""Bootstrap resamples per CI (rliable's default)."""
MAX_EXACT = 100_000
"""A permutation test enumerates every split when C(n1 + n2, n1) is at most this."""
MC_REPS = 100_000
"""Random splits of the Monte Carlo permutation test (above MAX_EXACT)."""
SEED = 0
"""The seed of every bootstrap and Monte Carlo draw."""
ALTERNATIVES = ("two-sided", "greater", "less")


def _sample(x, name: str = "sample") -> np.ndarray:
    """x as a 1-d float array of at least one finite value; ValueError (one line) if not."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-d sequence of numbers, got shape "
                         f"{a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} holds a non-finite value: {a.tolist()}")
    return a


def iqm(x) -> float:
    """The interquartile mean: the mean after cutting int(n / 4) values from each end."""
    from scipy import stats

    return float(stats.trim_mean(_sample(x), 0.25))


def _iqm_rows(a: np.ndarray) -> np.ndarray:
    from scipy import stats

    return stats.trim_mean(a, 0.25, axis=1)


ESTIMATORS = {"mean": lambda a: a.mean(axis=1), "iqm": _iqm_rows}
"""Row-wise estimators of a (resamples, seeds) array."""


def bootstrap_ci(x, estimator: str = "mean", level: float = 0.95,
                 reps: int = BOOTSTRAP_REPS, seed: int = SEED) -> tuple[float, float]:
    """The percentile bootstrap CI of `estimator` (mean or iqm) of the seeds' values x,
    the seeds resampled with replacement (one cell: one stratum). One seed: (x, x)."""
    a = _sample(x)
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; valid: {', '.join(ESTIMATORS)}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    stats = ESTIMATORS[estimator](a[rng.integers(0, a.size, size=(reps, a.size))])
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def cell_stats(x) -> dict:
    """Per-seed finals of one cell: n, mean and IQM, each with its bootstrap 95% CI."""
    a = _sample(x)
    return {"n": int(a.size), "mean": float(a.mean()), "mean_ci": bootstrap_ci(a, "mean"),
            "iqm": iqm(a), "iqm_ci": bootstrap_ci(a, "iqm")}


@dataclass(frozen=True)
class Permutation:
    """A permutation test's result: the p-value, whether every split was enumerated,
    the number of splits used, and the smallest p the test could give with these n."""
    p: float
    exact: bool
    splits: int
    smallest_p: float


def smallest_p(n1: int, n2: int, alternative: str = "two-sided",
               max_exact: int = MAX_EXACT, mc_reps: int = MC_REPS) -> float:
    """The smallest p-value the permutation test can reach with n1 and n2 seeds (data
    without ties): 1 / C(n1 + n2, n1) one-sided; two-sided twice that when n1 = n2 (the
    observed split and its mirror are equally extreme); 1 / (reps + 1) by Monte Carlo."""
    splits = math.comb(n1 + n2, n1)
    if splits > max_exact:
        return 1.0 / (mc_reps + 1)
    return (2 if alternative == "two-sided" and n1 == n2 else 1) / splits


def permutation_test(x, y, alternative: str = "two-sided", max_exact: int = MAX_EXACT,
                     mc_reps: int = MC_REPS, seed: int = SEED) -> Permutation:
    """The permutation test of mean(x) - mean(y) = 0 against `alternative` (two-sided:
    |T| at least the observed; greater: mean(x) above mean(y); less: below).

    Exact (every split of the pooled values into groups of n1 and n2) when C(n1 + n2, n1)
    <= max_exact; otherwise `mc_reps` random splits with a fixed seed, p = (1 + hits) /
    (1 + reps) (the observed split counted once: never 0)."""
    a, b = _sample(x, "x"), _sample(y, "y")
    if alternative not in ALTERNATIVES:
        raise ValueError(f"unknown alternative {alternative!r}; valid: "
                         f"{', '.join(ALTERNATIVES)}")
    pooled = np.concatenate([a, b])
    n1, n2, total = a.size, b.size, pooled.sum()
    splits = math.comb(n1 + n2, n1)

    def diff(sums: np.ndarray) -> np.ndarray:  # mean of group 1 minus mean of group 2
        return sums / n1 - (total - sums) / n2

    observed = float(diff(np.array(a.sum())))
    # splits that tie with the observed up to rounding count as ties
    tol = 1e-9 * max(1.0, float(np.abs(pooled).max()))

    def hits(t: np.ndarray) -> int:
        if alternative == "greater":
            return int(np.sum(t >= observed - tol))
        if alternative == "less":
            return int(np.sum(t <= observed + tol))
        return int(np.sum(np.abs(t) >= abs(observed) - tol))

    if splits <= max_exact:
        idx = np.fromiter(itertools.chain.from_iterable(
            itertools.combinations(range(n1 + n2), n1)), dtype=np.int64).reshape(-1, n1)
        return Permutation(hits(diff(pooled[idx].sum(axis=1))) / splits, True, splits,
                           smallest_p(n1, n2, alternative, max_exact, mc_reps))
    rng = np.random.default_rng(seed)
    count, done, batch = 0, 0, 10_000
    while done < mc_reps:
        k = min(batch, mc_reps - done)
        perm = np.argsort(rng.random((k, n1 + n2)), axis=1)[:, :n1]
        count += hits(diff(pooled[perm].sum(axis=1)))
        done += k
    return Permutation((1 + count) / (1 + mc_reps), False, mc_reps,
                       smallest_p(n1, n2, alternative, max_exact, mc_reps))


def hedges_g(x, y) -> float:
    """Hedges' g of x against y: (mean(x) - mean(y)) / pooled SD, times the small-sample
    correction 1 - 3 / (4 (n1 + n2) - 9). NaN when undefined (fewer than 3 seeds in all,
    or no spread in either group)."""
    a, b = _sample(x, "x"), _sample(y, "y")
    n1, n2 = a.size, b.size
    if n1 + n2 < 3:
        return float("nan")
    var = ((n1 - 1) * (a.var(ddof=1) if n1 > 1 else 0.0)
           + (n2 - 1) * (b.var(ddof=1) if n2 > 1 else 0.0)) / (n1 + n2 - 2)
    if var == 0:
        return float("nan")
    return float((a.mean() - b.mean()) / math.sqrt(var) * (1 - 3 / (4 * (n1 + n2) - 9)))


def prob_improvement(x, y) -> float:
    """P(X > Y) + 0.5 P(X = Y) for X a seed of x and Y a seed of y, over all pairs."""
    a, b = _sample(x, "x"), _sample(y, "y")
    d = a[:, None] - b[None, :]
    return float(((d > 0).sum() + 0.5 * (d == 0).sum()) / d.size)


def compare(x, y, margin: float = 0.0) -> dict:
    """x against y: the difference of means, Hedges' g, P(X > Y), the two-sided
    permutation p, and `p_within`: the one-sided p that mean(x) > mean(y) - margin (the
    permutation test of x + margin against y, a non-inferiority test at that margin)."""
    a, b = _sample(x, "x"), _sample(y, "y")
    if not margin >= 0:
        raise ValueError(f"margin must be at least 0, got {margin}")
    two = permutation_test(a, b)
    within = permutation_test(a + margin, b, "greater")
    return {"n": (int(a.size), int(b.size)), "diff": float(a.mean() - b.mean()),
            "hedges_g": hedges_g(a, b), "p_improve": prob_improvement(a, b),
            "p": two.p, "exact": two.exact, "smallest_p": two.smallest_p,
            "margin": float(margin), "p_within": within.p,
            "smallest_p_within": within.smallest_p}
