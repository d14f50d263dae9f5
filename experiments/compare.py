"""The same sweep cells under several settings, side by side (an ablation's table and figure).

    python -m experiments.compare variants=default:sweeps/layers/default,horizon30:sweeps/layers/horizon30 out=experiments/results/layers_original
    python -m experiments.compare help

Each variant is a sweep folder (`experiments.sweep ... out=FOLDER`) holding `<env>__<algo>/`
run directories; the comparison reads every (task, algorithm) cell that some variant has.
What a variant changes is read from its cells' config.json, not from its name: the run
options in which a cell differs from `experiments.run`'s defaults for its task and
algorithm are listed beside it.

Outputs in `out`: `RESULTS.md` (per task and algorithm, one row per variant: the final
return and costs as the sweep reports them, every seed listed, the safety layer's
last-tenth figures, episodes with positive continuous cost over the whole run, training
time) and `comparison.png` (returns above, continuous costs below, one column per cell, one
line per variant, mean and 95% CI over seeds).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from experiments.cli import parse_overrides
from experiments.sweep import (
    PAPER_ALGOS,
    PAPER_ENVS,
    SHIELD_FIGURES,
    TITLES,
    binned,
    cell_dir,
    cell_figures,
    check_names,
    finish_figure,
    label_column,
    load_cell,
)
from shrl_jax.registry import RUN_CONTROL_FIELDS

DEFAULTS = {"variants": "", "out": "", "envs": ",".join(PAPER_ENVS), "algos": "",
            "title": ""}
DOCS = {
    "variants": "comma-separated NAME:FOLDER, each FOLDER a sweep's out (at least two)",
    "out": "folder for RESULTS.md and comparison.png",
    "envs": "comma-separated tasks, in this order (those no variant has are skipped)",
    "algos": "comma-separated algorithms (default: every algorithm some variant has)",
    "title": "the figure's and RESULTS.md's title (default: the variants' names)",
}


def parse_variants(text: str) -> list[tuple[str, Path]]:
    """[(name, folder)] from NAME:FOLDER,...; one-line errors for a bad spec."""
    out = []
    for part in filter(None, text.split(",")):
        name, sep, folder = part.partition(":")
        if not sep or not name or not folder:
            raise SystemExit(f"error: variant {part!r} is not NAME:FOLDER")
        if not Path(folder).is_dir():
            raise SystemExit(f"error: variant {name}: no folder {folder}")
        out.append((name, Path(folder)))
    names = [n for n, _ in out]
    if len(out) < 2:
        raise SystemExit(f"error: variants= needs at least two NAME:FOLDER, got {text!r}")
    if len(set(names)) != len(names):
        raise SystemExit(f"error: variant names repeat: {', '.join(names)}")
    return out


IGNORED = {*RUN_CONTROL_FIELDS, "seeds"}
"""Run options that say where and how a run was kept, not what it trained (and the
number of seeds, which the per-seed returns show)."""


def options(config) -> list[str]:
    """The `key=value` run options in which a cell's config (its config.json, read back)
    differs from what `experiments.run env=.. algo=.. preset=..` trains by default (keys
    a config written before they existed lacks count as the default)."""
    from experiments import run as run_cli
    from shrl_jax import configs

    default, _, _ = run_cli.parse([f"env={config.env}", f"algo={config.algo}",
                                   f"preset={config.preset}"])
    base, _ = configs.flatten(default)
    given, _ = configs.flatten(config)

    def word(value) -> str:  # a tuple as the run CLI takes it
        return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)

    return [f"{k}={word(given[k])}" for k in base
            if k not in IGNORED and given[k] != base[k]]


def _summary(cell: dict) -> dict:
    ps = list(cell["per_seed"].values())
    out = cell_figures(cell)
    for key in SHIELD_FIGURES:
        vals = [p[key] for p in ps if key in p]
        out[key] = float(np.mean(vals)) if vals else float("nan")
    m = cell["metrics"]
    out["positive"] = int((m["episode_cost_continuous"] > 0).sum())
    out["episodes"] = len(m["episode_cost_continuous"])
    train_s = cell["summary"].get("train_s")
    out["train"] = f"{train_s / 60:.1f} min" if train_s else "-"
    return out


def _pct(x: float) -> str:
    return "-" if np.isnan(x) else f"{x:.1%}"


def table(cells: dict, configs: dict, variants: list[str], envs, algos) -> list[str]:
    rows = []
    for env in envs:
        for algo in algos:
            here = [v for v in variants if (v, env, algo) in cells]
            if not here:
                continue
            rows += [f"### {TITLES.get(env, env)}, {algo}", "",
                     ("| variant | options | return | per-seed return | 0/1 cost | "
                      "continuous cost | last-tenth episodes inside | actions changed | "
                      "no safe action in the box | margin | episodes with continuous cost "
                      "> 0 | train |"),
                     "|---|---|---|---|---|---|---|---|---|---|---|---|"]
            for v in here:
                s = _summary(cells[(v, env, algo)])
                (r, rc), (c, cc), (k, kc) = s["return"], s["cost"], s["cost_continuous"]
                margin = "-" if np.isnan(s["margin"]) else f"{s['margin']:.1e}"
                opts = " ".join(f"`{w}`" for w in options(configs[(v, env, algo)]))
                opts = opts or "(run defaults)"
                rows.append(
                    f"| {v} | {opts} | {r:.0f} ± {rc:.0f} | {s['per_seed']} | "
                    f"{c:.1f} ± {cc:.1f} | {k:+.1f} ± {kc:.1f} | {s['inside']:.0%} | "
                    f"{_pct(s['intervened'])} | {_pct(s['box_infeasible'])} | {margin} | "
                    f"{s['positive']} of {s['episodes']:,} | {s['train']} |")
            rows.append("")
    return rows


def plot(cells: dict, variants: list[str], columns: list[tuple], path: Path,
         title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(columns), figsize=(4.2 * len(columns), 7),
                             squeeze=False)
    for j, (env, algo) in enumerate(columns):
        for i, v in enumerate(variants):
            cell = cells.get((v, env, algo))
            if cell is None:
                continue
            for row, col in ((0, "episode_return"), (1, "episode_cost_continuous")):
                x, mu, lo, hi = binned(cell["metrics"], col)
                axes[row, j].plot(x, mu, lw=1.3, color=f"C{i}", label=v)
                axes[row, j].fill_between(x, lo, hi, color=f"C{i}", alpha=0.18)
        label_column(axes, j, f"{TITLES.get(env, env)}, {algo}")
    finish_figure(fig, axes, path, title)


def main(argv: list[str]) -> int:
    opts = parse_overrides(argv, DEFAULTS, DOCS)
    variants = parse_variants(opts["variants"])
    if not opts["out"]:
        raise SystemExit("error: out= is required (the folder for RESULTS.md and the figure)")
    from shrl_jax.registry import ALGOS, env_names
    from shrl_jax.run_files import read_config

    envs = check_names("envs", opts["envs"], env_names())
    algos = check_names("algos", opts["algos"], ALGOS) if opts["algos"] else None
    cells, configs, found = {}, {}, []
    for name, folder in variants:
        for env in envs:
            for algo in algos or ALGOS:
                path = cell_dir(folder, env, algo)
                cell = load_cell(path) if path.is_dir() else None
                if cell is None:
                    continue
                cells[(name, env, algo)] = cell
                configs[(name, env, algo)] = read_config(path)
                if algo not in found:
                    found.append(algo)
    if not cells:
        raise SystemExit(f"error: no cell results under {', '.join(str(f) for _, f in variants)}")
    # the paper's algorithms in its order, then the others
    algos = algos or sorted(found, key=lambda a: (
        PAPER_ALGOS.index(a) if a in PAPER_ALGOS else len(PAPER_ALGOS), ALGOS.index(a)))
    names = [n for n, _ in variants]
    columns = [(e, a) for e in envs for a in algos
               if any((v, e, a) in cells for v in names)]
    title = opts["title"] or f"shrl-jax: {', '.join(names)} (mean and 95% CI over seeds)"
    out = Path(opts["out"])
    out.mkdir(parents=True, exist_ok=True)
    plot(cells, names, columns, out / "comparison.png", title)
    unfinished = [f"{v} {e} {a}" for (v, e, a), c in cells.items() if not c["complete"]]
    lines = [
        f"# {title}", "",
        (f"Made on {time.strftime('%Y-%m-%d')} by `python -m experiments.compare "
         f"{' '.join(argv)}`. Each variant's folder is a sweep's (its RESULTS.md and "
         "sweep.json give the commands that ran it); 'options' are the run options in "
         "which a cell's config.json differs from the run defaults of its task and "
         "algorithm. Final figures: each seed's mean over its last tenth of episodes "
         "(the safety layer's: of its logged chunks), then the mean and 95% CI over "
         "seeds; 'episodes with continuous cost > 0' counts every episode of the run, "
         "all seeds. ![comparison](comparison.png)"), "",
        *([f"Unfinished cells (read as they stand): {', '.join(unfinished)}", ""]
          if unfinished else []),
        *table(cells, configs, names, envs, algos),
    ]
    (out / "RESULTS.md").write_text("\n".join(lines))
    print(f"[compare] wrote {out}/RESULTS.md and {out}/comparison.png "
          f"({len(cells)} cells, {len(columns)} columns)")
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
