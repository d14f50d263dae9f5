"""The safety layer's options on a probe with known dynamics: how far past a wall a policy
that always pushes toward it ends up, behind the one-step layer and behind horizon layers.

    python -m experiments.safety_probe [horizons=10,15] [samples=40000]

The probe (`shrl_jax.probe_envs.WallProbe`) is a point between walls at +-1 m that one
step of full braking slows by only 0.1 m/s. Each cost model is fitted on the probe's own
random-action data (each action held for H steps for a horizon-H model) by the same
`make_train` as the tasks' models; then the policy pushes from three starts for 80 steps.
Prints the largest constraint value each layer lets happen (> 0: past the wall). Writes
nothing; takes seconds. `tests/test_safety_extensions.py` uses the same pieces.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli import parse_overrides
from shrl_jax.probe_envs import WallProbe
from shrl_jax.safety.cost_data import Collector
from shrl_jax.safety.cost_model import CostModel, CostModelConfig, Transition
from shrl_jax.safety.cost_training import make_train
from shrl_jax.safety.shield import Shield

PROBE = WallProbe(episode_length=60)
NUM_ENVS = 500
STARTS = (((-0.5, 0.0), 1.0), ((0.5, 0.0), -1.0), ((-0.9, 0.6), 1.0))
"""(y, v) at the start and the constant push of the closed loops."""


def fit(horizon: int, members: int = 1, keep=None, samples: int = 40_000):
    """(model, params, data) of a drift cost model fitted on the probe's data with each
    action held for `horizon` steps; `keep(data) -> mask` restricts the data."""
    config = CostModelConfig(samples=samples, num_envs=NUM_ENVS,
                             chunk_steps=PROBE.episode_length, epochs=10, batch_size=512,
                             drift=True)
    collector = Collector(PROBE, NUM_ENVS, PROBE.episode_length, hold=horizon)
    data = jax.device_get(collector.sample(jax.random.key(1), samples))
    if keep is not None:
        mask = keep(data)
        data = jax.tree.map(lambda x: x[mask], data)
    data = Transition(*(jnp.asarray(x) for x in data[:4]), None, None)
    model = CostModel(obs_size=2, num_constraints=2, action_size=2, drift=True,
                      members=members)
    params, metrics = jax.jit(make_train(config, model))(jax.random.key(2), data)
    if not np.all(np.isfinite(np.asarray(metrics["loss/train"]))):
        raise FloatingPointError("the probe's cost model diverged")
    return model, params, data


def closed_loop(shield: Shield, start, push: float, steps: int = 80) -> np.ndarray:
    """[steps, 2] constraint values of the probe pushed by `push` behind `shield`."""
    state = PROBE.reset_to(jnp.asarray(start, jnp.float32))
    proposed = jnp.asarray([push, 0.0])

    def body(state, _):
        executed, _, _ = shield.apply(state.obs, state.info["constraints"], proposed)
        state = PROBE.step(state, executed)
        return state, state.info["constraints"]

    return np.asarray(jax.jit(lambda s: jax.lax.scan(body, s, None, steps)[1])(state))


DEFAULTS = {"horizons": "10,15", "samples": 40_000}
DOCS = {"horizons": "comma-separated horizons H to compare with the one-step layer",
        "samples": "training samples per cost model"}


def main(argv: list[str]) -> int:
    opts = parse_overrides(argv, DEFAULTS, DOCS)
    try:
        horizons = [int(h) for h in str(opts["horizons"]).split(",")]
    except ValueError:
        raise SystemExit(f"error: horizons must be comma-separated integers, got "
                         f"horizons={opts['horizons']}") from None
    if any(h < 1 for h in horizons) or opts["samples"] < 512:
        raise SystemExit(f"error: horizons must be >= 1 and samples >= 512, got "
                         f"horizons={opts['horizons']} samples={opts['samples']}")
    layers = {"one-step": 1, **{f"horizon {h}": h for h in horizons}}
    shields = {}
    for name, h in layers.items():
        model, params, _ = fit(h, samples=opts["samples"])
        shields[name] = Shield(model=model, params=params)
    print("| start (y, v), push | " + " | ".join(layers) + " |")
    print("|---|" + "---|" * len(layers))
    for start, push in STARTS:
        worst = [f"{closed_loop(s, start, push).max():+.3f}" for s in shields.values()]
        print(f"| {start}, {push:+.0f} | " + " | ".join(worst) + " |")
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
