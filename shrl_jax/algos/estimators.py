"""The on-policy algorithms' pure estimators: the diagonal Gaussian's log-density, KL and
entropy, conjugate gradient, GAE, shuffled minibatch epochs, and a finiteness check.
Functions of arrays only: no networks, no configs."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax

_LOG_2PI_E = math.log(2.0 * math.pi * math.e)
_LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
    """log N(x; mean, diag(exp(log_std)^2)), summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_kl(mean0, log_std0, mean1, log_std1) -> jax.Array:
    """KL(N0 || N1) of diagonal Gaussians, summed over the last axis."""
    var0, var1 = jnp.exp(2.0 * log_std0), jnp.exp(2.0 * log_std1)
    return jnp.sum(
        log_std1 - log_std0 + (var0 + (mean0 - mean1) ** 2) / (2.0 * var1) - 0.5,
        axis=-1,
    )


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Differential entropy of a diagonal Gaussian, summed over the last axis."""
    return jnp.sum(log_std + 0.5 * _LOG_2PI_E, axis=-1)


def conjugate_gradient(matvec, b: jax.Array, iters: int, tol: float = 1e-10):
    """Approximately solves A x = b for symmetric positive definite A, from x = 0.

    `iters` iterations of textbook CG (a fixed count, so it compiles to a scan); once
    the residual's squared norm falls below `tol` the iterate is frozen, so a system
    solved early never divides by a vanishing r^T r.
    """

    def body(carry, _):
        x, r, p, rr = carry
        active = rr > tol
        ap = matvec(p)
        pap = jnp.vdot(p, ap)
        alpha = jnp.where(active, rr / jnp.where(active, pap, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = jnp.vdot(r, r)
        beta = jnp.where(active, rr_new / jnp.where(active, rr, 1.0), 0.0)
        p = jnp.where(active, r + beta * p, p)
        rr = jnp.where(active, rr_new, rr)
        return (x, r, p, rr), None

    x0 = jnp.zeros_like(b)
    (x, _, _, _), _ = jax.lax.scan(body, (x0, b, b, jnp.vdot(b, b)), None, iters)
    return x


def gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminals: jax.Array,
    dones: jax.Array,
    gamma: float,
    lam: float,
) -> jax.Array:
    """Generalised advantage estimates (GAE paper, eq. 16) over a [T, ...] rollout.

    delta_t = r_t + gamma (1 - terminal_t) V(s'_t) - V(s_t), with s'_t the true next
    observation (`final_obs`: across a time-limit truncation it is the last state of
    the finished episode, not the restart), and
    A_t = delta_t + gamma lam (1 - done_t) A_{t+1}, A_T = 0: the recursion stops at
    every episode end (done = terminated or truncated), the bootstrap only at a true
    termination. Returns A [T, ...].
    """

    def back(adv_next, xs):
        r, v, nv, term, done = xs
        delta = r + gamma * (1.0 - term) * nv - v
        adv = delta + gamma * lam * (1.0 - done) * adv_next
        return adv, adv

    _, adv = jax.lax.scan(
        back,
        jnp.zeros_like(rewards[0]),
        (rewards, values, next_values, terminals, dones),
        reverse=True,
    )
    return adv


def all_finite(tree) -> jax.Array:
    """[] bool: every element of every leaf of `tree` is finite."""
    return jnp.all(jnp.array([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def minibatch_epochs(loss_fn, tx, params, opt, data, key, epochs: int, minibatches: int):
    """`epochs` shuffled passes of `minibatches` optimiser steps of `tx` on
    loss_fn(params, minibatch of `data`) (a pytree with a leading sample axis; a
    remainder that does not fill a minibatch is left out of that epoch).
    Returns (params, opt state, losses [epochs, minibatches])."""
    n = jax.tree.leaves(data)[0].shape[0]
    mb = n // minibatches

    def minibatch(carry, idx):
        params, opt = carry
        loss, grads = jax.value_and_grad(loss_fn)(
            params, jax.tree.map(lambda x: x[idx], data)
        )
        updates, opt = tx.update(grads, opt, params)
        return (optax.apply_updates(params, updates), opt), loss

    def epoch(carry, _):
        params, opt, key = carry
        key, k_perm = jax.random.split(key)
        perm = jax.random.permutation(k_perm, n)[: mb * minibatches]
        (params, opt), losses = jax.lax.scan(
            minibatch, (params, opt), perm.reshape(minibatches, mb)
        )
        return (params, opt, key), losses

    # The key rides in the carry: jax 0.10.2's key-reuse checker wrongly flags a
    # vmapped scan over an array of keys (its xs) as reusing them.
    (params, opt, _), losses = jax.lax.scan(epoch, (params, opt, key), None, epochs)
    return params, opt, losses
