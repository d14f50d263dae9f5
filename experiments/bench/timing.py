"""The timing discipline every benchmark shares (no JAX at import time, so the peers'
subprocesses use it too).

- `cpu_snapshot` / `disturbance`: CPU time of this process and of the whole machine
  (/proc/stat) around a timed interval; the load of *other* work, in cores, is
  (machine busy - ours) / wall.
- `summarize` / `timed_repeats`: the median of the clean repeats, flagged when fewer than
  MIN_CLEAN were clean.
- `shared` / `exclusive`: a file lock ($SHRL_BENCH_LOCK) that lets the benchmark compile
  two programs at once, one per core, while every timed interval runs alone.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import time

OTHER_LOAD_LIMIT = 0.25
"""A repeat is disturbed when other processes used more than this many cores during it
(this machine has 2 cores: one busy neighbour costs a pinned benchmark 15-50%)."""
MIN_CLEAN = 3
"""A figure is a median of at least this many clean repeats, else it is flagged."""

def cpu_snapshot() -> dict:
    """Wall clock, this process's CPU seconds (all threads) and the machine's busy
    CPU seconds summed over every core (/proc/stat; None where it does not exist)."""
    busy = None
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
        # user nice system idle iowait irq softirq steal (guest time is inside user).
        busy = (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        pass
    return {"wall": time.perf_counter(), "own_cpu": time.process_time(), "busy": busy}


def disturbance(before: dict, after: dict, limit: float = OTHER_LOAD_LIMIT) -> dict:
    """How much other work ran between two snapshots.

    other_load = (machine busy CPU s - this process's CPU s) / wall s, in cores; the
    interval is disturbed when it exceeds `limit`. /proc/stat counts in ticks of 10 ms,
    so intervals shorter than ~0.2 s read noisy; benchmarks time longer ones.
    """
    wall = after["wall"] - before["wall"]
    own = after["own_cpu"] - before["own_cpu"]
    if before["busy"] is None or after["busy"] is None or wall <= 0:
        return {"own_cpu_s": own, "other_load": None, "disturbed": False}
    other = max(0.0, (after["busy"] - before["busy"]) - own) / wall
    return {
        "own_cpu_s": own,
        # Below ~0.9 for a pinned compute-bound process: something shared its core.
        "own_share": round(own / wall, 3),
        "other_load": round(other, 3),
        "disturbed": other > limit,
    }


def summarize(
    values: list[float], disturbed: list[bool], min_clean: int = MIN_CLEAN
) -> dict:
    """Median of the clean repeats; with fewer than `min_clean` clean ones, the median
    of all of them, flagged (the caller prints such figures marked as disturbed)."""
    if not values:
        return {"median": None, "n": 0, "n_clean": 0, "flagged": True}
    clean = [v for v, d in zip(values, disturbed) if not d]
    use = clean if len(clean) >= min_clean else values
    return {
        "median": statistics.median(use),
        "n": len(values),
        "n_clean": len(clean),
        "flagged": len(clean) < min_clean,
    }


def timed_repeats(run_once, repeats: int, max_tries: int | None = None) -> list[dict]:
    """Calls `run_once()` (which does the work and returns a dict with `wall_s`) until
    `repeats` clean repeats or `max_tries` (default 2 x repeats) tries; each result gets
    the disturbance fields of its interval."""
    out = []
    for _ in range(max_tries or 2 * repeats):
        before = cpu_snapshot()
        r = run_once()
        r.update(disturbance(before, cpu_snapshot()))
        out.append(r)
        if sum(not x["disturbed"] for x in out) >= repeats:
            break
    return out


def die_with_parent() -> None:
    """In a measurement subprocess: get SIGTERM when the benchmark that started it
    ($SHRL_BENCH_PARENT) ends (Linux PR_SET_PDEATHSIG), so stopping the benchmark stops
    its measurements. Set here, after exec, not in a preexec_fn: forking a process
    that runs JAX threads and then running Python before exec can deadlock."""
    parent = os.environ.get("SHRL_BENCH_PARENT")
    if not parent:
        return
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # the benchmark ended before the prctl
        os._exit(1)


def load_average() -> float:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


@contextlib.contextmanager
def _flock(mode_name: str):
    path = os.environ.get("SHRL_BENCH_LOCK")
    if not path:
        yield
        return
    import fcntl

    with open(path, "a") as f:
        fcntl.flock(f, getattr(fcntl, mode_name))
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def shared():
    """Held while compiling: other compiles may run beside it, no timed interval does."""
    return _flock("LOCK_SH")


def exclusive():
    """Held while timing: nothing else of the benchmark runs meanwhile."""
    return _flock("LOCK_EX")
