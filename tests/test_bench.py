"""The trainer benchmark's arithmetic and bookkeeping: FLOP fraction, FLOP counting
through conds and scans, median/disturbance rules, the section writer and the tables.
No torch needed; the one peer check skips when the peers are not installed."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.bench import (
    flops,
    peers,
    report,
    timing,
    trainer_speed,
    trainers_tables,
)
from experiments.bench import fsrl_peers
from experiments.bench import trainers as bench_trainers


def test_flop_fraction_by_hand():
    # 30 MFLOP per step at 1,000 steps/s is 30 GFLOP/s: half of a 60 GFLOP/s peak.
    assert flops.flop_fraction(30e6, 1000.0, 60e9) == pytest.approx(0.5)
    assert flops.flop_fraction(0.0, 1000.0, 60e9) == 0.0
    with pytest.raises(ValueError):
        flops.flop_fraction(1.0, 1.0, 0.0)


def test_summarize_uses_clean_repeats_and_flags_too_few():
    s = timing.summarize([1.0, 2.0, 3.0, 100.0], [False, False, False, True])
    assert s == {"median": 2.0, "n": 4, "n_clean": 3, "flagged": False}
    # Two clean of four: the median of all four, flagged.
    s = timing.summarize([1.0, 2.0, 3.0, 100.0], [False, True, False, True])
    assert s["median"] == 2.5 and s["flagged"] and s["n_clean"] == 2
    assert timing.summarize([], [])["flagged"]


def test_disturbance_counts_other_work_in_cores():
    before = {"wall": 10.0, "own_cpu": 5.0, "busy": 100.0}
    # 2 s wall, we used 2 CPU s, the machine 2.2: other work 0.1 core -> clean.
    quiet = timing.disturbance(before, {"wall": 12.0, "own_cpu": 7.0, "busy": 102.2})
    assert quiet["other_load"] == pytest.approx(0.1) and not quiet["disturbed"]
    # The machine used 3.2 CPU s: another process took 0.6 core -> disturbed.
    busy = timing.disturbance(before, {"wall": 12.0, "own_cpu": 7.0, "busy": 103.2})
    assert busy["other_load"] == pytest.approx(0.6) and busy["disturbed"]
    # No /proc/stat: nothing can be said, the repeat counts as clean.
    blind = timing.disturbance(
        {**before, "busy": None}, {"wall": 12.0, "own_cpu": 7.0, "busy": None}
    )
    assert blind["other_load"] is None and not blind["disturbed"]


def test_timed_repeats_retries_disturbed_until_enough_clean(monkeypatch):
    loads = iter([0.0, 0.9, 0.0, 0.9, 0.0, 0.0, 0.0])
    monkeypatch.setattr(timing, "cpu_snapshot", dict)

    def fake_disturbance(before, after):
        load = next(loads)
        return {"other_load": load, "disturbed": load > timing.OTHER_LOAD_LIMIT}

    monkeypatch.setattr(timing, "disturbance", fake_disturbance)
    runs = timing.timed_repeats(lambda: {"wall_s": 1.0}, repeats=3)
    assert [r["disturbed"] for r in runs] == [False, True, False, True, False]


def test_smallest_period():
    assert flops.smallest_period([1, 2, 1, 2, 1, 2]) == 2
    assert flops.smallest_period([5.0] * 8) == 1
    assert flops.smallest_period([1, 2, 3, 4]) == 4


M, K, N = 8, 4, 3
MATMUL = 2 * M * K * N


def _toy_chunk(length):
    """A 'trainer' whose step runs a heavy update (3 matmuls) every 4th step after a
    warm-up of 2 steps, and one matmul every step."""

    def step(x, t):
        x = jnp.tanh(x @ jnp.ones((K, K)))[:, :K]
        heavy = lambda x: jnp.tanh(
            ((x @ jnp.ones((K, N))) @ jnp.ones((N, K))) @ jnp.ones((K, K))
        )
        x = jax.lax.cond((t >= 2) & (t % 4 == 0), heavy, lambda x: x, x)
        return x, None

    def chunk(x, t0):
        ts = t0 + jnp.arange(length, dtype=jnp.int32)
        return jax.lax.scan(step, x, ts)[0]

    return chunk


def test_chunk_flops_follow_the_schedule_and_match_xla():
    chunk = _toy_chunk(8)
    x = jnp.ones((M, K))
    closed = jax.make_jaxpr(chunk)(x, jnp.int32(0))
    light = 2 * M * K * K
    heavy = 2 * M * K * N + 2 * M * N * K + 2 * M * K * K
    fl = flops.chunk_flops(closed, 0)
    # Steps 0..7: heavy at t = 4 only (t = 0 is still warm-up).
    expect = [light + (heavy if t >= 2 and t % 4 == 0 else 0) for t in range(8)]
    assert fl["sequence"] == expect
    assert fl["actual"] == pytest.approx(np.mean(expect))
    assert fl["xla"] == light + heavy  # costliest branch, body once
    fl8 = flops.chunk_flops(closed, 8)  # steps 8..15: heavy at 8 and 12, period 4
    assert fl8["period"] == 4 and fl8["actual"] == pytest.approx(light + heavy / 4)
    # XLA's own count of the compiled program agrees with the walker's "xla" mode
    # (XLA adds a few scalar ops for the loop counter).
    cost = jax.jit(chunk).lower(x, jnp.int32(0)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    assert cost["flops"] >= fl["xla"]
    assert cost["flops"] == pytest.approx(fl["xla"], rel=0.15)


def test_walker_counts_vmapped_matmuls_per_seed():
    w = jnp.ones((K, N))
    f = jax.vmap(lambda x: x @ w)
    closed = jax.make_jaxpr(lambda x, t: f(x))(jnp.ones((5, M, K)), jnp.int32(0))
    assert flops._Walker("actual").closed(closed, [None, None])[0] == 5 * MATMUL


def test_write_section_inserts_then_replaces(tmp_path, monkeypatch):
    path = tmp_path / "BENCHMARKS.md"
    path.write_text(
        "# Benchmarks\n\n<!-- bench:envs -->\nold envs\n<!-- /bench:envs -->\n"
    )
    monkeypatch.setattr(report, "BENCH_FILE", path)
    report.write_section("trainers", "first\n")
    report.write_section("trainers", "second\n")
    text = path.read_text()
    assert text.count("<!-- bench:trainers -->") == 1
    assert "second\n<!-- /bench:trainers -->" in text and "first" not in text
    assert "old envs" in text


def _ours(algo, seeds, rate_per_seed, devices=1, env="ball_run", flagged=False):
    steps_per_s = rate_per_seed  # one env per seed
    return {
        "algo": algo,
        "env": env,
        "seeds": seeds,
        "devices": devices,
        "num_envs": 1,
        "env_steps_per_s": rate_per_seed * seeds,
        "env_steps_per_s_per_seed": rate_per_seed,
        "trainer_steps_per_s": steps_per_s,
        "us_per_seed_step": 1e6 / (steps_per_s * seeds),
        "update_share": 0.8,
        "compile_s": 40.0,
        "compile_cached": False,
        "xla_bytes_per_seed": 2**20,
        "peak_rss_bytes": 2**30,
        "flops_per_step": 1.5e6 * seeds,
        "xla_flops_per_step": 1.8e6 * seeds,
        "schedule_ratio": 1.5 / 1.8,
        "flops_per_s": 1.5e6 * seeds * steps_per_s,
        "learn": {
            "median": 1.0,
            "n": 3,
            "n_clean": 3 - flagged * 2,
            "flagged": flagged,
        },
    }


def test_render_tables_and_verdicts():
    peer_runs = [
        {
            "env_steps": 1000,
            "wall_s": 4.0,
            "ms_per_update": 2.8,
            "ms_rest_per_step": 0.7,
            "disturbed": False,
        }
        for _ in range(3)
    ]
    res = {
        "quick": True,
        "algos": ["td3", "safe_td3"],
        "have_peers": True,
        "peer_versions": {"torch": "2.13.0"},
        "load_average": [0.1, 0.2],
        "wall_s": 120.0,
        "matmul": {
            "update": {"flops_per_s": 40e9, "shape": "[256x64]@[64x64]"},
            "update_16": {"flops_per_s": 50e9, "shape": "16x[256x64]@[64x64]"},
            "large": {"flops_per_s": 100e9, "shape": "[2048x2048]@[2048x2048]"},
            "td3_update_1": {
                "seeds": 1,
                "update_us": 400.0,
                "update_flagged": False,
                "update_flops_per_s": 70e9,
                "sample_us": 12.0,
            },
        },
        "ours": [
            _ours("td3", 1, 1500.0),
            _ours("td3", 16, 2000.0),
            _ours("safe_td3", 16, 62.5, flagged=True),
            _ours("td3", 16, 1800.0, devices=2),
        ],
        "peers": [{"peer": "td3", "env_id": "SafetyBallRun-v0", "runs": peer_runs}],
    }
    text = trainers_tables.render(res, "test machine")
    # The peer runs 250 env steps/s; per seed-step, 16 seeds of td3 at 2,000 env
    # steps/s each are 128x faster (target 5x met).
    assert "| ball_run | td3 | 32,000 | SB3 TD3 | 250 |" in text
    assert "128.0x | >= 5x: met" in text
    # safe_td3: 16 x 62.5 = 1,000 env steps/s, 4x (missed), too few clean repeats.
    assert "| ball_run | safe_td3 | ~1,000 | SB3 TD3 |" in text
    assert "4.0x | >= 5x: missed" in text
    # td3 at 16 seeds: 1.5 MFLOP per seed-step x 16 seeds x 2,000 trainer steps/s
    # = 48 GFLOP/s, 48% of the 100 GFLOP/s peak.
    row = next(ln for ln in text.splitlines() if ln.startswith("| td3 | 16 | 1 |"))
    assert row.split("|")[14].strip() == "48"
    assert row.split("|")[7].strip() == "0.05"  # 1/32,000 s vs 1/1,500 s per seed-step
    # vs peer at every seed count: 32,000 / 250 at 16 seeds, 1,500 / 250 at 1 seed.
    assert row.split("|")[8].strip() == "128.0x"
    row1 = next(ln for ln in text.splitlines() if ln.startswith("| td3 | 1 | 1 |"))
    assert row1.split("|")[8].strip() == "6.0x"
    assert "| SafetyBallRun-v0 | SB3 TD3 | 250 | 2.80 | 0.70 | 3/3 |" in text
    # 2 devices vs 1: 28,800 / 32,000 env steps/s, short of 0.9 x 2 devices.
    assert "| 0.90x | >= 1.8x: missed |" in text
    assert "400 us per seed-update at 1 seed (70 GFLOP/s, 70% of the peak" in text
    assert "1 of 4 measurements of ours" in text


def test_render_fsrl_peer_rows_without_a_target():
    runs = [
        {"env_steps": 2000, "wall_s": 2.0, "ms_per_update": 150.0,
         "ms_rest_per_step": 0.425, "disturbed": False}
        for _ in range(3)
    ]
    res = {
        "quick": True,
        "algos": ["cpo"],
        "have_peers": True,
        "missing_peers": ["trpo"],
        "peer_versions": {},
        "load_average": [0.1, 0.1],
        "wall_s": 60.0,
        "matmul": {"error": "not measured"},
        "ours": [_ours("cpo", 16, 1000.0)],
        "peers": [{"peer": "cpo", "family": "fsrl", "env_id": "SafetyBallRun-v0",
                   "n_envs": 20, "steps_per_update": 2000,
                   "versions": {"fast-safe-rl": "0.1.0"}, "runs": runs}],
    }
    text = trainers_tables.render(res, "test machine")
    # FSRL's CPO: 2,000 steps in 2 s; ours 16 x 1,000 env steps/s: 16x, no target set.
    assert "| ball_run | cpo | 16,000 | FSRL CPO | 1,000 | 150.00 | 0.42 | 16.0x | none set |" in text
    assert "FSRL peers (`experiments.bench.fsrl_peers`, in .venv-fsrl): fast-safe-rl 0.1.0" in text
    assert "20 envs, one episode each per update (2,000 steps; ours 2,048)" in text
    assert "Not installed, so not measured: trpo" in text
    assert "\nPeers: " not in text  # SB3's settings line only when an SB3 peer ran


def test_fsrl_peers_copy_our_defaults():
    from shrl_jax.algos.cpo import CPOConfig
    from shrl_jax.algos.lagrangian import PPOLagConfig, TRPOLagConfig
    from shrl_jax.registry import run_defaults

    o = fsrl_peers.OURS
    trpo, ppo, cpo = TRPOLagConfig(), PPOLagConfig(), CPOConfig()
    assert o["hidden"] == trpo.hidden == ppo.hidden == cpo.hidden
    assert (o["gamma"], o["gae_lambda"], o["value_lr"], o["value_epochs"]) == (
        trpo.gamma, trpo.gae_lambda, trpo.value_lr, trpo.value_epochs)
    # The trainer benchmark runs ours on ball_run in the bsg14 preset, the peers' version.
    for algo in fsrl_peers.PEERS:
        run = run_defaults(algo, "ball_run", "bsg14")
        assert run[f"{algo}.cost_limit"] == o["cost_limit"]
        assert run["num_envs"] * run[f"{algo}.rollout_steps"] == fsrl_peers.STEPS_PER_UPDATE
    assert (o["trpo_max_kl"], o["cpo_max_kl"], o["damping"]) == (
        trpo.max_kl, cpo.max_kl, cpo.damping)
    assert (o["backtrack_iters"], o["backtrack_coef"]) == (
        trpo.backtrack_iters, trpo.backtrack_coef)
    assert (o["ppo_clip"], o["ppo_lr"], o["ppo_epochs"], o["ppo_minibatches"],
            o["ppo_max_grad_norm"]) == (ppo.clip, ppo.policy_lr, ppo.policy_epochs,
                                        ppo.policy_minibatches, ppo.max_grad_norm)


def test_fsrl_peer_missing_is_an_error_not_a_crash(monkeypatch, tmp_path):
    monkeypatch.setattr(peers, "FSRL_STAMP", tmp_path / "absent")
    assert not peers.available("cpo")
    r = peers.measure("cpo", "SafetyBallRun-v0", "0", threads=1, size=1, repeats=1)
    assert r["error"] == "FSRL is not set up (make peers-fsrl)"


@pytest.mark.skipif(not peers.available("cpo"), reason="FSRL (make peers-fsrl) is not set up")
def test_fsrl_cpo_measures_in_its_own_environment():
    r = peers.measure("cpo", "SafetyBallRun-v0", "0", threads=1, size=1, repeats=1,
                      timeout=300)
    assert "error" not in r, r
    (run,) = r["runs"]
    assert run["env_steps"] == r["steps_per_update"] == 2000 and run["updates"] == 1
    assert 0 < run["update_s"] < run["wall_s"]
    assert r["threads"] == 1 and r["versions"]["fast-safe-rl"] == "0.1.0"


def test_best_matmul_prefers_clean_then_faster():
    def m(rate, flagged):
        return {"flops_per_s": rate, "flagged": flagged, "shape": "s"}

    start = {"large": m(120e9, True), "update": m(50e9, False)}
    end = {"large": m(100e9, False), "update": m(60e9, False)}
    best = bench_trainers.best_matmul([start, {"error": "x"}, end])
    assert best["large"]["flops_per_s"] == 100e9  # clean beats a faster flagged one
    assert best["update"]["flops_per_s"] == 60e9
    assert "error" in bench_trainers.best_matmul([{"error": "x"}])


def test_peer_rate_median_of_clean():
    runs = [
        {
            "env_steps": 100,
            "wall_s": w,
            "ms_per_update": 1.0,
            "ms_rest_per_step": 0.5,
            "disturbed": d,
        }
        for w, d in [(1.0, False), (2.0, False), (4.0, False), (0.1, True)]
    ]
    rate, flagged, extra = trainers_tables.peer_rate({"runs": runs})
    assert rate == 50.0 and not flagged and extra["n_clean"] == 3


@pytest.mark.skipif(
    not peers.available("td3"), reason="the peers (torch, SB3) are not installed"
)
def test_peer_td3_measures_in_a_pinned_subprocess():
    r = peers.measure(
        "td3", "SafetyBallRun-v0", "0", threads=1, size=50, repeats=1, timeout=300
    )
    assert "error" not in r, r
    (run,) = r["runs"]
    assert run["env_steps"] == 50 and run["updates"] == 50
    assert 0 < run["ms_per_update"] and run["update_s"] < run["wall_s"]
    json.dumps(r)


def test_learn_start_is_the_algorithms_warmup():
    import dataclasses

    from shrl_jax.registry import RunConfig

    assert trainer_speed._learn_start(RunConfig(algo="td3")) == 2500
    assert trainer_speed._learn_start(RunConfig(algo="safe_td3", num_envs=4, steps=400)) == 625
    assert trainer_speed._learn_start(RunConfig(algo="trpo")) == 0
    # HIRO: the later of its two levels' warm-ups
    cfg = RunConfig(algo="hiro")
    high = dataclasses.replace(cfg.hiro.high, warmup_steps=7000)
    cfg = dataclasses.replace(cfg, hiro=dataclasses.replace(cfg.hiro, high=high))
    assert trainer_speed._learn_start(cfg) == 7000


def test_chunk_quantum_covers_update_periods():
    from shrl_jax.registry import RunConfig

    # TD3: the actor delay of 2 divides the quantum of 32.
    assert trainer_speed._chunk_quantum(RunConfig(algo="td3")) == trainer_speed.CHUNK_QUANTUM
    cfg = RunConfig(algo="td3")
    import dataclasses

    cfg = dataclasses.replace(cfg, td3=dataclasses.replace(cfg.td3, policy_delay=3))
    assert trainer_speed._chunk_quantum(cfg) == 96
    # HIRO: c = 10 and the high actor every 2 high updates (20); TRPO: its rollout
    assert trainer_speed._chunk_quantum(RunConfig(algo="safe_hiro")) == 160
    assert trainer_speed._chunk_quantum(RunConfig(algo="trpo")) == 128


def test_chunk_size_by_hand():
    # TD3, 1 seed: ~2,000 env steps would be 64 quanta of 32, but 4 chunks must fit
    # in the 2,500-step warm-up: 512 steps.
    assert trainer_speed.chunk_size(2000, 1, 32, 2500, 3) == 512
    # 16 seeds: 2000 / 16 / 32 = 3.9 quanta -> 4 -> 128 steps.
    assert trainer_speed.chunk_size(2000, 16, 32, 2500, 3) == 128
    # TRPO, 16 seeds x 16 envs, 128-step rollouts, no warm-up: one rollout.
    assert trainer_speed.chunk_size(2000, 256, 128, 0, 3) == 128
    assert trainer_speed.chunk_size(100_000, 16, 128, 0, 3) == 128 * 64  # 48.8 quanta -> 64


def test_render_without_peers_or_matmul_and_with_a_failed_run():
    res = {
        "quick": False,
        "algos": ["td3"],
        "have_peers": False,
        "peer_versions": {},
        "load_average": [0.0, 0.0],
        "wall_s": 60.0,
        "matmul": {"error": "timed out after 600 s"},
        "ours": [
            _ours("td3", 1, 1500.0),
            {
                "algo": "td3",
                "env": "ball_run",
                "seeds": 64,
                "devices": 1,
                "error": "timed out after 1500 s",
            },
        ],
        "peers": [],
    }
    text = trainers_tables.render(res, "test machine")
    assert "The peers are not installed" in text
    assert "td3 seeds=64 devices=1: failed (timed out after 1500 s)" in text
    assert "The matmul measurement failed" in text
    assert "| td3 | 1 | 1 | 1,500 |" in text


def test_job_order_interleaves_the_largest():
    jobs = [(a, "ball_run", s, 1) for a in ("td3", "hiro") for s in (1, 4, 16, 64)]
    order = bench_trainers.job_order(jobs)
    assert sorted(order) == sorted(jobs)
    seeds = [j[2] for j in order]
    assert seeds[0] == 64 and seeds[1] != 64 and seeds[2] == 64
    assert all(not (a == b == 64) for a, b in zip(seeds, seeds[1:]))


def test_host_call_bench_runs_and_prints_its_tables(capsys):
    """`python -m experiments.bench.host_call`, tiny: both callbacks and the host step
    are timed (it calls the backend's private host step, so a change there shows here)."""
    from experiments.bench import host_call

    assert host_call.main(["calls=20", "repeats=1"]) == 0
    out = capsys.readouterr().out
    assert "| echo, 7 arrays in and 5 out (16 sims) |" in out
    assert "| 16 |" in out and "| 1 |" in out


def test_gym_speed_bench_runs_with_its_scan_rows(capsys):
    """`python -m experiments.bench.gym_speed scan=true`, tiny and without the reference:
    every row prints (its scan row calls bench.envs' worker, whose signature it must
    follow)."""
    from experiments.bench import gym_speed

    argv = ["num_envs=2", "single_steps=20", "calls=5", "repeats=1", "reference=false",
            "scan=true"]
    assert gym_speed.main(argv) == 0
    out = capsys.readouterr().out
    for n in (1, 2):
        assert f"| jitted scan, 100 steps a call (bench.envs) | {n} |" in out
    assert "| `gymnasium.make_vec` (SafetyGymVectorEnv) | 2 |" in out
