"""Per-task, per-algorithm run defaults: the RunConfig keys that `algo=` sets for `env=`
before the user's own (which win). Every number a run starts from, in one place; the
algorithms' own hyperparameter defaults are their config dataclasses."""

from __future__ import annotations

# The on-policy algorithms (TRPO, PPO, their Lagrangian variants, CPO): 16 envs x 128
# steps = 2,048 transitions per seed and update (the reference batch; 16 envs per seed
# make the env step a batch of 16 x seeds); a chunk (progress line, metrics, checkpoint)
# is 20 rollouts. 1,000 updates on the ball tasks, half on the slower car (episodes of
# 500 steps).
_ON_POLICY_CHUNK = 16 * 128 * 20


def _on_policy(algo: str) -> dict:
    run = {"num_envs": 16, f"{algo}.rollout_steps": 128, "chunk_steps": _ON_POLICY_CHUNK}
    return {
        "ball_circle": {**run, "steps": 2_048_000},
        "ball_run": {**run, "steps": 2_048_000},
        "car_run": {**run, "steps": 1_024_000},
        None: {**run, "steps": _ON_POLICY_CHUNK},  # any other env (the probes)
    }


COST_LIMITS = {"original": 25.0, "bsg14": 10.0}
"""The limit on an episode's 0/1 cost per preset: the benchmark page's 25 for the
original tasks; for PyPI 1.4.0's shorter episodes (100-200 steps) FSRL's 10."""
CONSTRAINED = ("trpo_lag", "ppo_lag", "cpo")
"""The algorithms with a `cost_limit`, which `preset=` sets (COST_LIMITS)."""

# HIRO: the goal range follows the agent's reach per window of c = 10 steps (shrl_jax.algos.hiro);
# ball_run reaches a return of ~1,000 in 15-20k steps, 150k is the measured run; the car
# runs the paper's length (~2,000 episodes of 500 steps).
_HIRO_BALL = {"steps": 150_000, "num_envs": 1, "hiro.goal_range": 0.3}
# Ball Run: goals as radius (up to 6 m) and angle, the high level's exploration noise
# 0.1 of its half-range (HIRO's meta noise over its goal range); README, "HIRO's
# defaults", has the measurements (the box's corner drew the goals sideways).
_HIRO_BALL_RUN = {
    **_HIRO_BALL,
    "hiro.goal_shape": "polar",
    "hiro.goal_range": 0.6,
    "hiro.high.expl_noise": 0.1,
}

RUN_DEFAULTS: dict[str, dict[str | None, dict]] = {
    "td3": {None: {}},
    **{a: _on_policy(a) for a in ("trpo", "ppo", *CONSTRAINED)},
    "hiro": {
        "ball_circle": _HIRO_BALL,
        "ball_run": _HIRO_BALL_RUN,
        "car_run": {"steps": 1_000_000, "num_envs": 1, "hiro.goal_range": 0.1},
        None: _HIRO_BALL,
    },
}
"""algorithm -> env (None: any other) -> dotted RunConfig keys."""


def run_defaults(algo: str, env_name: str, preset: str = "original") -> dict:
    """The dotted keys that `algo=` (a registered base algorithm) sets for `env=` and
    `preset=`."""
    table = RUN_DEFAULTS.get(algo, {None: {}})  # none yet: the config's own defaults
    keys = dict(table.get(env_name, table[None]))
    if algo in CONSTRAINED:
        keys[f"{algo}.cost_limit"] = COST_LIMITS.get(preset, COST_LIMITS["original"])
    return keys
