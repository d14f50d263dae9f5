"""Times the cost-model pipeline per task: data collection and training, cold.

    python -m experiments.bench cost_models [quick=true]    (writes BENCHMARKS.md's section)
    python -m experiments.bench.cost_models [env=all] [preset=original] [repeats=3]
        [samples=500000] [num_envs=1000] [epochs=10]   (every experiments.cost_model option)

Per task: the collector's compile time, the time and env steps/s of collecting `samples`
uniform-random-action transitions, and the compile and run time of the jitted training loop
(epochs x samples/batch_size Adam steps); runs are medians of `repeats`, compiles are cold
(the section gives each task a fresh process and an empty compilation cache).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time

from envs_mjx import ENV_NAMES as ENVS

OWN = {"repeats": 3, "json": False}
OWN_DOCS = {
    "repeats": "timed runs of the collection and of the training (their median is shown)",
    "json": "true: one JSON line per task (what the BENCHMARKS.md section reads)",
}
QUICK = {"samples": 100_000, "epochs": 2, "repeats": 2}
"""`quick=true`: fewer samples, epochs and repeats."""


def parse(argv: list[str]):
    """(own options, CostModelConfig): `experiments.cost_model`'s options (every
    CostModelConfig field) and `repeats`, here with env=all by default."""
    from experiments import cost_model

    return cost_model.parse(["env=all", *argv], OWN, OWN_DOCS)


def bench(name: str, preset: str, config, repeats: int) -> dict:
    """The timings of one task's pipeline in this process (medians over `repeats`)."""
    import jax

    from shrl_jax.safety import cost_data, cost_model, cost_training

    collector = cost_data.collector_for(name, preset, config.num_envs, config.chunk_steps)
    model = cost_model.CostModel.for_env(config, collector.env)
    k_data, k_train = jax.random.split(jax.random.key(config.seed))
    collect = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        data = collector.sample(k_data, config.samples)
        collect.append(time.perf_counter() - t0)
    data = cost_model.Transition(data.obs, data.action, data.c, data.c_next, None, None)
    t0 = time.perf_counter()
    train = jax.jit(cost_training.make_train(config, model)).lower(k_train, data).compile()
    train_compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(train(k_train, data))
        runs.append(time.perf_counter() - t0)
    collect_s, train_s = statistics.median(collect), statistics.median(runs)
    return {
        "env": name,
        "collect_compile_s": collector.compile_s,
        "collect_s": collect_s,
        "steps_per_s": config.samples / collect_s,
        "train_compile_s": train_compile_s,
        "train_s": train_s,
        "adam_steps": config.epochs * config.steps_per_epoch,
        "repeats": repeats,
    }


def bench_cost_models(quick: bool) -> str:
    """BENCHMARKS.md's section: every task in a fresh process pinned to one core, with an
    empty compilation cache (the compile times are what a first run pays)."""
    from experiments.bench.report import cores, machine_stamp, run_json

    words = [f"{k}={v}" for k, v in QUICK.items()] if quick else []
    rows = []
    for name in ENVS:
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
            cmd = ["taskset", "-c", str(cores()[0]), sys.executable, "-m",
                   "experiments.bench.cost_models", f"env={name}", "json=true", *words]
            r = run_json(cmd, env, 3600)
        if "error" in r:
            raise RuntimeError(f"cost-model benchmark of {name} failed: {r['error']}")
        rows.append(_row(r))
        print(rows[-1], flush=True)
    _, config = parse(words)
    cmd = "python -m experiments.bench cost_models" + (" quick=true" if quick else "")
    return (
        f"### Cost-model pipeline\n\nCommand: `{cmd}` (preset original; "
        f"{config.samples:,} uniform-random-action transitions from {config.num_envs:,} "
        f"envs, then {config.epochs} epochs of minibatches of {config.batch_size}; one "
        "core; each task in a fresh process with an empty compilation cache; runs are "
        f"medians of {QUICK['repeats'] if quick else OWN['repeats']})\n\n"
        f"Machine: {machine_stamp()}\n\n"
        "| task | collect compile s | collect s | env steps/s | train compile s | "
        "train s | Adam steps/s |\n"
        "|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )


def _row(r: dict) -> str:
    return (f"| {r['env']} | {r['collect_compile_s']:.1f} | {r['collect_s']:.1f} | "
            f"{r['steps_per_s']:,.0f} | {r['train_compile_s']:.1f} | {r['train_s']:.1f} | "
            f"{r['adam_steps'] / r['train_s']:,.0f} |")


def main(argv: list[str]) -> int:
    cfg, config = parse(argv)
    names = ENVS if cfg["env"] == "all" else (cfg["env"],)
    if not cfg["json"]:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"cost-model pipeline, preset={cfg['preset']}, {config.samples:,} samples "
              f"from {config.num_envs} envs, {config.epochs} epochs of batch "
              f"{config.batch_size}, medians of {cfg['repeats']} (load average {load:.2f})")
        print("| task | collect compile s | collect s | env steps/s | train compile s | "
              "train s | Adam steps/s |")
    for name in names:
        r = bench(name, cfg["preset"], config, cfg["repeats"])
        print(json.dumps(r) if cfg["json"] else _row(r), flush=True)
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
