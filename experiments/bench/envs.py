"""Env throughput: env steps/s of each task, on both physics backends (MuJoCo C through
`mujoco.batch`, MJX), against the pybullet reference and plain MuJoCo C.

Preset bsg14 (the only version the reference package ships), batch 1, 256, 1024 and 4096
(quick: 1024), uniformly random actions, every substep, restarts included. The batch is
split over one worker process per core, each on its own core; the table gives the sum
and the rate per core.
Beside it, in the same run: the pybullet reference (one env, if `make reference`
installed it) and plain MuJoCo C stepping the same MJCF in a single-thread loop. Figures
are medians of several timed repeats.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from experiments.bench.report import ROOT, machine_stamp
from experiments.bench.report import cores as usable_cores
from experiments.reference_env import TASK_IDS as REFERENCE_IDS

BACKEND_LABELS = {"mujoco": "MuJoCo C (default on CPU)", "mjx": "MJX"}


def _worker(task: str, backend: str, batch: int, steps: int, repeats: int) -> dict:
    """Times a jitted rollout of `batch` envs in this process."""
    import jax
    import jax.numpy as jnp

    import envs_mjx
    from envs_mjx.wrappers import random_rollout, wrap_for_training

    env = envs_mjx.make(task, preset="bsg14", backend=backend)
    venv = wrap_for_training(env)
    rollout = random_rollout(venv, batch, steps)

    state = jax.jit(venv.reset)(jax.random.split(jax.random.key(0), batch))
    t0 = time.perf_counter()
    state, r = rollout(state, jax.random.key(1))
    jax.block_until_ready(r)
    compile_s = time.perf_counter() - t0
    _barrier()
    rates = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state, r = rollout(state, jax.random.key(2 + i))
        jax.block_until_ready(r)
        rates.append(batch * steps / (time.perf_counter() - t0))
    finite = bool(jnp.all(jnp.isfinite(state.obs)))
    return {"rates": rates, "compile_s": compile_s, "finite": finite}


def _barrier(timeout: float = 600.0) -> None:
    """Waits until every sibling worker has compiled, so timed repeats run side by side."""
    directory, count = os.environ.get("SHRL_BENCH_BARRIER"), int(os.environ.get("SHRL_BENCH_N", 1))
    if not directory:
        return
    Path(directory, str(os.getpid())).touch()
    deadline = time.time() + timeout
    while len(os.listdir(directory)) < count and time.time() < deadline:
        time.sleep(0.05)


def batched_speed(task: str, backend: str, batch: int, steps: int, repeats: int) -> dict:
    """Env steps/s summed over one pinned worker per core (batch split between them)."""
    cores = usable_cores()[: max(1, min(len(usable_cores()), batch))]
    per = batch // len(cores)
    import tempfile

    barrier = tempfile.mkdtemp(prefix="shrl-bench-")
    env = {**os.environ, "SHRL_BENCH_BARRIER": barrier, "SHRL_BENCH_N": str(len(cores))}
    procs = []
    for core in cores:
        cmd = ["taskset", "-c", str(core), sys.executable, "-m", "experiments.bench.envs", "_worker",
               task, backend, str(per), str(steps), str(repeats)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env))
    results = []
    for p in procs:
        out, _ = p.communicate(timeout=1800)
        if p.returncode != 0:
            raise RuntimeError(f"benchmark worker for {task} ({backend}) batch {per} failed")
        results.append(json.loads(out.strip().splitlines()[-1]))
    # Workers run side by side: sum their per-repeat rates, then take the median.
    summed = [sum(r["rates"][i] for r in results) for i in range(repeats)]
    return {
        "steps_per_s": statistics.median(summed),
        "compile_s": max(r["compile_s"] for r in results),
        "workers": len(cores),
        "finite": all(r["finite"] for r in results),
    }


def mujoco_c_speed(task: str, steps: int, repeats: int) -> float:
    """One env in plain MuJoCo C (python bindings), same MJCF, substeps and random controls."""
    import mujoco
    import numpy as np

    import envs_mjx

    env = envs_mjx.make(task, preset="bsg14")
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(repeats):
        mujoco.mj_resetData(m, d)
        actions = rng.uniform(-1, 1, (steps, 2))
        t0 = time.perf_counter()
        for t in range(steps):
            if m.nu:
                d.ctrl[:] = [0.5 * actions[t, 1]] * 2 + [actions[t, 0]] * 4
            else:
                d.xfrc_applied[1, :2] = 3.5 * actions[t]
            for _ in range(env.n_substeps):
                mujoco.mj_step(m, d)
            if (t + 1) % env.episode_length == 0:
                mujoco.mj_resetData(m, d)
        rates.append(steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def reference_speed(task: str, steps: int, repeats: int) -> float | None:
    """The pybullet reference's env steps/s on `task`'s counterpart (None: the reference
    is not installed, or the task has none: `experiments.reference_env.TASK_IDS`)."""
    if task not in REFERENCE_IDS:
        return None
    try:
        from experiments import reference_env

        return statistics.median(
            reference_env.measure_speed(REFERENCE_IDS[task], steps) for _ in range(repeats)
        )
    except ImportError:
        return None


def bench_envs(quick: bool) -> str:
    load_start = os.getloadavg()[0]
    # Quick: the batch of the headline figure only (`all --quick` took 5.2 min warm with
    # batch 1 as well; each batch is a worker start and a compile-cache load per core).
    batches = [1024] if quick else [1, 256, 1024, 4096]
    # The same rollout length in both modes, so a full run reuses the quick run's compiled
    # programs from the persistent cache.
    steps, repeats = (100, 3) if quick else (100, 5)
    import envs_mjx

    rows = []
    # Every registered task (`envs_mjx.register_task`) with the preset the reference ships.
    for task in (t for t in envs_mjx.task_names() if "bsg14" in envs_mjx.get_task(t).presets):
        ref = reference_speed(task, 2000 if quick else 5000, 3)
        c_speed = mujoco_c_speed(task, 2000 if quick else 5000, 3)
        for backend in ("mujoco", "mjx"):
            for b in batches:
                r = batched_speed(task, backend, b, steps if b > 1 else 10 * steps, repeats)
                rate, per_core = r["steps_per_s"], r["steps_per_s"] / r["workers"]
                ratio = f"{rate / ref:.1f}x" if ref else "n/a"
                rows.append(
                    f"| {task} | {BACKEND_LABELS[backend]} | {b} | {r['workers']} | {rate:,.0f} | "
                    f"{per_core:,.0f} | {per_core / c_speed:.2f}x | {ratio} | "
                    f"{r['compile_s']:.0f} | {ref and f'{ref:,.0f}' or 'not installed'} | "
                    f"{c_speed:,.0f} |"
                )
                print(rows[-1], flush=True)
    header = (
        "| task | backend | batch | pinned workers | env steps/s | per core | per core vs "
        "MuJoCo C | vs reference | compile s | pybullet reference, 1 env | MuJoCo C, 1 env |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|"
    )
    cmd = "python -m experiments.bench envs" + (" quick=true" if quick else "")
    return (
        f"### Env throughput\n\nCommand: `{cmd}` (preset bsg14, random actions, restarts "
        f"included; medians of {repeats} repeats)\n\nMachine: {machine_stamp()}\n\n"
        f"{header}\n" + "\n".join(rows) + "\n\n"
        + ("Quick run: batch 1024 only (the full run adds 1, 256 and 4096).\n\n" if quick else "")
        + f"1-minute load average: {load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the "
        "end (about 2 means both cores were busy with this benchmark alone).\n"
    )


def main(argv: list[str]) -> int:
    """`_worker TASK BACKEND BATCH STEPS REPEATS`: one worker of `batched_speed` (a JSON
    line)."""
    task, backend = argv[1], argv[2]
    batch, steps, repeats = int(argv[3]), int(argv[4]), int(argv[5])
    print(json.dumps(_worker(task, backend, batch, steps, repeats)))
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
