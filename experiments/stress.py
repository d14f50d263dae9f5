"""Stress test for XLA CPU hangs: many short vmapped MJX rollouts and trainer chunks.

    python -m experiments.stress [runs=20] [reps=10] [pin=true] [parallel=2] [task=ball_run]
                                 [workload=mixed]

`workload=rollout` executes a batched random-action rollout, `trainer` a chunk of the
TD3 trainer (env stepping, replay and updates of 4 vmapped seeds), `mixed` alternates
the two between processes (the default).

Each run is a new Python process that compiles (from the persistent cache) and executes a
batched rollout `reps` times, each execution under the watchdog (shrl_jax.watchdog); the
figure is hangs per runs x reps executions. (Tracing MJX costs ~20 s per process here, so
fresh processes for every execution would make 200 executions take over an hour.) `pin=true` is the project's default set-up:
every process pinned to one core, `parallel` of them side by side (one per core). `pin=false`
runs them unpinned, for comparison. Reports runs, hangs (watchdog or timeout), errors.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

from experiments.cli import parse_overrides

DEFAULTS = {"runs": 20, "reps": 10, "pin": True, "parallel": 2, "task": "ball_run", "batch": 256,
            "steps": 200, "timeout": 900, "record": False, "workload": "mixed"}
WORKLOADS = ("rollout", "trainer", "mixed")
DOCS = {
    "runs": "number of fresh processes to run",
    "reps": "rollout executions per process, each under the watchdog",
    "pin": "pin each process to one core (the project's default set-up)",
    "parallel": "processes side by side",
    "task": "env to roll out",
    "batch": "envs per rollout",
    "steps": "env steps per rollout execution",
    "timeout": "seconds after which a process counts as hung",
    "record": "write the result into BENCHMARKS.md",
    "workload": "what each execution runs: rollout, trainer (a TD3 trainer chunk) or mixed",
}


def _trainer_program(task: str, steps: int):
    """A compiled TD3 trainer chunk of 4 seeds x 4 envs, with its first state."""
    import jax

    from shrl_jax.runner import sharded_chunk, seed_mesh
    from shrl_jax.td3 import TD3Config
    from shrl_jax.trainer import RunConfig, make_env, make_train, seed_keys

    cfg = RunConfig(env=task, seeds=4, num_envs=4, steps=4 * steps * 100, chunk_steps=4 * steps,
                    td3=TD3Config(warmup_steps=64, batch_size=128))
    trainer = make_train(cfg, make_env(cfg))
    chunk = sharded_chunk(trainer, seed_mesh(cfg.seeds))
    state = jax.jit(jax.vmap(trainer.init))(seed_keys(cfg))
    return chunk, state


def _once_trainer(task: str, steps: int, reps: int) -> None:
    import jax
    import jax.numpy as jnp

    from shrl_jax.watchdog import Watchdog

    dog = Watchdog(first_deadline_s=60, factor=20, min_deadline_s=30)
    with dog.guard("compile", deadline_s=600):
        chunk, state = _trainer_program(task, steps)
        compiled = chunk.lower(state, jnp.int32(0)).compile()
    for i in range(reps):
        with dog.guard(f"trainer chunk {i}"):
            state, m = compiled(state, jnp.int32(i * steps))
            jax.block_until_ready(m)


def _once(task: str, batch: int, steps: int, reps: int) -> None:
    import jax

    import envs_mjx
    from envs_mjx.wrappers import wrap_for_training
    from shrl_jax.watchdog import Watchdog

    venv = wrap_for_training(envs_mjx.make(task))

    @jax.jit
    def rollout(state, key):
        def body(state, k):
            a = jax.random.uniform(k, (batch, 2), minval=-1, maxval=1)
            state = venv.step(state, a)
            return state, state.reward.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    # Compilation (slow on a busy machine) is guarded apart from execution, so that only a
    # stalled execution counts as a hang.
    dog = Watchdog(first_deadline_s=60, factor=20, min_deadline_s=30)
    with dog.guard("reset", deadline_s=600):
        state = jax.block_until_ready(
            jax.jit(venv.reset)(jax.random.split(jax.random.key(os.getpid()), batch))
        )
    with dog.guard("compile", deadline_s=600):
        compiled = rollout.lower(state, jax.random.key(0)).compile()
    for i in range(reps):
        with dog.guard(f"rollout {i}"):
            state, r = compiled(state, jax.random.key(i))
            jax.block_until_ready(r)


def main(argv: list[str]) -> int:
    if argv[:1] == ["_once"]:
        _once(argv[1], int(argv[2]), int(argv[3]), int(argv[4]))
        return 0
    if argv[:1] == ["_once_trainer"]:
        _once_trainer(argv[1], int(argv[3]), int(argv[4]))
        return 0
    cfg = parse_overrides(argv, DEFAULTS, DOCS)
    if cfg["workload"] not in WORKLOADS:
        raise SystemExit(f"error: unknown workload {cfg['workload']!r}; valid: "
                         f"{', '.join(WORKLOADS)}")
    cores = sorted(os.sched_getaffinity(0))
    running: list[tuple[subprocess.Popen, float]] = []
    counts = {"ok": 0, "hang": 0, "error": 0}
    started, t0 = 0, time.time()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    while started < cfg["runs"] or running:
        while started < cfg["runs"] and len(running) < cfg["parallel"]:
            kind = cfg["workload"]
            if kind == "mixed":
                kind = ("rollout", "trainer")[started % 2]
            entry = "_once" if kind == "rollout" else "_once_trainer"
            # A trainer chunk runs 1/4 of the rollout's steps (its updates dominate).
            steps = cfg["steps"] if kind == "rollout" else max(1, cfg["steps"] // 4)
            cmd = [sys.executable, "-m", "experiments.stress", entry, cfg["task"],
                   str(cfg["batch"]), str(steps), str(cfg["reps"])]
            if cfg["pin"]:
                cmd = ["taskset", "-c", str(cores[started % len(cores)]), *cmd]
            running.append((subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                                             stderr=subprocess.PIPE, text=True), time.time()))
            started += 1
        time.sleep(0.2)
        for proc, start in list(running):
            if proc.poll() is None and time.time() - start > cfg["timeout"]:
                proc.kill()
                proc.wait()
                counts["hang"] += 1
                running.remove((proc, start))
            elif proc.poll() is not None:
                from shrl_jax.watchdog import HANG_EXIT_CODE

                kind = {0: "ok", HANG_EXIT_CODE: "hang"}.get(proc.returncode, "error")
                counts[kind] += 1
                if kind == "error":
                    print(proc.stderr.read()[-2000:], file=sys.stderr)
                running.remove((proc, start))
    elapsed = time.time() - t0
    what = {"rollout": "rollout", "trainer": "TD3 trainer chunk",
            "mixed": "rollout or TD3 trainer chunk (alternating by process)"}[cfg["workload"]]
    line = (f"{cfg['runs']} processes x {cfg['reps']} executions of a {cfg['task']} {what} "
            f"(rollout batch {cfg['batch']}, {cfg['steps']} steps; pin={cfg['pin']}, "
            f"parallel={cfg['parallel']}): {counts['ok']} processes ok, {counts['hang']} hung, "
            f"{counts['error']} failed, in {elapsed:.0f} s")
    print("stress: " + line)
    if cfg["record"]:
        from experiments.bench import machine_stamp, write_section

        args = " ".join(argv)
        section = "stress" if cfg["pin"] else "stress-unpinned"
        setup = "pinned, the default" if cfg["pin"] else "unpinned, for comparison"
        write_section(section, f"### Hang stress test ({setup})\n\nCommand: `python -m experiments.stress "
                      f"{args}`\n\nMachine: {machine_stamp()}\n\nResult: {line}\n")
    return 0 if counts["hang"] == 0 and counts["error"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
