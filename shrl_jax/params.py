"""Per-task, per-algorithm run defaults: the RunConfig keys that `algo=` sets for `env=`
before the user's own (which win). Every number a run starts from, in one place; the
algorithms' own hyperparameter defaults are their config dataclasses."""

from __future__ import annotations

# TRPO: 16 envs x 128 steps = 2,048 transitions per seed and update (the reference batch;
# 16 envs per seed make the env step a batch of 16 x seeds); a chunk (progress line,
# metrics, checkpoint) is 20 rollouts. 1,000 updates on the ball tasks, half on the slower
# car (episodes of 500 steps).
_TRPO_CHUNK = 16 * 128 * 20
_TRPO = {"num_envs": 16, "trpo.rollout_steps": 128, "chunk_steps": _TRPO_CHUNK}

# HIRO: the goal range follows the agent's reach per window of c = 10 steps (shrl_jax.algos.hiro);
# ball_run reaches a return of ~1,000 in 15-20k steps, 150k is the measured run; the car
# runs the paper's length (~2,000 episodes of 500 steps).
_HIRO_BALL = {"steps": 150_000, "num_envs": 1, "hiro.goal_range": 0.3}

RUN_DEFAULTS: dict[str, dict[str | None, dict]] = {
    "td3": {None: {}},
    "trpo": {
        "ball_circle": {**_TRPO, "steps": 2_048_000},
        "ball_run": {**_TRPO, "steps": 2_048_000},
        "car_run": {**_TRPO, "steps": 1_024_000},
        None: {**_TRPO, "steps": _TRPO_CHUNK},  # any other env (the probes)
    },
    "hiro": {
        "ball_circle": _HIRO_BALL,
        "ball_run": _HIRO_BALL,
        "car_run": {"steps": 1_000_000, "num_envs": 1, "hiro.goal_range": 0.1},
        None: _HIRO_BALL,
    },
}
"""algorithm -> env (None: any other) -> dotted RunConfig keys."""


def run_defaults(algo: str, env_name: str) -> dict:
    """The dotted keys that `algo=` (a registered base algorithm) sets for `env=`."""
    table = RUN_DEFAULTS[algo]
    return dict(table.get(env_name, table[None]))
