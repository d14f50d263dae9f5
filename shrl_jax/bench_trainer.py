"""Trainer throughput: env steps/s per seed of the scan-compiled TD3 trainer.

    from shrl_jax.bench_trainer import trainer_speed
    rows = trainer_speed("ball_run", seed_counts=(1, 4, 16))

For each seed count it compiles the run's chunk once (the compile time is reported apart),
then times chunks in warm-up (env step and replay insert only: uniform random actions, no
updates) and chunks after it (the same plus `updates_per_step` TD3 updates), so the split of
a step between the env and the updates can be read off. Figures are medians of `repeats`
chunks. Meant to be called by `experiments/bench.py`; keep budgets small on shared machines.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from shrl_jax.runner import seed_mesh, sharded_chunk
from shrl_jax.td3 import TD3Config
from shrl_jax.trainer import RunConfig, make_env, make_train, seed_keys


def trainer_speed(
    env: str = "ball_run",
    seed_counts=(1, 4, 16),
    preset: str = "bsg14",
    chunk_steps: int = 500,
    repeats: int = 3,
    num_envs: int = 1,
    td3: TD3Config | None = None,
) -> list[dict]:
    """One dict per seed count: compile_s, env steps/s (total and per seed), update share."""
    td3 = td3 or TD3Config()
    rows = []
    for seeds in seed_counts:
        # Warm-up covers the first `repeats` chunks exactly; learning chunks follow.
        warm = repeats * chunk_steps
        cfg = RunConfig(
            env=env,
            preset=preset,
            seeds=seeds,
            num_envs=num_envs,
            steps=warm + (repeats + 1) * chunk_steps,
            chunk_steps=chunk_steps,
            td3=dataclasses.replace(td3, warmup_steps=warm),
        )
        trainer = make_train(cfg, make_env(cfg))
        mesh = seed_mesh(seeds)
        state = jax.jit(
            jax.vmap(trainer.init), out_shardings=NamedSharding(mesh, P("seed"))
        )(seed_keys(cfg))
        t0 = time.perf_counter()
        chunk = sharded_chunk(trainer, mesh).lower(state, jnp.int32(0)).compile()
        compile_s = time.perf_counter() - t0
        times = {"warmup": [], "learning": []}
        t = 0
        for phase in ("warmup", "learning"):
            for _ in range(repeats):
                start = time.perf_counter()
                state, metrics = chunk(state, jnp.int32(t))
                jax.block_until_ready(metrics)
                times[phase].append(time.perf_counter() - start)
                t += cfg.chunk_iterations
        steps = cfg.chunk_iterations * num_envs * seeds
        warm_s = statistics.median(times["warmup"])
        learn_s = statistics.median(times["learning"])
        rows.append(
            {
                "env": env,
                "preset": preset,
                "seeds": seeds,
                "num_envs": num_envs,
                "hidden": list(td3.hidden),
                "batch_size": td3.batch_size,
                "updates_per_step": td3.updates_per_step,
                "devices": int(mesh.devices.size),
                "compile_s": round(compile_s, 1),
                "env_steps_per_s": round(steps / learn_s, 1),
                "env_steps_per_s_per_seed": round(steps / learn_s / seeds, 1),
                "warmup_env_steps_per_s": round(steps / warm_s, 1),
                "update_share": round(max(0.0, 1 - warm_s / learn_s), 3),
            }
        )
    return rows


if __name__ == "__main__":
    import json
    import sys

    counts = tuple(int(x) for x in sys.argv[1:]) or (1, 4, 16)
    for row in trainer_speed(seed_counts=counts):
        print(json.dumps(row), flush=True)
