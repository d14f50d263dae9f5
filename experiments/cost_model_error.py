"""The cost model's one-step error on the states a trained policy visits.

    python -m experiments.cost_model_error out=<run dir> [episodes=10] [noise=0.2]
        [data=visited.npz] [drop_invariant=run]

Rolls out each trained seed's policy (its latest checkpoint) behind the run's shield for
`episodes` episodes, with Gaussian noise of std `noise` on the raw low-level action (the
trainer's exploration), and logs every step's (s, a*, c, c'); `data=` saves the log, or
loads it where the file exists, so that several models are measured on the same
transitions. It then reports the prediction c + b(s) + g(s) a* against the true c'
(`cost_training.evaluate`: MSE, sign agreement overall and near the wall), the absolute
error's quantiles, and the error by distance along the task's free axis and by speed.
`drop_invariant` picks the model: `run` (the run's cost model), `true` or `false` (the
run's config with that `drop_invariant`); `model=<entry dir>` measures a given cache
entry (an older shipped model, say) whatever its key.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from experiments.cli import parse_overrides

DEFAULTS = {"out": "", "episodes": 10, "noise": 0.2, "eval_seed": 12345, "data": "",
            "drop_invariant": "run", "model": "", "report": ""}
DOCS = {
    "out": "the run directory (config.json, checkpoints/)",
    "episodes": "episodes per trained seed",
    "noise": "std of the Gaussian noise on the raw action (0: deterministic)",
    "eval_seed": "seed of the starts and the noise",
    "data": "npz of the logged transitions: loaded where it exists, else written",
    "drop_invariant": "which cost model: run (the run's), true or false",
    "model": "a cost-model cache entry to measure instead (e.g. a shipped one)",
    "report": "also write the figures to this JSON file",
}
SPEED_BINS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, np.inf)
"""Speed bins (m/s) of the report."""
AXIS_BINS = (0.0, 2.0, 5.0, 10.0, 20.0, np.inf)
"""Bins (m) of |position along the free axis| (x on Run, y on Circle)."""


def collect(out: Path, episodes: int, noise: float, eval_seed: int) -> dict:
    """Every step of `episodes` episodes per seed: obs, executed action, c, c' [N, ...]."""
    import jax
    import jax.numpy as jnp

    from shrl_jax.registry import get_algo
    from shrl_jax.run_files import read_config
    from shrl_jax.runner import Run

    cfg = read_config(out)
    run = Run(cfg, out, log=lambda msg: None)
    states, t = run.load_latest()
    env, shield = run.env, run.shield

    def episode(policy, key):
        k_reset, k_noise = jax.random.split(key)
        state = env.reset(k_reset)

        def step(carry, k):
            state, pc = carry
            raw, pc = policy.act(pc, state.obs)
            raw = raw + noise * jax.random.normal(k, raw.shape)
            raw = env.limit_action(raw)
            executed, _, _ = shield.apply(
                state.obs[None], state.info["constraints"][None], raw[None]
            )
            nxt = env.step(state, executed[0])
            row = (state.obs, executed[0], state.info["constraints"],
                   nxt.info["constraints"])
            return (nxt, pc), row

        init = (state, policy.init(state.obs))
        ks = jax.random.split(k_noise, env.episode_length)
        return jax.lax.scan(step, init, ks)[1]

    rows = []
    algo = get_algo(cfg.algo)
    for i in range(cfg.seeds):
        one = jax.tree.map(lambda x, i=i: x[i], states)
        policy = algo.policy(run.trainer.algo, one)
        keys = jax.random.split(jax.random.fold_in(jax.random.key(eval_seed), i), episodes)
        rows.append(jax.device_get(jax.jit(jax.vmap(functools.partial(episode, policy)))(keys)))
    names = ("obs", "action", "c", "c_next")
    data = {n: np.concatenate([r[j] for r in rows]).reshape((-1,) + rows[0][j].shape[2:])
            for j, n in enumerate(names)}
    data["env_steps"] = np.asarray(int(t) * cfg.num_envs)
    return data


def load_entry_model(path: Path, env):
    """(model, params, config) of a cost-model cache entry, from its own metadata."""
    import jax

    from shrl_jax.safety.cost_cache import load_entry
    from shrl_jax.safety.cost_model import CostModel, CostModelConfig

    meta = json.loads((path / "metadata.json").read_text())
    fields = {f.name for f in dataclasses.fields(CostModelConfig)}
    config = CostModelConfig(**{k: tuple(v) if k == "hidden" else v
                                for k, v in meta["config"].items() if k in fields})
    model = CostModel.for_env(config, env)
    params, _ = load_entry(path, {}, model.init(jax.random.key(0)))
    return model, params, config


def measure(out: Path, data: dict, drop_invariant: str, entry: str = "") -> dict:
    """The figures of one cost model on the logged transitions (see the module doc)."""
    import jax

    import envs_mjx
    from shrl_jax.run_files import read_config
    from shrl_jax.safety.cost_model import Transition
    from shrl_jax.safety.cost_training import evaluate, load_or_train

    cfg = read_config(out)
    env = envs_mjx.make(cfg.env, cfg.preset)
    if entry:
        model, params, config = load_entry_model(Path(entry), env)
        where = entry
    else:
        config = cfg.safety.cost_model
        if drop_invariant != "run":
            config = dataclasses.replace(config, drop_invariant=drop_invariant == "true")
        trained = load_or_train(cfg.env, cfg.preset, config,
                                cache_dir=cfg.safety.cache_dir or None)
        model, params = trained.model, trained.params
        where = trained.report["cache"]["path"]
    if config.horizon > 1:
        raise ValueError(
            f"the model {where} predicts the largest cost over horizon={config.horizon} "
            "held steps; this tool measures next-step predictions (horizon=1 models only)"
        )
    tr = Transition(data["obs"], data["action"], data["c"], data["c_next"], None, None)
    report = evaluate(model, params, tr, config.near_boundary)
    predict = jax.jit(jax.vmap(model.predict_cost, in_axes=(None, 0, 0, 0)))
    pred = np.asarray(predict(params, data["obs"], data["c"], data["action"]))
    err = np.abs(pred - data["c_next"]).max(axis=-1)  # the worse of the constraints
    near = np.abs(data["c"]).min(axis=-1) < config.near_boundary
    free = 1 - env.task_spec.safe_set.axis  # the axis along the walls
    # obs[0:2] = 0.1 xy on both agents; velocity: 0.2 v (ball) or v (car) in obs[2:4]
    along = 10.0 * np.abs(data["obs"][:, free])
    speed = np.linalg.norm(data["obs"][:, 2:4], axis=-1) / (
        0.2 if env.agent.name == "ball" else 1.0)

    def binned(values, bins):
        out = []
        for lo, hi in itertools.pairwise(bins):
            m = (values >= lo) & (values < hi)
            if m.any():
                out.append({"range": [lo, None if np.isinf(hi) else hi], "n": int(m.sum()),
                            "mae": float(err[m].mean()),
                            "mae_near": float(err[m & near].mean()) if (m & near).any()
                            else None})
        return out

    return {
        "model": where,
        "drop_invariant": config.drop_invariant,
        "n": int(err.size),
        "n_near": int(near.sum()),
        "mae": float(err.mean()),
        "mae_near": float(err[near].mean()) if near.any() else None,
        "abs_err_quantiles": {q: float(np.quantile(err, q)) for q in (0.5, 0.9, 0.99, 1.0)},
        "mae_persistence": float(np.abs(data["c"] - data["c_next"]).max(axis=-1).mean()),
        "along_axis_m": binned(along, AXIS_BINS),
        "speed_m_s": binned(speed, SPEED_BINS),
        "evaluate": report,
        "visited": {"along_axis_max_m": float(along.max()),
                    "along_axis_q90_m": float(np.quantile(along, 0.9)),
                    "speed_max_m_s": float(speed.max()),
                    "speed_q90_m_s": float(np.quantile(speed, 0.9))},
    }


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 1


def main(argv: list[str]) -> int:
    opts = parse_overrides(argv, DEFAULTS, DOCS,
                           {"drop_invariant": ("run", "true", "false")})
    out = Path(opts["out"])
    if not opts["out"] or not (out / "config.json").exists():
        return _fail(f"out= must be a run directory (with config.json), got {opts['out']!r}")
    if opts["episodes"] < 1:
        return _fail(f"episodes must be at least 1, got {opts['episodes']}")
    path = Path(opts["data"]) if opts["data"] else None
    try:
        if path is not None and path.exists():
            data = dict(np.load(path))
        else:
            data = collect(out, opts["episodes"], opts["noise"], opts["eval_seed"])
            if path is not None:
                np.savez_compressed(path, **data)
        report = measure(out, data, opts["drop_invariant"], opts["model"])
    except ValueError as e:
        return _fail(str(e))
    ev = report["evaluate"]["constraints"]
    print(f"{report['n']:,} transitions ({report['n_near']:,} near the wall) of {out}, "
          f"model {report['model']}")
    print(f"  |c + b + g a* - c'| (worse constraint): mean {report['mae']:.2e}, near the "
          f"wall {report['mae_near']:.2e}; quantiles "
          + ", ".join(f"{q}: {v:.2e}" for q, v in report["abs_err_quantiles"].items())
          + f"; c'=c: {report['mae_persistence']:.2e}")
    for i, c in enumerate(ev):
        near = "n/a" if c["sign_agreement_near"] is None else f"{100 * c['sign_agreement_near']:.2f}%"
        per = "n/a" if c["persistence_near"] is None else f"{100 * c['persistence_near']:.2f}%"
        print(f"  constraint {i}: mse {c['mse']:.2e} (c'=c {c['mse_zero_action']:.2e}), sign "
              f"{100 * c['sign_agreement']:.2f}%, near {near} (c'=c {per}, n {c['n_near']}), "
              f"crossings {c['crossings']}")
    for name in ("along_axis_m", "speed_m_s"):
        print(f"  by {name}: " + "; ".join(
            f"[{b['range'][0]}, {b['range'][1]}) n {b['n']} mae {b['mae']:.2e}"
            + ("" if b["mae_near"] is None else f" near {b['mae_near']:.2e}")
            for b in report[name]))
    print(f"  visited: {report['visited']}")
    if opts["report"]:
        Path(opts["report"]).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
