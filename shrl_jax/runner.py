"""The host side of a run: a Python loop over jitted chunks, sharded over seeds.

Between chunks it prints a progress line (env steps/s, compile time apart), appends the
finished episodes to metrics.csv and saves an orbax checkpoint (the latest few kept). The
seed axis is sharded over `jax.devices()` with `shard_map` (seeds are independent, so each
device steps its own seeds with no communication); with several hosts after
`jax.distributed.initialize()` the same code runs and only process 0 writes files.

A run directory:

    config.json        the resolved config
    metrics.csv        one row per finished episode
    train_metrics.csv  per seed and chunk, the chunk's means of every train/, loss/,
                       safety/ (and algorithm-specific) metric
    checkpoints/       orbax checkpoints of the whole train state (replay buffers included)
    curve.png          return and cost vs env steps, mean and 95% CI over seeds (at the end)
    summary.json       written last: its presence marks the run complete

Resuming restores the last checkpoint, drops metrics rows written after it, and runs the
same chunks again, so a killed and resumed run ends with the same metrics as an
uninterrupted one (wall_time_s aside).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from shrl_jax import configs, loop
from shrl_jax.registry import RunConfig, make_env, make_train, seed_keys
from shrl_jax.watchdog import Watchdog

CSV_COLUMNS = (
    "seed",
    "env",
    "env_steps",
    "episode_return",
    "episode_cost",
    "episode_cost_continuous",
    "episode_length",
    "wall_time_s",
)
SUMMARY_LAST_EPISODES = 10


def is_writer() -> bool:
    return jax.process_index() == 0


def seed_mesh(num_seeds: int) -> jax.sharding.Mesh:
    """A 1-d mesh over the most devices that divide the seeds evenly."""
    devices = jax.devices()
    n = max(d for d in range(1, len(devices) + 1) if num_seeds % d == 0)
    return jax.make_mesh(
        (n,), ("seed",), (jax.sharding.AxisType.Auto,), devices=devices[:n]
    )


def sharded_chunk(trainer, mesh: jax.sharding.Mesh):
    """trainer.chunk jitted with its seed axis split over `mesh` (no cross-device traffic)."""
    return jax.jit(
        jax.shard_map(
            trainer.chunk,
            mesh=mesh,
            in_specs=(P("seed"), P()),
            out_specs=(P("seed"), P("seed")),
            check_vma=False,
        ),
        donate_argnums=0,
    )


def _key_to_data(tree):
    return jax.tree.map(
        lambda x: (
            jax.random.key_data(x)
            if jnp.issubdtype(x.dtype, jax.dtypes.prng_key)
            else x
        ),
        tree,
    )


def _data_to_key(tree, template):
    return jax.tree.map(
        lambda x, t: (
            jax.random.wrap_key_data(x)
            if jnp.issubdtype(t.dtype, jax.dtypes.prng_key)
            else x
        ),
        tree,
        template,
    )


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
                    int(length[s, step, e]),
                    f"{wall:.3f}",
                ]
            )
    return rows


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _truncate_metrics(path: Path, max_env_steps: int) -> None:
    """Keeps the complete rows up to max_env_steps (rows after the checkpoint are redone).

    Works for metrics.csv and train_metrics.csv: both have env_steps in column 2 of a
    header that fixes the number of columns.
    """
    if not path.exists():
        return
    with path.open() as f:
        lines = f.read().split("\n")
    header = lines[0]
    keep = [header]
    n_cols = len(header.split(","))
    for line in lines[1:]:
        parts = line.split(",")
        if len(parts) == n_cols and int(parts[2]) <= max_env_steps:
            keep.append(line)
    _atomic_write(path, "\n".join(keep) + "\n")


def diagnostic_keys(metrics: dict) -> list[str]:
    """The non-episode metrics of a chunk (train/, loss/, safety/, ...), sorted."""
    return sorted(k for k in metrics if not k.startswith("episode/"))


def diagnostic_rows(
    metrics: dict, keys: list[str], cfg: RunConfig, t_end: int, steps: int
) -> list[list]:
    """One train_metrics.csv row per seed: the means over the chunk's `steps` real steps.

    Update-time metrics are zero on steps without an update (warm-up, TRPO's rollout
    steps, HIRO's high level between decisions) and must not be diluted by them: a
    `loss/*` metric is averaged over its non-zero steps; where the algorithm reports
    `train/updates` (1 on steps with an update), a metric that is zero on every step
    without one is averaged over the update steps, unless it is one of the env-step
    metrics (`loop.is_env_step_metric`: reward, env health, the shield's), which
    can be zero between updates by chance (safe-TRPO's `safety/box_infeasible` was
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
        updates = per_step.get("train/updates")
        for k in keys:
            v = per_step[k]
            if k.startswith("loss/"):
                v = v[v != 0]
            elif (updates is not None and k != "train/updates"
                  and not loop.is_env_step_metric(k)):
                idle = updates == 0
                if idle.any() and (~idle).any() and not np.any(v[idle]):
                    v = v[~idle]
            row.append(_fmt(v.mean()) if v.size else "0")
        rows.append(row)
    return rows


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))
    return {c: np.array([float(r[c]) for r in rows]) for c in CSV_COLUMNS}


def _ci95(x: np.ndarray) -> float:
    if len(x) < 2:
        return 0.0
    from scipy import stats

    return float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / math.sqrt(len(x)))


def summarize(m: dict[str, np.ndarray], last: int = SUMMARY_LAST_EPISODES) -> dict:
    """Per seed the mean of its last `last` episodes; then the mean and 95% CI over seeds."""
    out = {}
    seeds = np.unique(m["seed"])
    for col in ("episode_return", "episode_cost", "episode_cost_continuous"):
        per_seed = []
        for s in seeds:
            mask = m["seed"] == s
            per_seed.append(np.mean(m[col][mask][-last:]))
        per_seed = np.array(per_seed)
        out[f"final_{col}"] = float(per_seed.mean()) if len(per_seed) else float("nan")
        out[f"final_{col}_ci95"] = _ci95(per_seed)
    out["episodes"] = len(m["seed"])
    return out


def plot_curve(m: dict[str, np.ndarray], path: Path, title: str) -> None:
    """Return and cost vs env steps: mean over seeds (of each seed's episodes) and 95% CI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    steps = np.unique(m["env_steps"])
    seeds = np.unique(m["seed"])
    for ax, col, label in zip(
        axes, ("episode_return", "episode_cost"), ("return", "cost")
    ):
        mean, lo, hi = [], [], []
        for st in steps:
            at = m["env_steps"] == st
            per_seed = np.array(
                [
                    m[col][at & (m["seed"] == s)].mean()
                    for s in seeds
                    if np.any(at & (m["seed"] == s))
                ]
            )
            mu, ci = per_seed.mean(), _ci95(per_seed)
            mean.append(mu)
            lo.append(mu - ci)
            hi.append(mu + ci)
        ax.plot(steps, mean, lw=1.5)
        ax.fill_between(steps, lo, hi, alpha=0.3)
        ax.set_xlabel("env steps per seed")
        ax.set_ylabel(f"episode {label}")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{title} ({len(seeds)} seeds, mean and 95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


class Run:
    """A resumable training run of `cfg` in `out_dir` (which the caller has prepared)."""

    def __init__(
        self,
        cfg: RunConfig,
        out_dir: Path,
        env=None,
        log=print,
        watchdog: Watchdog | None = None,
    ):
        import orbax.checkpoint as ocp

        self.cfg, self.out, self.log = cfg, Path(out_dir), log
        self.env = make_env(cfg) if env is None else env
        self.trainer = make_train(cfg, self.env, log=log)
        self.mesh = seed_mesh(cfg.seeds)
        self.sharding = NamedSharding(self.mesh, P("seed"))
        self.dog = watchdog or Watchdog()
        self.ckpt = ocp.CheckpointManager(
            (self.out / "checkpoints").absolute(),
            options=ocp.CheckpointManagerOptions(
                max_to_keep=cfg.keep_checkpoints, enable_async_checkpointing=False
            ),
        )
        self._chunk = sharded_chunk(self.trainer, self.mesh)
        self._init = jax.jit(jax.vmap(self.trainer.init), out_shardings=self.sharding)

    # state ----------------------------------------------------------------------------
    def _abstract(self, keys):
        shapes = jax.eval_shape(jax.vmap(self.trainer.init), keys)
        return shapes

    def _restore(self, keys):
        import orbax.checkpoint as ocp

        step = self.ckpt.latest_step()
        template = self._abstract(keys)
        leaves, treedef = jax.tree.flatten(jax.eval_shape(_key_to_data, template))
        target = {
            f"leaf_{i}": jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self.sharding)
            for i, x in enumerate(leaves)
            if x.size
        }
        replicated = NamedSharding(self.mesh, P())
        scalar = lambda dt: jax.ShapeDtypeStruct((), dt, sharding=replicated)
        restored = self.ckpt.restore(
            step,
            args=ocp.args.StandardRestore(
                {
                    "state": target,
                    "t": scalar(jnp.int32),
                    "train_s": scalar(jnp.float32),
                }
            ),
        )
        # orbax cannot store zero-size arrays (e.g. MJX's empty actuator fields): rebuilt.
        filled = [
            restored["state"][f"leaf_{i}"]
            if x.size
            else jax.device_put(jnp.zeros(x.shape, x.dtype), self.sharding)
            for i, x in enumerate(leaves)
        ]
        state = _data_to_key(jax.tree.unflatten(treedef, filled), template)
        return state, int(restored["t"]), float(restored["train_s"])

    def _save(self, index: int, state, t: int, train_s: float) -> None:
        import orbax.checkpoint as ocp

        leaves = jax.tree.leaves(_key_to_data(state))
        tree = {
            "state": {f"leaf_{i}": x for i, x in enumerate(leaves) if x.size},
            "t": jnp.asarray(t, jnp.int32),
            "train_s": jnp.asarray(train_s, jnp.float32),
        }
        self.ckpt.save(index, args=ocp.args.StandardSave(tree))
        self.ckpt.wait_until_finished()

    # loop -----------------------------------------------------------------------------
    def run(self, resume: bool = False) -> dict:
        cfg = self.cfg
        keys = seed_keys(cfg)
        metrics_path = self.out / "metrics.csv"
        diag_path = self.out / "train_metrics.csv"
        n_chunk = cfg.chunk_iterations
        if resume and self.ckpt.latest_step() is not None:
            state, t, train_s = self._restore(keys)
            if is_writer():
                _truncate_metrics(metrics_path, t * cfg.num_envs)
                _truncate_metrics(diag_path, t * cfg.num_envs)
            self.log(
                f"resumed from checkpoint {self.ckpt.latest_step()} at "
                f"{t * cfg.num_envs:,} env steps per seed"
            )
        else:
            state = self._init(keys)
            t, train_s = 0, 0.0
            if is_writer():
                _atomic_write(metrics_path, ",".join(CSV_COLUMNS) + "\n")

        t_compile = time.perf_counter()
        # A compile has its own bound and does not feed the chunks' adaptive deadline.
        with self.dog.guard(
            f"compile {cfg.algo} {cfg.env}", deadline_s=self.dog.first_deadline_s
        ):
            compiled = self._chunk.lower(state, jnp.int32(t)).compile()
        compile_s = time.perf_counter() - t_compile
        self.log(
            f"compiled the {n_chunk}-step chunk for {cfg.seeds} seed(s) on "
            f"{self.mesh.devices.size} device(s) in {compile_s:.1f} s"
        )

        recent: list[list] = []
        while t < cfg.iterations:
            index = t // n_chunk
            start = time.perf_counter()
            with self.dog.guard(
                f"chunk {index + 1}/{cfg.num_chunks} of {cfg.algo} {cfg.env}"
            ):
                state, metrics = compiled(state, jnp.int32(t))
                metrics = jax.block_until_ready(metrics)
            chunk_s = time.perf_counter() - start
            metrics = self._gather(metrics)
            done_steps = min(n_chunk, cfg.iterations - t)
            rows = episode_rows(metrics, cfg, t, train_s, chunk_s)
            keys = diagnostic_keys(metrics)
            diag = diagnostic_rows(metrics, keys, cfg, t + done_steps, done_steps)
            if is_writer():
                if not diag_path.exists():
                    _atomic_write(
                        diag_path, ",".join(["seed", "chunk", "env_steps", *keys]) + "\n"
                    )
                for path, lines in ((metrics_path, rows), (diag_path, diag)):
                    with path.open("a") as f:
                        f.writelines(",".join(map(str, r)) + "\n" for r in lines)
                        f.flush()
                        os.fsync(f.fileno())
            t += done_steps
            train_s += chunk_s
            self._save(index + 1, state, t, train_s)
            recent = (recent + rows)[-max(1, cfg.seeds * cfg.num_envs * 2) :]
            self._progress(metrics, t, chunk_s, done_steps, recent)

        self.ckpt.close()
        return self._finish(compile_s, train_s)

    def _gather(self, metrics):
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            return multihost_utils.process_allgather(metrics, tiled=True)
        return jax.device_get(metrics)

    def _progress(self, metrics, t, chunk_s, done_steps, recent):
        cfg = self.cfg
        sps = cfg.seeds * cfg.num_envs * done_steps / max(chunk_s, 1e-9)
        where = f"{t * cfg.num_envs:,}/{cfg.steps:,} env steps per seed x{cfg.seeds}"
        speed = f"{sps:,.0f} env steps/s ({sps / cfg.seeds:,.0f} per seed)"
        parts = [f"[{cfg.algo} {cfg.env}] {where}", speed]
        if recent:
            r = np.array([[float(x[3]), float(x[4])] for x in recent])
            parts.append(f"return {r[:, 0].mean():+.2f} cost {r[:, 1].mean():.2f}")
        for k in sorted(k for k in metrics if k.startswith("loss/")):
            v = np.asarray(metrics[k])
            v = v[v != 0]
            if v.size:
                parts.append(f"{k[5:]} {v.mean():.4g}")
        if "safety/correction" in metrics and cfg.algo.startswith("safe_"):
            corr = np.asarray(metrics["safety/correction"]).mean()
            frac = np.asarray(metrics["safety/intervened"]).mean()
            parts.append(f"correction {corr:.3g} ({frac:.1%} of actions)")
        self.log(" | ".join(parts))

    def _finish(self, compile_s: float, train_s: float) -> dict:
        cfg = self.cfg
        total = cfg.seeds * cfg.iterations * cfg.num_envs
        summary = {
            "env": cfg.env,
            "algo": cfg.algo,
            "preset": cfg.preset,
            "seeds": list(range(cfg.seed, cfg.seed + cfg.seeds)),
            "env_steps_per_seed": cfg.iterations * cfg.num_envs,
            "compile_s": round(compile_s, 2),
            "train_s": round(train_s, 2),
            "env_steps_per_s": round(total / max(train_s, 1e-9), 1),
            "devices": int(self.mesh.devices.size),
        }
        if is_writer():
            m = read_metrics(self.out / "metrics.csv")
            summary.update(summarize(m))
            if len(m["seed"]):
                plot_curve(
                    m, self.out / "curve.png", f"{cfg.algo} on {cfg.env} ({cfg.preset})"
                )
            summary["complete"] = True
            _atomic_write(
                self.out / "summary.json", json.dumps(summary, indent=2) + "\n"
            )
        return summary


def write_config(cfg: RunConfig, out_dir: Path) -> None:
    if is_writer():
        _atomic_write(
            Path(out_dir) / "config.json",
            json.dumps(configs.to_dict(cfg), indent=2) + "\n",
        )


def read_config(out_dir: Path) -> RunConfig:
    return configs.from_dict(
        RunConfig, json.loads((Path(out_dir) / "config.json").read_text())
    )
