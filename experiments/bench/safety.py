"""Throughput of the safety-layer projection: the paper's (onto the half-spaces,
`shrl_jax.safety.projection.project_batch`) and the shield's default, within the action box
(`project_into_box`, vmapped). `bench_safety` measures each case in a subprocess on one
core (`python -m experiments.bench.safety K REPEATS box|free`, one JSON line).
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.report import cores, machine_stamp, run_json
from shrl_jax.safety.projection import project_batch, project_into_box


def _random_instances(key: jax.Array, batch: int, k: int, a_dim: int):
    """A mix of safe, singly and multiply active, and some infeasible instances."""
    k_a, k_g, k_x, k_c, k_o = jax.random.split(key, 5)
    action = 2.0 * jax.random.normal(k_a, (batch, a_dim))
    g = jax.random.normal(k_g, (batch, k, a_dim))
    x0 = jax.random.normal(k_x, (batch, a_dim))
    c = jax.random.normal(k_c, (batch, k))
    # Mostly feasible around x0; a negative offset now and then makes it infeasible.
    offset = jax.random.normal(k_o, (batch, k)) + 0.5
    h = c + jnp.einsum("bka,ba->bk", g, x0) + offset
    return action, c, g, h


def benchmark_projection(
    batch: int = 4096,
    K: int = 2,
    A: int = 2,
    repeats: int = 20,
    seed: int = 0,
    box: bool = False,
) -> dict:
    """Projected actions per second of ``jax.jit(project_batch)`` on this machine
    (``box``: of ``jax.jit(jax.vmap(project_into_box))``, bounds [-1, 1]).

    Args:
      batch: actions projected per call.
      K: constraints per action.
      A: action dimension.
      repeats: timed calls after compilation; the median is reported.
      seed: PRNG seed of the random instances.
      box: time the projection within the action box instead.

    Returns:
      dict with ``actions_per_s`` (batch / median call time), ``median_s``,
      ``min_s``, ``compile_s`` (lowering + compilation, timed separately from the
      runs), ``batch``, ``K``, ``A``, ``box``, ``repeats`` and ``backend``.
    """
    args = _random_instances(jax.random.key(seed), batch, K, A)
    args = jax.block_until_ready(args)
    fn = jax.jit(jax.vmap(project_into_box) if box else project_batch)

    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up run, not timed

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    median_s = float(np.median(times))
    return {
        "K": K,
        "A": A,
        "box": box,
        "batch": batch,
        "repeats": repeats,
        "compile_s": round(compile_s, 4),
        "median_s": median_s,
        "min_s": float(np.min(times)),
        "actions_per_s": batch / median_s,
        "backend": jax.default_backend(),
    }


def bench_safety(quick: bool) -> str:
    """Projected actions per second of the safety layer (one core): onto the half-spaces at
    K = 1, 2, 4, and within the action box at K = 2 (the shield's default)."""
    rows = []
    core = str(cores()[0])
    for k, box in ((1, False), (2, False), (4, False), (2, True)):
        cmd = ["taskset", "-c", core, sys.executable, "-m", "experiments.bench.safety", str(k),
               "5" if quick else "20", "box" if box else "free"]
        r = run_json(cmd, None, 1800)
        if "error" in r:
            raise RuntimeError(f"safety benchmark K={k} box={box} failed: {r['error']}")
        kind = "within the box [-1, 1]^2 (shield default)" if box else "onto the half-spaces"
        rows.append(f"| {kind} | {k} | {r['batch']} | {r['actions_per_s']:,.0f} | "
                    f"{1e3 * r['median_s']:.2f} | {r['compile_s']:.1f} |")
        print(rows[-1], flush=True)
    cmd = "python -m experiments.bench safety" + (" quick=true" if quick else "")
    return (
        f"### Safety-layer projection\n\nCommand: `{cmd}` (`jit(vmap(project))` and "
        "`jit(vmap(project_into_box))`, A = 2, exact active-set enumeration; one core; "
        "median of repeats)\n\n"
        f"Machine: {machine_stamp()}\n\n"
        "| projection | K constraints | batch | projected actions/s | ms per batch | "
        "compile s |\n"
        "|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    k, repeats, kind = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    print(json.dumps(benchmark_projection(4096, K=k, repeats=repeats, box=kind == "box")))
