"""Hang reproducer and matrix: many unpinned batched MJX rollouts and trainer chunks.

    python -m experiments.stress [runs=10] [reps=10] [config=shipped] [task=car_run]
                                 [batch=1024] [steps=100] [workload=rollout] [pin=false]
    python -m experiments.stress matrix=true [runs=10] [reps=10] [record=true]

Each run is a new Python process that resets `batch` envs, compiles (from the persistent
cache) and executes `reps` rollouts of `steps` steps (or TD3 trainer chunks), each guarded by
the watchdog (shrl_jax.watchdog); `parallel` processes run side by side, unpinned by default
(a user's set-up). A process that stops making progress counts as one hang. `config` picks
the XLA set-up under test (CONFIGS): `shipped` is the package's own (LAPACK-free linear
algebra, envs_mjx._runtime); the others keep jaxlib's LAPACK kernels (`SHRL_LAPACK=1`) and add
one public lead each. `matrix=true` runs every configuration and writes one table.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

from experiments.cli import parse_overrides

_LAPACK = {"SHRL_LAPACK": "1"}
# name -> (environment of the child process, what it tests)
CONFIGS = {
    "lapack": (_LAPACK, "jaxlib 0.10.2 as shipped (LAPACK custom calls)"),
    "no_ynn": ({**_LAPACK, "XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type="},
               "YNN fusions off (jax-ml/jax#39257)"),
    "eigen_1thread": ({**_LAPACK, "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false"},
                      "--xla_cpu_multi_thread_eigen=false (PyAutoFit#1530)"),
    "sync_dispatch": ({**_LAPACK, "JAX_CPU_ENABLE_ASYNC_DISPATCH": "false"},
                      "jax_cpu_enable_async_dispatch=False (jax-ml/jax#25861)"),
    "all_three": ({**_LAPACK, "JAX_CPU_ENABLE_ASYNC_DISPATCH": "false",
                   "XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type= "
                                "--xla_cpu_multi_thread_eigen=false"},
                  "the three leads together"),
    "shipped": ({}, "LAPACK-free Cholesky / triangular solve / LU (envs_mjx._runtime)"),
}
DEFAULTS = {"runs": 10, "reps": 10, "pin": False, "parallel": 2, "task": "car_run",
            "batch": 1024, "steps": 100, "timeout": 900, "record": False,
            "workload": "rollout", "config": "shipped", "matrix": False, "max_hangs": 3}
WORKLOADS = ("rollout", "trainer", "mixed")
DOCS = {
    "runs": "number of fresh processes to run",
    "reps": "executions per process, each under the watchdog",
    "pin": "pin each process to one core (the old workaround)",
    "parallel": "processes side by side",
    "task": "env to roll out",
    "batch": "envs per rollout",
    "steps": "env steps per rollout execution",
    "timeout": "seconds after which a process counts as hung",
    "record": "write the result into BENCHMARKS.md",
    "workload": "what each execution runs: rollout, trainer (a TD3 trainer chunk) or mixed",
    "config": f"XLA set-up: {', '.join(CONFIGS)}",
    "matrix": "run every config in turn and write one table",
    "max_hangs": "stop a config after this many hung processes (it is no cure)",
}


def _trainer_program(task: str, steps: int):
    """A compiled TD3 trainer chunk of 4 seeds x 4 envs, with its first state."""
    import jax

    from shrl_jax.algos.td3 import TD3Config
    from shrl_jax.registry import RunConfig, make_env, make_train, seed_keys
    from shrl_jax.sharding import seed_mesh, sharded_chunk

    cfg = RunConfig(env=task, seeds=4, num_envs=4, steps=4 * steps * 100, chunk_steps=4 * steps,
                    td3=TD3Config(warmup_steps=64, batch_size=128))
    trainer = make_train(cfg, make_env(cfg))
    chunk = sharded_chunk(trainer, seed_mesh(cfg.seeds))
    state = jax.jit(jax.vmap(trainer.init))(seed_keys(cfg))
    return chunk, state, 4 * 4 * steps


def _rollout_program(task: str, batch: int, steps: int, dog):
    import jax

    import envs_mjx
    from envs_mjx.wrappers import random_rollout, wrap_for_training

    venv = wrap_for_training(envs_mjx.make(task))
    rollout = random_rollout(venv, batch, steps)

    with dog.guard("reset", deadline_s=180):
        state = jax.block_until_ready(
            jax.jit(venv.reset)(jax.random.split(jax.random.key(os.getpid()), batch))
        )
    print("done reset", flush=True)
    return rollout, state, batch * steps


def _child(kind: str, task: str, batch: int, steps: int, reps: int) -> None:
    """One process: prints `done ...` per finished execution, then its median speed."""
    import jax
    import jax.numpy as jnp

    from shrl_jax.watchdog import Watchdog

    # Compilation (slow on a busy machine) is guarded apart from execution.
    dog = Watchdog(first_deadline_s=60, factor=20, min_deadline_s=30)
    if kind == "rollout":
        program, state, env_steps = _rollout_program(task, batch, steps, dog)
        args = lambda i: (state, jax.random.key(i))  # noqa: E731
    else:
        program, state, env_steps = _trainer_program(task, steps)
        args = lambda i: (state, jnp.int32(i * steps))  # noqa: E731
    with dog.guard("compile", deadline_s=600):
        compiled = program.lower(*args(0)).compile()
    times = []
    for i in range(reps):
        with dog.guard(f"{kind} {i}"):
            t = time.perf_counter()
            state, out = compiled(*args(i))
            jax.block_until_ready(out)
            times.append(time.perf_counter() - t)
        print(f"done {kind} {i}", flush=True)
    print(f"speed {env_steps / statistics.median(times):.1f}", flush=True)


def run_config(cfg: dict, config: str) -> dict:
    """Runs cfg['runs'] processes under one configuration; counts executions and hangs."""
    from shrl_jax.watchdog import HANG_EXIT_CODE

    cores = sorted(os.sched_getaffinity(0))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    for key in ("SHRL_LAPACK", "XLA_FLAGS", "JAX_CPU_ENABLE_ASYNC_DISPATCH"):
        env.pop(key, None)
    env.update(CONFIGS[config][0])
    running: list[tuple[subprocess.Popen, object, float, str]] = []
    out = {"config": config, "ok": 0, "hang": 0, "error": 0, "executions": 0,
           "speed": {"rollout": [], "trainer": []}}
    started, t0 = 0, time.time()

    def finish(proc, err, kind, status):
        # stdout holds a few short lines; stderr went to a file, so that a chatty child can
        # never fill a pipe and stall as if it hung.
        text = proc.stdout.read()
        out["executions"] += text.count("done ")
        for line in text.splitlines():
            if line.startswith("speed "):
                out["speed"][kind].append(float(line.split()[1]))
        out[status] += 1
        err.seek(0)
        if status == "error":
            print(err.read().decode(errors="replace")[-2000:], file=sys.stderr)
        err.close()

    while (started < cfg["runs"] and out["hang"] < cfg["max_hangs"]) or running:
        while (started < cfg["runs"] and out["hang"] < cfg["max_hangs"]
               and len(running) < cfg["parallel"]):
            kind = cfg["workload"]
            if kind == "mixed":
                kind = ("rollout", "trainer")[started % 2]
            # A trainer chunk runs 1/4 of the rollout's steps (its updates dominate).
            steps = cfg["steps"] if kind == "rollout" else max(1, cfg["steps"] // 4)
            cmd = [sys.executable, "-m", "experiments.stress", "_child", kind, cfg["task"],
                   str(cfg["batch"]), str(steps), str(cfg["reps"])]
            if cfg["pin"]:
                cmd = ["taskset", "-c", str(cores[started % len(cores)]), *cmd]
            err = tempfile.TemporaryFile()
            proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=err, text=True)
            running.append((proc, err, time.time(), kind))
            started += 1
        time.sleep(0.2)
        for item in list(running):
            proc, err, start, kind = item
            if proc.poll() is None and time.time() - start > cfg["timeout"]:
                proc.kill()
                proc.wait()
                finish(proc, err, kind, "hang")
                running.remove(item)
            elif proc.poll() is not None:
                finish(proc, err, kind, {0: "ok", HANG_EXIT_CODE: "hang"}.get(proc.returncode,
                                                                         "error"))
                running.remove(item)
    out["started"], out["elapsed_s"] = started, time.time() - t0
    return out


def _speed(values: list[float]) -> str:
    return f"{statistics.median(values):,.0f}" if values else "-"


def main(argv: list[str]) -> int:
    if argv[:1] == ["_child"]:
        _child(argv[1], argv[2], int(argv[3]), int(argv[4]), int(argv[5]))
        return 0
    cfg = parse_overrides(argv, DEFAULTS, DOCS,
                          choices={"workload": WORKLOADS, "config": tuple(CONFIGS)})
    configs = list(CONFIGS) if cfg["matrix"] else [cfg["config"]]
    what = {"rollout": "rollout", "trainer": "TD3 trainer chunk (4 seeds x 4 envs)",
            "mixed": "rollout or TD3 trainer chunk (alternating by process)"}[cfg["workload"]]
    setup = (f"{cfg['runs']} processes x (reset + {cfg['reps']} executions) of a {cfg['task']} "
             f"{what}, batch {cfg['batch']}, {cfg['steps']} steps; "
             f"{'pinned' if cfg['pin'] else 'unpinned'}, {cfg['parallel']} processes at a time; "
             f"a config stops after {cfg['max_hangs']} hung processes")
    rows = []
    for config in configs:
        r = run_config(cfg, config)
        rows.append(r)
        print(f"stress: {config}: {r['hang']} of {r['started']} processes hung, "
              f"{r['error']} failed, {r['executions']} executions finished, rollout "
              f"{_speed(r['speed']['rollout'])} env steps/s per process, trainer "
              f"{_speed(r['speed']['trainer'])}, in {r['elapsed_s']:.0f} s", flush=True)
    if cfg["record"]:
        from experiments.bench.report import machine_stamp, write_section

        lines = [
            f"### {'Hang matrix' if cfg['matrix'] else 'Hang stress test: ' + cfg['config']} "
            f"({'pinned' if cfg['pin'] else 'unpinned'})",
            "", f"Command: `python -m experiments.stress {' '.join(argv)}`", "",
            f"Machine: {machine_stamp()}", "", f"Set-up: {setup}.", "",
            "| config | what | processes hung | executions finished | failed "
            "| rollout env steps/s per process (median) | trainer env steps/s | wall s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['config']} | {CONFIGS[r['config']][1]} | {r['hang']} / {r['started']} "
                f"| {r['executions']} | {r['error']} | {_speed(r['speed']['rollout'])} "
                f"| {_speed(r['speed']['trainer'])} | {r['elapsed_s']:.0f} |")
        name = "stress-matrix" if cfg["matrix"] else f"stress-{cfg['config']}"
        write_section(name, "\n".join(lines) + "\n")
    return 0 if all(r["hang"] == 0 and r["error"] == 0 for r in rows) else 1


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
