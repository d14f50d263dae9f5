"""The host side of a run: a Python loop over jitted chunks, sharded over seeds.

Between chunks it prints a progress line (env steps/s, compile time apart), appends the
finished episodes to the run's files (`shrl_jax.run_files`) and saves an orbax checkpoint
(the latest few kept). The seed axis is sharded over the devices (`shrl_jax.sharding`).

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

Over several processes (`jax.distributed`, see `experiments.run`), each process holds its
devices' seeds; process 0 alone writes and reads the run directory: it gathers every
seed's metrics and state to write them, and on resume restores the checkpoint and sends
it to the others. The other hosts need no shared filesystem.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from shrl_jax import configs
from shrl_jax.live_log import LiveLogs, progress_bar, time_left
from shrl_jax.registry import RunConfig, make_env, make_train, seed_keys
from shrl_jax.run_files import (
    CSV_COLUMNS,
    atomic_write,
    diagnostic_keys,
    diagnostic_rows,
    episode_rows,
    plot_curve,
    read_metrics,
    summarize,
    truncate_metrics,
)
from shrl_jax.safety.shield import make_shield
from shrl_jax.sharding import broadcast, gather, is_writer, seed_mesh, sharded_chunk
from shrl_jax.watchdog import Watchdog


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
        self.shield = make_shield(cfg, self.env, log=log)
        self.trainer = make_train(cfg, self.env, shield=self.shield)
        self.mesh = seed_mesh(cfg.seeds)
        self.sharding = NamedSharding(self.mesh, P("seed"))
        self.dog = watchdog or Watchdog()
        self.ckpt = None
        if is_writer():
            # Process 0 saves alone, so orbax must not wait for the others at barriers.
            self.ckpt = ocp.CheckpointManager(
                (self.out / "checkpoints").absolute(),
                options=ocp.CheckpointManagerOptions(
                    max_to_keep=cfg.keep_checkpoints,
                    enable_async_checkpointing=False,
                    multiprocessing_options=ocp.options.MultiprocessingOptions(
                        primary_host=0, active_processes={0}
                    ),
                ),
            )
        self._chunk = sharded_chunk(self.trainer, self.mesh)
        self._init = jax.jit(jax.vmap(self.trainer.init), out_shardings=self.sharding)

    # state ----------------------------------------------------------------------------
    def _abstract(self, keys):
        shapes = jax.eval_shape(jax.vmap(self.trainer.init), keys)
        return shapes

    def latest_step(self) -> int | None:
        """The latest checkpoint's index (process 0's answer on every process)."""
        step = self.ckpt.latest_step() if self.ckpt is not None else None
        step = int(broadcast(np.int32(-1 if step is None else step)))
        return None if step < 0 else step

    def _restore(self, keys):
        import orbax.checkpoint as ocp

        template = self._abstract(keys)
        leaves, treedef = jax.tree.flatten(jax.eval_shape(_key_to_data, template))
        stored = {f"leaf_{i}": np.zeros(x.shape, x.dtype) for i, x in enumerate(leaves)
                  if x.size}
        tree = {
            "state": stored,
            "t": np.zeros((), np.int32),
            "train_s": np.zeros((), np.float32),
        }
        if self.ckpt is not None:
            tree = self.ckpt.restore(
                self.ckpt.latest_step(), args=ocp.args.StandardRestore(tree)
            )
        tree = broadcast(tree)
        # orbax cannot store zero-size arrays (e.g. MJX's empty actuator fields): rebuilt.
        filled = [
            self._place(tree["state"][f"leaf_{i}"] if x.size else np.zeros(x.shape, x.dtype))
            for i, x in enumerate(leaves)
        ]
        state = _data_to_key(jax.tree.unflatten(treedef, filled), template)
        return state, int(tree["t"]), float(tree["train_s"])

    def _place(self, x: np.ndarray) -> jax.Array:
        """A host array of every seed, split over the seed mesh (each process its part)."""
        return jax.make_array_from_callback(x.shape, self.sharding, lambda index: x[index])

    def load_latest(self):
        """(states of every seed, trainer steps done) from the latest checkpoint."""
        if self.latest_step() is None:
            raise ValueError(f"no checkpoint in {self.out / 'checkpoints'}")
        state, t, _ = self._restore(seed_keys(self.cfg))
        return state, t

    def _save(self, index: int, state, t: int, train_s: float) -> None:
        import orbax.checkpoint as ocp

        kept = {
            f"leaf_{i}": x
            for i, x in enumerate(jax.tree.leaves(_key_to_data(state)))
            if x.size
        }
        host = gather(kept)  # every process takes part; process 0 writes
        if self.ckpt is None:
            return
        tree = {
            "state": host,
            "t": np.asarray(t, np.int32),
            "train_s": np.asarray(train_s, np.float32),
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
        latest = self.latest_step() if resume else None
        if latest is not None:
            state, t, train_s = self._restore(keys)
            if is_writer():
                truncate_metrics(metrics_path, t * cfg.num_envs)
                truncate_metrics(diag_path, t * cfg.num_envs)
            self.log(
                f"resumed from checkpoint {latest} at "
                f"{t * cfg.num_envs:,} env steps per seed"
            )
        else:
            state = self._init(self._replicated(keys))
            t, train_s = 0, 0.0
            if is_writer():
                atomic_write(metrics_path, ",".join(CSV_COLUMNS) + "\n")

        logs = None
        if is_writer():
            seeds = list(range(cfg.seed, cfg.seed + cfg.seeds))
            logs = LiveLogs(self.out, seeds, resumed_at=t * cfg.num_envs if t else None,
                            wandb=cfg.wandb, wandb_project=cfg.wandb_project,
                            config=configs.to_dict(cfg))

        t_compile = time.perf_counter()
        # A compile has its own bound and does not feed the chunks' adaptive deadline.
        with self.dog.guard(
            f"compile {cfg.algo} {cfg.env}", deadline_s=self.dog.first_deadline_s
        ):
            compiled = self._chunk.lower(state, self._replicated(jnp.int32(t))).compile()
        compile_s = time.perf_counter() - t_compile
        self.log(
            f"compiled the {n_chunk}-step chunk for {cfg.seeds} seed(s) on "
            f"{self.mesh.devices.size} device(s) in {compile_s:.1f} s"
        )

        recent: list[list] = []
        last_save = time.monotonic()
        while t < cfg.iterations:
            index = t // n_chunk
            start = time.perf_counter()
            with self.dog.guard(
                f"chunk {index + 1}/{cfg.num_chunks} of {cfg.algo} {cfg.env}"
            ):
                state, metrics = compiled(state, self._replicated(jnp.int32(t)))
                metrics = jax.block_until_ready(metrics)
            chunk_s = time.perf_counter() - start
            metrics = gather(metrics)
            done_steps = min(n_chunk, cfg.iterations - t)
            rows = episode_rows(metrics, cfg, t, train_s, chunk_s)
            keys = diagnostic_keys(metrics)
            diag = diagnostic_rows(metrics, keys, cfg, t + done_steps, done_steps)
            if is_writer():
                if not diag_path.exists():
                    atomic_write(
                        diag_path, ",".join(["seed", "chunk", "env_steps", *keys]) + "\n"
                    )
                for path, lines in ((metrics_path, rows), (diag_path, diag)):
                    with path.open("a") as f:
                        f.writelines(",".join(map(str, r)) + "\n" for r in lines)
                        f.flush()
                        os.fsync(f.fileno())
            t += done_steps
            train_s += chunk_s
            if logs is not None:
                logs.chunk(t * cfg.num_envs, rows, CSV_COLUMNS, diag, keys)
            if self._save_due(last_save, t >= cfg.iterations):
                self._save(index + 1, state, t, train_s)
                last_save = time.monotonic()
            recent = (recent + rows)[-max(1, cfg.seeds * cfg.num_envs * 2) :]
            self._progress(metrics, t, chunk_s, done_steps, recent)

        if self.ckpt is not None:
            self.ckpt.close()
        if logs is not None:
            logs.close()
        return self._finish(compile_s, train_s)

    def _save_due(self, last_save: float, final: bool) -> bool:
        """Whether this chunk is checkpointed: the last one, or `checkpoint_s` after the
        previous save, decided by process 0 (saving is collective)."""
        due = final or time.monotonic() - last_save >= self.cfg.checkpoint_s
        return bool(broadcast(np.int32(due)))

    def _replicated(self, tree):
        """`tree` (the same on every process) as arrays that every device holds: a jit
        over several processes takes global arrays only."""
        whole = NamedSharding(self.mesh, P())
        data = jax.tree.map(
            lambda a: jax.make_array_from_callback(
                a.shape, whole, lambda index: np.asarray(a)[index]
            ),
            _key_to_data(tree),
        )
        return _data_to_key(data, tree)

    def _progress(self, metrics, t, chunk_s, done_steps, recent):
        cfg = self.cfg
        sps = cfg.seeds * cfg.num_envs * done_steps / max(chunk_s, 1e-9)
        where = f"{t * cfg.num_envs:,}/{cfg.steps:,} env steps per seed x{cfg.seeds}"
        speed = f"{sps:,.0f} env steps/s ({sps / cfg.seeds:,.0f} per seed)"
        left = time_left(t, cfg.iterations, chunk_s / max(done_steps, 1))
        parts = [f"[{cfg.algo} {cfg.env}] {where}", f"{speed}, {left} left"]
        if sys.stdout.isatty():  # a bar on a terminal; logs and pipes get plain lines
            parts[0] = f"{progress_bar(t, cfg.iterations)} {parts[0]}"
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
            atomic_write(
                self.out / "summary.json", json.dumps(summary, indent=2) + "\n"
            )
        return summary
