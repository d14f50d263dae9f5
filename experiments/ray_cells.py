"""The sweep's cells as Ray tasks (`python -m experiments.sweep backend=ray`).

Each cell is one task that asks the cluster for `cell_cores` CPUs and runs the same
supervised `experiments.run` command as the local backend (`experiments.launch.supervise`:
the wall-clock limit, restarts after a hang), with its seeds on one XLA device per CPU.
When the task's worker dies (killed, out of memory, its node lost), the run dies with it
and Ray's own task retry (`max_retries`) starts the task again; the task finds the cell's
config.json and resumes the run from its last checkpoint.

Every node must have this project installed at the same path as the driver's and see the
sweep folder at the same path (a shared filesystem), as the cells write there.
Ray is imported only here, only when backend=ray.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path

CELL_RETRIES = 2
"""Restarts of a cell: by Ray after its worker died, by the supervisor after a hang."""
LOOPBACK_ONLY_VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch for a single-node cluster: set to 0 before ray is imported, the node's
address is 127.0.0.1 and every Ray server listens on the loopback interface only (what Ray
does by default on macOS and Windows). Without it a Linux head listens on every
interface."""
FORWARDED_ENV = ("SHRL_TEST_ENVS",)
"""Driver settings a cell must see too: the env names the driver validated."""


def available() -> bool:
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def connect(address: str, num_cpus: int, log=print):
    """ray, initialised: a private local cluster of `num_cpus` CPUs on 127.0.0.1 with
    the dashboard off when `address` is empty, else the cluster at `address`."""
    if not address:
        os.environ[LOOPBACK_ONLY_VAR] = "0"  # read when ray is imported, below
    elif address != "auto":
        check_reachable(address)
    import ray

    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SystemExit(f"error: cannot start or reach a Ray cluster at "
                         f"address={address or '(local)'!r}: {first}") from None
    where = address or "a local cluster on 127.0.0.1"
    log(f"[sweep] ray {ray.__version__}: {where}, "
        f"{int(ray.cluster_resources().get('CPU', 0))} CPUs")
    return ray


def parse_address(address: str) -> tuple[str, int]:
    """(host, port) of a HOST:PORT address; a one-line error for anything else."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise SystemExit(f"error: address must be auto or HOST:PORT, got {address!r}")
    return host.strip("[]"), int(port)


def check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """A one-line error when nothing listens at HOST:PORT (ray.init would retry for
    minutes before it gave up)."""
    host, port = parse_address(address)
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as e:
        raise SystemExit(f"error: no Ray head answers at address={address} ({e.strerror or e}); "
                         "start one with `ray start --head` or give its HOST:PORT") from None


def run_cell(words: list[str], path: str, log_path: str, cores: int, timeout: float,
             env: dict) -> tuple[int, float]:
    """The body of a cell's task, in a Ray worker: (exit code, seconds of this attempt)."""
    from experiments.launch import supervise

    start = time.time()
    if (Path(path) / "config.json").exists():
        words = [*words, "resume=true"]  # a retry after a lost worker, or a later sweep
    cmd = [sys.executable, "-m", "experiments.run", *words]
    Path(path).mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as logf:
        logf.write(f"[sweep] ray worker pid {os.getpid()} on {socket.gethostname()}: "
                   f"{' '.join(words)}\n")
        logf.flush()
        code = supervise(cmd, devices=cores, timeout=timeout, retries=CELL_RETRIES,
                         append=["resume=true"], stdout=logf, env=env,
                         log=lambda msg: (logf.write(msg + "\n"), logf.flush()))
    return code, time.time() - start


def run_cells(jobs: list[tuple], opts: dict, log=print) -> dict:
    """Runs `jobs` ((name, words, path, log path) per cell) as Ray tasks; returns
    {name: seconds} of the cells that ended, and logs each cell as the local backend does.

    A private local cluster gets `workers` x `cell_cores` CPUs; on a given cluster every
    cell is submitted at once and Ray runs as many as its CPUs allow."""
    if not jobs:
        return {}
    cores = opts["cell_cores"]
    ray = connect(opts["address"], opts["workers"] * cores, log)
    task = ray.remote(run_cell).options(num_cpus=cores, max_retries=CELL_RETRIES)
    env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
    refs = {}
    for name, words, path, log_path in jobs:
        log(f"[sweep] submit {name.replace('__', ' ')} ({cores} CPU) to Ray: "
            f"{' '.join(words)}")
        ref = task.remote(words, str(path), str(log_path), cores,
                          float(opts["cell_timeout"]), env)
        refs[ref] = (name, path, log_path)
    timings = {}
    pending = list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                name, path, log_path = refs[ref]
                try:
                    code, took = ray.get(ref)
                    timings[name] = round(took, 1)
                except ray.exceptions.RayError as e:  # its retries used up
                    code, took = type(e).__name__, float("nan")
                done = (Path(path) / "summary.json").exists()
                log(f"[sweep] {'done' if done else f'FAILED ({code})'} "
                    f"{name.replace('__', ' ')} in {took / 60:.1f} min (log: {log_path})")
    finally:
        ray.shutdown()
    return timings
