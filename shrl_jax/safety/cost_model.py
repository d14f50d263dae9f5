"""Learned linear cost models of the safety layer (Dalal et al. 2018; paper sec. 4.2).

The safety layer needs, per task, how the next step's constraint values change with the
action. This module holds that model's settings (`CostModelConfig`), its network
(`CostNet`) and its pure prediction API (`CostModel`: paper eq. 2, and the projection of
eq. 3 with it); collecting its data is `cost_data`'s, fitting and evaluating it
`cost_training`'s, and caching it `cost_cache`'s.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from envs_mjx import registry as task_registry
from shrl_jax.safety import projection as safety_layer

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

def invariant_inputs(task_name: str) -> tuple[int, ...]:
    """The dims `drop_invariant` leaves out of a task's model input: the registered
    task's `TaskSpec.invariant_obs` (neither its reward nor its constraints depend on
    them, so neither does the constraints' one-step change); ValueError (one line) for
    an unknown task. Run: obs[0] = 0.1 x; the data start within metres of the origin,
    trained policies run tens of metres, so g(s) would be extrapolated in x. Circle:
    none; its free axis y is covered by the wide-spawn data (|y| <= 6 against the
    circle's 7) and also enters its extra obs (the distance to the circle)."""
    spec = task_registry.find_task(task_name)
    if spec is None:
        raise ValueError(
            f"no invariant inputs known for task {task_name!r}; "
            f"valid: {', '.join(task_registry.task_names())}"
        )
    return spec.invariant_obs


# --------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class CostModelConfig:
    """Data, network and training settings of one cost model (paper section 5.2).

    The paper's model (`CostModel`) is an MLP ([64, 64] ReLU + dropout, a *linear*
    output layer) fitted by minimising the squared error of its eq. 2 prediction over
    transitions ``(s, a, c, c')`` collected with uniformly random actions (500,000 per
    model, Adam 1e-3, 10 epochs, batch 512; paper section 5.2): the defaults below.

    Data coverage (``spawn``): from the tasks' own starts, random actions seldom reach a
    wall (the car never does); ``spawn="wide"`` starts the data episodes across the
    walls instead (`cost_data.WideSpawn`). ``spawn="env"`` is the default. Input domain
    (``drop_invariant``, off by default): the Run data stay within metres of the origin
    along the corridor while policies run far along it; leaving x out of the input makes
    the model the same at every x, as the constraint is (:func:`invariant_inputs`).

    One extension, off by default (``drift=False`` is the paper): the random-action data
    show that most of ``c' - c`` is the action-independent drift of the current
    velocity, which eq. 2 has no term for. With ``drift=True`` the network also outputs
    ``b(s)`` and the model is ``c' ~ c + b(s) + g(s)^T a``; the safety layer then
    projects with ``c + b`` in place of ``c`` (:meth:`CostModel.project` does it).

    Beyond the paper's one-step model, two options (off by default): ``ensemble=N`` fits
    N members, each on a bootstrap resample of the data, whose mean is the model and
    whose disagreement at the proposed action, sigma(s, a), widens the safety layer's
    margin (the shield projects onto ``c + b + g x + kappa sigma <= h``, a shift of h,
    so the projection stays exact); ``horizon=H`` fits the same linear form to the
    largest constraint value over the next H steps with the action held for all of them
    (the data hold each random action for H steps), so the layer brakes while braking
    still helps.
    """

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
    drop_invariant: bool = False
    """Extension: leave out of the input the obs dims the constraints do not depend on
    (`invariant_inputs`: Run's x along the corridor)."""
    near_boundary: float = NEAR_BOUNDARY_DEFAULT
    """Report threshold on |c| for 'near the boundary' (see NEAR_BOUNDARY_DEFAULT)."""
    ensemble: int = 1
    """Extension: members fitted on bootstrap resamples; their spread sets the shield's
    margin (SafetyConfig.kappa). 1 is the paper's single model."""
    horizon: int = 1
    """Extension: predict max_{j=1..H} c(s_{t+j}) with the action held for H steps (the
    data hold each random action that long). 1 is the paper's next-step model."""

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
        for name in ("ensemble", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def steps_per_epoch(self) -> int:
        return self.samples // self.batch_size

    def to_json(self) -> dict:
        """The config as JSON; the extensions added after FORMAT_VERSION 1 appear only
        when set, so the cache keys of every model without them stay as they were."""
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        for name in LATER_FIELDS:
            if d[name] == 1:
                del d[name]
        return d


LATER_FIELDS = ("ensemble", "horizon")
"""CostModelConfig fields that enter the cache key only when not at their default 1."""


# ------------------------------------------------------------------------ data record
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

    For each task the paper linearises the next step's constraint values in the action
    (paper eq. 2)::

        c_i(s') ~ c_i(s) + g_i(s)^T a,     g(s) = f_w(s) in R^{K x A},

    with ``f_w`` the network `CostNet` (how it is fitted: `CostModelConfig`). The safety
    layer then projects actions with ``shrl_jax.safety.projection.project(a, c, g, h)``
    (paper eq. 3), ``h = 0`` being the wall. Usage::

        model, params, report = cost_training.load_or_train("ball_run", "original", CostModelConfig())
        g = model.predict(params, obs)                 # [K, A], pure, vmappable, no dropout
        a_safe, correction = model.project(params, obs, c, action)  # h = 0: the wall

    ``params`` is a dict: ``net`` (the flax parameters), ``obs_mean`` / ``obs_std``
    [obs_dim] (input standardisation) and ``out_scale`` [K] (output scale); the last
    three are fixed from the training data, not trained. They are two choices the paper
    leaves open, both fixed linear reparametrisations that keep the model exactly eq. 2
    (``normalize=True``): inputs are standardised with the training data's mean and std,
    and each constraint's output is scaled by the data's RMS cost change per unit of
    action. The per-step cost changes are tiny (the ball moves ~2 mm per action unit in
    one step of 1/60 s, so |g| ~ 2e-3), and the scale keeps the network's outputs O(1),
    so that Adam's ~1e-3 steps per weight are small against them.
    """

    obs_size: int
    num_constraints: int
    action_size: int
    hidden: tuple[int, ...] = (64, 64)
    dropout_rate: float = 0.1
    drift: bool = False
    dropped_inputs: tuple[int, ...] = ()
    """Obs dims the network does not see (their standardised value is set to 0)."""
    members: int = 1
    """Ensemble members (> 1: every params leaf has a leading [members] axis)."""

    @classmethod
    def from_config(
        cls, config: CostModelConfig, obs_size: int, k: int, a: int, task: str = ""
    ) -> CostModel:
        """The model of `config` for a task (its registered name is needed with
        drop_invariant)."""
        dropped = invariant_inputs(task) if config.drop_invariant else ()
        return cls(
            obs_size,
            k,
            a,
            tuple(config.hidden),
            config.dropout_rate,
            config.drift,
            dropped,
            config.ensemble,
        )

    @classmethod
    def for_env(cls, config: CostModelConfig, env) -> CostModel:
        """`from_config` with a task env's sizes and name (`envs_mjx.make`'s env)."""
        return cls.from_config(config, env.observation_size, env.num_constraints,
                               env.action_size, env.name)

    @property
    def net(self) -> CostNet:
        k, a = self.num_constraints, self.action_size
        return CostNet(k * a + (k if self.drift else 0), self.hidden, self.dropout_rate)

    def init(self, key: jax.Array) -> dict:
        """Parameters with identity normalisation (train() sets it from the data);
        with members > 1, one set per member stacked on a leading axis."""
        if self.members > 1:
            return jax.vmap(self.init_member)(jax.random.split(key, self.members))
        return self.init_member(key)

    def init_member(self, key: jax.Array) -> dict:
        """One member's parameters (the whole model's when members == 1)."""
        net = self.net.init(key, jnp.zeros((self.obs_size,)))["params"]
        return {
            "net": net,
            "obs_mean": jnp.zeros((self.obs_size,)),
            "obs_std": jnp.ones((self.obs_size,)),
            "out_scale": jnp.ones((self.num_constraints,)),
        }

    def apply_member(
        self, params: dict, obs: jax.Array, *, dropout_key: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """One member's ``(g [..., K, A], b [..., K])`` for obs [..., obs_dim]; dropout
        iff a key. ``b`` is zero unless ``drift``."""
        k, a = self.num_constraints, self.action_size
        x = (jnp.asarray(obs) - params["obs_mean"]) / params["obs_std"]
        if self.dropped_inputs:
            x = x.at[..., list(self.dropped_inputs)].set(0.0)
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

    def apply_members(
        self, params: dict, obs: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Every member's ``(g [M, ..., K, A], b [M, ..., K])`` (M = 1 for one model)."""
        if self.members == 1:
            g, b = self.apply_member(params, obs)
            return g[None], b[None]
        return jax.vmap(lambda p: self.apply_member(p, obs))(params)

    def apply(self, params: dict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The model's ``(g [..., K, A], b [..., K])``: the members' mean (eq. 2 is
        linear in g and b, so the mean model predicts the mean prediction)."""
        if self.members == 1:
            return self.apply_member(params, obs)
        g, b = self.apply_members(params, obs)
        return g.mean(axis=0), b.mean(axis=0)

    def spread(self, params: dict, obs: jax.Array, action: jax.Array) -> jax.Array:
        """sigma [..., K]: the members' standard deviation of the predicted cost change
        ``b + g a`` at obs [..., obs_dim] and action [..., A] (zeros for one model)."""
        return self.apply_with_spread(params, obs, action)[2]

    def apply_with_spread(
        self, params: dict, obs: jax.Array, action: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(g, b, sigma)``: :meth:`apply` and :meth:`spread` from one pass over the
        members (what the shield needs for its margin)."""
        if self.members == 1:
            g, b = self.apply_member(params, obs)
            return g, b, jnp.zeros(jnp.shape(obs)[:-1] + (self.num_constraints,))
        g, b = self.apply_members(params, obs)
        change = b + jnp.einsum("m...ka,...a->m...k", g, action)
        return g.mean(axis=0), b.mean(axis=0), jnp.std(change, axis=0)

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

