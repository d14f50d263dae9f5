"""Runs a command the way this project runs everything on CPU: pinned to one core.

    python -m experiments.launch [--cores 0] [--timeout SECONDS] -- CMD ...

XLA's CPU runtime was seen to wedge (every thread idle in its Eigen pool, block_until_ready
never returning) in 9 of ~50 unpinned batched MJX runs on a 2-core machine, and in none of ~40
runs pinned with taskset. So the default pins the command to one core (the first this process
may use), and an optional wall-clock timeout turns a hang into a failure. Set
SHRL_NO_PIN=1 to run unpinned.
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
    parser.add_argument("cmd", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        parser.error("no command given (usage: python -m experiments.launch -- CMD ...)")
    try:
        return subprocess.run(pinned_command(cmd, args.cores), timeout=args.timeout).returncode
    except subprocess.TimeoutExpired:
        print(f"error: {' '.join(cmd)} exceeded {args.timeout:.0f} s and was killed", file=sys.stderr)
        return 124


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
