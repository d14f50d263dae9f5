"""An optional supervisor for a command: a wall-clock limit, restarts, core placement.

    python -m experiments.launch [timeout=SECONDS] [cores=0,1]
                                 [retries=N retry_append=resume=true] -- CMD ...

Nothing needs it: runs, tests, sweeps and benchmarks use every core and do not wedge
(docs/hangs.md). It is for long jobs on shared machines. `timeout=` turns a stall into
a failure (exit 124); with `retries=N`, a command that ends with the watchdog's hang exit
code (75, shrl_jax/watchdog.py) is started again, at most N times, with the
`retry_append` words added (for a run: `resume=true`, so it continues from its last
checkpoint); `cores=` places the command on those cores (taskset), one XLA device each.

The command runs in a session of its own: SIGTERM and SIGINT sent to the supervisor
(a terminal's Ctrl-C, a cluster's preemption notice) are passed on to it once, so a run
checkpoints and stops (exit 79, never restarted) instead of dying with the supervisor.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading

from experiments.cli import parse_overrides

try:  # Linux only; elsewhere the command outlives a killed supervisor
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
except (AttributeError, OSError):
    _PRCTL = None


def placed_command(cmd: list[str], cores: str | None) -> list[str]:
    """`cmd` on the cores `cores` (a taskset list), or unchanged when None."""
    if cores is None or not hasattr(os, "sched_getaffinity"):
        return cmd
    return ["taskset", "-c", cores, *cmd]


def placed_env(cores: str | None, devices: int | None = None) -> dict:
    """The environment for a placed command: one XLA CPU device per core it owns.

    `devices` gives the count where the cores are a number, not a list (a Ray task
    asks the cluster for CPUs, and Ray does not say which cores they are)."""
    env = dict(os.environ)
    if "JAX_NUM_CPU_DEVICES" in env:
        return env
    if cores is not None:
        devices = sum(len(range(int(a), int(b or a) + 1))
                      for a, _, b in (part.partition("-") for part in cores.split(",")))
    if devices is not None:
        env["JAX_NUM_CPU_DEVICES"] = str(devices)
    return env


def _die_with_parent() -> None:
    """Runs in the child before exec: SIGKILL it when its supervisor dies.

    A supervisor killed outright (a Ray worker lost with its node, `kill -9`) cannot end
    its command; a command left running would write into the run directory beside the
    restarted one."""
    _PRCTL(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


@contextlib.contextmanager
def forward_signals(children):
    """While entered, SIGTERM / SIGINT go to the processes `children()` returns instead
    of ending this one; yields a list that holds the signals passed on (main thread
    only; elsewhere nothing changes)."""
    passed: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield passed
        return

    def handle(signum, frame):
        passed.append(signum)
        for child in children():
            if child.poll() is None:
                child.send_signal(signum)

    previous = {sig: signal.signal(sig, handle) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield passed
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def supervise(cmd: list[str], cores: str | None = None, devices: int | None = None,
              timeout: float = 0.0, retries: int = 0, append: list[str] = (),
              stdout=None, env: dict | None = None, log=None) -> int:
    """Runs `cmd` (placed on `cores`), restarting it after a hang; returns its exit code.

    124 when it outlives `timeout` seconds (0: no limit); a command that ends with the
    watchdog's hang code is started again, at most `retries` times, with the `append`
    words added. `env` entries are added to the command's environment."""
    from shrl_jax.watchdog import HANG_EXIT_CODE

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    child_env = {**placed_env(cores, devices), **(env or {})}
    for attempt in range(retries + 1):
        proc = subprocess.Popen(placed_command(cmd, cores), env=child_env, stdout=stdout,
                                stderr=subprocess.STDOUT if stdout else None,
                                preexec_fn=_die_with_parent if _PRCTL else None,
                                start_new_session=True)
        with forward_signals(lambda: [proc]) as stopped:
            try:
                code = proc.wait(timeout=timeout or None)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                log(f"error: {' '.join(cmd)} exceeded {timeout:.0f} s and was killed")
                return 124
        if code != HANG_EXIT_CODE or attempt == retries or stopped:
            return code
        log(f"launch: hang detected, restarting ({attempt + 1}/{retries})")
        cmd = cmd + [w for w in append if w not in cmd]
    return code


DEFAULTS = {"cores": "", "timeout": 0.0, "retries": 0, "retry_append": ""}
DOCS = {
    "cores": "taskset core list, e.g. 0 or 0-3 (default: every core, no taskset)",
    "timeout": "seconds before the command is killed (0: no limit)",
    "retries": "restarts after a hang (exit 75)",
    "retry_append": "comma-separated words added to the command when it is restarted",
}


def main(argv: list[str]) -> int:
    if "--" not in argv:
        print("error: no command given (usage: python -m experiments.launch [key=value ...] "
              "-- CMD ...)", file=sys.stderr)
        return 2
    split = argv.index("--")
    opts = parse_overrides(argv[:split], DEFAULTS, DOCS)
    cmd = argv[split + 1:]
    if not cmd:
        print("error: no command given after --", file=sys.stderr)
        return 2
    append = [w for w in opts["retry_append"].split(",") if w]
    return supervise(cmd, cores=opts["cores"] or None, timeout=opts["timeout"],
                     retries=opts["retries"], append=append)


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
