"""The host side of a run: a Python loop over jitted chunks, sharded over seeds.

`Run` trains a run directory's config chunk by chunk: between chunks it reports
progress, appends the finished episodes to the run's files (`shrl_jax.run_files`) and
saves a checkpoint, so that a killed run resumes where it was saved. `experiments.run`
is its command line.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from shrl_jax import checkpoint_sums, configs, replay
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
from shrl_jax.preemption import Preempted, StopSignals, wait_for
from shrl_jax.safety.shield import make_shield
from shrl_jax.sharding import (
    broadcast,
    broadcast_text,
    gather,
    is_writer,
    seed_mesh,
    sharded_chunk,
)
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


class _DropOrbaxThreadErrors(logging.Filter):
    """Orbax logs a traceback for an exception of its writer threads, then raises it in
    the caller, which reports it in one line: the logged copy is dropped."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "raised an exception" not in record.getMessage()


def _is_late_write_callback(exc_type, exc) -> bool:
    """A tensorstore write that finished after orbax gave up on a failed save (its event
    loop already closed): tensorstore reports the callback's error as unraisable, from
    its own thread and possibly after the save has returned. The save's failure itself
    has been raised to the caller."""
    return exc_type is RuntimeError and str(exc) == "Event loop is closed"


def _install_late_write_filter() -> None:
    """Drops `_is_late_write_callback` reports from `sys.unraisablehook` (once per
    process); every other report reaches the hook that was there before."""
    previous = sys.unraisablehook
    if getattr(previous, "drops_late_writes", False):
        return

    def hook(report):
        if not _is_late_write_callback(report.exc_type, report.exc_value):
            previous(report)

    hook.drops_late_writes = True
    sys.unraisablehook = hook


@contextlib.contextmanager
def _quiet_orbax_errors():
    logger, drop = logging.getLogger("absl"), _DropOrbaxThreadErrors()
    logger.addFilter(drop)
    _install_late_write_filter()
    try:
        yield
    finally:
        logger.removeFilter(drop)


class CheckpointMismatch(ValueError):
    """A checkpoint whose arrays do not fit the run's state (one line)."""


def _fit(stored, template):
    """The stored state in the template's shapes: equal leaves as they are, a replay
    buffer with fewer slots grown (`replay.grow`; the template's leaves carry the seed
    axis first); anything else that differs is an error (one line)."""

    def same(x, want):
        if tuple(x.shape) != tuple(want.shape) or np.dtype(x.dtype) != np.dtype(want.dtype):
            raise CheckpointMismatch(
                f"the checkpoint does not fit this run's state (an array saved as "
                f"{x.dtype}{list(x.shape)}, this run's is {want.dtype}{list(want.shape)})")
        return x

    def fit(x, want):
        if isinstance(x, replay.ReplayState):
            slots = jax.tree.leaves(want.data)[0].shape[1]
            if jax.tree.leaves(x.data)[0].shape[1] < slots:
                x = replay.grow(x, slots, batch_dims=1)
            return jax.tree.map(same, x, want)
        return same(x, want)

    return jax.tree.map(fit, stored, template,
                        is_leaf=lambda n: isinstance(n, replay.ReplayState))


class Run:
    """A resumable training run of `cfg` in `out_dir` (which the caller has prepared).

    Between chunks it prints a progress line (env steps/s, compile time apart), appends
    the finished episodes to the run's files (`shrl_jax.run_files`) and saves an orbax
    checkpoint (the latest few kept). The seed axis is sharded over the devices
    (`shrl_jax.sharding`). A run directory:

        config.json        the resolved config
        metrics.csv        one row per finished episode
        train_metrics.csv  per seed and chunk, the chunk's means of every train/, loss/,
                           safety/ (and algorithm-specific) metric
        checkpoints/       orbax checkpoints of the whole train state (replay buffers included)
        curve.png          return and cost vs env steps, mean and 95% CI over seeds (at the end)
        summary.json       written last: its presence marks the run complete

    Over several processes (`jax.distributed`, see `experiments.run`), each process
    holds its devices' seeds; process 0 alone writes and reads the run directory: it
    gathers every seed's metrics and state to write them, and on resume restores the
    checkpoint and sends it to the others. The other hosts need no shared filesystem.
    """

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

    def _read_intact(self) -> tuple[int, dict] | None:
        """(step, stored tree) of the newest checkpoint that passes its checksums and
        restores; the damaged ones newer than it are set aside, each with a line.
        Process 0 only; None when no checkpoint is left."""
        import orbax.checkpoint as ocp

        for step in sorted(self.ckpt.all_steps(), reverse=True):
            why = checkpoint_sums.check(self.out, step)
            tree = None
            if why is None:
                try:
                    tree = self.ckpt.restore(step, args=ocp.args.StandardRestore())
                except Exception as e:  # orbax reports damage as many kinds
                    text = str(e).strip().splitlines()
                    why = f"it does not restore ({text[0][:200] if text else type(e).__name__})"
            if tree is not None:
                return step, tree
            where = checkpoint_sums.quarantine(self.out, step)
            self.log(f"checkpoint {step} is damaged: {why}; moved to {where}, "
                     "trying the one before it")
            self.ckpt.reload()
        return None

    def _restore(self, keys, tree=None):
        """(states, trainer steps done, training seconds) from a stored checkpoint tree
        (process 0's, sent to every process), fitted to this run's state: leaves as
        saved, replay buffers grown where this run is longer than the saved one."""
        template = self._abstract(keys)
        data = jax.eval_shape(_key_to_data, template)
        leaves, treedef = jax.tree.flatten(data)
        if is_writer():
            stored = [np.asarray(tree["state"][f"leaf_{i}"]) if x.size else
                      np.zeros(x.shape, x.dtype) for i, x in enumerate(leaves)]
            header = {"shapes": [list(a.shape) for a in stored],
                      "t": int(tree["t"]), "train_s": float(tree["train_s"])}
        else:
            stored, header = None, None
        header = json.loads(broadcast_text(json.dumps(header)))
        if not is_writer():
            stored = [np.zeros(tuple(shape), x.dtype)
                      for shape, x in zip(header["shapes"], leaves)]
        stored = broadcast(stored)
        fitted = _fit(jax.tree.unflatten(treedef, stored), data)
        filled = [self._place(np.asarray(x)) for x in jax.tree.leaves(fitted)]
        state = _data_to_key(jax.tree.unflatten(treedef, filled), template)
        return state, header["t"], header["train_s"]

    def _place(self, x: np.ndarray) -> jax.Array:
        """A host array of every seed, split over the seed mesh (each process its part)."""
        return jax.make_array_from_callback(x.shape, self.sharding, lambda index: x[index])

    def _resume_point(self, keys):
        """(states, trainer steps, training seconds, checkpoint index) of the newest intact
        checkpoint, or None where none is left (every process)."""
        found = self._read_intact() if self.ckpt is not None else None
        step = int(broadcast(np.int32(-1 if found is None else found[0])))
        if step < 0:
            return None
        state, t, train_s = self._restore(keys, found[1] if found else None)
        return state, t, train_s, step

    def load_latest(self):
        """(states of every seed, trainer steps done) from the newest intact checkpoint."""
        found = self._resume_point(seed_keys(self.cfg))
        if found is None:
            raise ValueError(f"no checkpoint in {self.out / 'checkpoints'}")
        return found[0], found[1]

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
        with _quiet_orbax_errors():
            self.ckpt.save(index, args=ocp.args.StandardSave(tree))
            self.ckpt.wait_until_finished()
        checkpoint_sums.write(self.out, index)
        checkpoint_sums.prune(self.out, set(self.ckpt.all_steps()))

    # loop -----------------------------------------------------------------------------
    def run(self, resume: bool = False, stop: StopSignals | None = None) -> dict:
        """Trains to the end (or from the newest intact checkpoint with `resume`) and
        returns the summary; raises `Preempted` after saving when `stop` is requested.

        Resuming restores the newest intact checkpoint (`shrl_jax.checkpoint_sums`: a
        damaged one is set aside and the one before it used), drops metrics rows written
        after it, and runs the same chunks again, so a killed and resumed run ends with
        the same metrics as an uninterrupted one (wall_time_s aside). A resumed run may be
        longer than the saved one: its replay buffers, capped at the old length, grow as
        if made for the new one (`shrl_jax.replay.grow`). SIGTERM or SIGINT (`stop`,
        `shrl_jax.preemption`) stop a run after its current chunk, saved.
        """
        cfg = self.cfg
        stop = stop or StopSignals(self.log)
        keys = seed_keys(cfg)
        metrics_path = self.out / "metrics.csv"
        diag_path = self.out / "train_metrics.csv"
        n_chunk = cfg.chunk_iterations
        found = self._resume_point(keys) if resume else None
        if found is not None:
            state, t, train_s, step = found
            if is_writer():
                truncate_metrics(metrics_path, t * cfg.num_envs, CSV_COLUMNS)
                truncate_metrics(diag_path, t * cfg.num_envs)
            self.log(
                f"resumed from checkpoint {step} (chunk {math.ceil(t / n_chunk)} of "
                f"{cfg.num_chunks}) at {t * cfg.num_envs:,} of {cfg.steps:,} env steps "
                "per seed"
            )
        else:
            if resume:
                self.log("no intact checkpoint to resume from: starting from the beginning")
            state = self._init(self._replicated(keys))
            t, train_s = 0, 0.0
            if is_writer():
                atomic_write(metrics_path, ",".join(CSV_COLUMNS) + "\n")
                diag_path.unlink(missing_ok=True)
        saved_t = t

        logs = None
        if is_writer():
            seeds = list(range(cfg.seed, cfg.seed + cfg.seeds))
            logs = LiveLogs(self.out, seeds, resumed_at=t * cfg.num_envs if t else None,
                            wandb=cfg.wandb, wandb_project=cfg.wandb_project,
                            config=configs.to_dict(cfg))

        try:
            return self._train(state, t, train_s, saved_t, logs, stop)
        except Preempted:
            raise  # closed on its way out
        except BaseException:
            self._close(logs, quiet=True)  # a fault: the files stay as they are
            raise

    def _train(self, state, t: int, train_s: float, saved_t: int, logs, stop) -> dict:
        cfg = self.cfg
        n_chunk = cfg.chunk_iterations
        metrics_path = self.out / "metrics.csv"
        diag_path = self.out / "train_metrics.csv"

        def stop_here(halt: bool) -> None:
            """Ends the run for a signal: its last chunk saved unless saved already."""
            if not halt:
                return
            if t != saved_t:
                self._save(math.ceil(t / n_chunk), state, t, train_s)
            self._close(logs)
            raise Preempted(stop.requested or "a signal", t * cfg.num_envs,
                            saved=t > 0)

        t_compile = time.perf_counter()
        # A compile has its own bound and does not feed the chunks' adaptive deadline.
        with self.dog.guard(
            f"compile {cfg.algo} {cfg.env}", deadline_s=self.dog.first_deadline_s
        ):
            compiled = wait_for(
                lambda: self._chunk.lower(state, self._replicated(jnp.int32(t))).compile())
        compile_s = time.perf_counter() - t_compile
        self.log(
            f"compiled the {n_chunk}-step chunk for {cfg.seeds} seed(s) on "
            f"{self.mesh.devices.size} device(s) in {compile_s:.1f} s"
        )

        def run_chunk(state, t):
            return jax.block_until_ready(compiled(state, self._replicated(jnp.int32(t))))

        recent: list[list] = []
        last_save = time.monotonic()
        stop_here(self._decide(False, stop)[1])
        while t < cfg.iterations:
            start = time.perf_counter()
            with self.dog.guard(
                f"chunk {t // n_chunk + 1}/{cfg.num_chunks} of {cfg.algo} {cfg.env}"
            ):
                state, metrics = wait_for(run_chunk, state, t)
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
            due = (t >= cfg.iterations
                   or time.monotonic() - last_save >= cfg.checkpoint_s)
            due, halt = self._decide(due, stop)
            if due:
                # numbered by chunks done, rounded up: a run extended after a partial
                # last chunk numbers its next one past it
                self._save(math.ceil(t / n_chunk), state, t, train_s)
                last_save, saved_t = time.monotonic(), t
            recent = (recent + rows)[-max(1, cfg.seeds * cfg.num_envs * 2) :]
            self._progress(metrics, t, chunk_s, done_steps, recent)
            if t < cfg.iterations:
                stop_here(halt)

        self._close(logs)
        return self._finish(compile_s, train_s)

    def _close(self, logs, quiet: bool = False) -> None:
        """Closes the checkpoint manager and the live logs; `quiet` after a fault (a full
        disk fails their last flush too, which must not hide the fault)."""
        for close in (self.ckpt.close if self.ckpt is not None else None,
                      logs.close if logs is not None else None):
            if close is None:
                continue
            try:
                close()
            except Exception:
                if not quiet:
                    raise

    def _decide(self, due: bool, stop: StopSignals) -> tuple[bool, bool]:
        """(save this chunk, stop for a signal): process 0's answers on every process
        (saving is collective; a signal that reached process 0 stops them all)."""
        flags = broadcast(np.array([due, stop.requested is not None], np.int32))
        return bool(flags[0]), bool(flags[1])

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
