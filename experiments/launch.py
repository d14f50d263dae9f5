"""An optional supervisor for a command: a wall-clock limit, restarts, core placement.

    python -m experiments.launch [timeout=SECONDS] [cores=0,1]
                                 [retries=N retry_append=resume=true] -- CMD ...

Nothing needs it: runs, tests, sweeps and benchmarks use every core and do not wedge
(README, "Hangs"). It is for long jobs on shared machines. `timeout=` turns a stall into
a failure (exit 124); with `retries=N`, a command that ends with the watchdog's hang exit
code (75, shrl_jax/watchdog.py) is started again, at most N times, with the
`retry_append` words added (for a run: `resume=true`, so it continues from its last
checkpoint); `cores=` places the command on those cores (taskset), one XLA device each.
"""

from __future__ import annotations

import os
import subprocess
import sys

from experiments.cli import parse_overrides


def placed_command(cmd: list[str], cores: str | None) -> list[str]:
    """`cmd` on the cores `cores` (a taskset list), or unchanged when None."""
    if cores is None or not hasattr(os, "sched_getaffinity"):
        return cmd
    return ["taskset", "-c", cores, *cmd]


def placed_env(cores: str | None) -> dict:
    """The environment for a placed command: one XLA CPU device per core it owns."""
    env = dict(os.environ)
    if cores is not None and "JAX_NUM_CPU_DEVICES" not in env:
        n = sum(len(range(int(a), int(b or a) + 1))
                for a, _, b in (part.partition("-") for part in cores.split(",")))
        env["JAX_NUM_CPU_DEVICES"] = str(n)
    return env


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
    cores = opts["cores"] or None
    append = [w for w in opts["retry_append"].split(",") if w]
    from shrl_jax.watchdog import HANG_EXIT_CODE

    for attempt in range(opts["retries"] + 1):
        try:
            code = subprocess.run(placed_command(cmd, cores), env=placed_env(cores),
                                  timeout=opts["timeout"] or None).returncode
        except subprocess.TimeoutExpired:
            print(f"error: {' '.join(cmd)} exceeded {opts['timeout']:.0f} s and was killed",
                  file=sys.stderr)
            return 124
        if code != HANG_EXIT_CODE or attempt == opts["retries"]:
            return code
        print(f"launch: hang detected, restarting ({attempt + 1}/{opts['retries']})",
              file=sys.stderr)
        cmd = cmd + [w for w in append if w not in cmd]
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
