"""The MuJoCo C backend's way into the host, against jax.pure_callback, in one process.

    python -m experiments.bench.host_call [calls=2000] [repeats=5] [help]

Times, inside one jitted scan, a host callback that does nothing but hand its arguments
back, with the argument count of a physics step (7 arrays in, 5 out, 16 simulations'
worth) and with one array each way: `jax.pure_callback` (which copies every argument
into a jax.Array first) beside `envs_mjx.physics.host_call` (numpy views of XLA's
buffers). Then the backend's host step itself for 1 and 16 ball_run simulations, and
MuJoCo's own `mujoco.batch` step inside it. Figures are medians of the repeats no other
process disturbed (experiments.bench.timing). Prints a markdown table.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from experiments.bench.report import machine_stamp
from experiments.bench.timing import summarize, timed_repeats
from experiments.cli import parse_overrides

DEFAULTS = {"calls": 2000, "repeats": 5}
DOCS = {"calls": "callbacks per timed scan", "repeats": "clean repeats per figure"}
N_SIMS = 16
# The physics step's arguments: qpos, qvel, act, qacc_warmstart, time, action, active
# (MujocoState's leaves and the two inputs); its results: the state's five leaves.
STEP_ARGS = ((7,), (6,), (0,), (6,), (), (2,), ())
STEP_RESULTS = 5


def _per_call_us(callback_of, shapes, calls: int, repeats: int) -> dict:
    """us per call of `callback_of(host_fn, result_shapes, *args)` in a jitted scan."""
    import jax
    import jax.numpy as jnp

    args = [jnp.zeros((N_SIMS, *s), jnp.float32) for s in shapes]
    n_out = min(len(args), STEP_RESULTS)
    results = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in args[:n_out]]

    def echo(*xs):
        return [np.asarray(x) for x in xs[:n_out]]

    @jax.jit
    def run(args):
        def body(args, _):
            out = callback_of(echo, results, *args)
            return [o + 1.0 for o in out] + list(args[n_out:]), None

        return jax.lax.scan(body, args, None, length=calls)[0]

    jax.block_until_ready(run(args))

    def once():
        t0 = time.perf_counter()
        jax.block_until_ready(run(args))
        wall = time.perf_counter() - t0
        return {"wall_s": wall, "us": wall / calls * 1e6}

    runs = timed_repeats(once, repeats)
    return summarize([r["us"] for r in runs], [r["disturbed"] for r in runs], repeats)


def _host_step_us(n: int, repeats: int, steps: int = 500) -> tuple[dict, dict]:
    """us per call of ball_run's host step for n simulations, and of mujoco.batch's step
    alone (the physics inside it)."""
    import jax
    import jax.numpy as jnp

    import envs_mjx

    env = envs_mjx.make("ball_run", preset="bsg14", backend="mujoco")
    phys = env.physics
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), n))
    state = jax.tree.map(np.asarray, states.pipeline_state)
    action = np.zeros((n, 2), np.float32)
    controls = np.asarray(jax.vmap(env.agent.controls)(jnp.asarray(action)))
    wrench = np.asarray(
        jax.vmap(env.agent.wrench)(state.qpos, state.qvel, jnp.asarray(action))
    )
    active = np.ones((n,), bool)
    batch, views = phys._pool.acquire(n)
    phys._pool.release(n, (batch, views))

    def timed(work):
        def once():
            t0 = time.perf_counter()
            for _ in range(steps):
                work()
            wall = time.perf_counter() - t0
            return {"wall_s": wall, "us": wall / steps * 1e6}

        runs = timed_repeats(once, repeats)
        return summarize([r["us"] for r in runs], [r["disturbed"] for r in runs], repeats)

    host = timed(lambda: phys._host_step(state, controls, wrench, active))
    physics = timed(lambda: batch.step(None))
    return host, physics


def main(argv: list[str]) -> int:
    cfg = parse_overrides(argv, DEFAULTS, DOCS)
    import jax

    from envs_mjx.physics import host_call

    def pure(fn, results, *args):
        return jax.pure_callback(fn, results, *args, vmap_method="broadcast_all")

    calls, repeats = cfg["calls"], cfg["repeats"]
    print(f"Machine: {machine_stamp()}\n")
    print("| what | jax.pure_callback (us) | host_call (us) | ratio |")
    print("|---|---|---|---|")
    for label, shapes in (
        (f"echo, 7 arrays in and 5 out ({N_SIMS} sims)", STEP_ARGS),
        (f"echo, 1 array in and out ({N_SIMS} x 24 floats)", ((24,),)),
    ):
        theirs = _per_call_us(pure, shapes, calls, repeats)
        ours = _per_call_us(host_call, shapes, calls, repeats)
        flag = " (flagged)" if theirs["flagged"] or ours["flagged"] else ""
        print(f"| {label} | {theirs['median']:,.1f} | {ours['median']:,.1f} | "
              f"{theirs['median'] / ours['median']:.1f}x{flag} |")
    print("\n| ball_run sims | host step (us) | of which mujoco.batch step (us) |")
    print("|---|---|---|")
    for n in (1, N_SIMS):
        host, physics = _host_step_us(n, repeats)
        flag = " (flagged)" if host["flagged"] or physics["flagged"] else ""
        print(f"| {n} | {host['median']:,.1f} | {physics['median']:,.1f}{flag} |")
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
