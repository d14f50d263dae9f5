"""An optional supervisor for a command: a wall-clock limit, restarts, core placement.

    python -m experiments.launch [--timeout SECONDS] [--cores 0,1]
                                 [--retries N --retry-append resume=true] -- CMD ...

Nothing needs it: runs, tests, sweeps and benchmarks use every core and do not wedge
(README, "Hangs"). It is for long jobs on shared machines. `--timeout` turns a stall into a
failure (exit 124); with `--retries N`, a command that ends with the watchdog's hang exit
code (75, shrl_jax/watchdog.py) is started again, at most N times, with `--retry-append`
words added (for a run: `resume=true`, so it continues from its last checkpoint);
`--cores` places the command on those cores (taskset), with one XLA device per core.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys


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


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.launch")
    parser.add_argument("--cores", default=None, help="taskset core list (default: every core)")
    parser.add_argument("--timeout", type=float, default=None, help="seconds before it is killed")
    parser.add_argument("--retries", type=int, default=0, help="restarts after a hang (exit 75)")
    parser.add_argument("--retry-append", action="append", default=[],
                        help="words added to the command when it is restarted")
    parser.add_argument("cmd", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        parser.error("no command given (usage: python -m experiments.launch -- CMD ...)")
    from shrl_jax.watchdog import HANG_EXIT_CODE

    for attempt in range(args.retries + 1):
        try:
            code = subprocess.run(placed_command(cmd, args.cores), env=placed_env(args.cores),
                                  timeout=args.timeout).returncode
        except subprocess.TimeoutExpired:
            print(f"error: {' '.join(cmd)} exceeded {args.timeout:.0f} s and was killed",
                  file=sys.stderr)
            return 124
        if code != HANG_EXIT_CODE or attempt == args.retries:
            return code
        print(f"launch: hang detected, restarting ({attempt + 1}/{args.retries})", file=sys.stderr)
        cmd = cmd + [w for w in args.retry_append if w not in cmd]
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
