"""Per-task, per-algorithm run defaults: the RunConfig keys that `algo=` sets for `env=`
before the user's own (which win). Every number a run starts from, in one place; the
algorithms' own hyperparameter defaults are their config dataclasses.

These are learning settings, so they live here and not in the tasks' specs
(`envs_mjx.registry.TaskSpec`): keyed by the registered task names, a task without an
entry of its own gets the algorithm's (the `None` entry; tests/test_task_registry.py
checks that every named entry is a registered task)."""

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
# the ranges below are per window of the original preset (10 steps of 1/60 s) and
# `run_defaults` scales them to the preset's window (`goal_range_scale`). ball_run reaches
# a return of ~1,000 in 15-20k steps, 150k is the measured run; the car runs the paper's
# length (~2,000 episodes of 500 steps).
_HIRO_BALL = {"steps": 150_000, "num_envs": 1, "hiro.goal_range": 0.3}
# Ball Run: goals as radius (up to 6 m) and angle, the high level's exploration noise
# 0.1 of its half-range (HIRO's meta noise over its goal range); docs/results.md, "HIRO's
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


def goal_range_scale(env_name: str, preset: str) -> float:
    """How much farther the agent travels in one HIRO window on `preset` than on the
    original preset: the ratio of their env steps' durations (a window is c steps, the
    physics per second is the same on every preset, so at a given speed the distance per
    window scales with dt). HIRO's goal ranges in RUN_DEFAULTS are stated for the original
    preset's window and multiplied by this: 1.0 on the original preset, 6.0 on bsg14's
    Ball Circle (windows of 1.0 s against 1/6 s), 2.0 on its Ball Run and Car Run. 1.0 for
    an env without presets (the probes). Measured (experiments/results/hiro_goal_scale/,
    reach.py): at top speed the ball covers 2.01 m per original window and 12.09 m per
    bsg14 Circle window, the car 0.57 m and 1.15 m per Run window, so every range keeps
    its ratio to the top reach (Circle 1.49x, Ball Run 2.98x, Car Run 1.74x). A given
    `hiro.goal_range=` wins (it is the user's, in metres / 10 for its own window), and a
    changed `hiro.c` is not scaled for."""
    from envs_mjx import registry  # the presets' timings: the task's own

    spec = registry.find_task(env_name)
    if spec is None or preset not in spec.presets or "original" not in spec.presets:
        return 1.0
    # rounded, as is the scaled range (0.3 * 6.0 = 1.7999999999999998): float noise
    return round(spec.presets[preset].dt / spec.presets["original"].dt, 9)


def run_defaults(algo: str, env_name: str, preset: str = "original") -> dict:
    """The dotted keys that `algo=` (a registered base algorithm) sets for `env=` and
    `preset=`: HIRO's goal range scaled to the preset's window (`goal_range_scale`), a
    constrained algorithm's cost limit per preset (COST_LIMITS)."""
    table = RUN_DEFAULTS.get(algo, {None: {}})  # none yet: the config's own defaults
    keys = dict(table.get(env_name, table[None]))
    if algo in CONSTRAINED:
        keys[f"{algo}.cost_limit"] = COST_LIMITS.get(preset, COST_LIMITS["original"])
    if "hiro.goal_range" in keys:
        scale = goal_range_scale(env_name, preset)
        if scale != 1.0:  # the original preset's ranges stay exactly as stated
            keys["hiro.goal_range"] = round(keys["hiro.goal_range"] * scale, 9)
    return keys
