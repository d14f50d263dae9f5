"""The paper's figure 3, reproduced: algorithms x tasks, every seed reported.

A sweep runs each cell (one algorithm on one task, its seeds vmapped) as an
`experiments.run`, on this machine's cores or on a Ray cluster, resumable cell by cell,
and writes the figure and RESULTS.md (every seed's final figures and a verdict on each of
the paper's claims). Its options, examples and outputs: `main`; the backends:
`run_cells`; more in docs/running.md ("Sweeps and ablations") and docs/cluster.md.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from envs_mjx import registry as task_registry
from experiments.cli import parse_overrides
from shrl_jax.preemption import PREEMPTED_EXIT_CODE
from shrl_jax.run_lock import RunLock

PAPER_ALGOS = ("hiro", "safe_hiro", "trpo", "safe_trpo")
PAPER_ENVS = ("ball_run", "ball_circle", "car_run")
TITLES = task_registry.by_name("title")
"""Task name -> its display title (`TaskSpec.title`), for every registered task."""

DEFAULTS = {
    "preset": "original",
    "seeds": 5,
    "seed": 0,
    "algos": ",".join(PAPER_ALGOS),
    "envs": ",".join(PAPER_ENVS),
    "out": "",
    "workers": 2,
    "budget": 1.0,
    "cell_timeout": 4 * 3600,
    "report": False,
    "backend": "local",
    "address": "",
    "cell_cores": 1,
}
DOCS = {
    "preset": "benchmark version: original (the paper's) or bsg14",
    "seeds": "seeds per cell (vmapped in one run)",
    "seed": "first seed",
    "algos": "comma-separated algorithms; safe_<x>@<layer> (layer ours or paper) runs "
             "that named safety layer as a cell of its own",
    "envs": "comma-separated tasks",
    "out": "sweep folder (default sweeps/<preset>)",
    "workers": "cells run side by side (backend=ray: the size of a private local cluster)",
    "budget": "multiplies every cell's env steps (the algorithm's run default for the task)",
    "cell_timeout": "seconds after which a cell's run is killed (it can be resumed); a "
                    "limit for a stuck cell, above the longest run default's time (Car "
                    "Run's HIRO cells take over an hour on one busy core)",
    "report": "only rebuild figure3.png and RESULTS.md from the cells on disk (their run "
              "directories, else out/raw/)",
    "backend": "where the cells run: local (this machine's cores) or ray (a Ray cluster)",
    "address": "backend=ray: auto or HOST:PORT of a running cluster (default: start a "
               "private one on 127.0.0.1)",
    "cell_cores": "cores per cell, one XLA device each (its seeds sharded over them)",
}
BACKENDS = ("local", "ray")

SWEEP_LOCK = "sweep.lock"
"""The sweep folder's lock, held while sweep.json and RESULTS.md are rewritten."""
REPORT_LOCK_WAIT_S = 600.0
"""How long a sweep waits for another invocation's report to be written."""
LAST_FRACTION = 0.1
"""Final figures are each seed's mean over its last tenth of episodes."""


# ----------------------------------------------------------------------------- cells
LAYER_MARK = "@"
"""`algos=` entries `<safe_ algorithm>@<layer>` run that algorithm with `safety.layer=`
that named layer (`shrl_jax.safety.shield.LAYERS`: ours, paper), as a cell of its own
(`<env>__safe_hiro@paper/`): figure 3 with the paper's layer beside ours. A plain safe_
entry runs the default layer (ours)."""


def split_variant(name: str) -> tuple[str, str | None]:
    """An algos= entry -> (algorithm, its named safety layer or None)."""
    algo, mark, layer = name.partition(LAYER_MARK)
    return algo, (layer if mark else None)


def algo_names() -> list[str]:
    """The valid algos= entries: every algorithm, and each safe_ one at each named layer."""
    from shrl_jax.registry import ALGOS
    from shrl_jax.safety.shield import LAYERS

    return [*ALGOS, *(f"{a}{LAYER_MARK}{layer}" for a in ALGOS if a.startswith("safe_")
                      for layer in LAYERS)]


def cell_dir(out: Path, env: str, algo: str) -> Path:
    return out / f"{env}__{algo}"


def cell_words(algo: str, passthrough: list[str]) -> list[str]:
    """The passed-through words that are options of `algo` (`cpo.max_kl=` reaches the
    CPO cells only, `safety.*` the safe_ ones)."""
    from shrl_jax.registry import foreign_key

    return [w for w in passthrough if not foreign_key(w.partition("=")[0], algo)]


def cell_args(env: str, algo: str, opts: dict, passthrough: list[str]) -> list[str]:
    """The experiments.run words of one cell (its passthrough words win).

    A cell's env steps are the algorithm's run default for the task (what
    `experiments.run env=.. algo=..` trains), times `budget`, rounded to a multiple of
    its num_envs.
    """
    from shrl_jax.registry import RunConfig, run_defaults

    algo, layer = split_variant(algo)
    words = [f"env={env}", f"algo={algo}", f"preset={opts['preset']}",
             f"seeds={opts['seeds']}", f"seed={opts['seed']}",
             *([f"safety.layer={layer}"] if layer else [])]
    given = {w.partition("=")[0] for w in passthrough}
    if "steps" not in given and opts["budget"] != 1.0:
        defaults = run_defaults(algo, env, opts['preset'])
        steps = defaults.get("steps", RunConfig.steps) * opts["budget"]
        n = int(defaults.get("num_envs", RunConfig.num_envs))
        words.append(f"steps={max(n, int(round(steps / n)) * n)}")
    return words + cell_words(algo, passthrough)


def is_done(path: Path) -> bool:
    return (path / "summary.json").exists()


def cell_done(out: Path, env: str, algo: str, opts: dict) -> bool:
    """A cell is done when its run directory finished, or, where the folder holds no run
    directory for it (a committed results folder), when its raw files record a complete
    run of the same seeds: a sweep too long for one sitting goes on from the cells
    already committed."""
    if cell_dir(out, env, algo).exists():
        return is_done(cell_dir(out, env, algo))
    meta = raw_paths(out, env, algo)["meta"]
    if not meta.exists():
        return False
    meta = json.loads(meta.read_text())
    config = meta.get("config", {})
    return (bool(meta.get("summary", {}).get("complete"))
            and (config.get("seed"), config.get("seeds")) == (opts["seed"], opts["seeds"]))


def cell_jobs(cells, opts: dict, passthrough: list[str], out: Path) -> list[tuple]:
    """(name, run words, run directory, log path) of each unfinished cell, longest first
    (the car's cells), so that the last round is not one long cell alone."""
    todo = [c for c in cells if not cell_done(out, *c, opts)]
    todo.sort(key=lambda c: (c[0] != "car_run", c[1].startswith("trpo")))
    out = out.absolute()  # the cells may run elsewhere (another cwd, a Ray worker)
    return [(f"{env}__{algo}", cell_args(env, algo, opts, passthrough)
             + [f"out={cell_dir(out, env, algo)}"], cell_dir(out, env, algo),
             out / f"{env}__{algo}.log") for env, algo in todo]


def core_groups(cores: list[int], per_cell: int) -> list[str]:
    """Disjoint taskset lists of `per_cell` cores each."""
    return [",".join(map(str, cores[i:i + per_cell]))
            for i in range(0, len(cores) - per_cell + 1, per_cell)]


def run_cells(cells, opts: dict, passthrough: list[str], out: Path, log=print) -> dict:
    """Runs the unfinished cells on the chosen backend; returns {cell: seconds} and, if a
    signal stopped the sweep, "stopped": its name.

    Each cell (one algorithm on one task) is one `experiments.run` with its seeds
    vmapped, supervised by `experiments.launch` (a wall-clock limit; restarted from its
    last checkpoint if its watchdog reports a stall). `backend=local` (the default) runs
    `workers` cells side by side, each placed on `cell_cores` cores of its own
    (independent cells scale better as processes than as devices sharing one thread
    pool: `run_cells_locally`); `backend=ray` makes each cell a Ray task asking for
    `cell_cores` CPUs (`experiments.ray_cells`; Ray retries a cell whose worker died,
    and the run resumes from its last checkpoint).
    """
    jobs = cell_jobs(cells, opts, passthrough, out)
    if opts["backend"] == "ray":
        from experiments import ray_cells

        return ray_cells.run_cells(jobs, opts, log)
    return run_cells_locally(jobs, opts, log)


def run_cells_locally(jobs: list[tuple], opts: dict, log=print) -> dict:
    """Runs the cells `workers` at a time, each on `cell_cores` cores of its own.

    A cell another process is running (its run directory's lock is held: a second sweep
    on the same folder) is left to it. SIGTERM / SIGINT pass on to the running cells,
    which checkpoint and stop; no new cell starts."""
    import signal

    from experiments.launch import forward_signals
    from experiments.ray_cells import CELL_RETRIES  # shared with Ray; imports no Ray
    from shrl_jax.run_lock import RunLock

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    free = core_groups(cores, opts["cell_cores"])[:max(1, opts["workers"])]
    timings = {}
    running: dict[str, tuple] = {}
    with forward_signals(lambda: [r[0] for r in running.values()]) as stopped:
        # Once a signal stopped the sweep, the cells not yet started stay unstarted: the
        # loop ends when the running ones have checkpointed and exited.
        while (jobs and not stopped) or running:
            while jobs and free and not stopped:
                name, words, path, log_path = jobs.pop(0)
                lock = RunLock(path)
                if lock.is_held_elsewhere():
                    log(f"[sweep] skip {name.replace('__', ' ')}: in use by "
                        f"{lock.holder()}")
                    continue
                group = free.pop(0)
                if (path / "config.json").exists():
                    words = [*words, "resume=true"]
                cmd = [sys.executable, "-m", "experiments.launch", f"cores={group}",
                       f"timeout={opts['cell_timeout']}", f"retries={CELL_RETRIES}",
                       "retry_append=resume=true", "--",
                       sys.executable, "-m", "experiments.run", *words]
                path.mkdir(parents=True, exist_ok=True)
                logf = log_path.open("a")
                log(f"[sweep] start {name.replace('__', ' ')} on core {group}: "
                    f"{' '.join(words)}")
                proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT,
                                        start_new_session=True)
                running[group] = (proc, name, path, log_path, time.time(), logf)
            time.sleep(0.5 if stopped else 2.0)
            for group, (proc, name, path, log_path, start, logf) in list(running.items()):
                if proc.poll() is None:
                    continue
                logf.close()
                del running[group]
                free.append(group)
                took = time.time() - start
                timings[name] = round(took, 1)
                state = "done" if is_done(path) else f"FAILED ({proc.returncode})"
                if proc.returncode == PREEMPTED_EXIT_CODE:
                    state = "stopped (resumable)"
                log(f"[sweep] {state} {name.replace('__', ' ')} in {took / 60:.1f} min "
                    f"(log: {log_path})")
    if stopped:
        timings["stopped"] = signal.Signals(stopped[0]).name
    return timings


# ---------------------------------------------------------------------------- results
RAW = "raw"
"""The sweep folder's subfolder of raw data: per cell `<env>__<algo>.csv.gz` (its
metrics.csv, byte for byte), `<env>__<algo>.train.csv.gz` (train_metrics.csv's seed,
chunk, env_steps and safety-layer columns, values as written; only where it has them)
and `<env>__<algo>.json` (its summary.json and config.json). The report is rebuilt from
them where a cell's run directory is absent (a clone of the committed results)."""
TRAIN_KEYS = ("seed", "chunk", "env_steps")


def load_cell(path: Path) -> dict | None:
    """A cell's per-seed episode series and final figures, from its run directory (None
    if not run)."""
    from shrl_jax.run_files import read_metrics

    if not (path / "metrics.csv").exists():
        return None
    summary = json.loads((path / "summary.json").read_text()) if is_done(path) else {}
    return _cell(read_metrics(path / "metrics.csv"),
                 _shield_figures(path / "train_metrics.csv"), summary)


def raw_paths(out: Path, env: str, algo: str) -> dict[str, Path]:
    """The raw files of one cell (see RAW)."""
    base = out / RAW / f"{env}__{algo}"
    return {"metrics": base.with_name(base.name + ".csv.gz"),
            "train": base.with_name(base.name + ".train.csv.gz"),
            "meta": base.with_name(base.name + ".json")}


def load_raw_cell(out: Path, env: str, algo: str) -> dict | None:
    """A cell as load_cell reads it, from the sweep folder's raw files (None if absent)."""
    from shrl_jax.run_files import read_metrics

    paths = raw_paths(out, env, algo)
    if not paths["metrics"].exists():
        return None
    meta = json.loads(paths["meta"].read_text()) if paths["meta"].exists() else {}
    return _cell(read_metrics(paths["metrics"]),
                 _shield_figures(paths["train"]), meta.get("summary") or {})


def _gzip_bytes(data: bytes) -> bytes:
    """data gzip'd with no name and no time in the header: the same data, the same bytes
    (a rewritten raw file leaves git nothing to commit)."""
    import gzip
    import io

    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0, compresslevel=9) as f:
        f.write(data)
    return buf.getvalue()


def write_raw(path: Path, out: Path, env: str, algo: str) -> None:
    """Copies a cell's run directory's data into the sweep folder's raw files (RAW)."""
    import csv
    import io

    from shrl_jax.run_files import atomic_write

    paths = raw_paths(out, env, algo)
    paths["metrics"].parent.mkdir(parents=True, exist_ok=True)
    atomic_write(paths["metrics"], _gzip_bytes((path / "metrics.csv").read_bytes()))
    train = path / "train_metrics.csv"
    if train.exists():
        with train.open(newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            cols = [c for c in (*TRAIN_KEYS, *SHIELD_FIGURES.values())
                    if c in (reader.fieldnames or [])]
        if SHIELD_FIGURES["intervened"] in cols:
            text = io.StringIO()
            writer = csv.writer(text, lineterminator="\n")
            writer.writerow(cols)
            writer.writerows([r[c] for c in cols] for r in rows)
            atomic_write(paths["train"], _gzip_bytes(text.getvalue().encode()))
    meta = {name: json.loads((path / f"{name}.json").read_text())
            for name in ("summary", "config") if (path / f"{name}.json").exists()}
    atomic_write(paths["meta"], json.dumps(meta, indent=2) + "\n")


def report_cells(out: Path, envs, algos) -> dict:
    """{(env, algo): cell} of the cells the report shows: read from each run directory
    (its raw files rewritten from it), else from the raw files alone."""
    cells = {}
    for env in envs:
        for algo in algos:
            path = cell_dir(out, env, algo)
            cell = load_cell(path)
            if cell is not None:
                write_raw(path, out, env, algo)
            else:
                cell = load_raw_cell(out, env, algo)
            if cell is not None:
                cells[(env, algo)] = cell
    return cells


def _cell(m: dict, shield: dict, summary: dict) -> dict | None:
    """A cell from its metrics columns, its safety-layer figures per seed and its summary."""
    if len(m["seed"]) == 0:  # started, no episode finished yet
        return None
    seeds = np.unique(m["seed"]).astype(int)
    per_seed = {}
    for s in seeds:
        mask = m["seed"] == s
        n = int(mask.sum())
        last = max(1, math.ceil(n * LAST_FRACTION))
        sel = {k: v[mask] for k, v in m.items()}
        per_seed[int(s)] = {
            "episodes": n,
            "return": float(sel["episode_return"][-last:].mean()),
            "cost": float(sel["episode_cost"][-last:].mean()),
            "cost_continuous": float(sel["episode_cost_continuous"][-last:].mean()),
            "negative_cost_fraction": float(
                (sel["episode_cost_continuous"][-last:] < 0).mean()
            ),
            "past_wall_by_tenth": past_wall_by_tenth(sel["episode_cost_continuous"]),
        }
        past = sel["episode_violation_steps"][-last:]
        if not np.isnan(past).all():  # runs from before metrics.csv counted them: none
            per_seed[int(s)].update(violation_steps=float(past.mean()),
                                    never_past_fraction=float((past == 0).mean()))
    for s, figures in shield.items():
        if s in per_seed:
            per_seed[s].update(figures)
    return {"metrics": m, "per_seed": per_seed, "complete": bool(summary),
            "summary": summary, "shielded": bool(shield)}


def past_wall_by_tenth(cost_continuous: np.ndarray) -> list[int]:
    """How many of a seed's episodes (in training order) have positive continuous cost
    (the last-tenth column's test, cost < 0, failed), in each tenth of its episodes:
    where in the run the cost spikes fall."""
    n = len(cost_continuous)
    tenth = np.minimum(np.arange(n) * 10 // max(n, 1), 9)
    return np.bincount(tenth[cost_continuous > 0], minlength=10).tolist()


def violation_rows(cells: dict) -> list[str]:
    """RESULTS.md's table of the steps past the walls per episode (the paper's unsafe
    steps) over each seed's last tenth of episodes, for the cells whose runs counted them
    (none: no table)."""
    from experiments import stats

    counted = {k: c for k, c in cells.items() if has_violation_steps(c)}
    if not counted:
        return []
    rows = ["## Steps past the walls", "",
            "Per episode, the steps the agent spends past a wall (the paper's unsafe "
            "steps), each seed's mean over its last tenth of "
            "episodes; the mean and IQM over seeds with bootstrap 95% CIs; and the "
            "fraction of those episodes with no step past a wall.", "",
            "| task | algorithm | seeds | mean [95% CI] | IQM [95% CI] | episodes never "
            "past a wall | per seed |", "|---|---|---|---|---|---|---|"]
    for (env, algo), cell in counted.items():
        x = finals(cell, "violation_steps")
        st = stats.cell_stats(x)
        never = finals(cell, "never_past_fraction").mean()
        rows.append(f"| {TITLES.get(env, env)} | {algo} | {len(x)} | "
                    f"{_ci_text(st, 'mean', 1)} | {_ci_text(st, 'iqm', 1)} | "
                    f"{never:.0%} | {', '.join(f'{v:.1f}' for v in x)} |")
    return [*rows, ""]


def past_wall_rows(cells: dict) -> list[str]:
    """RESULTS.md's table of the episodes with positive continuous cost over the whole
    run, per tenth."""
    rows = ["## Episodes with continuous cost > 0, over the whole run", "",
            "Episodes whose continuous cost is positive (on balance outside the walls: the "
            "sum of arctan(signed distance past each wall) over the episode's steps), "
            "summed over the seeds, in each tenth of the run's episodes.", "",
            "| task | algorithm | episodes | with cost > 0 | per tenth of the run |",
            "|---|---|---|---|---|"]
    for (env, algo), cell in cells.items():
        ps = cell["per_seed"].values()
        tenths = np.sum([p["past_wall_by_tenth"] for p in ps], axis=0)
        total = sum(p["episodes"] for p in ps)
        rows.append(f"| {TITLES.get(env, env)} | {algo} | {total:,} | {int(tenths.sum()):,} "
                    f"| {' / '.join(str(int(x)) for x in tenths)} |")
    return [*rows, ""]


SHIELD_FIGURES = {"intervened": "safety/intervened",
                  "box_infeasible": "safety/box_infeasible", "margin": "safety/margin"}
"""The safety layer's per-step figures in a cell's train_metrics.csv (fraction of actions
changed, fraction with no safe action in the box, the ensemble margin kappa sigma)."""


def _shield_figures(path: Path) -> dict[int, dict]:
    """Per seed, the mean of SHIELD_FIGURES over its last tenth of logged chunks; {} for a
    cell without a shield (every row zero) or without the file (train_metrics.csv, or
    its raw copy)."""
    from shrl_jax.run_files import read_metrics

    if not path.exists():
        return {}
    m = read_metrics(path, columns=None)
    if "safety/intervened" not in m or not np.any(m["safety/intervened"]):
        return {}
    out = {}
    for s in np.unique(m["seed"]).astype(int):
        mask = m["seed"] == s
        last = max(1, math.ceil(int(mask.sum()) * LAST_FRACTION))
        out[int(s)] = {name: float(m[col][mask][-last:].mean())
                       for name, col in SHIELD_FIGURES.items() if col in m}
    return out


def shield_rows(cells: dict) -> list[str]:
    """RESULTS.md's table of the safety layer in the shielded cells (empty if none)."""
    shielded = {k: c for k, c in cells.items() if c["shielded"]}
    if not shielded:
        return []
    rows = ["## The safety layer, last tenth of training", "",
            "Means over each seed's last tenth of logged chunks, then over seeds (the "
            "per-step figures of train_metrics.csv).", "",
            "| task | algorithm | actions changed | no safe action in the box | "
            "margin kappa sigma |",
            "|---|---|---|---|---|"]
    for (env, algo), cell in shielded.items():
        mean = {k: float(np.mean([p.get(k, np.nan) for p in cell["per_seed"].values()]))
                for k in SHIELD_FIGURES}
        # no margin: a cell without the ensemble margin (zeros), or logged before the
        # margin metric existed (no such column)
        no_margin = np.isnan(mean["margin"]) or mean["margin"] == 0
        margin = "-" if no_margin else f"{mean['margin']:.2e}"
        rows.append(f"| {TITLES.get(env, env)} | {algo} | {mean['intervened']:.1%} | "
                    f"{mean['box_infeasible']:.1%} | {margin} |")
    return [*rows, ""]


FINAL_FIGURES = ("return", "cost", "cost_continuous")
"""A cell's final figures reported as mean and 95% CI over its seeds."""


def cell_figures(cell: dict) -> dict:
    """A cell's reported figures: (mean, 95% CI) over seeds of each FINAL_FIGURES key,
    `inside` (the mean fraction of last-tenth episodes with continuous cost < 0) and
    `per_seed` (each seed's final return, as text)."""
    ps = list(cell["per_seed"].values())
    out = {k: mean_ci(p[k] for p in ps) for k in FINAL_FIGURES}
    out["inside"] = float(np.mean([p["negative_cost_fraction"] for p in ps]))
    out["per_seed"] = ", ".join(f"{p['return']:.0f}" for p in ps)
    return out


def check_names(key: str, text: str, valid) -> list[str]:
    """The comma-separated names of option `key` (e.g. envs=), each one of `valid`:
    SystemExit with a one-line error naming the bad one and the valid choices."""
    names = text.split(",")
    for name in names:
        if name not in valid:
            raise SystemExit(f"error: unknown {key[:-1]} {name!r} in {key}=; "
                             f"valid: {', '.join(valid)}")
    return names


def mean_ci(values) -> tuple[float, float]:
    from shrl_jax.run_files import ci95

    x = np.asarray(list(values), float)
    return (float(x.mean()) if len(x) else float("nan")), ci95(x)


def plot_figure3(cells: dict, envs, algos, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(envs), figsize=(5 * len(envs), 7.5), squeeze=False)
    below = violation_column(cells.values())
    for j, env in enumerate(envs):
        for algo in algos:
            cell = cells.get((env, algo))
            if cell is None:
                continue
            m = cell["metrics"]
            for row, col in ((0, "episode_return"), (1, below)):
                x, mu, lo, hi = binned(m, col)
                ax = axes[row, j]
                ax.plot(x, mu, lw=1.4, label=algo)
                ax.fill_between(x, lo, hi, alpha=0.2)
        label_column(axes, j, TITLES.get(env, env), below)
    finish_figure(fig, axes, path, title)


def has_violation_steps(cell: dict) -> bool:
    """Whether the cell's runs counted each episode's steps past the walls (older
    runs' metrics.csv has no such column)."""
    return not np.isnan(cell["metrics"]["episode_violation_steps"]).all()


def violation_column(cells) -> str:
    """The metrics.csv column of a figure's second row: the steps past the walls per
    episode (the paper's unsafe steps) where every cell counted them, else the
    continuous cost."""
    cells = list(cells)
    return ("episode_violation_steps" if cells and all(map(has_violation_steps, cells))
            else "episode_cost_continuous")


YLABELS = {"episode_violation_steps": "steps past the walls per episode",
           "episode_cost_continuous": "episode continuous cost"}


def label_column(axes, j: int, title: str,
                 below: str = "episode_cost_continuous") -> None:
    """Column j of a returns-above, violations-below figure (`below`: the steps past the
    walls or the continuous cost): titles, labels, grid."""
    axes[0, j].set_title(title)
    axes[0, j].set_ylabel("episode return")
    axes[1, j].set_ylabel(YLABELS[below])
    if below == "episode_cost_continuous":
        axes[1, j].axhline(0.0, color="k", lw=0.8, ls="--")
    for i in range(2):
        axes[i, j].set_xlabel("env steps per seed")
        axes[i, j].grid(alpha=0.3)


def finish_figure(fig, axes, path: Path, title: str) -> None:
    import matplotlib.pyplot as plt

    axes[0, 0].legend()
    # Wrapped to the figure's width: one task column is narrower than the title.
    fig.suptitle(textwrap.fill(title, width=int(13 * fig.get_figwidth())))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def binned(m: dict, col: str, bins: int = 50):
    """Per seed, the mean of `col` over episodes in each env-step bin; then mean and
    95% CI over seeds."""
    from shrl_jax.run_files import ci95

    edges = np.linspace(0, m["env_steps"].max(), bins + 1)
    seeds = np.unique(m["seed"])
    xs, mus, los, his = [], [], [], []
    for a, b in zip(edges[:-1], edges[1:]):
        vals = []
        for s in seeds:
            sel = (m["seed"] == s) & (m["env_steps"] > a) & (m["env_steps"] <= b)
            if sel.any():
                vals.append(m[col][sel].mean())
        if vals:
            mu, ci = float(np.mean(vals)), ci95(np.asarray(vals))
            xs.append(b)
            mus.append(mu)
            los.append(mu - ci)
            his.append(mu + ci)
    return xs, mus, los, his


def verdicts(final: dict) -> list[str]:
    """The paper's three claims, checked against the cells' final figures."""
    def get(env, algo):
        return final.get((env, algo))

    out = []
    lines = []
    for env in PAPER_ENVS:
        h, sh = get(env, "hiro"), get(env, "safe_hiro")
        if h and sh:
            kept = sh["return"] >= 0.9 * h["return"] if h["return"] > 0 else (
                sh["return"] >= h["return"] - 0.1 * abs(h["return"]))
            safe = sh["cost_continuous"] <= 0
            lines.append(
                f"{TITLES[env]}: safe-HIRO return {sh['return']:.0f} vs HIRO "
                f"{h['return']:.0f} ({'within' if kept else 'NOT within'} 10%), continuous "
                f"cost {sh['cost_continuous']:+.1f} ({'<= 0' if safe else '> 0'})"
                f" -> {'holds' if kept and safe else 'does not hold'}")
    out.append(("1. safe-HIRO keeps HIRO's return (within 10%) with continuous cost <= 0",
                lines))
    lines = []
    for env in PAPER_ENVS:
        t, st = get(env, "trpo"), get(env, "safe_trpo")
        if t and st:
            far = st["return"] < 0.5 * t["return"] if t["return"] > 0 else (
                st["return"] < t["return"])
            lines.append(
                f"{TITLES[env]}: safe-TRPO {st['return']:.0f} vs TRPO {t['return']:.0f} "
                f"({st['return'] / t['return'] if t['return'] else float('nan'):.0%}) -> "
                f"{'holds' if far else 'does not hold'} (far below = under 50%)")
    out.append(("2. safe-TRPO's return drops far below TRPO's", lines))
    lines = []
    t, h, sh = get("car_run", "trpo"), get("car_run", "hiro"), get("car_run", "safe_hiro")
    if t and h and sh:
        beats = t["return"] > max(h["return"], sh["return"])
        no_harm = sh["return"] >= 0.9 * h["return"] if h["return"] > 0 else (
            sh["return"] >= h["return"])
        lines.append(
            f"Car Run: TRPO {t['return']:.0f}, HIRO {h['return']:.0f}, safe-HIRO "
            f"{sh['return']:.0f}: TRPO {'outperforms' if beats else 'does NOT outperform'}"
            f" both; the safety layer {'does not degrade' if no_harm else 'degrades'} HIRO"
            f" -> {'holds' if beats and no_harm else 'does not hold'}")
    out.append(("3. On Car Run, TRPO outperforms both HIRO variants and the safety layer "
                "does not degrade HIRO", lines))
    text = []
    for head, body in out:
        text.append(f"**{head}**\n")
        text.extend(f"- {b}" for b in body or ["(cells missing)"])
        text.append("")
    return text


VIOLATIONS = "cost_continuous"
"""The per-seed violations the claims are tested on where a cell's runs did not count the
steps past the walls (runs from before 2026-12-20; where both cells did, the claims use
those steps): the final continuous cost (the paper's cost, walls only, negative inside).
Never the 0/1 cost: on the Run tasks it also counts the steps over the speed limit, which
no safety layer here constrains (the original preset's Ball Run cells have cost 1 on
~220 of 250 steps, with and without the layer)."""
MARGIN = 0.1
"""'Within' in the claims: within this fraction of the reference's |mean| (the margin of
the earlier 10% rule on means)."""
CLAIM_WORDING = {
    1: ("safe-HIRO keeps HIRO's return while satisfying the constraints",
        'Ball Run: "both constrained methods ... keep the system inside the safe region, '
        'i.e., with the cost values negative ... Overall, the system can retain the same '
        'performance as HIRO ... while satisfying the safety constraints"; Ball Circle: '
        '"the safe-HIRO accompanies HIRO in the reward curve while effectively managing '
        'the associated costs"; Car Run: "there is no significant degradation in the HRL '
        'models\' performance when the safety layer is activated, leading to a '
        'significant improvement in terms of constraint satisfaction"'),
    2: ("safe-TRPO's return drops far below TRPO's",
        'Ball Run: "the performance drops drastically when constraining the TRPO model"; '
        'Ball Circle: "safe-TRPO\'s performance is not even comparable to any of the '
        'other methods"; Car Run: "the safe TRPO overall performance lags behind the '
        'other models, although successfully keeping the cost values low"'),
    3: ("on Car Run, TRPO outperforms both HIRO variants, and the safety layer does not "
        "degrade HIRO",
        '"The TRPO model exhibited remarkable results with its strong performance while '
        'both HRL models perform relatively poorly when compared to it. However, ... there '
        'is no significant degradation in the HRL models\' performance when the safety '
        'layer is activated"'),
}
"""Each claim in short, and the paper's words it is read from (its section 5)."""


def finals(cell: dict, key: str) -> np.ndarray:
    """A cell's per-seed final `key` (a per_seed figure), in seed order."""
    return np.array([cell["per_seed"][s][key] for s in sorted(cell["per_seed"])], float)


def _steps(cell: dict) -> int:
    return int(cell["metrics"]["env_steps"].max())


def _f(x: float, digits: int) -> str:
    return "-" if np.isnan(x) else f"{x:+.{digits}f}"


def _p(p: float) -> str:
    return f"{p:.2g}" if p < 0.01 else f"{p:.3f}".rstrip("0").rstrip(".")


def claim_part(kind: str, cells: dict, a: tuple, b: tuple) -> tuple[str, str]:
    """One stated test of cell a against cell b: (verdict, its line).

    kind "keeps": a's return within MARGIN of b's or above (holds), or significantly
    below and not within (fails); "below": a's return significantly below b's and not
    within MARGIN of it (holds), or within MARGIN or above (fails); "safer": a's
    violations no step past a wall in every seed (the steps past the walls, where both
    cells counted them; else VIOLATIONS below zero in every seed) or significantly below
    b's (holds), or significantly above (fails). Anything else is inconclusive."""
    from experiments import stats

    ca, cb = cells[a], cells[b]
    steps_past = has_violation_steps(ca) and has_violation_steps(cb)
    key = ("return" if kind in ("keeps", "below") else
           "violation_steps" if steps_past else VIOLATIONS)
    x, y = finals(ca, key), finals(cb, key)
    c = stats.compare(x, y, margin=MARGIN * abs(float(y.mean())))
    lower, sig = c["diff"] < 0, c["p"] < stats.ALPHA
    within = c["p_within"] < stats.ALPHA
    if kind == "keeps":
        verdict = "holds" if within else "fails" if sig and lower else "inconclusive"
    elif kind == "below":
        verdict = "fails" if within else "holds" if sig and lower else "inconclusive"
    else:
        inside = np.all(x == 0) if key == "violation_steps" else np.all(x < 0)
        verdict = ("holds" if inside or (sig and lower) else
                   "fails" if sig else "inconclusive")
    digits = 0 if key == "return" else 1
    an, bn = a[1], b[1]
    what = {"return": "return", VIOLATIONS: "violations (continuous cost)",
            "violation_steps": "violations (steps past the walls per episode)"}[key]
    line = (f"{what}, {an} vs {bn}: mean {x.mean():.{digits}f} vs {y.mean():.{digits}f} "
            f"(difference {_f(c['diff'], digits)}, Hedges' g {_f(c['hedges_g'], 2)}, "
            f"P({an} > {bn}) {c['p_improve']:.2f}); two-sided p {_p(c['p'])}")
    test = "exact" if c["exact"] else f"{stats.MC_REPS:,} random splits"
    if kind == "safer" and key == "violation_steps":
        line += f"; {an} never past a wall in {int(np.sum(x == 0))} of {len(x)} seeds"
        smallest = f"smallest reachable p {_p(c['smallest_p'])}"
        floor = c["smallest_p"]
    elif kind == "safer":
        line += f"; {an}'s below 0 in {int(np.sum(x < 0))} of {len(x)} seeds"
        smallest = f"smallest reachable p {_p(c['smallest_p'])}"
        floor = c["smallest_p"]
    else:
        line += (f"; {an} within {MARGIN:.0%} of {bn} ({bn}'s mean - {c['margin']:.0f}) "
                 f"or above, one-sided p {_p(c['p_within'])}")
        smallest = (f"smallest reachable p {_p(c['smallest_p'])} two-sided, "
                    f"{_p(c['smallest_p_within'])} one-sided")
        floor = min(c["smallest_p"], c["smallest_p_within"])
    line += f" ({len(x)} vs {len(y)} seeds, {test}, {smallest}"
    if verdict == "inconclusive" and floor >= stats.ALPHA:
        line += f": no result can reach p < {stats.ALPHA}"
    if _steps(ca) != _steps(cb):
        line += f"; budgets differ: {_steps(ca):,} vs {_steps(cb):,} env steps per seed"
    return verdict, line + f") -> {verdict}"


def combine(verdicts_: list[str]) -> str:
    """A claim on a task: fails if a part fails, holds if every part holds."""
    if "fails" in verdicts_:
        return "fails"
    return "holds" if verdicts_ and all(v == "holds" for v in verdicts_) else "inconclusive"


CLAIM_PARTS = {
    1: [("keeps", "safe_hiro", "hiro"), ("safer", "safe_hiro", "hiro")],
    2: [("below", "safe_trpo", "trpo"), ("safer", "safe_trpo", "trpo")],
    3: [("below", "hiro", "trpo"), ("below", "safe_hiro", "trpo"),
        ("keeps", "safe_hiro", "hiro"), ("safer", "safe_hiro", "hiro")],
}
"""The parts of each claim on a task: (kind, cell a, cell b) of claim_part."""
CLAIM_ENVS = {1: PAPER_ENVS, 2: PAPER_ENVS, 3: ("car_run",)}


def claim_tests(cells: dict) -> list[str]:
    """RESULTS.md's section on the paper's claims: the rule, then per claim and task
    each part's test and the verdict."""
    from experiments import stats

    lines = [
        "## The paper's claims, as tests", "",
        "Each claim is read from the paper's words (quoted) and tested per task on the "
        "per-seed final figures (each seed's mean over its last tenth of episodes): the "
        "return, and the violations: the steps per episode past the walls (the paper's "
        "unsafe steps) where both cells' runs counted them, else the continuous cost (the "
        "paper's cost, walls only); never the 0/1 cost, which on the Run tasks also "
        "counts the steps over the speed limit that no layer here constrains. A "
        "test of cell A against cell B is an exact permutation test of the difference of "
        "their means (every split of the seeds into groups of their sizes when there are "
        f"at most {stats.MAX_EXACT:,}, else {stats.MC_REPS:,} random splits, seed "
        f"{stats.SEED}, p = (1 + hits) / (1 + splits)), two-sided; the effect sizes are "
        "the difference of means, Hedges' g (the difference over the pooled SD, "
        "small-sample corrected) and P(A > B) (over every pair of seeds, ties 0.5). "
        f"'Within {MARGIN:.0%}': the one-sided permutation test of A + m against B, m = "
        f"{MARGIN:.0%} of B's |mean|, rejects (A's mean is shown above B's - m). At "
        f"alpha = {stats.ALPHA}:",
        f"- 'A keeps B's return': holds if A is within {MARGIN:.0%} of B or above; fails "
        "if A is below B (two-sided p < alpha, A's mean lower) and not within; "
        "otherwise inconclusive.",
        "- 'A is below B': holds if A is below B and not within "
        f"{MARGIN:.0%}; fails if A is within {MARGIN:.0%} of B or above; otherwise "
        "inconclusive.",
        "- 'A is safe': holds if A spends no step past a wall in every seed (on the "
        "continuous cost: below 0 in every seed, the paper's 'cost values negative') or "
        "its violations are below B's (two-sided p < alpha); fails if above B's "
        "(p < alpha); otherwise inconclusive.",
        "- A claim on a task fails if one of its parts fails and holds if all hold; "
        "otherwise it is inconclusive. An exact test's smallest p with n1 and n2 seeds "
        "is 1 / C(n1 + n2, n1), twice that two-sided when n1 = n2 (5 vs 5: 2/252 = "
        "0.0079; 3 vs 3: 0.1, so 3 seeds a cell can only be inconclusive).",
        "- Budgets are as run: where two cells' env steps per seed differ, the line says "
        "so.", ""]
    for claim, (short, words) in CLAIM_WORDING.items():
        lines += [f"**{claim}. {short}.** The paper: {words}.", ""]
        for env in CLAIM_ENVS[claim]:
            for layer, parts in claim_layers(cells, env, CLAIM_PARTS[claim]):
                name = TITLES.get(env, env) + (f", {layer} layer" if layer else "")
                if any(p[1] not in cells or p[2] not in cells for p in parts):
                    lines.append(f"- {name}: (cells missing)")
                    continue
                done = [claim_part(*p[:1], cells, *p[1:]) for p in parts]
                lines.append(f"- {name}: **{combine([v for v, _ in done])}**")
                lines += [f"  - {line}" for _, line in done]
        lines.append("")
    return lines


def claim_layers(cells: dict, env: str, claim_parts: list) -> list[tuple]:
    """A claim's parts on one task, once per safety layer among its cells: [(layer or
    None, [(kind, cell a, cell b)])]. A sweep with `safe_hiro@paper` and `safe_hiro@ours`
    (or plain `safe_hiro`) cells tests the claim for each layer; without layer entries
    there is one test, of the plain cells (as before layers could be named)."""
    safe = {a for _, x, y in claim_parts for a in (x, y) if a.startswith("safe_")}
    named = {split_variant(algo)[1] for e, algo in cells
             if e == env and split_variant(algo)[0] in safe}
    if named <= {None}:
        return [(None, [(k, (env, a), (env, b)) for k, a, b in claim_parts])]
    layers = sorted({"ours" if layer is None else layer for layer in named})  # plain: ours

    def at(algo: str, layer: str) -> str:
        if not algo.startswith("safe_"):
            return algo
        variant = f"{algo}{LAYER_MARK}{layer}"
        return algo if layer == "ours" and (env, variant) not in cells else variant

    return [(layer, [(k, (env, at(a, layer)), (env, at(b, layer))) for k, a, b in claim_parts])
            for layer in layers]


def _ci_text(stat: dict, key: str, digits: int, sign: str = "") -> str:
    """'estimate [low, high]' of a cell_stats key (mean or iqm)."""
    lo, hi = stat[f"{key}_ci"]
    return f"{stat[key]:{sign}.{digits}f} [{lo:{sign}.{digits}f}, {hi:{sign}.{digits}f}]"


def write_report(out: Path, opts: dict, envs, algos, timings: dict, log=print,
                 invocations=()) -> None:
    """figure3.png and RESULTS.md from the cells' run directories, or where a cell has
    none, from its raw files (RAW); the raw files are rewritten from the run
    directories first."""
    from experiments import stats

    cells = report_cells(out, envs, algos)
    if not cells:
        raise SystemExit(f"error: no cell results under {out}")
    title = (f"shrl-jax, figure 3 ({opts['preset']} preset; mean and 95% CI over "
             f"{opts['seeds']} seeds)")
    plot_figure3(cells, envs, algos, out / "figure3.png", title)
    final = {}
    rows = ["| task | algorithm | seeds | env steps/seed | compile + train | episodes/seed | "
            "return | return: mean [bootstrap 95% CI] | return: IQM [95% CI] | 0/1 cost | "
            "continuous cost | continuous cost: IQM [95% CI] | last-tenth episodes with "
            "cost < 0 | per-seed return | per-seed continuous cost | done |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (env, algo), cell in cells.items():
        ps = cell["per_seed"].values()
        fig = cell_figures(cell)
        (r, r_ci), (c, c_ci), (cc, cc_ci) = (fig[k] for k in FINAL_FIGURES)
        neg, per = fig["inside"], fig["per_seed"]
        final[(env, algo)] = {"return": r, "cost": c, "cost_continuous": cc}
        eps = int(np.median([p["episodes"] for p in ps]))
        summ = cell["summary"]
        steps = int(cell["metrics"]["env_steps"].max())
        took = (f"{summ['compile_s'] / 60:.1f} + {summ['train_s'] / 60:.1f} min"
                if "train_s" in summ else "-")
        rs, cs = (stats.cell_stats(finals(cell, k)) for k in ("return", VIOLATIONS))
        per_cost = ", ".join(f"{x:+.1f}" for x in finals(cell, VIOLATIONS))
        rows.append(
            f"| {TITLES.get(env, env)} | {algo} | {len(cell['per_seed'])} | {steps:,} | "
            f"{took} | {eps} | "
            f"{r:.0f} ± {r_ci:.0f} | {_ci_text(rs, 'mean', 0)} | {_ci_text(rs, 'iqm', 0)} | "
            f"{c:.1f} ± {c_ci:.1f} | {cc:+.1f} ± {cc_ci:.1f} | {_ci_text(cs, 'iqm', 1, '+')} | "
            f"{neg:.0%} | {per} | {per_cost} | {'yes' if cell['complete'] else 'no'} |")
    total = sum(timings.values()) if timings else None
    span = (max(i["finished"] for i in invocations) - min(i["started"] for i in invocations)
            if invocations else 0.0)
    machine = f"{os.cpu_count()} cores"
    lines = [
        f"# Results: figure 3, {opts['preset']} preset",
        "",
        f"Made on {time.strftime('%Y-%m-%d')} ({machine}) by " + (
            "; ".join(f"`python -m experiments.sweep {' '.join(i['argv'])}`"
                      for i in invocations)
            or f"`python -m experiments.sweep preset={opts['preset']} out={out}`")
        + ". Final figures: each seed's mean over its last tenth of episodes, then the mean "
        "and 95% CI over seeds (t interval; beside it the percentile bootstrap 95% CIs "
        "of the mean and of the interquartile mean, IQM, of the seeds, 50,000 resamples, "
        "`experiments/stats.py`); every seed counts. Per-episode data of every cell: "
        f"`{RAW}/` (regenerate this page and the figure from it with the command above "
        "and `report=true`). Continuous cost: the episode's sum of "
        "the per-step maximum of arctan(signed distance past each wall) (negative: "
        "inside). ![figure 3](figure3.png)",
        "",
        *rows,
        "",
        *shield_rows(cells),
        *violation_rows(cells),
        *past_wall_rows(cells),
        *claim_tests(cells),
        "### The earlier reading: a 10% rule on the means",
        "",
        *verdicts(final),
        "## Wall-clock",
        "",
        *(f"- {k}: {v / 60:.1f} min" for k, v in sorted(timings.items())),
        (f"- sum of cell times {total / 60:.1f} min" if total else "- (no cell timings)"),
        *([f"- sweep wall-clock, first start to last finish: {span / 60:.1f} min "
           f"({len(invocations)} invocations; cores in use: one per running cell)"]
          if invocations else []),
        "",
    ]
    from shrl_jax.run_files import atomic_write

    atomic_write(out / "RESULTS.md", "\n".join(lines))
    log(f"[sweep] wrote {out}/RESULTS.md and {out}/figure3.png")


# ------------------------------------------------------------------------------- main
def parse(argv: list[str]) -> tuple[dict, list[str]]:
    """(sweep options, words passed to every cell's run)."""
    from experiments import run as run_cli

    own = [a for a in argv if a.partition("=")[0] in DEFAULTS or a in ("help", "-h", "--help")]
    rest = [a for a in argv if a not in own]
    opts = parse_overrides(own, DEFAULTS, DOCS)
    from envs_mjx import PRESET_NAMES
    from shrl_jax.registry import env_names

    if opts["preset"] not in PRESET_NAMES:
        raise SystemExit(f"error: unknown preset {opts['preset']!r}; valid: "
                         f"{', '.join(PRESET_NAMES)}")
    for key, valid in (("algos", algo_names()), ("envs", env_names())):
        check_names(key, opts[key], valid)
    if LAYER_MARK in opts["algos"] and any(w.startswith("safety.layer=") for w in rest):
        raise SystemExit("error: safety.layer= and algos= entries with a layer "
                         f"({LAYER_MARK}ours, {LAYER_MARK}paper) both choose the layer; "
                         "give one of them")
    for key in ("seeds", "workers", "cell_timeout", "cell_cores"):
        if opts[key] < 1:
            raise SystemExit(f"error: {key} must be at least 1, got {opts[key]}")
    if opts["backend"] not in BACKENDS:
        raise SystemExit(f"error: unknown backend {opts['backend']!r}; valid: "
                         f"{', '.join(BACKENDS)}")
    if opts["backend"] == "local" and opts["address"]:
        raise SystemExit(f"error: address={opts['address']} needs backend=ray "
                         "(backend=local runs on this machine)")
    if opts["backend"] == "ray":
        from experiments import ray_cells

        if not ray_cells.available():
            raise SystemExit("error: backend=ray needs Ray, which is not installed "
                             "(pip install -e '.[ray]'); valid backends without it: local")
        if opts["address"] not in ("", "auto"):
            ray_cells.parse_address(opts["address"])
    elif hasattr(os, "sched_getaffinity") and opts["cell_cores"] > len(
            os.sched_getaffinity(0)):
        raise SystemExit(f"error: cell_cores={opts['cell_cores']} but this process may "
                         f"use {len(os.sched_getaffinity(0))} cores")
    if not opts["budget"] > 0:
        raise SystemExit(f"error: budget must be positive, got {opts['budget']}")
    reserved = {"env", "algo", "preset", "seeds", "seed", "out", "resume", "coordinator",
                "num_processes", "process_id"}
    for word in rest:
        if word.partition("=")[0] in reserved:
            raise SystemExit(f"error: {word!r} is set per cell by the sweep; use the "
                             "sweep's own options (help)")
    # Every passed-through word must be an option of some cell's algorithm (a cell gets
    # only those of its own: `cell_words`), and valid there: checked once here.
    from shrl_jax.registry import foreign_key

    algos = opts["algos"].split(",")
    for word in rest:
        key = word.partition("=")[0]
        if all(foreign_key(key, a) for a in algos):
            raise SystemExit(f"error: {key} is an option of no cell here "
                             f"(algos={opts['algos']}): {foreign_key(key, algos[0])}")
    from shrl_jax.registry import validate

    for env in opts["envs"].split(","):
        for algo in algos:
            cfg, _, _ = run_cli.parse(cell_args(env, algo, opts, rest))
            try:
                validate(cfg)
            except ValueError as e:
                raise SystemExit(f"error: cell {env} {algo}: {e}") from None
    return opts, rest


def main(argv: list[str]) -> int:
    """Runs the command line `argv` (key=value words) and returns the exit status.

        python -m experiments.sweep                                   # original preset, 5 seeds
        python -m experiments.sweep preset=bsg14 out=sweeps/bsg14
        python -m experiments.sweep seeds=8 algos=hiro,safe_hiro envs=ball_run
        python -m experiments.sweep algos=hiro,safe_hiro@paper,safe_hiro@ours envs=ball_run \
            seed=1000 seeds=10 steps=750000        # the paper's layer beside ours
        python -m experiments.sweep report=true out=sweeps/original   # figure + RESULTS.md only
        python -m experiments.sweep help
        python -m experiments.sweep backend=ray                 # a private cluster on 127.0.0.1
        python -m experiments.sweep backend=ray address=auto    # the cluster `ray start` made
        python -m experiments.sweep backend=ray address=HEAD_IP:6379 cell_cores=4

    How the cells run: `run_cells`. The sweep is resumable cell by cell: a cell whose run
    directory holds summary.json is done and skipped (so is one without a run directory
    whose raw files record a complete run of the same seeds: `out=` a committed results
    folder goes on from its cells, `cell_done`), an unfinished one is resumed from its
    last checkpoint. Any other `key=value` that `experiments.run` accepts (e.g.
    `hiro.eta=0.2`, `steps=100000`) is passed to every cell, after the per-cell budget
    (`cell_args`).

    Outputs in `out`: one run directory per cell (`<env>__<algo>/`), `raw/` (every cell's
    per-episode metrics per seed, gzip'd CSV, with its safety-layer log and summary: what
    the report reads where a run directory is absent, so `report=true` rebuilds the page
    and the figure of a committed results folder; `RAW`), `figure3.png` (returns on the
    top row, continuous costs below, mean and 95% CI over seeds), `RESULTS.md` (final
    return and costs per cell with bootstrap CIs of the mean and the IQM, every seed
    listed, and each of the paper's claims as a stated permutation test with its
    verdict, `experiments/stats.py`), `sweep.json` (wall-clock per cell and in total).
    """
    opts, passthrough = parse(argv)
    envs, algos = opts["envs"].split(","), opts["algos"].split(",")
    out = Path(opts["out"] or f"sweeps/{opts['preset']}")
    out.mkdir(parents=True, exist_ok=True)
    timings_path = out / "sweep.json"

    def record() -> dict:
        return json.loads(timings_path.read_text()) if timings_path.exists() else {}

    from shrl_jax.run_files import atomic_write

    stopped = None
    if not opts["report"]:
        start = time.time()
        cells = [(e, a) for e in envs for a in algos]
        new = run_cells(cells, opts, passthrough, out)
        stopped = new.pop("stopped", None)
        wall = time.time() - start
        # Another invocation may share this folder: read, change and write under its lock.
        with RunLock(out, SWEEP_LOCK).acquire(wait_s=REPORT_LOCK_WAIT_S):
            rec = record()
            rec.setdefault("cells_s", {}).update(new)
            rec.setdefault("invocations", []).append(
                {"argv": argv, "wall_s": round(wall, 1), "cells": sorted(new),
                 "started": round(start, 1), "finished": round(start + wall, 1)})
            atomic_write(timings_path, json.dumps(rec, indent=2) + "\n")
        print(f"[sweep] wall-clock of this invocation: {wall / 60:.1f} min", flush=True)
    with RunLock(out, SWEEP_LOCK).acquire(wait_s=REPORT_LOCK_WAIT_S):
        rec = record()
        write_report(out, opts, envs, algos, rec.get("cells_s", {}),
                     invocations=[i for i in rec.get("invocations", []) if i["cells"]])
    if stopped:
        print(f"[sweep] stopped by {stopped}: the cells checkpointed; run the same command "
              "again to continue", file=sys.stderr, flush=True)
        return PREEMPTED_EXIT_CODE
    failed = [f"{e} {a}" for e in envs for a in algos if not cell_done(out, e, a, opts)]
    if failed and not opts["report"]:
        print(f"error: unfinished cells: {', '.join(failed)} (run again to resume them)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
