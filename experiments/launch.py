"""Runs a command the way this project runs everything on CPU: pinned to one core.

    python -m experiments.launch [--cores 0] [--timeout SECONDS]
                                 [--retries N --retry-append resume=true] -- CMD ...

XLA's CPU runtime was seen to wedge (every thread idle in its Eigen pool, block_until_ready
never returning) in 9 of ~50 unpinned batched MJX runs on a 2-core machine, and in none of ~40
runs pinned with taskset. So the default pins the command to one core (the first this process
may use), and an optional wall-clock timeout turns a hang into a failure. Set
SHRL_NO_PIN=1 to run unpinned.

With `--retries N`, a command that ends with the watchdog's hang exit code (75, see
shrl_jax/watchdog.py) is started again, at most N times, with `--retry-append` words added
(for a run: `resume=true`, so it continues from its last checkpoint).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys


def pinned_command(cmd: list[str], cores: str | None) -> list[str]:
    if os.environ.get("SHRL_NO_PIN") == "1" or not hasattr(os, "sched_getaffinity"):
        return cmd
    if cores is None:
        cores = str(min(os.sched_getaffinity(0)))
    return ["taskset", "-c", cores, *cmd]


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.launch")
    parser.add_argument("--cores", default=None, help="taskset core list (default: one core)")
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
            code = subprocess.run(pinned_command(cmd, args.cores), timeout=args.timeout).returncode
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
