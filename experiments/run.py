"""Train an agent: `python -m experiments.run env=<task> algo=<algo> [key=value ...]`.

The command line of one training run: every field of `shrl_jax.registry.RunConfig` is an
option (`help` prints them resolved, with their docs). It prepares and locks the run
directory, then trains it with `shrl_jax.runner.Run`, on one process or several. Its
options, examples and exits: `main`; more in docs/running.md and docs/cluster.md.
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
from shrl_jax.preemption import PREEMPTED_EXIT_CODE, Preempted, StopSignals
from shrl_jax.registry import (
    ALGOS,
    RUN_CONTROL_FIELDS,
    RunConfig,
    env_names,
    foreign_key,
    run_defaults,
    validate,
)
from shrl_jax.run_lock import LOCK_NAME, RunLock, RunLocked
from shrl_jax.safety.shield import LAYERS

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
    choices = {"env": env_names(), "algo": ALGOS, "preset": PRESET_NAMES,
               "safety.layer": tuple(LAYERS)}
    parsed = parse_overrides(argv, values, docs, choices, signed=SIGNED_KEYS)
    given = {a.partition("=")[0] for a in argv}
    for key in sorted(given):
        why = foreign_key(key, parsed["algo"])
        if why:
            raise SystemExit(f"error: {why}")
    # algo= picks the algorithm's defaults for the env (e.g. TRPO's many envs per
    # seed); the user's own keys win over them.
    defaults = run_defaults(parsed["algo"], parsed["env"], parsed["preset"])
    # safety.layer= picks a named layer's settings (LAYERS), under the user's own keys too.
    defaults.update({f"safety.{k}": v for k, v in LAYERS[parsed["safety.layer"]].items()})
    cfg = configs.unflatten(
        RunConfig(),
        {**defaults, **{k: v for k, v in parsed.items() if k in given}},
    )
    if want_help:
        flat, _ = configs.flatten(cfg)
        for key, value in flat.items():
            if foreign_key(key, cfg.algo):
                continue  # another algorithm's option, or the layer of a safe_ one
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


EXTENDABLE = ("steps",)
"""What a resume may change besides the run-control fields: a larger `steps` trains on."""


def _lock(out: Path) -> RunLock:
    try:
        return RunLock(out).acquire()
    except RunLocked as e:
        raise SystemExit(f"error: {e}") from None


def _resume_config(cfg: RunConfig, given: set[str], out: Path) -> RunConfig:
    """The saved config of the run in `out`, with the run-control fields and a larger
    `steps` from the command line (checked: nothing else may change)."""
    from shrl_jax.run_files import read_config

    saved = read_config(out)
    saved_flat, _ = configs.flatten(saved)
    new_flat, _ = configs.flatten(cfg)
    for key in sorted(given - set(RUN_CONTROL_FIELDS)):
        if new_flat[key] == saved_flat[key]:
            continue
        if key in EXTENDABLE and new_flat[key] > saved_flat[key]:
            continue
        if key in EXTENDABLE:
            raise SystemExit(f"error: {key}={new_flat[key]} is less than the run being "
                             f"resumed ({key}={saved_flat[key]}); a run can only grow")
        raise SystemExit(
            f"error: {key}={new_flat[key]} differs from the run being "
            f"resumed ({key}={saved_flat[key]}); drop it or start a new run"
        )
    keep = {k: getattr(cfg, k) for k in RUN_CONTROL_FIELDS}
    keep.update({k: new_flat[k] for k in EXTENDABLE if k in given})
    return configs.unflatten(saved, keep)


def prepare_dir(cfg: RunConfig, given: set[str]) -> tuple[RunConfig, Path, RunLock]:
    """The run directory, created or checked and locked for this process (the caller
    releases the lock; the OS does if the process dies); on resume the saved config
    (checked, maybe extended)."""
    holder: list[RunLock] = []
    try:
        cfg, out = _prepare_dir(cfg, given, holder)
    except BaseException:
        for lock in holder:
            lock.release()
        raise
    return cfg, out, holder[0]


def _prepare_dir(cfg: RunConfig, given: set[str], holder: list) -> tuple[RunConfig, Path]:
    from shrl_jax.run_files import read_config, write_config

    if cfg.resume:
        out = Path(cfg.out) if cfg.out else latest_incomplete(cfg)
        if not (out / "config.json").exists():
            raise SystemExit(f"error: nothing to resume in {out} (no config.json)")
        holder.append(_lock(out))
        resumed = _resume_config(cfg, given, out)
        old_steps = read_config(out).steps
        if resumed.steps > old_steps:
            try:
                validate(resumed)
            except ValueError as e:
                raise SystemExit(f"error: {e}") from None
            note = extension_note(resumed)
            _print(f"extending the run from {old_steps:,} to {resumed.steps:,} env steps "
                   f"per seed{note}")
            write_config(resumed, out)
            (out / "summary.json").unlink(missing_ok=True)  # complete again at the end
        return resumed, out
    out = Path(cfg.out) if cfg.out else default_dir(cfg)
    if out.exists() and not out.is_dir():
        raise SystemExit(f"error: out={out} is a file, not a directory")
    if out.exists() and any(p.name != LOCK_NAME for p in out.iterdir()):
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
        holder.append(_lock(out))
        for child in out.iterdir():
            if child.name != LOCK_NAME:
                shutil.rmtree(child) if child.is_dir() else child.unlink()
    else:
        holder.append(_lock(out))
    cfg = configs.unflatten(cfg, {"out": str(out)})
    write_config(cfg, out)
    return cfg, out


def extension_note(cfg: RunConfig) -> str:
    """What differs from a run launched at the new length, if anything (a line's tail)."""
    spec_cfg = getattr(cfg, cfg.algo.removeprefix("safe_"), None)
    if getattr(spec_cfg, "std_schedule", "learned") == "anneal":
        return ("; its std anneal now spans the new length, so from here it differs from "
                "a run launched at it")
    return " (the same trajectory as a run launched at the new length)"


class FaultExit(SystemExit):
    """A fault of the machine, reported in one line; the command line ends the process
    at once after printing it: the shutdown of orbax's and tensorboardX's threads on a
    full disk would add tracebacks of their own."""


def fault_message(e: BaseException, out: Path | None) -> str | None:
    """The one-line error for a fault of the machine (disk, folder), or None."""
    text = str(e)
    if isinstance(e, OSError):
        where = f" ({e.filename})" if getattr(e, "filename", None) else ""
        reason = e.strerror or text
    elif isinstance(e, ValueError) and ("os_error_code" in text or "RESOURCE_EXHAUSTED" in text
                                        or "No space left" in text):
        reason = ("No space left on device" if "No space left" in text
                  else text.splitlines()[0][:200])
        where = ""
    else:
        return None
    tail = (f"; {out} is resumable: fix it, then python -m experiments.run out={out} "
            "resume=true" if out is not None and (out / "config.json").exists() else "")
    return f"error: {reason}{where}{tail}"


def main(argv: list[str]) -> int:
    """Runs the command line `argv` (key=value words) and returns the exit status.

        python -m experiments.run                                  # short td3 run on ball_run
        python -m experiments.run env=car_run algo=td3 seeds=8 steps=200000 out=runs/car8
        python -m experiments.run out=runs/car8 resume=true        # after a crash or a kill
        python -m experiments.run out=runs/car8 resume=true steps=400000   # train it longer
        python -m experiments.run env=ball_circle td3.batch_size=100 td3.hidden=300,300 help

    Every field of `shrl_jax.registry.RunConfig` is an option, nested ones dotted
    (`td3.tau=0.01`); `help` prints the resolved config with each field's doc. Bad input
    ends with a one-line error and exit status 1. The run directory holds config.json,
    metrics.csv, checkpoints/, curve.png and, once the run has finished, summary.json
    (see `shrl_jax.runner.Run`).

    A run holds its directory's lock (run.lock) for its life: a second process on it
    ends with an error naming the holder. SIGTERM or SIGINT make it checkpoint after the
    current chunk and exit with status 79 (`shrl_jax.preemption`); a full disk, an
    unwritable folder or a checkpoint that cannot be read end it with a one-line error,
    resumable.

    One run over several processes (hosts), its seeds split over all their devices: the
    same command on each host, with `jax.distributed`'s three settings (docs/cluster.md,
    "One run over several processes"):

        python -m experiments.run seeds=8 ... coordinator=HOST0:PORT num_processes=2 process_id=0
        python -m experiments.run seeds=8 ... coordinator=HOST0:PORT num_processes=2 process_id=1
        srun python -m experiments.run seeds=8 ... coordinator=auto    # SLURM (or Open MPI)

    Process 0 hosts the coordinator (listening on HOST0:PORT only) and alone writes and
    reads the run directory; the others take their config from it and write nothing.
    """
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
    held: list[RunLock] = []  # process 0's lock on the run directory, for this call
    try:
        return _run_locked(cfg, given, held)
    finally:
        for lock in held:
            lock.release()


def _run_locked(cfg: RunConfig, given: set[str], held: list) -> int:
    from shrl_jax.sharding import broadcast_text, check_seeds, is_writer

    # Process 0 prepares the directory; every process then runs its config, or ends
    # with its error.
    outcome = {"error": "", "config": None, "complete": ""}
    if is_writer():
        try:
            if not cfg.resume:  # before the directory is made (a resumed run: below)
                check_seeds(cfg.seeds)
            cfg, out, lock = prepare_dir(cfg, given)
            held.append(lock)
            outcome["config"] = configs.to_dict(cfg)
            if cfg.resume and (out / "summary.json").exists():
                outcome["complete"] = (out / "summary.json").read_text().strip()
        except SystemExit as e:
            outcome["error"] = str(e)
        except ValueError as e:
            outcome["error"] = f"error: {e}"
        except OSError as e:
            outcome["error"] = fault_message(e, None)
            outcome["fault"] = True
    outcome = json.loads(broadcast_text(json.dumps(outcome)))
    if outcome["error"]:
        raise (FaultExit if outcome.get("fault") else SystemExit)(outcome["error"])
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

    from shrl_jax.runner import CheckpointMismatch, Run

    import jax

    where = (f" (process {jax.process_index()} of {jax.process_count()})"
             if jax.process_count() > 1 else "")
    _print(f"run directory: {out}{where}")
    try:
        with StopSignals(_print) as stop:
            summary = Run(cfg, out, log=_print).run(resume=cfg.resume, stop=stop)
    except Preempted as e:
        saved = ("checkpoint saved" if e.saved else "nothing to save yet")
        _print(f"stopped by {e.signame} at {e.env_steps:,} env steps per seed ({saved}); "
               f"continue with: python -m experiments.run out={out} resume=true")
        return PREEMPTED_EXIT_CODE
    except CheckpointMismatch as e:
        raise SystemExit(f"error: {e}") from None
    except (OSError, ValueError) as e:
        message = fault_message(e, out)
        if message is None:
            raise
        raise FaultExit(message) from None
    if is_writer():
        _print("summary: " + json.dumps(summary))
        _print(f"done: {out}/metrics.csv, {out}/curve.png, {out}/summary.json")
    else:
        _print(f"done{where}: process 0 wrote {out}")
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    try:
        code = main(sys.argv[1:])
    except FaultExit as e:
        print(e, file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(1)
    sys.exit(code)
