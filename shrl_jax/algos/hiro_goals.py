"""HIRO's goal space (Nachum et al. 2018), as pure functions: the goal transition, the
low level's intrinsic reward and observation, the high level's window and its reward
(paper eq. 4), and the off-policy goal relabelling (HIRO eq. 5)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

GOAL_DIMS = 2
"""The goal lives on obs[0:2] (0.1 * the agent's xy in metres, in every task)."""
SQRT_EPS = 1e-10
"""Inside the sqrt of the intrinsic reward (its gradient at 0 stays finite)."""
GOAL_SHAPES = ("box", "disc", "polar")
"""The goal sets: the box |g_i| <= goal_range; the disc ||g|| <= goal_range, reached
from the high level's unit-box action by a radial stretch (disc) or as radius and
angle (polar)."""


def goal_from_action(u: jax.Array, shape: str, goal_range: float) -> jax.Array:
    """The goal of a high-level action u. box: the action is the goal (its TD3 acts
    within +-goal_range). disc and polar: u lies in the unit box (its TD3's bounds).
    disc stretches it radially onto the disc, g = goal_range * u ||u||_inf / ||u||_2,
    so that the box's boundary lands on the circle and its corner (1, 1) asks no
    farther than (1, 0) does (but at 45 degrees). polar reads u as radius and angle,
    g = goal_range (1 + u_0) / 2 (cos pi u_1, sin pi u_1): the actor's tanh saturates
    toward the zero goal or straight back (u_1 = +-1), and straight ahead (+x) is
    its centre."""
    if shape == "box":
        return u
    if shape == "polar":
        radius = goal_range * (1.0 + u[..., :1]) / 2.0
        angle = jnp.pi * u[..., 1:2]
        return radius * jnp.concatenate([jnp.cos(angle), jnp.sin(angle)], axis=-1)
    sup = jnp.max(jnp.abs(u), axis=-1, keepdims=True)
    norm = jnp.linalg.norm(u, axis=-1, keepdims=True)
    return goal_range * u * jnp.where(norm > 1e-12, sup / jnp.maximum(norm, 1e-12), 1.0)


def action_from_goal(g: jax.Array, shape: str, goal_range: float) -> jax.Array:
    """The inverse of `goal_from_action` (for a relabelled goal: the critic's input)."""
    if shape == "box":
        return g
    if shape == "polar":
        norm = jnp.sqrt(jnp.sum(g**2, axis=-1, keepdims=True))
        angle = jnp.arctan2(g[..., 1:2], g[..., 0:1])
        return jnp.concatenate([2.0 * norm / goal_range - 1.0, angle / jnp.pi], axis=-1)
    sup = jnp.max(jnp.abs(g), axis=-1, keepdims=True)
    norm = jnp.linalg.norm(g, axis=-1, keepdims=True)
    ratio = jnp.where(sup > 1e-12, norm / jnp.maximum(sup, 1e-12), 1.0)
    return g * ratio / goal_range


def project_goal(g: jax.Array, shape: str, goal_range: float) -> jax.Array:
    """The nearest goal in the goal set: clipped per dim (box), scaled onto the disc
    (disc, polar)."""
    if shape == "box":
        return jnp.clip(g, -goal_range, goal_range)
    norm = jnp.linalg.norm(g, axis=-1, keepdims=True)
    return g * jnp.minimum(1.0, goal_range / jnp.maximum(norm, 1e-12))



def goal_transition(obs: jax.Array, goal: jax.Array, next_obs: jax.Array) -> jax.Array:
    """h(s, g, s') = s + g - s' on the goal dims: the same world target, from s'."""
    k = goal.shape[-1]
    return obs[..., :k] + goal - next_obs[..., :k]


def intrinsic_reward(obs: jax.Array, goal: jax.Array, next_obs: jax.Array) -> jax.Array:
    """HIRO's low-level reward -||s + g - s'|| (1e-10 inside the sqrt)."""
    d = goal_transition(obs, goal, next_obs)
    return -jnp.sqrt(jnp.sum(d**2, axis=-1) + SQRT_EPS)


def low_observation(obs: jax.Array, goal: jax.Array, sees_xy: bool) -> jax.Array:
    """What the low level observes: (s, g), without the absolute xy unless `sees_xy`."""
    k = goal.shape[-1]
    return jnp.concatenate([obs if sees_xy else obs[..., k:], goal], axis=-1)


class HighTransition(NamedTuple):
    """One high-level window of up to c steps."""

    obs: jax.Array
    """[O] s_t, where the goal was chosen."""
    goal: jax.Array
    """[k] g_t, the goal chosen (relabelled when sampled)."""
    reward: jax.Array
    """[] high_reward_scale * sum of (env reward - eta * correction) over the window."""
    next_obs: jax.Array
    """[O] s_{t+c}: the true obs after the window (final_obs at an episode end)."""
    terminal: jax.Array
    """[] 1.0 where the window ended by a termination (truncation: 0, bootstrap)."""
    states: jax.Array
    """[c, O] s_t .. s_{t+c-1} (rows past `length` are stale)."""
    actions: jax.Array
    """[c, A] the raw low-level actions a_t .. a_{t+c-1}."""
    length: jax.Array
    """[] int32: valid steps of the window (c unless an episode end cut it)."""


def relabel(
    low_action,
    batch: HighTransition,
    key: jax.Array,
    goal_range: float,
    num_candidates: int = 10,
    std: float = 0.5,
    shape: str = "box",
) -> tuple[jax.Array, jax.Array]:
    """HIRO's off-policy correction of a batch of windows (Nachum et al. 2018, eq. 5).

    `low_action(states [..., O], goals [..., k]) -> [..., A]` is the current low policy.
    Returns (goals [B, k], the index of the chosen candidate [B]): 0 = the stored goal,
    1 = s_{t+c} - s_t, 2.. = Gaussian draws around it (std `std * goal_range` per dim),
    all projected into the goal set (`project_goal` of `shape`). The score of a
    candidate g~ is -sum_{i < length} ||a_i - mu_lo(s_i, g~ + s_t - s_i)||^2 (the goal
    transition from g~ in closed form); ties go to the lowest index, so the stored goal
    is kept when it explains the actions as well as any other.
    """
    b, k = batch.goal.shape
    c = batch.states.shape[1]
    start = batch.obs[:, :k]
    diff = batch.next_obs[:, :k] - start
    noise = jax.random.normal(key, (b, num_candidates - 2, k)) * (std * goal_range)
    cands = jnp.concatenate(
        [batch.goal[:, None], diff[:, None], diff[:, None] + noise], axis=1
    )
    cands = project_goal(cands, shape, goal_range)  # [B, N, k]
    to_start = start[:, None, :] - batch.states[:, :, :k]  # [B, c, k]
    valid = (jnp.arange(c) < batch.length[:, None]).astype(jnp.float32)  # [B, c]

    def score(cand):
        """-sum_i ||a_i - mu_lo(s_i, g~_i)||^2 of one candidate per window [B, k],
        with g~_i = g~ + s_t - s_{t+i}."""
        pred = low_action(batch.states, cand[:, None, :] + to_start)  # [B, c, A]
        err = jnp.sum((batch.actions - pred) ** 2, axis=-1)  # [B, c]
        return -jnp.sum(err * valid, axis=-1)

    # One candidate at a time: the low policy's activations for all N candidates at
    # once ([seeds, B, N, c, 64] under the seed vmap, 41 MB per layer at 16 seeds)
    # leave the cache, and that ran the relabelling at a third of the matmul rate.
    scores = jax.lax.map(score, jnp.swapaxes(cands, 0, 1))  # [N, B]
    best = jnp.argmax(scores.T, axis=-1)
    chosen = jnp.take_along_axis(cands, best[:, None, None], axis=1)[:, 0]
    return chosen, best


def window_reward(
    rewards: jax.Array, corrections: jax.Array, eta: float, scale: float
) -> jax.Array:
    """The high level's reward of a window: scale * sum_i (R_i - eta * correction_i)
    (paper eq. 4 per step, summed over the window's steps on the last axis)."""
    return scale * jnp.sum(rewards - eta * corrections, axis=-1)
