"""Evaluation of a trained agent: its deterministic policy (`Algorithm.policy`), behind
the run's shield for the safe_* algorithms, on fresh starts of the task, one episode per
key, all episodes stepped together in one jitted scan."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shrl_jax.loop import Policy


def evaluate(env, policy: Policy, shield, keys: jax.Array, record_qpos: bool = False):
    """Runs one episode of `env.episode_length` steps (or to its termination) per key.

    Returns per-episode arrays [E]: `return`, `cost` (the summed 0/1 cost),
    `cost_continuous` (the summed per-step maximum of the constraints, as metrics.csv
    has it), `violation_steps` (steps past a wall), `interventions` (steps the shield
    changed the action), `length`; with
    `record_qpos`, also `qpos` [E, T + 1, nq] (the start and every step, for rendering).
    """
    n_steps = env.episode_length

    def episode(key):
        state = env.reset(key)

        def step(carry, _):
            state, pc, alive, sums = carry
            raw, pc = policy.act(pc, state.obs)
            executed, _, safety_m = shield.apply(
                state.obs[None],
                state.info["constraints"][None],
                env.limit_action(raw)[None],
            )
            nxt = env.step(state, executed[0])
            terms = {
                "return": nxt.reward,
                "cost": nxt.metrics["cost"],
                "cost_continuous": nxt.metrics["cost_continuous"],
                "violation_steps": nxt.metrics["violation"],
                "interventions": safety_m["safety/intervened"][0],
                "length": jnp.ones(()),
            }
            sums = {k: sums[k] + alive * v for k, v in terms.items()}
            alive = alive * (1.0 - nxt.done)
            qpos = nxt.pipeline_state.qpos if record_qpos else jnp.zeros(())
            return (nxt, pc, alive, sums), qpos

        zeros = {k: jnp.zeros(()) for k in ("return", "cost", "cost_continuous",
                                           "violation_steps", "interventions", "length")}
        init = (state, policy.init(state.obs), jnp.ones(()), zeros)
        (_, _, _, sums), qpos = jax.lax.scan(step, init, None, n_steps)
        if record_qpos:
            sums["qpos"] = jnp.concatenate([state.pipeline_state.qpos[None], qpos])
        return sums

    return jax.vmap(episode)(keys)
