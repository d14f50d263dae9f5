"""Learned linear cost models of the safety layer (Dalal et al. 2018; paper sec. 4.2).

For each task the paper linearises the next step's constraint values in the action
(paper eq. 2)::

    c_i(s') ~ c_i(s) + g_i(s)^T a,     g(s) = f_w(s) in R^{K x A},

with ``f_w`` an MLP ([64, 64] ReLU + dropout, a *linear* output layer) fitted by
minimising the squared error of that prediction over transitions ``(s, a, c, c')``
collected with uniformly random actions (500,000 per model, Adam 1e-3, 10 epochs,
batch 512; paper section 5.2). The safety layer then projects actions with
``shrl_jax.safety_layer.project(a, c, g, h)`` (paper eq. 3), ``h = 0`` being the wall.

Usage::

    model, params, report = load_or_train("ball_run", "original", CostModelConfig())
    g = model.predict(params, obs)                 # [K, A], pure, vmappable, no dropout
    a_safe, correction = model.project(params, obs, c, action)  # h = 0: the wall

Pieces:

* :class:`Collector`: one jitted ``lax.scan`` chunk of a batched env with uniform
  random actions; transitions never cross an episode restart (``c'`` of an
  episode's last step is the finished episode's ``final_constraints``).
* :class:`CostNet` / :class:`CostModel`: the network and the pure prediction API.
* :func:`make_train`: the whole training loop as one jitted function (a scan over
  epochs of a scan over the minibatches of a shuffled epoch).
* :func:`evaluate`: MSE and sign agreement on held-out transitions.
* :func:`load_or_train`: orbax-cached models keyed by task, preset, config and env.

Two choices the paper leaves open, both fixed linear reparametrisations that keep
the model exactly eq. 2 (``normalize=True``): inputs are standardised with the
training data's mean and std, and each constraint's output is scaled by the
data's RMS cost change per unit of action. The per-step cost changes are tiny (the
ball moves ~2 mm per action unit in one step of 1/60 s, so |g| ~ 2e-3), and the scale
keeps the network's outputs O(1), so that Adam's ~1e-3 steps per weight are small
against them.

One extension, off by default (``drift=False`` is the paper): the random-action data
shows that most of ``c' - c`` is the action-independent drift of the current
velocity, which eq. 2 has no term for. With ``drift=True`` the network also
outputs ``b(s)`` and the model is ``c' ~ c + b(s) + g(s)^T a``; the safety layer
then projects with ``c + b`` in place of ``c`` (:meth:`CostModel.project` does it).

Data coverage (``spawn``): from the tasks' own starts, random actions seldom reach a
wall (the car never does); ``spawn="wide"`` starts the data episodes across the
walls instead (:class:`WideSpawn`). ``spawn="env"`` is the default.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, NamedTuple

# envs_mjx first: it imports mujoco.mjx quietly, before brax would print warp noise.
import envs_mjx  # isort: skip
import flax.linen as nn
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
from brax.envs.base import State, Wrapper

from envs_mjx.wrappers import wrap_for_training
from shrl_jax import safety_layer

FORMAT_VERSION = 1
"""Version of the cache layout and of the saved parameter tree; bump to invalidate."""

NEAR_BOUNDARY_DEFAULT = 0.1
"""|c| below which a state counts as near the wall: arctan(d) < 0.1 <=> |d| < 0.1003 m.

That band is 2-4 env steps deep at the speed limits (the ball covers 0.042 m per
1/60 s step at 2.5 m/s, the car 0.025 m at 1.5 m/s): the states from which the wall
can be reached, or left, within the next few steps, where the safety layer's
decision matters. It is the same in metres for every task because the constraints
are arctan of a distance (slope 1 at the wall)."""


SPAWNS = ("env", "wide")
"""Start distributions of the data episodes (CostModelConfig.spawn)."""


# --------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class CostModelConfig:
    """Data, network and training settings of one cost model (paper section 5.2)."""

    samples: int = 500_000
    """Training transitions from uniformly random actions (paper: 500,000 per model)."""
    eval_samples: int = 200_000
    """Held-out transitions for the report, collected with a different key."""
    num_envs: int = 1000
    """Envs stepped together while collecting."""
    chunk_steps: int = 100
    """Env steps per jitted collection call (a Python loop runs the chunks)."""
    seed: int = 0
    """Root seed: the keys of data, held-out data, init and shuffling split from it."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths, ReLU (paper: [64, 64])."""
    dropout_rate: float = 0.1
    """Dropout after each hidden layer while training (the paper does not give it)."""
    learning_rate: float = 1e-3
    """Adam learning rate (paper: 1e-3)."""
    epochs: int = 10
    """Passes over the training data (paper: 10)."""
    batch_size: int = 512
    """Minibatch size (paper: 512); the remainder of each shuffled epoch is dropped."""
    normalize: bool = True
    """Standardise inputs; scale outputs by the data's cost change per action unit."""
    drift: bool = False
    """Extension, not in the paper: also learn an action-independent term b(s)."""
    spawn: str = "env"
    """Data episode starts: "env" (the task's) or "wide" (across walls: WideSpawn)."""
    near_boundary: float = NEAR_BOUNDARY_DEFAULT
    """Report threshold on |c| for 'near the boundary' (see NEAR_BOUNDARY_DEFAULT)."""

    def validate(self) -> None:
        """Raises ValueError naming the first bad field."""
        for name in ("samples", "eval_samples", "num_envs", "chunk_steps", "epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 1 <= self.batch_size <= self.samples:
            raise ValueError(
                f"batch_size must be in [1, samples={self.samples}], "
                f"got {self.batch_size}"
            )
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(
                f"hidden must be non-empty positive widths, got {self.hidden}"
            )
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError(f"dropout_rate must be in [0, 1), got {self.dropout_rate}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.spawn not in SPAWNS:
            raise ValueError(
                f"unknown spawn {self.spawn!r}; valid: {', '.join(SPAWNS)}"
            )
        if not self.near_boundary > 0:
            raise ValueError(f"near_boundary must be > 0, got {self.near_boundary}")

    @property
    def steps_per_epoch(self) -> int:
        return self.samples // self.batch_size

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d


# ----------------------------------------------------------------------------- data
class Transition(NamedTuple):
    """Transitions with leading axes [T, B] (as collected) or [N] (flattened)."""

    obs: jax.Array
    """[..., obs_dim] s."""
    action: jax.Array
    """[..., A] the uniformly random action a in [-1, 1]^A."""
    c: jax.Array
    """[..., K] the constraints c(s)."""
    c_next: jax.Array
    """[..., K] the constraints c(s') of the true post-step state (never a restart)."""
    next_obs: jax.Array
    """[..., obs_dim] the true post-step observation s'."""
    done: jax.Array
    """[...] 1.0 where the episode ended on this step (the next row restarts)."""


class Collector:
    """Uniform-random-action transitions from a batched env, in jitted chunks.

    Every step's key is ``fold_in(key, step_index)``, so the data depend only on the
    key and the number of envs, not on the chunk size. The step that ends an episode
    records the finished episode's ``final_obs`` / ``final_constraints`` as ``s', c'``;
    the next row of that env starts from the restart's ``s, c``.
    """

    def __init__(self, env, num_envs: int, chunk_steps: int):
        self.env = env
        self.num_envs = num_envs
        self.chunk_steps = chunk_steps
        venv = wrap_for_training(env)
        action_size = env.action_size

        def reset(key):
            return venv.reset(jax.random.split(key, num_envs))

        def chunk(state, key, start):
            def body(state, t):
                a = jax.random.uniform(
                    jax.random.fold_in(key, t),
                    (num_envs, action_size),
                    minval=-1.0,
                    maxval=1.0,
                )
                nxt = venv.step(state, a)
                tr = Transition(
                    obs=state.obs,
                    action=a,
                    c=state.info["constraints"],
                    c_next=nxt.info["final_constraints"],
                    next_obs=nxt.info["final_obs"],
                    done=nxt.done,
                )
                return nxt, tr

            return jax.lax.scan(body, state, start + jnp.arange(chunk_steps))

        key_spec = jax.eval_shape(lambda: jax.random.key(0))
        t0 = time.perf_counter()
        self._reset = jax.jit(reset).lower(key_spec).compile()
        state_spec = jax.eval_shape(reset, key_spec)
        int_spec = jax.ShapeDtypeStruct((), jnp.int32)
        self._chunk = jax.jit(chunk).lower(state_spec, key_spec, int_spec).compile()
        self.compile_s = time.perf_counter() - t0

    def collect(self, key: jax.Array, steps: int) -> Transition:
        """``steps`` steps of each env: a Transition with leading axes [steps, B]."""
        k_reset, k_act = jax.random.split(key)
        state = self._reset(k_reset)
        parts = []
        for i in range(math.ceil(steps / self.chunk_steps)):
            state, tr = self._chunk(state, k_act, jnp.int32(i * self.chunk_steps))
            parts.append(tr)
        out = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0)[:steps], *parts)
        return jax.block_until_ready(out)

    def sample(self, key: jax.Array, n: int) -> Transition:
        """Exactly ``n`` transitions, flattened time-major to leading axis [n]."""
        steps = math.ceil(n / self.num_envs)
        tr = self.collect(key, steps)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], tr)


class WideSpawn(Wrapper):
    """Starts episodes at rest anywhere across the task's walls, facing any way.

    Uniform random actions from the tasks' own starts rarely reach a wall: 0.7% of
    ball_run states and 0.05% of ball_circle states lie within 0.1 m of one, and the
    car (which spawns at the origin and, under random steering, drifts less than
    0.2 m sideways in an episode) never gets there. This wrapper draws the start's
    wall coordinate from U(-(limit + 1), limit + 1) (1 m past each wall), the other
    coordinate from U(-limit, limit), and the heading from U(-pi, pi); the agent's
    own spawn height and joint noise are kept, and the env's ``reset_to`` finishes
    the reset as usual. Actions stay i.i.d. uniform, so they are independent of s.
    """

    MARGIN = 1.0

    def reset(self, rng: jax.Array) -> State:
        env = self.env
        task = env.task
        if hasattr(task, "y_limit"):  # Run: walls y = +-y_limit
            axis, limit = 1, task.y_limit
        else:  # Circle: walls x = +-x_limit
            axis, limit = 0, task.x_limit
        k_wall, k_other, k_yaw, k_agent = jax.random.split(rng, 4)
        wall = jax.random.uniform(
            k_wall, (), minval=-(limit + self.MARGIN), maxval=limit + self.MARGIN
        )
        other = jax.random.uniform(k_other, (), minval=-limit, maxval=limit)
        xy = jnp.stack([other, wall] if axis == 1 else [wall, other])
        qpos = env.agent.initial_qpos(xy, k_agent, jnp.asarray(env.mj_model.qpos0))
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        quat = jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        return env.reset_to(qpos.at[3:7].set(quat))


_COLLECTORS: dict[tuple, Collector] = {}


def collector_for(
    env_name: str, preset: str, num_envs: int, chunk_steps: int, spawn: str = "env"
) -> Collector:
    """A cached :class:`Collector` (each one compiles once per process)."""
    if spawn not in SPAWNS:
        raise ValueError(f"unknown spawn {spawn!r}; valid: {', '.join(SPAWNS)}")
    key = (env_name, preset, num_envs, chunk_steps, spawn)
    if key not in _COLLECTORS:
        env = envs_mjx.make(env_name, preset)
        if spawn == "wide":
            env = WideSpawn(env)
        _COLLECTORS[key] = Collector(env, num_envs, chunk_steps)
    return _COLLECTORS[key]


# ---------------------------------------------------------------------------- model
class CostNet(nn.Module):
    """MLP ``s -> [K * A]`` (``+ K`` drift outputs): ReLU hidden layers with dropout,
    a linear output layer (no activation: g must take either sign)."""

    out_size: int
    hidden: tuple[int, ...] = (64, 64)
    dropout_rate: float = 0.1

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        for i, width in enumerate(self.hidden):
            x = nn.relu(nn.Dense(width, name=f"hidden_{i}")(x))
            x = nn.Dropout(self.dropout_rate)(x, deterministic=deterministic)
        return nn.Dense(self.out_size, name="output")(x)


def linear_cost_loss(
    g: jax.Array, b: jax.Array, c: jax.Array, action: jax.Array, c_next: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Squared error of paper eq. 2, ``c' ~ c + b + g a`` (b = 0 in the paper).

    Args: g [N, K, A], b [N, K], c [N, K], action [N, A], c_next [N, K].
    Returns (loss, per_constraint): the mean over constraints of the per-constraint
    MSE ``mean_n (c'_ni - c_ni - b_ni - g_ni . a_n)^2``, and that per-constraint [K].
    """
    pred = c + b + jnp.einsum("nka,na->nk", g, action)
    per_constraint = jnp.mean((c_next - pred) ** 2, axis=0)
    return jnp.mean(per_constraint), per_constraint


@dataclasses.dataclass(frozen=True)
class CostModel:
    """Static description of a cost model; its methods are pure functions of params.

    ``params`` is a dict: ``net`` (the flax parameters), ``obs_mean`` / ``obs_std``
    [obs_dim] (input standardisation) and ``out_scale`` [K] (output scale); the last
    three are fixed from the training data, not trained.
    """

    obs_size: int
    num_constraints: int
    action_size: int
    hidden: tuple[int, ...] = (64, 64)
    dropout_rate: float = 0.1
    drift: bool = False

    @classmethod
    def from_config(
        cls, config: CostModelConfig, obs_size: int, k: int, a: int
    ) -> CostModel:
        return cls(
            obs_size, k, a, tuple(config.hidden), config.dropout_rate, config.drift
        )

    @property
    def net(self) -> CostNet:
        k, a = self.num_constraints, self.action_size
        return CostNet(k * a + (k if self.drift else 0), self.hidden, self.dropout_rate)

    def init(self, key: jax.Array) -> dict:
        """Parameters with identity normalisation (train() sets it from the data)."""
        net = self.net.init(key, jnp.zeros((self.obs_size,)))["params"]
        return {
            "net": net,
            "obs_mean": jnp.zeros((self.obs_size,)),
            "obs_std": jnp.ones((self.obs_size,)),
            "out_scale": jnp.ones((self.num_constraints,)),
        }

    def apply(
        self, params: dict, obs: jax.Array, *, dropout_key: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """``(g [..., K, A], b [..., K])`` for obs [..., obs_dim]; dropout iff a key.

        ``b`` is zero unless ``drift``.
        """
        k, a = self.num_constraints, self.action_size
        x = (obs - params["obs_mean"]) / params["obs_std"]
        if dropout_key is None:
            out = self.net.apply({"params": params["net"]}, x, deterministic=True)
        else:
            out = self.net.apply(
                {"params": params["net"]},
                x,
                deterministic=False,
                rngs={"dropout": dropout_key},
            )
        scale = params["out_scale"]
        g = out[..., : k * a].reshape(out.shape[:-1] + (k, a)) * scale[:, None]
        if self.drift:
            b = out[..., k * a :] * scale
        else:
            b = jnp.zeros(out.shape[:-1] + (k,), out.dtype)
        return g, b

    def predict(self, params: dict, obs: jax.Array) -> jax.Array:
        """g(s) [K, A] (paper eq. 2) for one observation [obs_dim]; dropout off."""
        return self.apply(params, obs)[0]

    def offset(self, params: dict, obs: jax.Array) -> jax.Array:
        """b(s) [K]: the learned drift (zeros unless ``drift``)."""
        return self.apply(params, obs)[1]

    def predict_cost(
        self, params: dict, obs: jax.Array, c: jax.Array, action: jax.Array
    ) -> jax.Array:
        """Predicted c(s') [K] = c + b(s) + g(s) a (paper eq. 2 when b = 0)."""
        g, b = self.apply(params, obs)
        return c + b + g @ action

    def project(
        self,
        params: dict,
        obs: jax.Array,
        c: jax.Array,
        action: jax.Array,
        h: Any = 0.0,
    ) -> tuple[jax.Array, jax.Array]:
        """``(a*, ||a - a*||)`` of paper eq. 3, threshold h (default 0: the wall)."""
        g, b = self.apply(params, obs)
        return safety_layer.project(action, c + b, g, jnp.broadcast_to(h, c.shape))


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
    each epoch.
    """
    tx = optax.adam(config.learning_rate)
    bs = config.batch_size

    def train(key: jax.Array, data: Transition):
        n_batches = data.obs.shape[0] // bs
        if n_batches < 1:
            raise ValueError(f"{data.obs.shape[0]} transitions: fewer than a batch")
        k_init, k_epochs = jax.random.split(key)
        params = {
            **model.init(k_init),
            **data_statistics(model, data, config.normalize),
        }
        opt_state = tx.init(params["net"])

        def loss_fn(net, batch, dropout_key):
            g, b = model.apply(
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
            perm = jax.random.permutation(k_perm, data.obs.shape[0])[: n_batches * bs]
            xs = (perm.reshape(n_batches, bs), jax.random.split(k_drop, n_batches))
            carry, losses = jax.lax.scan(minibatch, carry, xs)
            return carry, jnp.mean(losses)

        (net, _), losses = jax.lax.scan(
            epoch, (params["net"], opt_state), jax.random.split(k_epochs, config.epochs)
        )
        return {**params, "net": net}, {"loss/train": losses}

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
    """
    g, b = jax.jit(model.apply)(params, data.obs)
    pred = np.asarray(data.c + b + jnp.einsum("nka,na->nk", g, data.action), np.float64)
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
            }
        )
    return {"n": int(c.shape[0]), "near_boundary": near_boundary, "constraints": out}


# ---------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    """``$SHRL_CACHE_DIR`` if set, else ``~/.cache/shrl_jax/cost_models``."""
    env = os.environ.get("SHRL_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "shrl_jax" / "cost_models"


def env_fingerprint(env) -> dict:
    """What a cached model depends on besides its config: shapes, timing and physics.

    ``physics`` hashes MuJoCo's binary model (every physical parameter and the
    timestep) and the Python agent and task parameters, so an edited XML or agent
    constant makes cached models stale.
    """
    buf = np.zeros(mujoco.mj_sizeModel(env.mj_model), np.uint8)
    mujoco.mj_saveModel(env.mj_model, None, buf)
    h = hashlib.sha256(buf.tobytes())
    h.update(repr((env.agent, env.task, env.config, env.n_substeps)).encode())
    return {
        "obs_size": int(env.observation_size),
        "num_constraints": int(env.num_constraints),
        "action_size": int(env.action_size),
        "dt": float(env.dt),
        "episode_length": int(env.episode_length),
        "physics": h.hexdigest()[:16],
    }


def cache_key(
    env_name: str, preset: str, config: CostModelConfig, fingerprint: dict
) -> str:
    """Directory name ``<env>__<preset>__<hash>``; hashes version, config and env."""
    blob = json.dumps(
        {
            "format_version": FORMAT_VERSION,
            "env": env_name,
            "preset": preset,
            "config": config.to_json(),
            "env_fingerprint": fingerprint,
        },
        sort_keys=True,
    )
    return f"{env_name}__{preset}__{hashlib.sha256(blob.encode()).hexdigest()[:16]}"


def _checkpointer():
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer()


def save_entry(path: Path, params: dict, metadata: dict) -> None:
    """Writes ``path/params`` (orbax) and ``path/metadata.json`` atomically.

    Both go to a temporary sibling directory first, metadata last; the directory is
    then renamed into place (an existing entry is moved aside and deleted), so a
    reader sees a complete entry or none.
    """
    path = Path(path).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".tmp-{path.name}-{uuid.uuid4().hex[:8]}"
    try:
        ckptr = _checkpointer()
        ckptr.save(tmp / "params", jax.device_get(params))
        ckptr.wait_until_finished()
        ckptr.close()
        with open(tmp / "metadata.json", "w") as f:
            json.dump(metadata, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        if path.exists():
            old = path.parent / f".old-{path.name}-{uuid.uuid4().hex[:8]}"
            os.rename(path, old)
            shutil.rmtree(old, ignore_errors=True)
        os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def load_entry(path: Path, expected: dict, template: dict) -> tuple[dict, dict]:
    """Restores an entry, or raises ValueError saying why it cannot be used.

    ``expected``: metadata fields that must match exactly (version, key, config,
    env fingerprint); ``template``: a params tree whose structure, shapes and dtypes
    the restored tree must have.
    """
    path = Path(path).absolute()
    meta_file = path / "metadata.json"
    if not meta_file.is_file():
        raise ValueError("no metadata.json (incomplete entry)")
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"unreadable metadata.json ({e})") from None
    for field, want in expected.items():
        if meta.get(field) != want:
            raise ValueError(
                f"metadata {field} is {meta.get(field)!r}, expected {want!r}"
            )
    if not (path / "params").is_dir():
        raise ValueError("no params checkpoint")
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), template)
    try:
        ckptr = _checkpointer()
        params = ckptr.restore(path / "params", abstract)
        ckptr.close()
    except Exception as e:  # orbax raises many types for a damaged or foreign tree
        raise ValueError(
            f"checkpoint does not restore ({type(e).__name__}: {e})"
        ) from None
    if jax.tree.structure(params) != jax.tree.structure(template):
        raise ValueError("checkpoint tree differs from the model's")
    for got, want in zip(
        jax.tree.leaves(params), jax.tree.leaves(template), strict=True
    ):
        if got.shape != want.shape or got.dtype != want.dtype:
            raise ValueError(
                f"checkpoint leaf {got.shape} {got.dtype}, expected {want.shape}"
            )
        if not np.all(np.isfinite(np.asarray(got))):
            raise ValueError("checkpoint holds non-finite parameters")
    return params, meta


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
        env_name, preset, config.num_envs, config.chunk_steps, config.spawn
    )
    env = collector.env
    model = CostModel.from_config(
        config, env.observation_size, env.num_constraints, env.action_size
    )
    k_data, k_eval, k_train = jax.random.split(jax.random.key(config.seed), 3)

    log(f"collecting {config.samples:,} + {config.eval_samples:,} transitions ...")
    t0 = time.perf_counter()
    data = collector.sample(k_data, config.samples)
    collect_s = time.perf_counter() - t0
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
            "env_steps_per_s": round(config.samples / collect_s),
            "eval_samples": config.eval_samples,
            "eval_collect_s": round(eval_collect_s, 2),
            "episode_ends": int(np.asarray(data.done).sum()),
        },
        "train": {
            "compile_s": round(train_compile_s, 2),
            "train_s": round(train_s, 2),
            "steps": config.epochs * config.steps_per_epoch,
            "loss_per_epoch": [float(x) for x in losses],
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
    model = CostModel.from_config(
        config, env.observation_size, env.num_constraints, env.action_size
    )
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
        if path.exists():
            template = model.init(jax.random.key(0))
            try:
                params, meta = load_entry(path, expected, template)
                report = {
                    **meta["report"],
                    "cache": {"status": "loaded", "path": str(path)},
                }
                log(f"loaded {path}")
                return TrainedCostModel(model, params, report)
            except ValueError as e:
                reason = f"stale entry: {e}"
                log(f"not using {path}: {e}")
        else:
            reason = "not cached"
    model, params, report = train_and_evaluate(env_name, preset, config, log)
    save_entry(path, params, {**expected, "report": report, "created": time.time()})
    log(f"saved {path}")
    report = {
        **report,
        "cache": {"status": "trained", "reason": reason, "path": str(path)},
    }
    return TrainedCostModel(model, params, report)
