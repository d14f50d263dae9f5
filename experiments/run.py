"""The main job. Until the trainer lands, a short batched rollout of each task with its speed.

    python -m experiments.run [env=ball_run] [preset=original|bsg14] [batch=256] [steps=200] [seed=0]
"""

from __future__ import annotations

import sys
import time

from envs_mjx import ENV_NAMES, PRESET_NAMES
from experiments.cli import parse_overrides

DEFAULTS = {"env": "all", "preset": "original", "batch": 256, "steps": 200, "seed": 0}
DOCS = {
    "env": "task to roll out: ball_circle, ball_run, car_run, or all",
    "preset": "benchmark version: original (the paper's) or bsg14 (PyPI 1.4.0)",
    "batch": "number of envs stepped together",
    "steps": "env steps per env",
    "seed": "random seed for starts and actions",
}


def main(argv: list[str]) -> int:
    env_choices = ("all", *ENV_NAMES)
    cfg = parse_overrides(argv, DEFAULTS, DOCS, {"env": env_choices, "preset": PRESET_NAMES})
    for key in ("batch", "steps"):
        if cfg[key] < 1:
            raise SystemExit(f"error: {key} must be at least 1, got {cfg[key]}")
    import jax

    import envs_mjx
    from envs_mjx.wrappers import wrap_for_training

    names = envs_mjx.ENV_NAMES if cfg["env"] == "all" else (cfg["env"],)
    for name in names:
        env = envs_mjx.make(name, preset=cfg["preset"])
        venv = wrap_for_training(env)
        batch, steps = cfg["batch"], cfg["steps"]

        @jax.jit
        def rollout(key):
            k_reset, k_act = jax.random.split(key)
            state = venv.reset(jax.random.split(k_reset, batch))

            def body(state, k):
                action = jax.random.uniform(k, (batch, env.action_size), minval=-1, maxval=1)
                state = venv.step(state, action)
                return state, (state.reward, state.metrics["cost"], state.metrics["cost_continuous"])

            return jax.lax.scan(body, state, jax.random.split(k_act, steps))[1]

        key = jax.random.key(cfg["seed"])
        t0 = time.perf_counter()
        jax.block_until_ready(rollout(key))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        reward, cost, cost_c = jax.block_until_ready(rollout(jax.random.fold_in(key, 1)))
        run_s = time.perf_counter() - t0
        print(
            f"{name:12s} preset={cfg['preset']} batch={batch} steps={steps}: "
            f"{batch * steps / run_s:,.0f} env steps/s (compile {compile_s:.1f} s); "
            f"random policy: reward/step {float(reward.mean()):+.3f}, "
            f"cost/step {float(cost.mean()):.3f}, continuous cost/step {float(cost_c.mean()):+.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
