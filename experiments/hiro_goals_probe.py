"""Probes a HIRO run's latest checkpoint: where its high level puts the goals, what its
critic says about them, and what the low level makes of fixed goals.

    python -m experiments.hiro_goals_probe out=<run dir> episodes=4 [evaluate=false]

Per trained seed, on the last 3,000 windows of the seed's high-level buffer: the
deterministic goal mu_hi(s) (norm, |angle| from +x, share at the bound per dim), the
critic's Q1 at the policy's goal norm by angle (-60..60 degrees); the critic against
what any policy can earn: min(Q1, Q2)(s, mu_hi(s)) beside r_max / (1 - gamma), r_max
the largest window reward in the whole buffer (a value above it is overestimation,
since truncated episodes bootstrap), and how that value moves when the task's invariant
observation dims (Run: 0.1 x) are shifted by 1.0 (10 m), which the return does not
depend on; and (unless evaluate=false) the evaluated
return and continuous cost of the deterministic policy, of the policy with its goal
turned straight ahead (same norm, y = 0) and of constant goals (the same goal at every
decision). Prints; writes nothing. docs/results.md, "HIRO's defaults", quotes its figures.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

from experiments.cli import parse_overrides

DEFAULTS = {"out": "", "episodes": 4, "eval_seed": 7, "evaluate": True}
DOCS = {"out": "the HIRO run directory", "episodes": "episodes per evaluated policy",
        "eval_seed": "seed of the evaluation's starts",
        "evaluate": "also evaluate the policy, turned straight and constant goals"}
SHIFT = 1.0
"""Shift of the invariant obs dims at which the critic is read again (Run: 10 m)."""
ANGLES = (-60, -40, -20, 0, 20, 40, 60)
"""Degrees from +x at which the critic is read."""


def main(argv: list[str]) -> int:
    opts = parse_overrides(argv, DEFAULTS, DOCS)
    # A copy: the run may still be writing checkpoints.
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir) / "run"
        shutil.copytree(opts["out"], tmp, ignore=shutil.ignore_patterns("tensorboard"))
        return _probe(opts, tmp)


def _probe(opts: dict, tmp: Path) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from shrl_jax.algos.hiro import evaluation_policy
    from shrl_jax.algos.hiro_goals import action_from_goal
    from shrl_jax.evaluation import evaluate
    from shrl_jax.run_files import read_config
    from shrl_jax.runner import Run

    cfg = read_config(tmp)
    run = Run(cfg, tmp, log=lambda *a: None)
    states, t = run.load_latest()
    algo = run.trainer.algo
    h = algo.cfg
    r = h.goal_range
    print(f"{opts['out']}: checkpoint at {int(t) * cfg.num_envs} env steps per seed, "
          f"goals {h.goal_shape} {r}")
    consts = [(r, 0.0), (0.5 * r, 0.0), (0.7071 * r, 0.7071 * r)]
    if h.goal_shape == "box":
        consts += [(r, r), (1.4142 * r, 0.0), (2 * r, 0.0)]
    keys = jax.random.split(jax.random.key(opts["eval_seed"]), opts["episodes"])
    for i in range(cfg.seeds):
        s = jax.tree.map(lambda x, i=i: x[i], states)
        n = int(s.high_buffer.size)
        obs = s.high_buffer.data.obs[max(0, n - 3000) : n]
        g = algo.high_goal(s.high.actor, obs)
        norm = jnp.linalg.norm(g, axis=-1)
        angle = jnp.degrees(jnp.arctan2(g[:, 1], g[:, 0]))
        at = np.asarray(jnp.mean(jnp.abs(g) >= 0.99 * r, axis=0))

        def q(goal, s=s):
            a = action_from_goal(goal, h.goal_shape, r)
            return algo.high.q_values(s.high.critic, obs, a)[0]

        q_by_angle = [
            float(jnp.mean(q(norm[:, None] * jnp.array([np.cos(a), np.sin(a)]))))
            for a in np.radians(ANGLES)
        ]

        bound = float(jnp.max(s.high_buffer.data.reward[:n])) / (1.0 - h.high.gamma)
        value = lambda o, s=s: jnp.minimum(
            *algo.high.q_values(s.high.critic, o, algo.high.policy(s.high.actor, o)))
        v = value(obs)
        dims = list(run.env.invariant_obs)
        moves = [float(jnp.median(value(obs.at[:, dims].add(d)) - v)) if dims else 0.0
                 for d in (-SHIFT, SHIFT)]
        print(f"seed {cfg.seed + i}: high critic min(Q1, Q2)(s, mu_hi) median "
              f"{float(jnp.median(v)):.0f} (p5 {float(jnp.percentile(v, 5)):.0f}, p95 "
              f"{float(jnp.percentile(v, 95)):.0f}) against r_max / (1 - gamma) = "
              f"{bound:.0f}; with invariant obs dims {dims} shifted by -+{SHIFT}: "
              f"{moves[0]:+.0f} / {moves[1]:+.0f}")

        def policy(const=None, straight=False, s=s):
            def decide(o):
                new = algo.high_goal(s.high.actor, o) if const is None else jnp.array(const)
                return jnp.stack([jnp.linalg.norm(new), 0.0]) if straight else new

            return evaluation_policy(algo, s, decide)

        print(f"  mu_hi norm {float(jnp.mean(norm)):.3f}, |angle| "
              f"{float(jnp.mean(jnp.abs(angle))):.0f} deg, at the bound x {at[0]:.2f} "
              f"y {at[1]:.2f}; Q1 by angle {ANGLES}: {np.round(q_by_angle, 2).tolist()}")
        if not opts["evaluate"]:
            continue
        rows = [("policy", policy()), ("policy turned straight", policy(straight=True))]
        rows += [(f"constant ({x:.2f}, {y:.2f})", policy(const=(x, y))) for x, y in consts]
        evals = []
        for name, p in rows:
            e = jax.jit(lambda k, p=p: evaluate(run.env, p, run.shield, k))(keys)
            evals.append(f"{name} {float(jnp.mean(e['return'])):.0f} / "
                         f"{float(jnp.mean(e['cost_continuous'])):+.0f}")
        print("  return / continuous cost: " + "; ".join(evals))
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
