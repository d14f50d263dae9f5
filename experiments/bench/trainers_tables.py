"""The trainer benchmark's tables: the BENCHMARKS.md section rendered from the raw
results of `experiments.bench.trainers.run` (also from a saved run's JSON)."""

from __future__ import annotations

from experiments.bench import peers as peers_mod
from experiments.bench.flops import flop_fraction
from experiments.bench.timing import summarize

PEER_OF = {"td3": "td3", "hiro": "td3", "trpo": "trpo", "trpo_lag": "trpo_lag",
           "ppo_lag": "ppo_lag", "cpo": "cpo"}
"""The peer each algorithm family is compared with (its safe_ variant shares it)."""
TARGET = {"td3": 5.0, "trpo": 20.0}
"""Per seed-step speed-up over the peer that issue 7 asks for, at 16 seeds."""
COMPARE_SEEDS = 16
OFF_POLICY = ("td3", "hiro")


def _base(algo: str) -> str:
    return algo.removeprefix("safe_")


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


PEER_LABEL = {"td3": "SB3 TD3", "trpo": "sb3-contrib TRPO",
              "trpo_lag": "FSRL TRPO-Lagrangian", "ppo_lag": "FSRL PPO-Lagrangian",
              "cpo": "FSRL CPO"}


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
        "peer's (SB3 TD3 for the TD3 and HIRO families, sb3-contrib TRPO for TRPO's, "
        "FSRL's own TRPO-Lagrangian, PPO-Lagrangian and CPO for ours) on BallRun, one "
        "peer process against this many seeds trained together.",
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
                target = TARGET.get(p["peer"])
                verdict = (
                    "none set" if target is None
                    else f">= {target:.0f}x: " + ("met" if speed >= target else "missed")
                )
                lines.append(
                    f"| {env} | {algo} | "
                    f"{_fmt_rate(mine['env_steps_per_s'], mine['learn']['flagged'])} | "
                    + _peer_cells(p)
                    + f" | {speed:.1f}x | {verdict} | {p['n_clean']}/{p['n']} |"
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
        sb3 = any(q.get("family") != "fsrl" for q in peers)
        lines += [] if not sb3 else [
            "",
            "Peers: " + ", ".join(f"{k} {x}" for k, x in v.items()) + "; torch on "
            "1 thread, pinned to one core like ours; TD3 [64,64], batch 256, one "
            "gradient step per env step after our 2,500 warm-up steps; TRPO [64,64] "
            "tanh, n_steps 2048 (ours: 16 envs x 128 steps), 10 CG iterations, 80 "
            "value minibatch steps. Peer ms rest/step: env step, acting, replay and "
            "SB3's bookkeeping, per env step.",
        ]
        fsrl = next((q for q in peers if q.get("family") == "fsrl"), None)
        if fsrl:
            lines += [
                "",
                "FSRL peers (`experiments.bench.fsrl_peers`, in .venv-fsrl): "
                + ", ".join(f"{k} {x}" for k, x in fsrl.get("versions", {}).items())
                + f"; one thread; [64,64]; {fsrl['n_envs']} envs, one episode each per "
                f"update ({fsrl['steps_per_update']:,} steps; ours 2,048); TRPO-Lag and CPO one natural-gradient "
                "step on the whole batch and 10 full-batch critic steps, PPO-Lag 10 "
                "epochs of 64-sample minibatches. Their ms rest/step: env, acting and "
                "tianshou's buffers.",
            ]
        if res.get("missing_peers"):
            lines.append(
                "\nNot installed, so not measured: " + ", ".join(res["missing_peers"])
                + " (`make peers` for SB3's, `make peers-fsrl` for FSRL's)."
            )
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
