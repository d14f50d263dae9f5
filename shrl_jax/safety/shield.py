"""The safety layer between a policy and the env, shared by every `safe_*` algorithm.

A `Shield` holds a task's learned linear cost model (`shrl_jax.safety.cost_model`) and
projects each proposed action onto the actions it predicts safe, within the env's action
box (`shrl_jax.safety.projection`); `SafetyConfig` is its settings (`safety.*`) and
`make_shield` builds it for a run. The narrative and why the defaults differ from the
paper: docs/safety-layer.md.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from envs_mjx.env import ACTION_BOUND
from shrl_jax import configs
from shrl_jax.safety import projection as safety_layer
from shrl_jax.safety.cost_model import CostModel, CostModelConfig

SAFE_PREFIX = "safe_"


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """The safety layer of the safe_* algorithms (paper sec. 4.2).

    ``bounds="box"`` projects within the action box (`Shield`); ``bounds=clip`` is the
    paper's project-then-clip. Two extensions beyond the paper, off by default: an
    ensemble cost model (`safety.cost_model.ensemble=5 safety.kappa=1`) moves each wall
    in by kappa times its members' spread at the proposed action, and a horizon model
    (`safety.cost_model.horizon=10`) predicts the largest cost over the next H steps.
    The default cost model adds a drift term, wide-spawn data and leaves Run's x out of
    its input (`safety.cost_model.drift=false safety.cost_model.spawn=env
    safety.cost_model.drop_invariant=false` is the paper's; `safety.layer=paper` sets
    all of it and `safety.bounds=clip`, `LAYERS`). Why these defaults differ from the
    paper: docs/safety-layer.md ("The projection and the two named layers", "Cost
    models").
    """

    threshold: float = 0.0
    """h: every predicted next constraint value must stay <= h (0: at the wall)."""
    cost_model: CostModelConfig = dataclasses.field(
        default_factory=lambda: CostModelConfig(
            drift=True, spawn="wide", drop_invariant=True
        )
    )
    """The task's cost model (cached per config). Default drift, wide spawn and no
    input along the Run corridor, see below."""
    cache_dir: str = ""
    """Cost-model cache folder ("": the default, see cost_model.default_cache_dir)."""
    bounds: str = "box"
    """box: project within the action box (see above); clip: the paper's projection,
    then clip to the box."""
    kappa: float = 0.0
    """Margin in ensemble spreads: each constraint's threshold becomes h - kappa sigma
    (needs cost_model.ensemble > 1; 0: the mean model's projection)."""
    layer: str = "ours"
    """The named layer these settings start from (LAYERS): ours (the defaults above) or
    paper (the paper's layer: project then clip, a next-step model without the drift
    term on the task's own starts and the full observation); keys given beside it win."""

    @classmethod
    def named(cls, layer: str) -> SafetyConfig:
        """The settings of the named layer (LAYERS)."""
        validate_layer(layer)
        return configs.unflatten(cls(layer=layer), LAYERS[layer])


LAYERS: dict[str, dict[str, Any]] = {
    "ours": {},
    "paper": {
        "bounds": "clip",
        "cost_model.drift": False,
        "cost_model.spawn": "env",
        "cost_model.drop_invariant": False,
    },
}
"""Each named layer's departures from SafetyConfig's defaults, as dotted keys under
`safety.`: the paper's switches every extension of ours off (the ensemble, the horizon
model and the margin are off in both)."""

BOUNDS = ("box", "clip")


def validate_layer(layer: str) -> None:
    if layer not in LAYERS:
        raise ValueError(f"safety.layer must be one of {', '.join(LAYERS)}, got {layer!r}")


def is_safe(algo: str) -> bool:
    return algo.startswith(SAFE_PREFIX)


def base_algo(algo: str) -> str:
    """'safe_hiro' -> 'hiro'; 'td3' -> 'td3'."""
    return algo[len(SAFE_PREFIX) :] if is_safe(algo) else algo


def validate(cfg: SafetyConfig) -> None:
    """Raises ValueError (one line) for a bad safety config."""
    validate_layer(cfg.layer)
    if cfg.bounds not in BOUNDS:
        raise ValueError(
            f"safety.bounds must be one of {', '.join(BOUNDS)}, got {cfg.bounds!r}"
        )
    if not cfg.kappa >= 0:
        raise ValueError(f"safety.kappa must be >= 0, got {cfg.kappa}")
    if cfg.kappa > 0 and cfg.cost_model.ensemble < 2:
        raise ValueError(
            f"safety.kappa={cfg.kappa} needs safety.cost_model.ensemble >= 2 (a spread), "
            f"got ensemble={cfg.cost_model.ensemble}"
        )
    cfg.cost_model.validate()


class Shield(NamedTuple):
    """A (possibly disabled) safety layer; `apply` is pure and works on any batch shape.

    It projects each proposed action onto the actions whose predicted next constraint
    values stay at or under h (paper eq. 2 and 3), within the env's action box
    (`envs_mjx.env.ACTION_BOUND`)::

        a* = argmin_{x in [-1,1]^A} 1/2 ||x - clip(a)||^2  s.t.  c_i(s) + g_i(s)^T x <= h
        correction = ||clip(a) - a*||                       (paper sec. 4.3, eq. 4)

    Where no action in the box is safe, as much of the unbounded correction as fits in
    the box is executed (`safety/box_infeasible` counts it); `bounds="clip"` is the
    paper's project-then-clip. With an ensemble cost model and `kappa` > 0, each wall
    moves in by kappa times the members' spread at the proposed action, ``h - kappa
    sigma_i(s, clip(a))`` (a shift of h, so the projection stays exact; `safety/margin`
    logs it). With a horizon model, c + b + g x is the largest cost over the next H
    steps with x held, so the layer starts braking while braking is still possible.
    A disabled shield passes actions through with correction 0 and the same metric keys.
    """

    model: CostModel | None
    """The cost model (None: disabled)."""
    params: Any
    """Its parameters (closed over as constants by the compiled trainer)."""
    threshold: float = 0.0
    action_size: int = 2
    bounds: str = "box"
    kappa: float = 0.0
    """Margin in ensemble spreads (SafetyConfig.kappa)."""

    @property
    def enabled(self) -> bool:
        return self.model is not None

    @classmethod
    def disabled(cls, action_size: int) -> Shield:
        return cls(model=None, params=None, threshold=0.0, action_size=action_size)

    def apply(
        self, obs: jax.Array, constraints: jax.Array, action: jax.Array
    ) -> tuple[jax.Array, jax.Array, dict]:
        """(executed action [..., A], correction [...], metrics) for obs [..., O],
        constraints [..., K] (c(s) of the state acted in) and action [..., A].

        Metrics are per action, shaped like `correction` [...] (average them over the
        env axis for a per-seed metric): `safety/correction`, `safety/intervened` (1 where
        the action was changed), `safety/infeasible` (1 where even outside the box no
        action satisfies every linearised constraint), `safety/box_infeasible` (1 where
        no action inside the box does, so the executed action still has a predicted
        violation; with bounds=clip, where clipping re-violated a predicted constraint),
        `safety/margin` (the largest kappa sigma_i subtracted from h; 0 without kappa).
        """
        batch = action.shape[:-1]
        if not self.enabled:
            zero = jnp.zeros(batch, jnp.float32)
            return action, zero, self._metrics(zero, zero, zero, zero, zero)

        low, high = -ACTION_BOUND, ACTION_BOUND

        def one(o, c, a):
            if self.kappa > 0:
                g, b, sigma = self.model.apply_with_spread(
                    self.params, o, jnp.clip(a, low, high)
                )
                margin = self.kappa * sigma
            else:
                g, b = self.model.apply(self.params, o)
                margin = jnp.zeros(c.shape, jnp.float32)
            c_pred = c + b  # the drift term (zero unless the model learned one)
            h = self.threshold - margin
            if self.bounds == "box":
                info = safety_layer.project_into_box(a, c_pred, g, h, low, high)
                return info.safe_action, info.feasible, ~info.in_box_feasible, margin
            a_c = jnp.clip(a, low, high)
            info = safety_layer.project_with_info(a_c, c_pred, g, h)
            executed = jnp.clip(info.safe_action, low, high)
            violated = jnp.any(c_pred + g @ executed > h + 1e-6)
            return executed, info.feasible, violated & info.feasible, margin

        flat = lambda x: x.reshape((-1,) + x.shape[len(batch) :])
        executed, feasible, box_infeasible, margin = jax.vmap(one)(
            flat(obs), flat(constraints), flat(action)
        )
        executed = executed.reshape(action.shape)
        correction = jnp.linalg.norm(jnp.clip(action, low, high) - executed, axis=-1)
        intervened = (correction > 0).astype(jnp.float32)
        infeasible = 1.0 - feasible.reshape(batch).astype(jnp.float32)
        box_infeasible = box_infeasible.reshape(batch).astype(jnp.float32)
        margin = jnp.max(margin, axis=-1).reshape(batch)
        return executed, correction, self._metrics(
            correction, intervened, infeasible, box_infeasible, margin
        )

    @staticmethod
    def _metrics(correction, intervened, infeasible, box_infeasible, margin) -> dict:
        return {
            "safety/correction": correction,
            "safety/intervened": intervened,
            "safety/infeasible": infeasible,
            "safety/box_infeasible": box_infeasible,
            "safety/margin": margin,
        }


def check_task(algo: str, env_name: str) -> None:
    """Raises ValueError for a safe algorithm on an env without a cost model (the probes)."""
    import envs_mjx

    if is_safe(algo) and env_name not in envs_mjx.ENV_NAMES:
        raise ValueError(
            f"algo={algo} needs a task with a cost model, got env={env_name}; "
            f"valid: {', '.join(envs_mjx.ENV_NAMES)}"
        )


def make_shield(cfg, env, log=None) -> Shield:
    """The shield of a run config: enabled for `safe_*` algorithms, else disabled.

    An enabled shield's cost model comes from `cost_training.load_or_train`'s cache,
    trained on first use. Raises ValueError for a safe algorithm on an env without
    constraints (the probes).
    """
    if not is_safe(cfg.algo):
        return Shield.disabled(env.action_size)
    from shrl_jax.safety.cost_training import load_or_train

    check_task(cfg.algo, cfg.env)
    trained = load_or_train(
        cfg.env,
        cfg.preset,
        cfg.safety.cost_model,
        cache_dir=cfg.safety.cache_dir or None,
        log=log,
    )
    return Shield(
        model=trained.model,
        params=trained.params,
        threshold=float(cfg.safety.threshold),
        action_size=env.action_size,
        bounds=cfg.safety.bounds,
        kappa=float(cfg.safety.kappa),
    )
