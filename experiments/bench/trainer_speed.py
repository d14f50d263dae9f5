"""Trainer throughput of one algorithm at one seed count, in this process.

    python -m experiments.bench.trainer_speed ALGO ENV SEEDS [REPEATS CHUNK MAX_TRIES]

`trainer_speed` compiles the run's chunk once (compile time, XLA's memory and cost
analysis), times chunks of warm-up (acting and env only, where the algorithm has one) and
chunks of learning, and counts the FLOPs one trainer step runs
(`experiments.bench.flops.chunk_flops`). Figures are medians of clean repeats
(`experiments.bench.timing`). The trainer benchmark (`experiments.bench.trainers`) runs
each measurement in a fresh pinned subprocess.
"""

from __future__ import annotations

import math
import resource
import time

from experiments.bench.flops import chunk_flops, chunk_flops_scan
from experiments.bench.timing import (
    die_with_parent,
    exclusive,
    load_average,
    shared,
    summarize,
    timed_repeats,
)

RUN_ITERATIONS = 1 << 20
"""The benchmark's run length in trainer steps (only the first few chunks run)."""
CHUNK_QUANTUM = 32
"""Timed chunks are multiples of this many trainer steps, and of the algorithm's update
periods (`Algorithm.periods`)."""


def _learn_start(cfg) -> int:
    """The first trainer step of learning: the algorithm's warm-up (env steps per seed,
    `Algorithm.warmup`) over num_envs."""
    from shrl_jax.registry import get_algo

    algo = get_algo(cfg.algo)
    return math.ceil(algo.warmup(getattr(cfg, algo.name)) / cfg.num_envs)


def chunk_size(
    env_steps: int, env_steps_per_step: int, quantum: int, warmup: int, repeats: int
) -> int:
    """Trainer steps per timed chunk: about `env_steps` env steps of all seeds
    together, a power of two times `quantum` (whole update periods), and, where the
    algorithm has a warm-up of `warmup` trainer steps, small enough that a first chunk
    and `repeats` timed ones fit inside it."""
    blocks = max(1.0, env_steps / env_steps_per_step / quantum)
    if warmup:
        blocks = max(1.0, min(blocks, warmup / (repeats + 1) / quantum))
    n = quantum * 2 ** math.floor(math.log2(blocks) + 0.5)
    while warmup and n > quantum and n * (repeats + 1) > warmup:
        n //= 2
    return n


def _chunk_quantum(cfg) -> int:
    """CHUNK_QUANTUM, made a multiple of every update period of the algorithm."""
    from shrl_jax.registry import get_algo

    algo = get_algo(cfg.algo)
    return math.lcm(CHUNK_QUANTUM, *algo.periods(getattr(cfg, algo.name)))


def _config(
    algo: str, env: str, seeds: int, preset: str, overrides: dict | None = None
):
    """The RunConfig `python -m experiments.run env=<env> algo=<algo> seeds=<seeds>`
    would use (the algorithm's run defaults, then ours)."""
    from shrl_jax import configs
    from shrl_jax.registry import RunConfig, run_defaults

    values = {
        **run_defaults(algo, env, preset),
        "env": env,
        "algo": algo,
        "preset": preset,
        "seeds": seeds,
        **(overrides or {}),
    }
    return configs.unflatten(RunConfig(), values)


def trainer_speed(
    algo: str = "td3",
    env: str = "ball_run",
    seeds: int = 1,
    preset: str = "bsg14",
    repeats: int = 3,
    chunk_env_steps: int = 2000,
    overrides: dict | None = None,
    max_tries: int | None = None,
) -> dict:
    """Throughput of `algo` on `env` with `seeds` vmapped seeds, in this process.

    The run's config is the CLI's for `algo=` (its run defaults, e.g. its num_envs and
    budget, so the replay buffer and the rollout have their real sizes). A chunk covers
    about `chunk_env_steps` env steps of all seeds together, rounded to whole update
    periods. Compiling holds the shared benchmark lock, timing the exclusive one.
    """
    import dataclasses

    with shared():
        import jax
        import jax.numpy as jnp
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        from shrl_jax.safety import shield as shield_lib
        from shrl_jax.registry import make_env, make_train, seed_keys
        from shrl_jax.sharding import seed_mesh, sharded_chunk

        hits = []
        jax.monitoring.register_event_listener(
            lambda name, **_: (
                hits.append(name)
                if name == "/jax/compilation_cache/cache_hits"
                else None
            )
        )
        cfg = _config(algo, env, seeds, preset, overrides)
        brax_env = make_env(cfg)
        t_setup = time.perf_counter()
        shield = shield_lib.make_shield(cfg, brax_env)
        setup_s = time.perf_counter() - t_setup
        trainer = make_train(cfg, brax_env, shield)
        keys = seed_keys(cfg)

        # The chunk: whole update periods, about chunk_env_steps env steps of all
        # seeds, a power of two times the quantum.
        t_learn = _learn_start(cfg)
        quantum = _chunk_quantum(cfg)
        chunk_it = chunk_size(
            chunk_env_steps, seeds * cfg.num_envs, quantum, t_learn, repeats
        )
        t_start = chunk_it * math.ceil(max(t_learn, 2 * chunk_it) / chunk_it)
        # One budget for every seed count (2^20 trainer steps, more than any run
        # reaches here), so init is the same program and its buffers have full size.
        iterations = max(RUN_ITERATIONS, math.ceil(cfg.steps / cfg.num_envs))
        iterations = chunk_it * math.ceil(iterations / chunk_it)
        assert t_start + (2 * repeats + 3) * chunk_it <= iterations
        cfg = dataclasses.replace(
            cfg, steps=iterations * cfg.num_envs, chunk_steps=chunk_it * cfg.num_envs
        )
        trainer = make_train(cfg, brax_env, shield)
        assert cfg.chunk_iterations == chunk_it, (cfg.chunk_iterations, chunk_it)

        mesh = seed_mesh(seeds)
        t0 = time.perf_counter()
        # One seed's init, jitted (the same program at every seed count, so the
        # persistent cache serves it), stacked over seeds: vmap(init)(keys).
        init_one = jax.jit(trainer.init)
        per_seed = [init_one(k) for k in keys]
        state = jax.device_put(
            jax.tree.map(lambda *xs: jnp.stack(xs), *per_seed),
            NamedSharding(mesh, P("seed")),
        )
        del per_seed
        jax.block_until_ready(state)
        init_s = time.perf_counter() - t0
        # COMPILE (what a user waits for: tracing, lowering, XLA), traced once: the
        # FLOP count walks the same jaxpr.
        hits.clear()
        t0 = time.perf_counter()
        traced = sharded_chunk(trainer, mesh).trace(state, jnp.int32(0))
        trace_s = time.perf_counter() - t0
        compiled = traced.lower().compile()
        compile_s = time.perf_counter() - t0
        cached = bool(hits)
        t0 = time.perf_counter()
        fl = chunk_flops(traced.jaxpr, t_start)
        walk_s = time.perf_counter() - t0
        in_shardings = compiled.input_shardings[0][0]
        mem = compiled.memory_analysis()
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        # XLA counts the chunk's loop body (one step) once, each cond at its costliest
        # branch: scale its count by the schedule's real share of the matmul FLOPs.
        # Both analyses describe one device's program (its share of the seeds).
        n_dev = int(mesh.devices.size)
        xla_step = float(cost.get("flops", 0.0)) * n_dev
        # (the walker sees the shard_map body's per-device shapes, like XLA).
        actual = fl["actual"] * n_dev
        ratio = fl["actual"] / fl["xla"] if fl["xla"] else 1.0
        period = fl["period"]

    with exclusive():
        load_start = load_average()
        t = 0
        finite = True

        def run_chunk():
            nonlocal state, t, finite
            start = time.perf_counter()
            state, metrics = compiled(state, jnp.int32(t))
            jax.block_until_ready(metrics)
            wall = time.perf_counter() - start
            # The chunk returns zero-size leaves (empty MJX fields) replicated; the
            # compiled program wants its input layout back (a no-op for the rest).
            state = jax.device_put(state, in_shardings)
            finite = finite and all(
                bool(jnp.all(jnp.isfinite(v)))
                for v in jax.tree.leaves(metrics)
                if jnp.issubdtype(v.dtype, jnp.floating)
            )
            t += chunk_it
            return {"wall_s": wall}

        run_chunk()  # first execution: page-ins of the fresh buffers, not timed.
        warm_runs = []
        if t_learn >= t + chunk_it:
            room = (t_learn - t) // chunk_it
            tries = min(room, max_tries or 2 * repeats)
            warm_runs = timed_repeats(run_chunk, repeats, tries)
        t = max(t, t_start)
        learn_runs = timed_repeats(run_chunk, repeats, max_tries)
        load_end = load_average()

    learn = summarize(
        [r["wall_s"] for r in learn_runs], [r["disturbed"] for r in learn_runs]
    )
    warm = summarize(
        [r["wall_s"] for r in warm_runs], [r["disturbed"] for r in warm_runs]
    )
    steps_per_s = chunk_it / learn["median"]
    env_steps_per_s = steps_per_s * seeds * cfg.num_envs
    flops_per_step = xla_step * ratio
    mem_bytes = n_dev * (
        mem.argument_size_in_bytes
        + mem.output_size_in_bytes
        + mem.temp_size_in_bytes
        - mem.alias_size_in_bytes
    )
    return {
        "algo": algo,
        "env": env,
        "preset": preset,
        "seeds": seeds,
        "num_envs": cfg.num_envs,
        "devices": int(mesh.devices.size),
        "chunk_iterations": chunk_it,
        "learn_start": t_learn,
        "update_period": period,
        "setup_s": round(setup_s, 2),
        "init_s": round(init_s, 2),
        "flop_walk_s": round(walk_s, 2),
        "trace_s": round(trace_s, 2),
        "whole_periods": chunk_it % period == 0,
        "compile_s": round(compile_s, 2),
        "compile_cached": cached,
        "trainer_steps_per_s": steps_per_s,
        "env_steps_per_s": env_steps_per_s,
        "env_steps_per_s_per_seed": env_steps_per_s / seeds,
        "us_per_seed_step": 1e6 / (steps_per_s * seeds),
        "warmup_env_steps_per_s": (
            chunk_it * seeds * cfg.num_envs / warm["median"] if warm["median"] else None
        ),
        "update_share": (
            max(0.0, 1.0 - warm["median"] / learn["median"]) if warm["median"] else None
        ),
        "xla_flops_per_step": xla_step,
        "flops_per_step": flops_per_step,
        "matmul_flops_per_step": actual,
        "schedule_ratio": ratio,
        "flops_per_s": flops_per_step * steps_per_s,
        "xla_bytes": mem_bytes,
        "xla_bytes_per_seed": mem_bytes / seeds,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "learn": learn,
        "warmup": warm,
        "learn_runs": learn_runs,
        "other_load": [r["other_load"] for r in learn_runs],
        "load_average": [load_start, load_end],
        "finite": finite,
    }


def td3_update_speed(seeds: int, n: int = 200, repeats: int = 5) -> dict:
    """TD3's update alone and replay sampling alone, vmapped over `seeds`, on fixed
    data in one jitted scan of `n` (no env, no trainer loop): microseconds per
    seed-update, and the update's FLOP/s (its average matmul FLOPs, actor every
    `policy_delay`-th update, from `chunk_flops`). Separates an update's own cost
    from what the trainer step adds around it."""
    import jax
    import jax.numpy as jnp

    from shrl_jax import replay
    from shrl_jax.algos.td3 import TD3, TD3Config, Transition

    cfg = TD3Config()
    obs_dim, act_dim, b = 8, 2, cfg.batch_size
    algo = TD3(cfg, obs_dim, act_dim)
    keys = jax.random.split(jax.random.key(0), seeds)
    state = jax.vmap(algo.init)(keys)

    def fake(k):
        k1, k2 = jax.random.split(k)
        o = jax.random.normal(k1, (b, obs_dim))
        a = jax.random.uniform(k2, (b, act_dim), minval=-1.0, maxval=1.0)
        return Transition(o, a, jnp.zeros(b), o, jnp.zeros(b))

    batch = jax.vmap(fake)(keys)
    one = Transition(
        jnp.zeros(obs_dim),
        jnp.zeros(act_dim),
        jnp.zeros(()),
        jnp.zeros(obs_dim),
        jnp.zeros(()),
    )
    buffer = jax.vmap(lambda _: replay.init(one, cfg.buffer_size))(keys)

    def updates(state, key):
        def body(carry, i):
            state, key = carry
            key, k = jax.random.split(key)
            state, m = jax.vmap(
                lambda s, bb, kk: algo.update(s, bb, kk, i % cfg.policy_delay == 0)
            )(state, batch, jax.random.split(k, seeds))
            return (state, key), m["loss/critic"]

        return jax.lax.scan(body, (state, key), jnp.arange(n))

    def samples(buffer, key):
        def body(key, _):
            key, k = jax.random.split(key)
            got = jax.vmap(lambda bb, kk: replay.sample(bb, kk, b))(
                buffer, jax.random.split(k, seeds)
            )
            return key, got.obs.sum()

        return jax.lax.scan(body, key, jnp.arange(n))

    out = {"seeds": seeds}
    for name, f, arg in (("update", updates, state), ("sample", samples, buffer)):
        traced = jax.jit(f).trace(arg, jax.random.key(1))
        run = traced.lower().compile()
        jax.block_until_ready(run(arg, jax.random.key(1)))

        def once():
            t0 = time.perf_counter()
            jax.block_until_ready(run(arg, jax.random.key(1)))
            return {"wall_s": time.perf_counter() - t0}

        runs = timed_repeats(once, repeats)
        s = summarize([r["wall_s"] for r in runs], [r["disturbed"] for r in runs])
        out[f"{name}_us"] = 1e6 * s["median"] / (n * seeds)
        out[f"{name}_flagged"] = s["flagged"]
        if name == "update":
            # Matmul FLOPs of the n updates (the walker follows i % policy_delay).
            out["update_flops"] = chunk_flops_scan(traced.jaxpr) / (n * seeds)
    out["update_flops_per_s"] = out["update_flops"] / (out["update_us"] * 1e-6)
    return out


def main(argv: list[str]) -> int:
    """`python -m experiments.bench.trainer_speed ALGO ENV SEEDS [REPEATS CHUNK_ENV_STEPS
    MAX_TRIES]`: one JSON line of `trainer_speed` (the benchmark runs this pinned, one
    per process; MAX_TRIES 0: up to twice REPEATS when repeats are disturbed)."""
    import json

    die_with_parent()
    algo, env, seeds = argv[0], argv[1], int(argv[2])
    repeats = int(argv[3]) if len(argv) > 3 else 3
    chunk = int(argv[4]) if len(argv) > 4 else 2000
    tries = int(argv[5]) if len(argv) > 5 else 0
    row = trainer_speed(
        algo,
        env,
        seeds,
        repeats=repeats,
        chunk_env_steps=chunk,
        max_tries=tries or None,
    )
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    import sys

    sys.exit(main(sys.argv[1:]))
