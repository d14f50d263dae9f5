"""`python -m experiments.bench [envs|safety|cost_models|trainers|all] [quick=true]`: measures and writes
the sections of BENCHMARKS.md (every section carries its command and machine)."""

from __future__ import annotations

import sys

from experiments.bench.cost_models import bench_cost_models
from experiments.bench.envs import bench_envs
from experiments.bench.report import BENCH_FILE, write_section
from experiments.bench.safety import bench_safety
from experiments.bench.trainers import bench_trainers
from experiments.cli import HELP_WORDS, parse_overrides

SECTIONS = {
    "safety": bench_safety,
    "envs": bench_envs,
    "cost_models": bench_cost_models,
    "trainers": bench_trainers,
}
TARGETS = (*SECTIONS, "all")


def main(argv: list[str]) -> int:
    targets = [a for a in argv if "=" not in a and a not in HELP_WORDS]
    for t in targets:
        if t not in TARGETS:
            print(f"error: unknown benchmark {t!r}; valid: {', '.join(TARGETS)}",
                  file=sys.stderr)
            return 2
    cfg = parse_overrides([a for a in argv if a not in targets], {"quick": False},
                          {"quick": "the short version of each benchmark"})
    targets = targets or ["all"]
    for name, bench in SECTIONS.items():
        if name in targets or "all" in targets:
            write_section(name, bench(cfg["quick"]))
    print(f"wrote {BENCH_FILE}")
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
