"""Trains (or loads from the cache) the safety layer's cost models; prints the figures.

    python -m experiments.cost_model env=ball_run [preset=original] [samples=500000]
        [epochs=10] [retrain=false] [drift=false] [spawn=env] [drop_invariant=false]
        [ensemble=1] [horizon=1] [seed=0]
        [eval_samples=200000] [cache_dir=~/.cache/shrl_jax/cost_models]

env=all runs the three tasks in turn. Every `CostModelConfig` field is an option (hidden=,
batch_size=, ...); `help` lists them with their defaults.
"""

from __future__ import annotations

import os
import sys
import time

from envs_mjx import ENV_NAMES as ENVS
from envs_mjx import PRESET_NAMES as PRESETS
from experiments.cli import parse_overrides

OWN_DEFAULTS = {"env": "ball_run", "preset": "original", "retrain": False, "cache_dir": ""}
OWN_DOCS = {
    "env": f"task: {', '.join(ENVS)}, or all",
    "preset": f"benchmark version: {', '.join(PRESETS)}",
    "retrain": "true: train even when a valid cached model exists (and replace it)",
    "cache_dir": "cache directory (default: $SHRL_CACHE_DIR, else "
    "~/.cache/shrl_jax/cost_models)",
}
"""The command's own options; every `CostModelConfig` field is an option too, with its
default and its doc (the config is the one place they are declared)."""


def parse(argv: list[str], extra: dict | None = None,
          extra_docs: dict | None = None) -> tuple[dict, object]:
    """(the command's own options, the CostModelConfig) of the command line. `extra`
    (with `extra_docs`) adds options of a command built on this one (the benchmark's)."""
    from shrl_jax import configs
    from shrl_jax.safety.cost_model import SPAWNS, CostModelConfig

    own = {**OWN_DEFAULTS, **(extra or {})}
    values, docs = configs.flatten(CostModelConfig())
    opts = parse_overrides(
        argv, {**own, **values}, {**OWN_DOCS, **(extra_docs or {}), **docs},
        {"env": (*ENVS, "all"), "preset": PRESETS, "spawn": SPAWNS},
    )
    config = configs.unflatten(CostModelConfig(), {k: opts[k] for k in values})
    try:
        config.validate()
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    return {k: opts[k] for k in own}, config


def _pct(x) -> str:
    return "   n/a" if x is None else f"{100 * x:6.2f}%"


def format_report(report: dict) -> str:
    """The figures of one model as a few lines of text."""
    col, tr, ev = report["collect"], report["train"], report["eval"]
    cache = report["cache"]
    status = cache["status"] + (f" ({cache['reason']})" if "reason" in cache else "")
    when = "" if cache["status"] == "trained" else " (when it was trained)"
    cfg = report["config"]
    losses = tr["loss_per_epoch"]
    lines = [
        f"{report['env']} preset={report['preset']} drift={str(cfg['drift']).lower()} "
        f"spawn={cfg['spawn']} "
        f"drop_invariant={str(cfg.get('drop_invariant', False)).lower()} "
        f"ensemble={cfg.get('ensemble', 1)} horizon={cfg.get('horizon', 1)}: {status}",
        f"  cache: {cache['path']}",
        f"  data{when}: {col['train_samples']:,} train + {col['eval_samples']:,} "
        f"held-out transitions, {col['episode_ends']:,} episode ends in the training "
        "data; collection "
        f"{col['train_collect_s']:.1f} s + {col['eval_collect_s']:.1f} s "
        f"({col['env_steps_per_s']:,} env steps/s; compile {col['compile_s']:.1f} s)",
        f"  training{when}: {cfg['epochs']} epochs, {tr['steps']:,} minibatches of "
        f"{cfg['batch_size']} in {tr['train_s']:.1f} s "
        f"(compile {tr['compile_s']:.1f} s); "
        f"loss {losses[0]:.3e} -> {losses[-1]:.3e}",
        f"  held-out figures ({ev['n']:,} transitions; near the wall: |c| < "
        f"{ev['near_boundary']}; c'=c: the trivial prediction):",
        "    constraint       mse  mse(c'=c)     sign  sign near  c'=c near   n near"
        "  crossings  crossing agree",
    ]
    for i, c in enumerate(ev["constraints"]):
        lines.append(
            f"    {i:10d} {c['mse']:9.3e} {c['mse_zero_action']:10.3e} "
            f"{_pct(c['sign_agreement'])}"
            f"    {_pct(c['sign_agreement_near'])}    {_pct(c['persistence_near'])} "
            f"{c['n_near']:8d} {c['crossings']:10d}        "
            f"{_pct(c['crossing_agreement'])}"
        )
    for i, c in enumerate(ev["constraints"]):
        if "spread_mean" in c:
            near = c["spread_mean_near"]
            lines.append(
                f"    ensemble spread, constraint {i}: mean {c['spread_mean']:.3e} "
                f"(near the wall {'n/a' if near is None else f'{near:.3e}'}); truth "
                f"within mean + spread {_pct(c['covered_1sigma'])}; correlation with "
                f"|error| {c['spread_error_corr']}"
            )
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    cfg, config = parse(argv)
    from shrl_jax.safety.cost_training import load_or_train

    names = ENVS if cfg["env"] == "all" else (cfg["env"],)
    for name in names:
        t0 = time.perf_counter()
        result = load_or_train(
            name,
            cfg["preset"],
            config,
            cache_dir=os.path.expanduser(cfg["cache_dir"])
            if cfg["cache_dir"]
            else None,
            retrain=cfg["retrain"],
            log=lambda msg, name=name: print(f"[{name}] {msg}", flush=True),
        )
        print(format_report(result.report))
        print(f"  wall time of this call: {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
