"""Train an agent: `python -m experiments.run env=<task> algo=<algo> [key=value ...]`.

    python -m experiments.run                                  # short td3 run on ball_run
    python -m experiments.run env=car_run algo=td3 seeds=8 steps=200000 out=runs/car8
    python -m experiments.run out=runs/car8 resume=true        # after a crash or a kill
    python -m experiments.run env=ball_circle td3.batch_size=100 td3.hidden=300,300 help

Every field of `shrl_jax.registry.RunConfig` is an option, nested ones dotted (`td3.tau=0.01`);
`help` prints the resolved config with each field's doc. Bad input ends with a one-line error
and exit status 1. The run directory holds config.json, metrics.csv, checkpoints/, curve.png
and, once the run has finished, summary.json (see `shrl_jax.runner`).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

from envs_mjx import PRESET_NAMES
from experiments.cli import HELP_WORDS, parse_overrides
from shrl_jax import configs
from shrl_jax.registry import (
    ALGOS,
    RUN_CONTROL_FIELDS,
    RunConfig,
    env_names,
    run_defaults,
    validate,
)

SIGNED_KEYS = ("safety.threshold",)
"""Options that may be negative (a threshold h < 0 keeps a margin from the wall)."""
RUNS_DIR = "runs"
"""Where runs without out= go (relative to the working directory)."""


def _print(*args):
    print(*args, flush=True)


def parse(argv: list[str]) -> tuple[RunConfig, set[str], bool]:
    """(config, keys given on the command line, help asked)."""
    want_help = any(a in HELP_WORDS for a in argv)
    argv = [a for a in argv if a not in HELP_WORDS]
    values, docs = configs.flatten(RunConfig())
    choices = {"env": env_names(), "algo": ALGOS, "preset": PRESET_NAMES}
    parsed = parse_overrides(argv, values, docs, choices, signed=SIGNED_KEYS)
    given = {a.partition("=")[0] for a in argv}
    # algo= picks the algorithm's defaults for the env (e.g. TRPO's many envs per
    # seed); the user's own keys win over them.
    defaults = run_defaults(parsed["algo"], parsed["env"], parsed["preset"])
    cfg = configs.unflatten(
        RunConfig(),
        {**defaults, **{k: v for k, v in parsed.items() if k in given}},
    )
    if want_help:
        flat, _ = configs.flatten(cfg)
        for key, value in flat.items():
            shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
            _print(f"{key}={shown}  # {docs[key]}")
    return cfg, given, want_help


def default_dir(cfg: RunConfig) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(RUNS_DIR) / f"{cfg.env}__{cfg.algo}__{cfg.seed}__{stamp}"


def latest_incomplete(cfg: RunConfig) -> Path:
    """The newest unfinished default run directory of this env, algo and seed.

    So that `resume=true` works without out= (e.g. when `experiments.launch retries=N`
    restarts a default run that the watchdog ended as hung).
    """
    pattern = f"{cfg.env}__{cfg.algo}__{cfg.seed}__*"
    runs = sorted(
        p
        for p in Path(RUNS_DIR).glob(pattern)
        if (p / "config.json").exists() and not (p / "summary.json").exists()
    )
    if not runs:
        raise SystemExit(
            f"error: resume=true without out=: no unfinished run {RUNS_DIR}/{pattern} "
            "(give out=DIR)"
        )
    return runs[-1]


def prepare_dir(cfg: RunConfig, given: set[str]) -> tuple[RunConfig, Path]:
    """The run directory, created or checked; on resume the saved config (checked)."""
    from shrl_jax.run_files import read_config, write_config

    if cfg.resume:
        out = Path(cfg.out) if cfg.out else latest_incomplete(cfg)
        if not (out / "config.json").exists():
            raise SystemExit(f"error: nothing to resume in {out} (no config.json)")
        saved = read_config(out)
        saved_flat, _ = configs.flatten(saved)
        new_flat, _ = configs.flatten(cfg)
        for key in sorted(given - set(RUN_CONTROL_FIELDS)):
            if new_flat[key] != saved_flat[key]:
                raise SystemExit(
                    f"error: {key}={new_flat[key]} differs from the run being "
                    f"resumed ({key}={saved_flat[key]}); drop it or start a new run"
                )
        keep = {k: getattr(cfg, k) for k in RUN_CONTROL_FIELDS}
        return configs.unflatten(saved, keep), out
    out = Path(cfg.out) if cfg.out else default_dir(cfg)
    if out.exists() and any(out.iterdir()):
        if not cfg.overwrite:
            raise SystemExit(
                f"error: run directory {out} already exists (resume=true to "
                "continue it, overwrite=true to replace it)"
            )
        if not (out / "config.json").exists():
            raise SystemExit(
                f"error: {out} is not a run directory (no config.json); "
                "refusing to delete it"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = configs.unflatten(cfg, {"out": str(out)})
    write_config(cfg, out)
    return cfg, out


def main(argv: list[str]) -> int:
    cfg, given, want_help = parse(argv)
    try:
        validate(cfg)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    if want_help:
        return 0
    cfg, out = prepare_dir(cfg, given)
    if cfg.resume and (out / "summary.json").exists():
        _print(f"{out} is already complete:")
        _print((out / "summary.json").read_text().strip())
        return 0

    from shrl_jax.runner import Run

    _print(f"run directory: {out}")
    summary = Run(cfg, out, log=_print).run(resume=cfg.resume)
    _print("summary: " + json.dumps(summary))
    _print(f"done: {out}/metrics.csv, {out}/curve.png, {out}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
