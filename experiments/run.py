"""Train an agent: `python -m experiments.run env=<task> algo=<algo> [key=value ...]`.

    python -m experiments.run                                  # short td3 run on ball_run
    python -m experiments.run env=car_run algo=td3 seeds=8 steps=200000 out=runs/car8
    python -m experiments.run out=runs/car8 resume=true        # after a crash or a kill
    python -m experiments.run env=ball_circle td3.batch_size=100 td3.hidden=300,300 help

Every field of `shrl_jax.registry.RunConfig` is an option, nested ones dotted (`td3.tau=0.01`);
`help` prints the resolved config with each field's doc. Bad input ends with a one-line error
and exit status 1. The run directory holds config.json, metrics.csv, checkpoints/, curve.png
and, once the run has finished, summary.json (see `shrl_jax.runner`).

One run over several processes (hosts), its seeds split over all their devices: the same
command on each host, with `jax.distributed`'s three settings (README, "More than one
machine"):

    python -m experiments.run seeds=8 ... coordinator=HOST0:PORT num_processes=2 process_id=0
    python -m experiments.run seeds=8 ... coordinator=HOST0:PORT num_processes=2 process_id=1
    srun python -m experiments.run seeds=8 ... coordinator=auto    # SLURM (or Open MPI)

Process 0 hosts the coordinator (listening on HOST0:PORT only) and alone writes and reads
the run directory; the others take their config from it and write nothing.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

from envs_mjx import PRESET_NAMES
from experiments.cli import HELP_WORDS, parse_overrides
from shrl_jax import configs
from shrl_jax.live_log import check_wandb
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


DISTRIBUTED = {"coordinator": "", "num_processes": 1, "process_id": 0}
DISTRIBUTED_DOCS = {
    "coordinator": "HOST:PORT of process 0, where jax.distributed's coordinator listens "
                   "(auto: detected under SLURM or Open MPI; default: one process)",
    "num_processes": "processes of a run over several hosts",
    "process_id": "this process's index, 0 to num_processes - 1 (0 writes the files)",
}
"""The settings of a run over several processes: not part of the config (config.json)."""


def _print(*args):
    print(*args, flush=True)


def parse_distributed(argv: list[str]) -> tuple[dict, list[str]]:
    """(jax.distributed settings, the other words); a one-line error for bad ones."""
    own = [a for a in argv if a.partition("=")[0] in DISTRIBUTED]
    dist = parse_overrides(own, DISTRIBUTED, DISTRIBUTED_DOCS)
    given = {a.partition("=")[0] for a in own}
    coord, n, i = dist["coordinator"], dist["num_processes"], dist["process_id"]
    if coord and coord != "auto":
        host, _, port = coord.rpartition(":")
        if not host or not port.isdigit():
            raise SystemExit(f"error: coordinator must be HOST:PORT or auto, got {coord!r}")
    if not coord and (given - {"coordinator"}):
        raise SystemExit(f"error: num_processes={n} process_id={i} need "
                         "coordinator=HOST:PORT (or coordinator=auto under SLURM)")
    if n < 1 or i >= n:
        raise SystemExit(f"error: process_id must be in 0..{n - 1} for num_processes={n}, "
                         f"got {i}")
    dist["given"] = given
    return dist, [a for a in argv if a not in own]


def start_distributed(dist: dict) -> None:
    """jax.distributed.initialize with the settings, before any computation."""
    if not dist["coordinator"]:
        return
    import jax

    if dist["coordinator"] == "auto":
        # The cluster's environment (SLURM, Open MPI) gives what the user did not.
        kwargs = {k: dist[k] for k in ("num_processes", "process_id") if k in dist["given"]}
    else:
        # The coordinator listens on the address the others dial, not on every interface.
        kwargs = dict(coordinator_address=dist["coordinator"],
                      coordinator_bind_address=dist["coordinator"],
                      num_processes=dist["num_processes"], process_id=dist["process_id"])
    try:
        jax.distributed.initialize(**kwargs)
    except (RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SystemExit(f"error: jax.distributed.initialize failed "
                         f"(coordinator={dist['coordinator']}): {first}") from None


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
    dist, argv = parse_distributed(argv)
    if not dist["coordinator"]:
        return _main(dist, argv)
    try:
        return _main(dist, argv)
    except Exception:
        # A process that fails in a run over several must end at once: exiting normally
        # waits at jax.distributed's shutdown barrier while the others wait for it in
        # their next collective, and all stall for its 5-minute timeout. Killed, it
        # breaks their collectives and they fail too.
        import traceback

        traceback.print_exc()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(1)


def _main(dist: dict, argv: list[str]) -> int:
    cfg, given, want_help = parse(argv)
    try:
        validate(cfg)
        if cfg.wandb:  # before the run directory is made
            check_wandb()
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    if want_help:
        for key, value in DISTRIBUTED.items():
            _print(f"{key}={value}  # {DISTRIBUTED_DOCS[key]}")
        return 0
    start_distributed(dist)
    from shrl_jax.sharding import broadcast_text, check_seeds, is_writer

    # Process 0 prepares the directory; every process then runs its config, or ends
    # with its error.
    outcome = {"error": "", "config": None, "complete": ""}
    if is_writer():
        try:
            if not cfg.resume:  # before the directory is made (a resumed run: below)
                check_seeds(cfg.seeds)
            cfg, out = prepare_dir(cfg, given)
            outcome["config"] = configs.to_dict(cfg)
            if cfg.resume and (out / "summary.json").exists():
                outcome["complete"] = (out / "summary.json").read_text().strip()
        except SystemExit as e:
            outcome["error"] = str(e)
        except ValueError as e:
            outcome["error"] = f"error: {e}"
    outcome = json.loads(broadcast_text(json.dumps(outcome)))
    if outcome["error"]:
        raise SystemExit(outcome["error"])
    cfg = configs.from_dict(RunConfig, outcome["config"])
    out = Path(cfg.out)
    try:  # on the config every process now shares, so all of them stop alike
        check_seeds(cfg.seeds)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    if outcome["complete"]:
        _print(f"{out} is already complete:")
        _print(outcome["complete"])
        return 0

    from shrl_jax.runner import Run

    import jax

    where = (f" (process {jax.process_index()} of {jax.process_count()})"
             if jax.process_count() > 1 else "")
    _print(f"run directory: {out}{where}")
    summary = Run(cfg, out, log=_print).run(resume=cfg.resume)
    if is_writer():
        _print("summary: " + json.dumps(summary))
        _print(f"done: {out}/metrics.csv, {out}/curve.png, {out}/summary.json")
    else:
        _print(f"done{where}: process 0 wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
