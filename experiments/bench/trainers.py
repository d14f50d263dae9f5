"""Trainer throughput against the peers and against the machine's own limit.

    python -m experiments.bench trainers [quick=true]    (writes BENCHMARKS.md)
    python -m experiments.bench.trainers [quick=true] [only=td3,trpo]   (prints it only)
    python -m experiments.bench.trainers render=runs/bench/trainers-<time>.json

For every algorithm registered in `shrl_jax.registry.ALGOS`, on ball_run (preset bsg14,
the version the pybullet reference ships), at 1, 4, 16 and 64 vmapped seeds: env steps/s
in total and per seed, time per seed-step, compile time, XLA's buffer bytes per seed and
the process's peak RSS; td3 and trpo (one per peer family) also at 16 seeds on 2
simulated CPU devices (`XLA_FLAGS=--xla_force_host_platform_device_count=2`, both cores),
td3 also on car_run. Beside them, in the same run: Stable-Baselines3's TD3 and
sb3-contrib's TRPO on the pybullet reference (`experiments.bench.peers`; BallRun and CarRun),
the machine's float32 matmul rate at the updates' shapes and at 2048^3 (its peak), which
the learners' FLOP/s are divided by (`experiments.bench.flops.flop_fraction`), and TD3's
update timed alone (`experiments.bench.trainer_speed.td3_update_speed`).

Results: the section of BENCHMARKS.md, and every raw figure in
runs/bench/trainers-<time>.json.

Each measurement is a fresh subprocess pinned with taskset to one core, under a timeout.
Two run at once, one per core, so their compiles overlap; a file lock makes every timed
interval run alone (compiles hold it shared, timing exclusive), and a repeat during
which other processes used more than a quarter of a core is discarded and repeated
(`experiments.bench.timing.disturbance`). Figures are medians of at least 3 clean repeats;
a figure with fewer is marked with "~" and the table says how many were clean.

quick=true: 16 seeds (and 1 seed for td3), no 2-device run, peers on BallRun only, the
matmul measured once, disturbed repeats flagged rather than replaced. Compiled programs come
from the persistent cache when present: the first run on a machine compiles each
program (minutes each for the car and HIRO), later runs load them.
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
from experiments.bench.flops import flop_fraction, matmul_rate
from experiments.bench.report import ROOT, machine_stamp, run_json
from experiments.bench.report import cores as _cores
from experiments.bench.timing import die_with_parent, exclusive, summarize
from experiments.bench.trainer_speed import td3_update_speed

SEED_COUNTS = (1, 4, 16, 64)
PEER_OF = {"td3": "td3", "hiro": "td3", "trpo": "trpo"}
"""The peer each algorithm family is compared with (its safe_ variant shares it)."""
TARGET = {"td3": 5.0, "trpo": 20.0}
"""Per seed-step speed-up over the peer that issue 7 asks for, at 16 seeds."""
COMPARE_SEEDS = 16
OFF_POLICY = ("td3", "hiro")
JOB_TIMEOUT = 1500.0
BIG_SEEDS = 64
"""Runs with this many seeds go one at a time (HIRO at 64 seeds: ~8 GB of RSS)."""


def _base(algo: str) -> str:
    return algo.removeprefix("safe_")


class Jobs:
    """Runs measurements in pinned subprocesses, at most one per core at a time."""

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
    """What one run measures: {"ours": [(algo, env, seeds, devices)], "peers": [...]}."""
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
    the registered algorithms (default: all of them)."""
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
    td3_size, trpo_size = (500, 1) if quick else (1500, 2)
    load_start = os.getloadavg()[0]
    t_start = time.perf_counter()
    print(
        f"trainers: {len(p['ours'])} + {len(p['two_devices'])} runs of ours, "
        f"{len(p['peers']) if have_peers else 0} of the peers",
        flush=True,
    )

    tasks = [lambda core: ("matmul", jobs.matmul(core))]
    if have_peers:
        for peer, env in p["peers"]:
            size = td3_size if peer == "td3" else trpo_size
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
        peer_versions=peers_mod.versions() if have_peers else {},
        load_average=[load_start, os.getloadavg()[0]],
        wall_s=time.perf_counter() - t_start,
        cores=len(jobs.cores),
    )
    os.unlink(jobs.lock.name)
    return out


# ----------------------------------------------------------------------------- tables
def _fmt_rate(x: float | None, flagged: bool = False) -> str:
    if x is None:
        return "n/a"
    return ("~" if flagged else "") + f"{x:,.0f}"


def _gflops(m: dict) -> str:
    return ("~" if m.get("flagged") else "") + f"{m['flops_per_s'] / 1e9:.1f}"


def _find(rows: list[dict], **match) -> dict | None:
    for r in rows:
        if "error" not in r and all(r.get(k) == v for k, v in match.items()):
            return r
    return None


def peer_rate(p: dict) -> tuple[float | None, bool, dict]:
    """Median env steps/s of a peer's clean repeats (flagged if fewer than 3 clean)."""

    runs = p.get("runs") or []
    rates = [r["env_steps"] / r["wall_s"] for r in runs]
    s = summarize(rates, [r["disturbed"] for r in runs])
    ms = summarize([r["ms_per_update"] for r in runs], [r["disturbed"] for r in runs])
    rest = summarize(
        [r["ms_rest_per_step"] for r in runs], [r["disturbed"] for r in runs]
    )
    return (
        s["median"],
        s["flagged"],
        {
            "ms_update": ms["median"],
            "ms_rest": rest["median"],
            "n_clean": s["n_clean"],
            "n": s["n"],
        },
    )


PEER_LABEL = {"td3": "SB3 TD3", "trpo": "sb3-contrib TRPO"}


def peer_summary(p: dict) -> dict:
    """One peer measurement as the tables show it: {"peer", "label", "rate", "flagged",
    **peer_rate's extras}."""
    rate, flagged, extra = peer_rate(p)
    name = p["peer"]
    return {"peer": name, "label": PEER_LABEL[name], "rate": rate, "flagged": flagged, **extra}


def peer_of(peers: list[dict], algo: str, env: str) -> dict | None:
    """The summary of the peer measurement an algorithm of ours is compared with on
    `env`, or None if there is none (or it failed)."""
    name = PEER_OF.get(_base(algo))
    p = next(
        (
            q
            for q in peers
            if "error" not in q and q["peer"] == name and q["env_id"] == peers_mod.ENV_IDS.get(env)
        ),
        None,
    )
    return None if p is None else peer_summary(p)


def time_split(r: dict, peak: float, upd: float) -> dict:
    """Microseconds per seed-step: all of it, acting + env + replay (the warm-up
    chunks' rate), the updates (the rest), and what the updates' FLOPs would take at
    the machine's matmul peak and at the update-shape rate."""
    total = r["us_per_seed_step"]
    warm = r.get("warmup_env_steps_per_s")
    act = 1e6 * r["num_envs"] / warm if warm else None
    flops = r["flops_per_step"] / r["seeds"]
    return {
        "total": total,
        "act_env": act,
        "updates": total - act if act is not None else None,
        "ideal_peak": 1e6 * flops / peak,
        "ideal_update_shape": 1e6 * flops / upd,
    }


def _peer_cells(p: dict) -> str:
    """One peer's cells, the same in both peer tables: name, env steps/s, ms per
    update, ms of the rest per env step."""
    return (
        f"{p['label']} | {_fmt_rate(p['rate'], p['flagged'])} | {p['ms_update']:.2f} | "
        f"{p['ms_rest']:.2f}"
    )


def where_time_goes(rows: list[dict], peak: float, upd: float) -> list[str]:
    """The table that splits a seed-step's time, and what the split says."""

    def us(x):
        return "n/a" if x is None else f"{x:,.0f}"

    out = [
        "Where the time of a seed-step goes (us; acting + env + replay: the warm-up "
        "chunks, which act and store but do not update; updates: the rest):",
        "",
        "| algo | seeds | per seed-step | acting + env + replay | updates | "
        "updates' FLOPs at the peak | at the update-shape rate |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (r["algo"], r["seeds"])):
        if r["env"] != "ball_run":
            continue
        t = time_split(r, peak, upd)
        out.append(
            f"| {r['algo']} | {r['seeds']} | {us(t['total'])} | {us(t['act_env'])} | "
            f"{us(t['updates'])} | {us(t['ideal_peak'])} | "
            f"{us(t['ideal_update_shape'])} |"
        )
    out += [
        "",
        "The gap between the updates' time and their FLOPs at the matmul rate is work "
        "that is not large matmuls: Adam on every parameter, activations and losses "
        "(elementwise, memory-bound), the Polyak target update, the replay buffer's "
        "random gathers, and XLA's per-operation cost on 64-wide layers, which a "
        "while-loop body of small kernels pays on every step. Acting + env + replay is "
        "the MJX physics, the policy's forward pass and the buffer write.",
    ]
    return out


def td3_update_lines(mm: dict, peak: float) -> list[str]:
    """What TD3's update costs alone (no env, no trainer loop), for the split above."""
    parts = []
    for seeds in (1, COMPARE_SEEDS):
        u = mm.get(f"td3_update_{seeds}")
        if not u:
            continue
        mark = "~" if u["update_flagged"] else ""
        parts.append(
            f"{mark}{u['update_us']:,.0f} us per seed-update at {seeds} seed"
            f"{'s' if seeds > 1 else ''} ({u['update_flops_per_s'] / 1e9:.0f} GFLOP/s, "
            f"{100 * u['update_flops_per_s'] / peak:.0f}% of the peak; replay sampling "
            f"{u['sample_us']:,.1f} us)"
        )
    if not parts:
        return []
    return [
        "",
        "TD3's update alone (`td3_update_speed`: vmapped updates on a fixed batch in "
        "one jitted scan, no env, no trainer loop): " + "; ".join(parts) + ". A seed-"
        "step's updates minus this is what the trainer step adds around them (its "
        "conds, the key splits, the metrics).",
    ]


def render(res: dict, machine: str) -> str:
    """The BENCHMARKS.md section of one run."""

    quick = res["quick"]
    cmd = "python -m experiments.bench trainers" + (" quick=true" if quick else "")
    mm = res.get("matmul") or {}
    peak = (mm.get("large") or {}).get("flops_per_s")
    upd = (mm.get("update_16") or {}).get("flops_per_s")
    ours = res["ours"]
    one_dev = [r for r in ours if "error" not in r and r["devices"] == 1]
    lines = [
        "### Trainer throughput, against the peers and the machine's limit",
        "",
        f"Command: `{cmd}` (preset bsg14; every algorithm in `shrl_jax.registry.ALGOS` at its "
        "`algo=` defaults; one pinned core per measurement unless said; medians of >= 3 "
        "clean repeats, `~` where fewer were clean)",
        "",
        f"Machine: {machine}",
        "",
        f"Run: {res['wall_s'] / 60:.1f} min; 1-minute load average {res['load_average'][0]:.2f}"
        f" at the start, {res['load_average'][1]:.2f} at the end.",
        "",
        "#### Ours, ball_run, vs the number of seeds",
        "",
        "| algo | seeds | envs/seed | env steps/s | per seed | us per seed-step | "
        "vs 1 seed | vs peer | update share | compile s | XLA MiB/seed | peak RSS MiB | "
        "MFLOP/seed-step | % of matmul peak | clean |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(
        one_dev,
        key=lambda r: (
            res["algos"].index(r["algo"]) if r["algo"] in res["algos"] else 99,
            r["seeds"],
        ),
    ):
        if r["env"] != "ball_run":
            continue
        base1 = _find(one_dev, algo=r["algo"], env="ball_run", seeds=1)
        vs1 = (
            f"{r['us_per_seed_step'] / base1['us_per_seed_step']:.2f}"
            if base1
            else "n/a"
        )
        fl = r["learn"]["flagged"]
        peer = peer_of(res["peers"], r["algo"], "ball_run")
        vs_peer = (
            f"{r['env_steps_per_s'] / peer['rate']:.1f}x"
            if peer and peer["rate"]
            else "n/a"
        )
        frac = (
            f"{100 * flop_fraction(r['flops_per_step'], r['trainer_steps_per_s'], peak):.0f}"
            if peak
            else "n/a"
        )
        comp = f"{r['compile_s']:.0f}" + (" (cached)" if r["compile_cached"] else "")
        share = (
            f"{r['update_share']:.2f}" if r.get("update_share") is not None else "n/a"
        )
        lines.append(
            f"| {r['algo']} | {r['seeds']} | {r['num_envs']} | "
            f"{_fmt_rate(r['env_steps_per_s'], fl)} | "
            f"{_fmt_rate(r['env_steps_per_s_per_seed'], fl)} | {r['us_per_seed_step']:,.0f} | "
            f"{vs1} | {vs_peer} | {share} | {comp} | {r['xla_bytes_per_seed'] / 2**20:.1f} | "
            f"{r['peak_rss_bytes'] / 2**20:,.0f} | {r['flops_per_step'] / r['seeds'] / 1e6:.1f} | "
            f"{frac} | {r['learn']['n_clean']}/{r['learn']['n']} |"
        )
    errors = [r for r in ours if "error" in r]
    for r in errors:
        lines.append(
            f"\n{r['algo']} seeds={r['seeds']} devices={r['devices']}: failed "
            f"({r['error']})"
        )
    lines += [
        "",
        "us per seed-step: wall time of one trainer step over the seeds (a step is one "
        "action in each of a seed's envs); vs 1 seed: that time relative to 1 seed (below "
        "1: vmapping amortises). update share: 1 - (warm-up chunk time / learning chunk "
        "time), the part of a step spent in updates (n/a: no warm-up phase). compile: "
        "tracing + lowering + XLA for the chunk program, `(cached)` where the persistent "
        "cache served XLA's part. XLA MiB/seed: the chunk program's argument, output and "
        "temporary buffers (replay buffer and rollout included) over the seeds; peak RSS: "
        "the whole process, compiler included. vs peer: our env steps/s over the "
        "peer's (SB3 TD3 for the TD3 and HIRO families, sb3-contrib TRPO for TRPO's) on "
        "BallRun, one peer process against this many seeds trained together.",
        "",
    ]

    # PEERS
    peers = [p for p in res["peers"] if "error" not in p]
    lines += [
        "#### Against the peers (per seed-step, "
        f"{COMPARE_SEEDS} seeds vmapped vs one peer process, same core count)",
        "",
        f"Speed-up = the time of one seed's env step in a peer run over ours with "
        f"{COMPARE_SEEDS} seeds trained together, i.e. our env steps/s summed over the "
        "seeds over the peer's env steps/s.",
        "",
    ]
    if not res["have_peers"]:
        lines.append(
            "The peers are not installed (`make bench` or `pip install -e '.[peers]'`)."
        )
    else:
        lines += [
            f"| task | ours | env steps/s, {COMPARE_SEEDS} seeds | peer | peer env steps/s | "
            "peer ms/update | peer ms rest/step | speed-up | target | clean (peer) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for env in peers_mod.ENV_IDS:
            for algo in res["algos"]:
                mine = _find(one_dev, algo=algo, env=env, seeds=COMPARE_SEEDS)
                p = peer_of(peers, algo, env)
                if not (mine and p and p["rate"]):
                    continue
                speed = mine["env_steps_per_s"] / p["rate"]
                target = TARGET[p["peer"]]
                verdict = "met" if speed >= target else "missed"
                lines.append(
                    f"| {env} | {algo} | "
                    f"{_fmt_rate(mine['env_steps_per_s'], mine['learn']['flagged'])} | "
                    + _peer_cells(p)
                    + f" | {speed:.1f}x | >= {target:.0f}x: {verdict} | "
                    f"{p['n_clean']}/{p['n']} |"
                )
        for p in res["peers"]:
            if "error" in p:
                lines.append(
                    f"\npeer {p['peer']} on {p['env_id']} failed: {p['error']}"
                )
        lines += [
            "",
            "Every peer measurement of the run:",
            "",
            "| task | peer | env steps/s | ms per update | ms rest per step | clean |",
            "|---|---|---|---|---|---|",
        ]
        for q in peers:
            p = peer_summary(q)
            lines.append(f"| {q['env_id']} | {_peer_cells(p)} | {p['n_clean']}/{p['n']} |")
        v = res.get("peer_versions") or {}
        lines += [
            "",
            "Peers: " + ", ".join(f"{k} {x}" for k, x in v.items()) + "; torch on "
            "1 thread, pinned to one core like ours; TD3 [64,64], batch 256, one "
            "gradient step per env step after our 2,500 warm-up steps; TRPO [64,64] "
            "tanh, n_steps 2048 (ours: 16 envs x 128 steps), 10 CG iterations, 80 "
            "value minibatch steps. Peer ms rest/step: env step, acting, replay and "
            "SB3's bookkeeping, per env step.",
        ]
    lines.append("")

    # DEVICES
    two = [r for r in ours if "error" not in r and r["devices"] > 1]
    if two:
        lines += [
            "#### One core vs every core (seed axis sharded over one XLA CPU device per "
            f"core, the default of `python -m experiments.run`; {COMPARE_SEEDS} seeds)",
            "",
            "| algo | 1 device, 1 core: env steps/s | devices = cores | env steps/s | "
            "speed-up | target | compile s |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in two:
            one = _find(one_dev, algo=r["algo"], env=r["env"], seeds=r["seeds"])
            sp = (
                f"{r['env_steps_per_s'] / one['env_steps_per_s']:.2f}x"
                if one
                else "n/a"
            )
            ratio = one and r["env_steps_per_s"] / one["env_steps_per_s"]
            target = 0.9 * r["devices"]  # issue 14: >= 1.8x on 2 cores
            verdict = "n/a" if not one else ("met" if ratio >= target else "missed")
            lines.append(
                f"| {r['algo']} | {_fmt_rate(one and one['env_steps_per_s'])} | "
                f"{r['devices']} | {_fmt_rate(r['env_steps_per_s'], r['learn']['flagged'])} | "
                f"{sp} | >= {target:.1f}x: {verdict} | {r['compile_s']:.0f} |"
            )
        lines.append("")

    # LIMIT
    lines += ["#### How close to the limit", ""]
    if peak:
        lines.append(
            "Matmul rate of this core, float32, jitted (median of clean repeats, the "
            "better of a measurement at the start and one at the end; `~`: fewer than 3 "
            "clean): "
            f"{_gflops(mm['update'])} GFLOP/s at {mm['update']['shape']}, "
            f"{_gflops(mm['update_16'])} at {mm['update_16']['shape']} (an update's "
            f"layer, 16 seeds vmapped), {_gflops(mm['large'])} at {mm['large']['shape']} "
            "(the peak)."
        )
        lines += [
            "",
            "| algo | seeds | MFLOP per step (XLA) | schedule factor | GFLOP/s | "
            "% of peak | % of the update-shape rate | target >= 50% of peak |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in sorted(one_dev, key=lambda r: (r["algo"], r["seeds"])):
            if r["env"] != "ball_run":
                continue
            gf = r["flops_per_s"]
            verdict = "n/a (on-policy)"
            if _base(r["algo"]) in OFF_POLICY:
                verdict = "met" if gf >= 0.5 * peak else "missed"
            lines.append(
                f"| {r['algo']} | {r['seeds']} | {r['xla_flops_per_step'] / 1e6:,.1f} | "
                f"{r['schedule_ratio']:.2f} | {gf / 1e9:.1f} | {100 * gf / peak:.0f} | "
                f"{100 * gf / upd:.0f} | {verdict} |"
            )
        lines += [
            "",
            "FLOPs per step: XLA's cost analysis of the compiled chunk (it counts the "
            "chunk's loop body, one trainer step of all seeds, once, and every `cond` at "
            "its costliest branch), times the schedule factor: the matmul FLOPs a step "
            "really runs, averaged over 256 steps of learning by following the step "
            "counter through each `cond` of the jaxpr, over the same count taken XLA's "
            "way (TD3: the actor and target update every 2nd step gives about 0.8; "
            "TRPO: one update per 128-step rollout). Target: >= 50% of the peak for the "
            "off-policy learners at their defaults.",
            "",
            *where_time_goes(one_dev, peak, upd),
            *td3_update_lines(mm, peak),
        ]
    else:
        lines.append("The matmul measurement failed: " + str(mm.get("error")))
    lines.append("")
    measured = [r for r in ours if "error" not in r]
    disturbed = [r for r in measured if r["learn"]["flagged"]]
    if disturbed:
        lines.append(
            f"{len(disturbed)} of {len(measured)} measurements of ours (and the figures "
            "marked `~` elsewhere) had fewer than 3 clean repeats: other processes used "
            "the machine while they ran, so they are medians of disturbed repeats, "
            "likely low, and the matmul peak with them."
        )
        lines.append("")
    if quick:
        lines.append(
            "Quick run: fewer seed counts, peers on BallRun only (the full run adds "
            "1, 4 and 64 seeds for every algorithm, CarRun and 2 devices)."
        )
        lines.append("")
    return "\n".join(lines)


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
    sys.exit(main(sys.argv[1:]))
