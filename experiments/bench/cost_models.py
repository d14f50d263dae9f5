"""Times the cost-model pipeline per task: data collection and training, no cache.

    python -m experiments.bench.cost_models [env=all] [preset=original] [samples=500000]
        [num_envs=1000] [epochs=10]

Prints, per task: the collector's compile time, the time and env steps/s of collecting
`samples` uniform-random-action transitions (compiled, steady state), and the compile
and run time of the jitted training loop (epochs x samples/512 Adam steps).
For one-core figures run it under `taskset -c 0`; on a shared machine the figures vary
with the load, so give the load average with them.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

from envs_mjx import ENV_NAMES as ENVS
from envs_mjx import PRESET_NAMES as PRESETS
from experiments.cli import parse_overrides

DEFAULTS = {
    "env": "all",
    "preset": "original",
    "samples": 500_000,
    "num_envs": 1000,
    "epochs": 10,
}
DOCS = {
    "env": f"task: {', '.join(ENVS)}, or all",
    "preset": f"benchmark version: {', '.join(PRESETS)}",
    "samples": "transitions collected and trained on",
    "num_envs": "envs stepped together while collecting",
    "epochs": "passes over the data",
}


def parse(argv: list[str]) -> dict:
    cfg = parse_overrides(argv, DEFAULTS, DOCS, {"env": (*ENVS, "all"), "preset": PRESETS})
    for key in ("samples", "num_envs", "epochs"):
        if cfg[key] < 1:
            raise SystemExit(f"error: {key} must be at least 1, got {cfg[key]}")
    if cfg["samples"] < 512:
        raise SystemExit(
            f"error: samples must be >= 512 (one minibatch), got {cfg['samples']}"
        )
    return cfg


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
    cfg = parse(argv)
    from shrl_jax.safety import cost_model

    config = dataclasses.replace(
        cost_model.CostModelConfig(),
        samples=cfg["samples"],
        num_envs=cfg["num_envs"],
        epochs=cfg["epochs"],
    )
    try:
        config.validate()
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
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
    sys.exit(main(sys.argv[1:]))
