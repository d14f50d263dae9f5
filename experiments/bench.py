"""Throughput benchmarks; writes the tables of BENCHMARKS.md.

    python -m experiments.bench [envs|safety|trainers|all] [--quick]

envs: env steps/s of each task (preset bsg14, the only version the reference package ships) at
batch 1, 256, 1024 and 4096 (`--quick`: 1024): uniformly random actions, every substep,
restarts included. The batch is split over one worker process per core, each pinned to its
core (the hang-free way to use both cores, see README "Hangs"); the table gives the sum.
Beside it, in the same run: the pybullet reference (one env, if `make reference` installed
it) and plain MuJoCo C stepping the same MJCF in a single-thread loop. Figures are medians
of several timed repeats.

trainers: every registered algorithm at 1, 4, 16, 64 seeds against Stable-Baselines3's TD3
and sb3-contrib's TRPO on the pybullet reference, and against the machine's matmul rate
(`experiments/bench_trainers.py`).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCH_FILE = ROOT / "BENCHMARKS.md"
REFERENCE_IDS = {
    "ball_circle": "SafetyBallCircle-v0",
    "ball_run": "SafetyBallRun-v0",
    "car_run": "SafetyCarRun-v0",
}


def _worker(task: str, batch: int, steps: int, repeats: int) -> dict:
    """Times a jitted rollout of `batch` envs in this process."""
    import jax
    import jax.numpy as jnp

    import envs_mjx
    from envs_mjx.wrappers import wrap_for_training

    env = envs_mjx.make(task, preset="bsg14")
    venv = wrap_for_training(env)

    @jax.jit
    def rollout(state, key):
        def body(state, k):
            action = jax.random.uniform(k, (batch, 2), minval=-1.0, maxval=1.0)
            state = venv.step(state, action)
            return state, state.reward.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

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


def _cores() -> list[int]:
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]


def mjx_speed(task: str, batch: int, steps: int, repeats: int) -> dict:
    """Env steps/s summed over one pinned worker per core (batch split between them)."""
    cores = _cores()[: max(1, min(len(_cores()), batch))]
    per = batch // len(cores)
    import tempfile

    barrier = tempfile.mkdtemp(prefix="shrl-bench-")
    env = {**os.environ, "SHRL_BENCH_BARRIER": barrier, "SHRL_BENCH_N": str(len(cores))}
    procs = []
    for core in cores:
        cmd = ["taskset", "-c", str(core), sys.executable, "-m", "experiments.bench", "_worker",
               task, str(per), str(steps), str(repeats)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env))
    results = []
    for p in procs:
        out, _ = p.communicate(timeout=1800)
        if p.returncode != 0:
            raise RuntimeError(f"benchmark worker for {task} batch {per} failed")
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
    try:
        from experiments import reference_env

        return statistics.median(
            reference_env.measure_speed(REFERENCE_IDS[task], steps) for _ in range(repeats)
        )
    except ImportError:
        return None


def machine_stamp() -> str:
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        mem = int(re.search(r"MemTotal:\s+(\d+)", open("/proc/meminfo").read()).group(1))
        mem_s = f"{mem / 2**20:.0f} GiB"
    except OSError:
        mem_s = "?"
    from importlib.metadata import version

    pkgs = ", ".join(f"{p} {version(p)}" for p in ("jax", "mujoco", "mujoco-mjx", "brax"))
    date = datetime.date.today().isoformat()
    return f"{cpu}, {os.cpu_count()} cores, {mem_s}; {pkgs}; Python {platform.python_version()}; {date}"


def bench_envs(quick: bool) -> str:
    load_start = os.getloadavg()[0]
    # Quick: the batch of the headline figure only (`all --quick` took 5.2 min warm with
    # batch 1 as well; each batch is a worker start and a compile-cache load per core).
    batches = [1024] if quick else [1, 256, 1024, 4096]
    # The same rollout length in both modes, so a full run reuses the quick run's compiled
    # programs from the persistent cache.
    steps, repeats = (100, 3) if quick else (100, 5)
    rows = []
    for task in REFERENCE_IDS:
        ref = reference_speed(task, 2000 if quick else 5000, 3)
        c_speed = mujoco_c_speed(task, 2000 if quick else 5000, 3)
        for b in batches:
            r = mjx_speed(task, b, steps if b > 1 else 10 * steps, repeats)
            ratio = f"{r['steps_per_s'] / ref:.1f}x" if ref else "n/a"
            rows.append(
                f"| {task} | {b} | {r['workers']} | {r['steps_per_s']:,.0f} | {ratio} | "
                f"{r['compile_s']:.0f} | {ref and f'{ref:,.0f}' or 'not installed'} | {c_speed:,.0f} |"
            )
            print(rows[-1], flush=True)
    header = (
        "| task | batch | pinned workers | MJX env steps/s | vs reference | compile s "
        "| pybullet reference, 1 env | MuJoCo C, 1 env |\n|---|---|---|---|---|---|---|---|"
    )
    cmd = "python -m experiments.bench envs" + (" --quick" if quick else "")
    return (
        f"### Env throughput\n\nCommand: `{cmd}` (preset bsg14, random actions, restarts "
        f"included; medians of {repeats} repeats)\n\nMachine: {machine_stamp()}\n\n"
        f"{header}\n" + "\n".join(rows) + "\n\n"
        + ("Quick run: batch 1024 only (the full run adds 1, 256 and 4096).\n\n" if quick else "")
        + f"1-minute load average: {load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the "
        "end (about 2 means both cores were busy with this benchmark alone).\n"
    )


def _run_pinned(args: list[str], core: int | None = None, timeout: float = 1800) -> dict:
    """Runs `python -m experiments.bench <args>` pinned to one core; returns its JSON line."""
    core = _cores()[0] if core is None else core
    cmd = ["taskset", "-c", str(core), sys.executable, "-m", "experiments.bench", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark worker {args} failed: {out.stderr[-500:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_safety(quick: bool) -> str:
    """Projected actions per second of the safety layer (one pinned core): onto the
    half-spaces at K = 1, 2, 4, and within the action box at K = 2 (the shield's default)."""
    rows = []
    for k, box in ((1, False), (2, False), (4, False), (2, True)):
        r = _run_pinned(["_safety", str(k), "5" if quick else "20", "box" if box else "free"])
        kind = "within the box [-1, 1]^2 (shield default)" if box else "onto the half-spaces"
        rows.append(f"| {kind} | {k} | {r['batch']} | {r['actions_per_s']:,.0f} | "
                    f"{1e3 * r['median_s']:.2f} | {r['compile_s']:.1f} |")
        print(rows[-1], flush=True)
    cmd = "python -m experiments.bench safety" + (" --quick" if quick else "")
    return (
        f"### Safety-layer projection\n\nCommand: `{cmd}` (`jit(vmap(project))` and "
        "`jit(vmap(project_into_box))`, A = 2, exact active-set enumeration; one core; "
        "median of repeats)\n\n"
        f"Machine: {machine_stamp()}\n\n"
        "| projection | K constraints | batch | projected actions/s | ms per batch | "
        "compile s |\n"
        "|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )


def write_section(name: str, body: str) -> None:
    """Replaces the section between markers `<!-- bench:name -->` in BENCHMARKS.md."""
    start, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    text = BENCH_FILE.read_text() if BENCH_FILE.exists() else "# Benchmarks\n"
    block = f"{start}\n{body}{end}"
    if start in text:
        text = re.sub(re.escape(start) + ".*?" + re.escape(end), lambda _: block, text, flags=re.S)
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    BENCH_FILE.write_text(text)


def main(argv: list[str]) -> int:
    if argv[:1] == ["_safety"]:
        from experiments.bench_safety import benchmark_projection

        box = argv[3:4] == ["box"]
        print(json.dumps(benchmark_projection(4096, K=int(argv[1]), repeats=int(argv[2]), box=box)))
        return 0
    if argv[:1] == ["_worker"]:
        task, batch, steps, repeats = argv[1], int(argv[2]), int(argv[3]), int(argv[4])
        print(json.dumps(_worker(task, batch, steps, repeats)))
        return 0
    quick = "--quick" in argv
    targets = [a for a in argv if not a.startswith("--")] or ["all"]
    valid = ("envs", "safety", "trainers", "all")
    for t in targets:
        if t not in valid:
            print(f"error: unknown benchmark {t!r}; valid: {', '.join(valid)}", file=sys.stderr)
            return 2
    from experiments.bench_trainers import bench_trainers

    sections = {"safety": bench_safety, "envs": bench_envs, "trainers": bench_trainers}
    for name, bench in sections.items():
        if name in targets or "all" in targets:
            write_section(name, bench(quick))
    print(f"wrote {BENCH_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
