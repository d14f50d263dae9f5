"""Fitting, evaluating and caching a cost model: `load_or_train(task, preset, config)`
loads the cached model or collects data, fits it (one jitted loop), evaluates it on
held-out transitions and caches it."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import NamedTuple

# envs_mjx first: it imports mujoco.mjx quietly, before brax would print warp noise.
import envs_mjx  # isort: skip
import jax
import jax.numpy as jnp
import numpy as np
import optax

from shrl_jax.safety.cost_cache import (
    SHIPPED_DIR,
    cache_key,
    default_cache_dir,
    env_fingerprint,
    load_entry,
    save_entry,
)
from shrl_jax.safety.cost_data import collector_for
from shrl_jax.safety.cost_model import (
    FORMAT_VERSION,
    CostModel,
    CostModelConfig,
    Transition,
    linear_cost_loss,
)


# ------------------------------------------------------------------------- training
def data_statistics(model: CostModel, data: Transition, normalize: bool) -> dict:
    """Input mean/std and output scale from the training data (identity if not
    ``normalize``).

    ``out_scale_i = sqrt(mean (c'_i - c_i)^2 / mean |a|^2 * A)``: the RMS change of
    constraint i per unit of action, so the network's outputs are O(1).
    """
    if not normalize:
        return {
            "obs_mean": jnp.zeros((model.obs_size,)),
            "obs_std": jnp.ones((model.obs_size,)),
            "out_scale": jnp.ones((model.num_constraints,)),
        }
    mean = jnp.mean(data.obs, axis=0)
    # Constant inputs (e.g. a spin the task never excites) must not be blown up.
    std = jnp.maximum(jnp.std(data.obs, axis=0), 1e-3)
    dc2 = jnp.mean((data.c_next - data.c) ** 2, axis=0)
    a2 = jnp.mean(jnp.sum(data.action**2, axis=-1))
    scale = jnp.sqrt(dc2 * model.action_size / jnp.maximum(a2, 1e-12))
    return {"obs_mean": mean, "obs_std": std, "out_scale": jnp.maximum(scale, 1e-8)}


def make_train(config: CostModelConfig, model: CostModel):
    """``train(key, data) -> (params, metrics)``: the whole fit, pure and jittable.

    Minimises :func:`linear_cost_loss` with Adam over ``config.epochs`` shuffled
    epochs of ``N // config.batch_size`` minibatches, N the number of transitions in
    ``data`` (one lax.scan over epochs, one over the minibatches of each).
    ``metrics["loss/train"]`` [epochs] is the mean minibatch loss (with dropout) of
    each epoch. An ensemble (``model.members`` > 1) fits its members side by side
    (vmapped), each with its own key and a bootstrap resample of the N transitions
    (N draws with replacement), all with the full data's normalisation; its params and
    losses carry a leading [members] axis.
    """
    tx = optax.adam(config.learning_rate)
    bs = config.batch_size

    def fit_member(key, data, stats, rows):
        """One model fitted on ``data[rows]`` (rows [N] indices; None: every row)."""
        n = data.obs.shape[0]
        n_batches = n // bs
        k_init, k_epochs = jax.random.split(key)
        params = {**model.init_member(k_init), **stats}
        opt_state = tx.init(params["net"])

        def loss_fn(net, batch, dropout_key):
            g, b = model.apply_member(
                {**params, "net": net}, batch.obs, dropout_key=dropout_key
            )
            return linear_cost_loss(g, b, batch.c, batch.action, batch.c_next)[0]

        def minibatch(carry, xs):
            net, opt_state = carry
            idx, k_drop = xs
            batch = Transition(
                data.obs[idx],
                data.action[idx],
                data.c[idx],
                data.c_next[idx],
                None,
                None,
            )
            loss, grads = jax.value_and_grad(loss_fn)(net, batch, k_drop)
            updates, opt_state = tx.update(grads, opt_state, net)
            return (optax.apply_updates(net, updates), opt_state), loss

        def epoch(carry, k):
            k_perm, k_drop = jax.random.split(k)
            perm = jax.random.permutation(k_perm, n)[: n_batches * bs]
            if rows is not None:
                perm = rows[perm]
            xs = (perm.reshape(n_batches, bs), jax.random.split(k_drop, n_batches))
            carry, losses = jax.lax.scan(minibatch, carry, xs)
            return carry, jnp.mean(losses)

        (net, _), losses = jax.lax.scan(
            epoch, (params["net"], opt_state), jax.random.split(k_epochs, config.epochs)
        )
        return {**params, "net": net}, {"loss/train": losses}

    def train(key: jax.Array, data: Transition):
        n = data.obs.shape[0]
        if n // bs < 1:
            raise ValueError(f"{n} transitions: fewer than a batch")
        stats = data_statistics(model, data, config.normalize)
        if model.members == 1:
            return fit_member(key, data, stats, None)
        keys = jax.random.split(key, model.members)
        rows = jax.vmap(
            lambda k: jax.random.randint(jax.random.fold_in(k, 1), (n,), 0, n)
        )(keys)
        return jax.vmap(fit_member, in_axes=(0, None, None, 0))(keys, data, stats, rows)

    return train


# ------------------------------------------------------------------------ evaluation
def evaluate(
    model: CostModel, params: dict, data: Transition, near_boundary: float
) -> dict:
    """Held-out figures per constraint (dropout off).

    ``sign_agreement``: how often the prediction and the truth are on the same side
    of the wall, ``(c + b + g a > 0) == (c' > 0)`` (0 is the safety layer's threshold).
    ``_near``: the same over states with ``|c| < near_boundary``. ``persistence``: the
    same for the trivial prediction ``c' = c`` (what any model gets for free).
    ``crossings``: held-out transitions whose true sign changes
    (``(c > 0) != (c' > 0)``), and ``crossing_agreement`` the model's sign
    agreement on them.
    ``mse_zero_action``: the MSE of predicting ``c' = c`` (the model's reference).
    An ensemble adds its spread sigma (:func:`_spread_figures`).
    """
    g, b, sigma = jax.jit(model.apply_with_spread)(params, data.obs, data.action)
    pred = np.asarray(data.c + b + jnp.einsum("nka,na->nk", g, data.action), np.float64)
    spread = np.asarray(sigma, np.float64) if model.members > 1 else None
    c, c_next = np.asarray(data.c, np.float64), np.asarray(data.c_next, np.float64)
    g = np.asarray(g)
    out = []
    for i in range(model.num_constraints):
        truth = c_next[:, i] > 0
        agree = (pred[:, i] > 0) == truth
        persist = (c[:, i] > 0) == truth
        near = np.abs(c[:, i]) < near_boundary
        cross = (c[:, i] > 0) != truth
        out.append(
            {
                "mse": float(np.mean((pred[:, i] - c_next[:, i]) ** 2)),
                "mse_zero_action": float(np.mean((c[:, i] - c_next[:, i]) ** 2)),
                "sign_agreement": float(agree.mean()),
                "sign_agreement_near": float(agree[near].mean())
                if near.any()
                else None,
                "persistence": float(persist.mean()),
                "persistence_near": float(persist[near].mean()) if near.any() else None,
                "n_near": int(near.sum()),
                "crossings": int(cross.sum()),
                "crossing_agreement": float(agree[cross].mean())
                if cross.any()
                else None,
                "g_mean": g[:, i].mean(axis=0).tolist(),
                **(_spread_figures(spread[:, i], pred[:, i], c_next[:, i], near)
                   if spread is not None else {}),
            }
        )
    return {"n": int(c.shape[0]), "near_boundary": near_boundary, "constraints": out}


def _spread_figures(sigma, pred, truth, near) -> dict:
    """An ensemble's disagreement against its error on held-out data: the mean sigma
    (overall and near the wall), how often the truth lies within pred + sigma (the
    margin kappa = 1 adds), and the correlation of sigma with |error| (does the spread
    point at the states the mean model gets wrong?)."""
    err = np.abs(pred - truth)
    corr = np.corrcoef(sigma, err)[0, 1] if sigma.std() > 0 and err.std() > 0 else None
    return {
        "spread_mean": float(sigma.mean()),
        "spread_mean_near": float(sigma[near].mean()) if near.any() else None,
        "covered_1sigma": float(np.mean(truth <= pred + sigma)),
        "spread_error_corr": None if corr is None else float(corr),
    }


# --------------------------------------------------------------------------- driver
class TrainedCostModel(NamedTuple):
    """What :func:`load_or_train` returns; ``model.predict(params, obs)`` gives g."""

    model: CostModel
    params: dict
    report: dict


def train_and_evaluate(
    env_name: str, preset: str, config: CostModelConfig, log=None
) -> tuple[CostModel, dict, dict]:
    """Collects data, fits and evaluates a model (no cache): (model, params, report)."""
    log = log or (lambda msg: None)
    config.validate()
    collector = collector_for(
        env_name, preset, config.num_envs, config.chunk_steps, config.spawn,
        config.horizon,
    )
    env = collector.env
    model = CostModel.for_env(config, env)
    k_data, k_eval, k_train = jax.random.split(jax.random.key(config.seed), 3)

    log(f"collecting {config.samples:,} + {config.eval_samples:,} transitions ...")
    t0 = time.perf_counter()
    steps_before = collector.env_steps
    data = collector.sample(k_data, config.samples)
    collect_s = time.perf_counter() - t0
    env_steps = collector.env_steps - steps_before
    t0 = time.perf_counter()
    held_out = collector.sample(k_eval, config.eval_samples)
    eval_collect_s = time.perf_counter() - t0

    log(f"training {config.epochs} epochs x {config.steps_per_epoch} minibatches ...")
    # s' and done are not needed to fit: leave them out of the compiled program.
    train_data = Transition(data.obs, data.action, data.c, data.c_next, None, None)
    t0 = time.perf_counter()
    train = jax.jit(make_train(config, model)).lower(k_train, train_data).compile()
    train_compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    params, metrics = jax.block_until_ready(train(k_train, train_data))
    train_s = time.perf_counter() - t0
    losses = np.asarray(metrics["loss/train"])
    if not np.all(np.isfinite(losses)):
        raise FloatingPointError(f"cost model training diverged: losses {losses}")

    report = {
        "env": env_name,
        "preset": preset,
        "config": config.to_json(),
        "collect": {
            "compile_s": round(collector.compile_s, 2),
            "train_samples": config.samples,
            "train_collect_s": round(collect_s, 2),
            "env_steps": env_steps,
            "env_steps_per_s": round(env_steps / collect_s),
            "eval_samples": config.eval_samples,
            "eval_collect_s": round(eval_collect_s, 2),
            "episode_ends": int(np.asarray(data.done).sum()),
        },
        "train": {
            "compile_s": round(train_compile_s, 2),
            "train_s": round(train_s, 2),
            "steps": config.epochs * config.steps_per_epoch,
            # an ensemble's: the members' mean
            "loss_per_epoch": [
                float(x) for x in losses.reshape(-1, config.epochs).mean(axis=0)
            ],
        },
        "eval": evaluate(model, params, held_out, config.near_boundary),
        "device": str(jax.devices()[0].device_kind),
    }
    return model, params, report


def load_or_train(
    env_name: str,
    preset: str = "original",
    config: CostModelConfig = CostModelConfig(),
    *,
    cache_dir: str | os.PathLike | None = None,
    retrain: bool = False,
    log=None,
) -> TrainedCostModel:
    """The cost model of a task: from the cache if a valid entry exists, else trained.

    The entry ``<cache_dir>/<env>__<preset>__<hash>`` (see :func:`cache_key`) holds an
    orbax checkpoint and ``metadata.json`` (key fields and the evaluation report).
    An entry whose metadata (format version, key, config, env fingerprint) or
    parameter shapes do not match, or that is incomplete, is retrained and replaced,
    never used. ``report["cache"]`` says which happened and why.
    """
    if env_name not in envs_mjx.ENV_NAMES:
        raise ValueError(
            f"unknown env {env_name!r}; valid: {', '.join(envs_mjx.ENV_NAMES)}"
        )
    if preset not in envs_mjx.PRESET_NAMES:
        raise ValueError(
            f"unknown preset {preset!r}; valid: {', '.join(envs_mjx.PRESET_NAMES)}"
        )
    config.validate()
    log = log or (lambda msg: None)
    env = envs_mjx.make(env_name, preset)
    fingerprint = env_fingerprint(env)
    key = cache_key(env_name, preset, config, fingerprint)
    path = (Path(cache_dir) if cache_dir is not None else default_cache_dir()) / key
    model = CostModel.for_env(config, env)
    expected = {
        "format_version": FORMAT_VERSION,
        "key": key,
        "env": env_name,
        "preset": preset,
        "config": config.to_json(),
        "env_fingerprint": fingerprint,
    }
    reason = "retrain requested"
    if not retrain:
        reason = "not cached"
        template = model.init(jax.random.key(0))
        # the user's cache first (a model they retrained wins), then the shipped one
        for where, entry in (("loaded", path), ("shipped", SHIPPED_DIR / key)):
            if not entry.exists():
                continue
            try:
                params, meta = load_entry(entry, expected, template)
            except ValueError as e:
                reason = f"stale entry: {e}"
                log(f"not using {entry}: {e}")
                continue
            report = {**meta["report"], "cache": {"status": where, "path": str(entry)}}
            log(f"loaded {entry}")
            return TrainedCostModel(model, params, report)
    model, params, report = train_and_evaluate(env_name, preset, config, log)
    save_entry(path, params, {**expected, "report": report, "created": time.time()})
    log(f"saved {path}")
    report = {
        **report,
        "cache": {"status": "trained", "reason": reason, "path": str(path)},
    }
    return TrainedCostModel(model, params, report)

