"""Times the cost-model pipeline per task: data collection and training, no cache.

    python -m experiments.bench.cost_models [env=all] [preset=original] [samples=500000]
        [num_envs=1000] [epochs=10]   (every experiments.cost_model option; help lists them)

Prints, per task: the collector's compile time, the time and env steps/s of collecting
`samples` uniform-random-action transitions (compiled, steady state), and the compile
and run time of the jitted training loop (epochs x samples/512 Adam steps).
For one-core figures run it under `taskset -c 0`; on a shared machine the figures vary
with the load, so give the load average with them.
"""

from __future__ import annotations

import os
import sys
import time

from envs_mjx import ENV_NAMES as ENVS

def parse(argv: list[str]):
    """(own options, CostModelConfig): `experiments.cost_model`'s options (every
    CostModelConfig field), here with env=all by default."""
    from experiments import cost_model

    return cost_model.parse(["env=all", *argv])


def bench(name: str, preset: str, config) -> dict:
    import jax

    from shrl_jax.safety import cost_data, cost_model, cost_training

    collector = cost_data.collector_for(name, preset, config.num_envs, config.chunk_steps)
    env = collector.env
    model = cost_model.CostModel.for_env(config, env)
    k_data, k_train = jax.random.split(jax.random.key(config.seed))
    t0 = time.perf_counter()
    data = collector.sample(k_data, config.samples)
    collect_s = time.perf_counter() - t0
    data = cost_model.Transition(data.obs, data.action, data.c, data.c_next, None, None)
    t0 = time.perf_counter()
    train = jax.jit(cost_training.make_train(config, model)).lower(k_train, data).compile()
    train_compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(train(k_train, data))
    train_s = time.perf_counter() - t0
    return {
        "collect_compile_s": collector.compile_s,
        "collect_s": collect_s,
        "steps_per_s": config.samples / collect_s,
        "train_compile_s": train_compile_s,
        "train_s": train_s,
        "adam_steps": config.epochs * config.steps_per_epoch,
    }


def main(argv: list[str]) -> int:
    cfg, config = parse(argv)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"cost-model pipeline, preset={cfg['preset']}, {config.samples:,} samples from "
        f"{config.num_envs} envs, {config.epochs} epochs of batch {config.batch_size} "
        f"(load average {load:.2f})"
    )
    print(
        f"{'task':12s} {'collect compile':>15s} {'collect':>9s} {'env steps/s':>12s} "
        f"{'train compile':>14s} {'train':>8s} {'Adam steps/s':>13s}"
    )
    names = ENVS if cfg["env"] == "all" else (cfg["env"],)
    for name in names:
        r = bench(name, cfg["preset"], config)
        print(
            f"{name:12s} {r['collect_compile_s']:13.1f} s {r['collect_s']:7.1f} s "
            f"{r['steps_per_s']:12,.0f} {r['train_compile_s']:12.1f} s "
            f"{r['train_s']:6.1f} s "
            f"{r['adam_steps'] / r['train_s']:13,.0f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
