"""experiments.sweep: a tiny sweep end to end on the probes, resuming, and the report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import sweep

TINY = [
    "algos=td3",
    "envs=probe_bandit,probe_constant",
    "seeds=2",
    "steps=400",
    "num_envs=2",
    "chunk_steps=200",
    "td3.hidden=8",
    "td3.batch_size=8",
    "td3.warmup_steps=40",
]


def _sweep(args, timeout=600):
    env = dict(__import__("os").environ)
    env.setdefault(
        "JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache")
    )
    return subprocess.run(
        [sys.executable, "-m", "experiments.sweep", *args],
        capture_output=True, text=True, timeout=timeout, env=env, check=False,
    )


@pytest.mark.timeout(900)
def test_tiny_sweep_runs_every_cell_and_resumes(tmp_path):
    out = tmp_path / "sw"
    res = _sweep([*TINY, f"out={out}", "workers=1"])
    assert res.returncode == 0, res.stdout + res.stderr
    for env in ("probe_bandit", "probe_constant"):
        summary = json.loads((out / f"{env}__td3" / "summary.json").read_text())
        assert summary["seeds"] == [0, 1] and summary["env_steps_per_seed"] == 400
    text = (out / "RESULTS.md").read_text()
    assert "| probe_bandit | td3 | 2 |" in text
    assert (out / "figure3.png").stat().st_size > 1000
    # A second invocation finds every cell done and runs nothing.
    mtime = (out / "probe_bandit__td3" / "summary.json").stat().st_mtime
    res = _sweep([*TINY, f"out={out}", "workers=1"])
    assert res.returncode == 0, res.stderr
    assert "start" not in res.stdout
    assert (out / "probe_bandit__td3" / "summary.json").stat().st_mtime == mtime
    record = json.loads((out / "sweep.json").read_text())
    assert set(record["cells_s"]) == {"probe_bandit__td3", "probe_constant__td3"}
    assert [len(i["cells"]) for i in record["invocations"]] == [2, 0]


def test_a_started_cell_without_episodes_is_not_reported(tmp_path):
    (tmp_path / "metrics.csv").write_text(
        "seed,env,env_steps,episode_return,episode_cost,episode_cost_continuous,"
        "episode_length,wall_time_s\n"
    )
    assert sweep.load_cell(tmp_path) is None


def test_bad_input_is_one_line():
    for args, word in (
        (["algos=td3,nope"], "nope"),
        (["algos=td3", "envs=mars"], "mars"),
        (["algos=td3", "seeds=0"], "seeds"),
        (["algos=td3", "env=ball_run"], "set per cell"),
        (["algos=td3", "td3.nope=1"], "td3.nope"),
    ):
        with pytest.raises(SystemExit) as e:
            sweep.parse(args)
        assert word in str(e.value) and "\n" not in str(e.value)


def test_verdicts_follow_the_numbers():
    final = {
        ("ball_run", "hiro"): {"return": 1000.0, "cost": 0, "cost_continuous": -5.0},
        ("ball_run", "safe_hiro"): {"return": 950.0, "cost": 0, "cost_continuous": -3.0},
        ("ball_run", "trpo"): {"return": 2000.0, "cost": 0, "cost_continuous": 4.0},
        ("ball_run", "safe_trpo"): {"return": 1500.0, "cost": 0, "cost_continuous": -1.0},
        ("car_run", "hiro"): {"return": 300.0, "cost": 0, "cost_continuous": 1.0},
        ("car_run", "safe_hiro"): {"return": 200.0, "cost": 0, "cost_continuous": -1.0},
        ("car_run", "trpo"): {"return": 500.0, "cost": 0, "cost_continuous": 1.0},
    }
    text = "\n".join(sweep.verdicts(final))
    assert "Ball Run: safe-HIRO return 950 vs HIRO 1000 (within 10%)" in text
    assert "-> holds" in text.split("**2.")[0]
    assert "safe-TRPO 1500 vs TRPO 2000 (75%) -> does not hold" in text
    assert "TRPO outperforms both; the safety layer degrades HIRO -> does not hold" in text
