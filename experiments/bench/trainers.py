"""Trainer throughput against the peers and against the machine's own limit.

The trainer benchmark behind BENCHMARKS.md's section: every registered algorithm's env
steps/s at several seed counts, beside the peers a user would pick instead
(`experiments.bench.peers`, `experiments.bench.fsrl_peers`) and the machine's float32
matmul rate, each measured in a pinned subprocess. What one run measures: `plan` and
`run`; how it times: `Jobs`; its command line: `main`.
"""

from __future__ import annotations

import datetime
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from experiments.bench import peers as peers_mod
from experiments.bench.flops import matmul_rate
from experiments.bench.report import ROOT, machine_stamp, run_json
from experiments.bench.report import cores as _cores
from experiments.bench.timing import die_with_parent, exclusive
from experiments.bench.trainer_speed import td3_update_speed
from experiments.bench.trainers_tables import (
    COMPARE_SEEDS,
    PEER_OF,
    _base,
    render,
)

SEED_COUNTS = (1, 4, 16, 64)
JOB_TIMEOUT = 1500.0
BIG_SEEDS = 64
"""Runs with this many seeds go one at a time (HIRO at 64 seeds: ~8 GB of RSS)."""


class Jobs:
    """Runs measurements in pinned subprocesses, at most one per core at a time.

    Each measurement is a fresh subprocess pinned with taskset to one core, under a
    timeout. Two run at once, one per core, so their compiles overlap; a file lock makes
    every timed interval run alone (compiles hold it shared, timing exclusive), and a
    repeat during which other processes used more than a quarter of a core is discarded
    and repeated (`experiments.bench.timing.disturbance`). Figures are medians of at
    least 3 clean repeats; a figure with fewer is marked with "~" and the table says how
    many were clean.
    """

    def __init__(self, max_tries: int = 0):
        self.max_tries = max_tries
        """Timed repeats per measurement at most (0: twice the repeats, to replace
        disturbed ones)."""
        self.lock = tempfile.NamedTemporaryFile(prefix="shrl-bench-lock-", delete=False)
        # Every subprocess (ours, the peers, the matmul) shares this lock file.
        os.environ["SHRL_BENCH_LOCK"] = self.lock.name
        # Measurements end with this process (`experiments.bench.timing.die_with_parent`).
        os.environ["SHRL_BENCH_PARENT"] = str(os.getpid())
        self.env = dict(os.environ)
        self.cores = _cores()

    def ours(
        self,
        algo: str,
        env: str,
        seeds: int,
        repeats: int,
        chunk: int,
        core: str,
        devices: int = 1,
    ) -> dict:
        env_vars = dict(self.env)
        if devices > 1:
            env_vars["XLA_FLAGS"] = (
                env_vars.get("XLA_FLAGS", "")
                + f" --xla_force_host_platform_device_count={devices}"
            ).strip()
        cmd = [
            "taskset",
            "-c",
            core,
            sys.executable,
            "-m",
            "experiments.bench.trainer_speed",
            algo,
            env,
            str(seeds),
            str(repeats),
            str(chunk),
            str(self.max_tries),
        ]
        t0 = time.perf_counter()
        r = run_json(cmd, env_vars, JOB_TIMEOUT)
        r.update(
            job_s=round(time.perf_counter() - t0, 1),
            core=core,
            algo=algo,
            env=env,
            seeds=seeds,
            devices=r.get("devices", devices),
        )
        print(
            f"  {algo} {env} seeds={seeds} devices={devices}: "
            + (
                r["error"]
                if "error" in r
                else f"{r['env_steps_per_s']:,.0f} env steps/s, compile {r['compile_s']:.0f} s"
            )
            + f" ({r['job_s']:.0f} s)",
            flush=True,
        )
        return r

    def peer(self, peer: str, env_id: str, size: int, repeats: int, core: str) -> dict:

        r = peers_mod.measure(
            peer,
            env_id,
            core,
            threads=1,
            size=size,
            repeats=repeats,
            timeout=JOB_TIMEOUT,
        )
        print(f"  peer {peer} {env_id}: " + (r.get("error") or "ok"), flush=True)
        return r

    def matmul(self, core: str) -> dict:
        cmd = [
            "taskset",
            "-c",
            core,
            sys.executable,
            "-m",
            "experiments.bench.trainers",
            "_matmul",
        ]
        r = run_json(cmd, self.env, 600)
        print("  matmul: " + (r.get("error") or "ok"), flush=True)
        return r

    def parallel(self, tasks: list) -> list:
        """Runs `tasks` (callables taking a core) one per core at a time, in order;
        tasks with a true `big` attribute one at a time."""
        import queue
        import threading

        free: queue.Queue = queue.Queue()
        for c in self.cores:
            free.put(str(c))
        results = [None] * len(tasks)

        def run(i):
            core = free.get()
            try:
                results[i] = tasks[i](core)
            finally:
                free.put(core)

        big = threading.Semaphore(1)

        def run_gated(i):
            # One job of BIG_SEEDS seeds at a time: HIRO's 64 seeds take ~8 GB each.
            if getattr(tasks[i], "big", False):
                with big:
                    run(i)
            else:
                run(i)

        with ThreadPoolExecutor(len(self.cores)) as pool:
            list(pool.map(run_gated, range(len(tasks))))
        return results


def job_order(jobs: list[tuple]) -> list[tuple]:
    """Our runs (algo, env, seeds, devices) in the order they start: the largest seed
    counts first (their long compiles overlap the rest), each followed by a small one,
    so two of the largest rarely run side by side (memory: see BIG_SEEDS)."""
    by_size = sorted(jobs, key=lambda x: -x[2])
    big = [j for j in by_size if j[2] >= BIG_SEEDS]
    small = [j for j in by_size if j[2] < BIG_SEEDS]
    out = []
    for i in range(max(len(big), len(small))):
        out += big[i : i + 1] + small[i : i + 1]
    return out


def best_matmul(runs: list[dict]) -> dict:
    """Per shape, the best of several matmul measurements: an unflagged one over a
    flagged one, then the higher rate."""
    best: dict = {}
    for run in runs:
        if "error" in run:
            continue
        for u in run.get("td3_update", []):
            # TD3's update alone: per seed count, the clean and faster measurement.
            key = f"td3_update_{u['seeds']}"
            old = best.get(key)
            if old is None or (u["update_flagged"], u["update_us"]) < (
                old["update_flagged"],
                old["update_us"],
            ):
                best[key] = u
        for shape, m in run.items():
            if shape == "td3_update":
                continue
            old = best.get(shape)
            if old is None or (m["flagged"], -m["flops_per_s"]) < (
                old["flagged"],
                -old["flops_per_s"],
            ):
                best[shape] = m
    return best or next((r for r in runs if "error" in r), {"error": "not measured"})


def _matmul_worker() -> dict:
    """The machine's float32 matmul rates on this process's core."""


    with exclusive():
        return {
            "update": matmul_rate(256, 64),
            "update_16": matmul_rate(256, 64, batch=16),
            "large": matmul_rate(2048, 2048, min_s=0.5),
            "td3_update": [td3_update_speed(1), td3_update_speed(COMPARE_SEEDS)],
        }


def plan(algos: tuple[str, ...], quick: bool) -> dict:
    """What one run measures: {"ours": [(algo, env, seeds, devices)], "peers": [...]}.

    For every algorithm in `algos`, on ball_run (preset bsg14, the version the pybullet
    reference ships), at 1, 4, 16 and 64 vmapped seeds (`SEED_COUNTS`); td3, hiro and
    trpo also at 16 seeds on every core, one simulated CPU device each
    (`XLA_FLAGS=--xla_force_host_platform_device_count=2` on two cores), td3 also on
    car_run; the algorithms' peers on BallRun and CarRun. `quick`: 16 seeds (and 1 seed
    for the first algorithm, td3), no run on several devices, peers on BallRun only.
    """
    bases = [a for a in algos if not a.startswith("safe_")]
    if quick:
        ours = [(a, "ball_run", COMPARE_SEEDS, 1) for a in algos]
        ours.insert(0, (algos[0], "ball_run", 1, 1))
        two = []  # 2 devices: the full run (it runs alone, on both cores)
        peer_envs = ("ball_run",)
    else:
        ours = [(a, "ball_run", s, 1) for a in algos for s in SEED_COUNTS]
        # Beside the peers on CarRun: td3 (the car's compile is the longest). On every
        # core, one XLA device per core (what `experiments.run` does by default).
        ours += [(a, "car_run", COMPARE_SEEDS, 1) for a in bases if a == "td3"]
        every = len(_cores())
        two = [(a, "ball_run", COMPARE_SEEDS, every) for a in bases
               if a in ("td3", "hiro", "trpo") and every > 1]
        peer_envs = ("ball_run", "car_run")
    peer_names = sorted({PEER_OF[_base(a)] for a in algos if _base(a) in PEER_OF})
    peers = [(p, e) for e in peer_envs for p in peer_names]
    return {"ours": ours, "two_devices": two, "peers": peers}


def run(quick: bool, only: tuple[str, ...] = ()) -> dict:
    """Every measurement of one benchmark run (the raw dicts); `only`: a subset of
    the registered algorithms (default: all of them).

    Ours (`plan`): env steps/s in total and per seed, time per seed-step, compile time,
    XLA's buffer bytes per seed and the process's peak RSS. Beside them, in the same
    run: Stable-Baselines3's TD3 and sb3-contrib's TRPO on the pybullet reference
    (`experiments.bench.peers`; BallRun and CarRun), FSRL's TRPO-Lagrangian,
    PPO-Lagrangian and CPO beside ours (`experiments.bench.fsrl_peers`, in .venv-fsrl
    from `make peers-fsrl`; a peer that is not installed is named, not measured), the
    machine's float32 matmul rate at the updates' shapes and at 2048^3 (its peak), which
    the learners' FLOP/s are divided by (`experiments.bench.flops.flop_fraction`), and
    TD3's update timed alone (`experiments.bench.trainer_speed.td3_update_speed`). With
    `quick` the matmul is measured once and disturbed repeats are flagged rather than
    replaced (`Jobs`).
    """
    from shrl_jax.registry import ALGOS

    unknown = [a for a in only if a not in ALGOS]
    if unknown:
        raise ValueError(f"unknown algo {unknown[0]!r}; registered: {', '.join(ALGOS)}")
    algos = tuple(a for a in ALGOS if not only or a in only)
    p = plan(algos, quick)
    repeats = 3
    # Quick: no extra repeats to replace disturbed ones (they are flagged instead).
    jobs = Jobs(max_tries=repeats if quick else 0)
    # The same chunks in both modes, so a full run reuses the quick run's programs
    # from the persistent cache (compiling is most of a cold run).
    chunk = 2000
    have_peers = peers_mod.available()
    # Per repeat: TD3's env steps, TRPO's rollouts, FSRL's collect-and-update cycles.
    peer_size = {"td3": 500, "trpo": 1} if quick else {"td3": 1500, "trpo": 2}
    fsrl_size = 2 if quick else 3
    measurable = [(q, e) for q, e in p["peers"] if peers_mod.available(q)]
    missing = sorted({q for q, _ in p["peers"]} - {q for q, _ in measurable})
    load_start = os.getloadavg()[0]
    t_start = time.perf_counter()
    print(
        f"trainers: {len(p['ours'])} + {len(p['two_devices'])} runs of ours, "
        f"{len(measurable)} of the peers"
        + (f" ({', '.join(missing)} not installed)" if missing else ""),
        flush=True,
    )

    tasks = [lambda core: ("matmul", jobs.matmul(core))]
    for peer, env in measurable:
        size = peer_size.get(peer, fsrl_size)
        tasks.append(
            lambda core, peer=peer, env=env, size=size: (
                "peer",
                jobs.peer(peer, peers_mod.ENV_IDS[env], size, repeats, core),
            )
        )
    for algo, env, seeds, dev in job_order(p["ours"]):

        def task(core, a=algo, e=env, s=seeds):
            return "ours", jobs.ours(a, e, s, repeats, chunk, core)

        task.big = seeds >= BIG_SEEDS
        tasks.append(task)
    results = jobs.parallel(tasks)
    # Every core, one device each: alone.
    all_cores = ",".join(str(c) for c in jobs.cores)
    for algo, env, seeds, dev in p["two_devices"]:
        if len(jobs.cores) < dev:
            break
        results.append(
            ("ours", jobs.ours(algo, env, seeds, repeats, chunk, all_cores, dev))
        )
    # The matmul again at the end (full run): the peak is the better of the two (a
    # busy moment only lowers it, and a low peak would overstate every fraction).
    if not quick:
        results.append(("matmul", jobs.matmul(str(jobs.cores[0]))))
    out = {"ours": [], "peers": [], "matmul": {}, "matmul_runs": []}
    for kind, r in results:
        if kind == "matmul":
            out["matmul_runs"].append(r)
        else:
            out["peers" if kind == "peer" else "ours"].append(r)
    out["matmul"] = best_matmul(out["matmul_runs"])
    out.update(
        quick=quick,
        algos=list(algos),
        have_peers=have_peers,
        missing_peers=missing,
        peer_versions=peers_mod.versions() if peers_mod.available("td3") else {},
        load_average=[load_start, os.getloadavg()[0]],
        wall_s=time.perf_counter() - t_start,
        cores=len(jobs.cores),
    )
    os.unlink(jobs.lock.name)
    return out


def bench_trainers(quick: bool, only: tuple[str, ...] = ()) -> str:
    """Runs the measurements and returns the BENCHMARKS.md section."""

    res = run(quick, only)
    res["machine"] = machine_stamp()
    out = ROOT / "runs" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    (out / f"trainers-{stamp}.json").write_text(json.dumps(res, indent=1))
    return render(res, res["machine"])


DEFAULTS = {"quick": False, "only": "", "render": ""}
DOCS = {"quick": "16 seeds only, peers on BallRun only (minutes, not half an hour)",
        "only": "comma-separated algorithms (default: every registered one)",
        "render": "re-render the section from a run's raw JSON, measuring nothing"}


def main(argv: list[str]) -> int:
    """Runs the command line `argv` (key=value words, `DOCS`) and returns the exit status.

        python -m experiments.bench trainers [quick=true]    (writes BENCHMARKS.md)
        python -m experiments.bench.trainers [quick=true] [only=td3,trpo]   (prints it only)
        python -m experiments.bench.trainers render=runs/bench/trainers-<time>.json

    Results: the section of BENCHMARKS.md, and every raw figure in
    runs/bench/trainers-<time>.json (`bench_trainers`). Compiled programs come from the
    persistent cache when present: the first run on a machine compiles each program
    (minutes each for the car and HIRO), later runs load them.
    """
    if argv[:1] == ["_matmul"]:
        die_with_parent()
        print(json.dumps(_matmul_worker()))
        return 0
    from experiments.cli import parse_overrides

    cfg = parse_overrides(argv, DEFAULTS, DOCS)
    if cfg["render"]:
        res = json.loads(Path(cfg["render"]).read_text())
        print(render(res, res.get("machine") or machine_stamp()))
        return 0
    only = tuple(a for a in cfg["only"].split(",") if a)
    try:
        print(bench_trainers(cfg["quick"], only))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
