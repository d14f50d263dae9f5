"""What every benchmark shares: where results go, the machine they ran on, how a measuring
subprocess reports back."""

from __future__ import annotations

import datetime
import json
import os
import platform
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BENCH_FILE = ROOT / "BENCHMARKS.md"


def importable(*modules: str) -> bool:
    """Whether every one of `modules` can be imported here (an optional peer's stack)."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in modules)


def installed_versions(packages) -> dict:
    """{package: version} of those of `packages` that are installed here."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for p in packages:
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            pass
    return out


def cores() -> list[int]:
    """The cores this process may run on."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]


def machine_stamp() -> str:
    """CPU, cores, memory, the versions that matter and today's date, on one line."""
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        mem = int(re.search(r"MemTotal:\s+(\d+)", open("/proc/meminfo").read()).group(1))
        mem_s = f"{mem / 2**20:.0f} GiB"
    except OSError:
        mem_s = "?"
    from importlib.metadata import version

    pkgs = ", ".join(f"{p} {version(p)}" for p in ("jax", "mujoco", "mujoco-mjx", "brax"))
    date = datetime.date.today().isoformat()
    return f"{cpu}, {os.cpu_count()} cores, {mem_s}; {pkgs}; Python {platform.python_version()}; {date}"


def write_section(name: str, body: str) -> None:
    """Replaces the section between markers `<!-- bench:name -->` in BENCHMARKS.md."""
    start, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    text = BENCH_FILE.read_text() if BENCH_FILE.exists() else "# Benchmarks\n"
    block = f"{start}\n{body}{end}"
    if start in text:
        text = re.sub(re.escape(start) + ".*?" + re.escape(end), lambda _: block, text, flags=re.S)
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    BENCH_FILE.write_text(text)


def run_json(cmd: list[str], env: dict | None, timeout: float) -> dict:
    """Runs `cmd`; its last stdout line as JSON, or {"error": ...}."""
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=timeout,
                             env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = out.stdout.strip().splitlines()
    if out.returncode != 0 or not lines:
        tail = [ln for ln in out.stderr.strip().splitlines() if ln.strip()][-1:]
        return {"error": (tail or [f"exit {out.returncode}"])[0][:300]}
    try:
        return json.loads(lines[-1])
    except json.JSONDecodeError:
        return {"error": f"no JSON in: {lines[-1][:200]}"}
