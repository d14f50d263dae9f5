"""The runner's per-chunk diagnostics rows (train_metrics.csv) and the curve's statistics,
by hand."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from shrl_jax.registry import RunConfig
from shrl_jax.run_files import (
    CSV_COLUMNS,
    ci95,
    curve,
    diagnostic_keys,
    diagnostic_rows,
    read_metrics,
    truncate_metrics,
)


def test_update_metrics_are_averaged_over_update_steps_only():
    cfg = RunConfig(env="probe_bandit", seed=3, seeds=2, steps=8, num_envs=2, chunk_steps=8)
    updates = np.array([[0, 0, 0, 1], [0, 0, 0, 1]], np.float32)  # [seed, step]
    metrics = {
        "episode/done": np.zeros((2, 4, 2)),
        "train/updates": updates,
        "train/kl": updates * np.array([[0.004], [0.008]]),
        "train/reward": np.array([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 8.0]]),
        "loss/critic": np.array([[0.0, 0.0, 2.0, 4.0], [0.0, 1.0, 0.0, 0.0]]),
        "safety/intervened": np.ones((2, 4, 2)) * np.array([0.0, 1.0])[None, None],
        "safety/box_infeasible": np.repeat(updates[:, :, None], 2, axis=2),
    }
    keys = diagnostic_keys(metrics)
    assert keys == sorted(k for k in metrics if k != "episode/done")
    rows = diagnostic_rows(metrics, keys, cfg, t_end=4, steps=4)
    got = [dict(zip(["seed", "chunk", "env_steps", *keys], r)) for r in rows]
    assert got[0]["seed"] == 3 and got[1]["seed"] == 4 and got[0]["env_steps"] == 8
    assert float(got[0]["train/kl"]) == 0.004 and float(got[1]["train/kl"]) == 0.008
    assert float(got[0]["train/reward"]) == 2.5  # a per-step metric: plain mean
    # An env-step metric that happens to be zero between updates is still a plain
    # mean (it is not update-time): 8 / 4.
    assert float(got[1]["train/reward"]) == 2.0
    assert float(got[1]["safety/box_infeasible"]) == 0.25
    assert float(got[0]["loss/critic"]) == 3.0 and float(got[1]["loss/critic"]) == 1.0
    assert float(got[0]["safety/intervened"]) == 0.5  # mean over envs, then steps
    assert float(got[0]["train/updates"]) == 0.25


def test_sharded_chunk_keeps_zero_size_leaves_sharded_across_calls():
    """MJX states hold zero-size fields; the chunk's outputs must come back with the
    shardings it was compiled for, or the second chunk of a multi-device run fails."""
    import jax
    import jax.numpy as jnp

    from shrl_jax.loop import Trainer
    from shrl_jax.sharding import seed_mesh, sharded_chunk

    def chunk(states, t0):
        nxt = jax.tree.map(lambda x: x + 1, states)
        return nxt, {"m": nxt["x"][:, None, 0] + t0}

    trainer = Trainer(cfg=None, algo=None, init=None, step=None, chunk=chunk, train=None)
    n = len(jax.devices())
    mesh = seed_mesh(2 * n)
    run = sharded_chunk(trainer, mesh)
    seed = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    states = jax.device_put(
        {"x": jnp.zeros((2 * n, 3)), "empty": jnp.zeros((2 * n, 16, 0))}, seed
    )
    for t in range(3):
        states, metrics = run(states, jnp.int32(t))
    np.testing.assert_array_equal(np.asarray(states["x"]), 3.0)
    assert states["empty"].sharding == seed


def test_late_tensorstore_callbacks_are_dropped_and_other_unraisables_kept(monkeypatch, capsys):
    """After a failed save, tensorstore reports writes that end after orbax closed its
    event loop as unraisable `RuntimeError('Event loop is closed')`: those are dropped,
    every other unraisable exception still reaches the previous hook."""
    from shrl_jax import runner

    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda report: seen.append(report.exc_value))
    runner._install_late_write_filter()
    runner._install_late_write_filter()  # once per process: a second call adds nothing

    class Raises:
        def __init__(self, exc):
            self.exc = exc

        def __del__(self):
            raise self.exc

    Raises(RuntimeError("Event loop is closed"))
    Raises(RuntimeError("something else"))
    Raises(ValueError("Event loop is closed"))
    assert [f"{type(e).__name__}: {e}" for e in seen] == [
        "RuntimeError: something else", "ValueError: Event loop is closed"]


def test_ci95_is_the_t_interval():
    # sd of 1..5 is sqrt(2.5); t(0.975, 4 dof) = 2.776445 (tables)
    assert ci95(np.arange(1.0, 6.0)) == pytest.approx(2.776445 * np.sqrt(2.5 / 5), rel=1e-6)
    assert ci95(np.array([3.0])) == 0.0 and ci95(np.array([])) == 0.0


def test_curve_averages_each_seeds_episodes_then_the_seeds():
    """Step 10: seed 0 ends two episodes (1, 3: mean 2), seed 1 one (4): mean 3 over two
    seeds. Step 20: only seed 1 (5): its value, no interval."""
    m = {"env_steps": np.array([10, 10, 20, 10]), "seed": np.array([0, 0, 1, 1]),
         "episode_return": np.array([1.0, 3.0, 5.0, 4.0])}
    steps, mean, ci = curve(m, "episode_return")
    np.testing.assert_array_equal(steps, [10, 20])
    np.testing.assert_allclose(mean, [3.0, 5.0])
    assert ci[0] == pytest.approx(ci95(np.array([2.0, 4.0]))) and ci[1] == 0.0


OLD_HEADER = ("seed,env,env_steps,episode_return,episode_cost,episode_cost_continuous,"
              "episode_length,wall_time_s")
"""metrics.csv before it counted the steps past the walls."""


def test_an_older_runs_metrics_read_nan_steps_and_a_resume_adds_the_column(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text(f"{OLD_HEADER}\n0,0,10,1.5,0,-2,10,1.0\n0,0,20,2.5,1,3,10,2.0\n")
    m = read_metrics(path)
    assert list(m) == list(CSV_COLUMNS)
    assert np.isnan(m["episode_violation_steps"]).all() and m["episode_return"][1] == 2.5
    with path.open("a") as f:
        f.write("0,0,2")  # a row cut short by a kill
    truncate_metrics(path, 10, CSV_COLUMNS)  # the resume's cut, from a checkpoint at 10
    assert path.read_text() == (",".join(CSV_COLUMNS) + "\n0,0,10,1.5,0,-2,nan,10,1.0\n")
    with path.open("a") as f:  # the resumed run's rows fit the header
        f.write("0,0,20,2.5,1,3,4,10,2.0\n")
    assert read_metrics(path)["episode_violation_steps"][1] == 4.0
    truncate_metrics(path, 20, CSV_COLUMNS)  # a current file is kept as it is
    assert read_metrics(path)["episode_violation_steps"][1] == 4.0
    path.write_text("seed,env,env_steps,what\n0,0,1,2\n")
    with pytest.raises(ValueError, match="not metrics.csv's"):
        truncate_metrics(path, 10, CSV_COLUMNS)
