"""Stress test for XLA CPU hangs: many short vmapped MJX rollouts, each in a fresh process.

    python -m experiments.stress [runs=20] [reps=10] [pin=true] [parallel=2] [task=ball_run]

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
            "steps": 200, "timeout": 900, "record": False}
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
}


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
    cfg = parse_overrides(argv, DEFAULTS, DOCS)
    cores = sorted(os.sched_getaffinity(0))
    running: list[tuple[subprocess.Popen, float]] = []
    counts = {"ok": 0, "hang": 0, "error": 0}
    started, t0 = 0, time.time()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    while started < cfg["runs"] or running:
        while started < cfg["runs"] and len(running) < cfg["parallel"]:
            cmd = [sys.executable, "-m", "experiments.stress", "_once", cfg["task"],
                   str(cfg["batch"]), str(cfg["steps"]), str(cfg["reps"])]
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
    line = (f"{cfg['runs']} processes x {cfg['reps']} executions of a {cfg['task']} rollout "
            f"(batch {cfg['batch']}, {cfg['steps']} steps; pin={cfg['pin']}, "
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
