"""Fault campaign: kill -9 short real runs at random moments, resume each to completion.

    python -m experiments.faults [kills=100] [env=probe_bandit] [parallel=2] [seed=0]
                                 [double=1] [record=false]

One uninterrupted run is the reference. Each trial starts the same run in a fresh
directory and SIGKILLs it at a moment of one kind (KINDS, in turn): at a random time
from the start (mostly start-up and compile), inside a chunk (a random delay after a
random progress line), while a checkpoint is being written (orbax's temporary folder
exists), or during the final summary (after the last chunk's line). Every `double`-th
trial also kills its first resume at a random time; trials go on until `kills` SIGKILLs
have landed (a kill that comes after the run ended does not count). Then `resume=true`
runs until it ends. A trial counts
as resumed when that last resume exits 0, and as identical when metrics.csv and
train_metrics.csv equal the reference's row for row (wall-clock columns aside) with no
row missing or repeated. `record=true` writes the table into BENCHMARKS.md.
"""

from __future__ import annotations

import csv
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

from experiments.cli import parse_overrides

COMMON = ["algo=td3", "seeds=2", "checkpoint_s=0", "keep_checkpoints=2", "td3.hidden=16,16",
          "td3.batch_size=32"]
RUNS = {
    # the trainer's state, a replay buffer in every checkpoint, 12 chunks; its program
    # loads from the compilation cache, so a trial costs mostly process start-up
    "probe_bandit": ["env=probe_bandit", "steps=2400", "num_envs=2", "chunk_steps=200",
                     "td3.warmup_steps=100"],
    # a real task's MJX state too (MJX: the MuJoCo C backend's host calls are not cached)
    "ball_run": ["env=ball_run", "physics=mjx", "steps=1500", "chunk_steps=250",
                 "td3.warmup_steps=200"],
}
"""The short runs a campaign kills, by its `env=`."""
KINDS = ("random", "chunk", "checkpoint", "summary")
DEFAULTS = {"kills": 100, "env": "probe_bandit", "parallel": 2, "seed": 0, "record": False,
            "double": 1, "timeout": 600}
DOCS = {
    "kills": "SIGKILLs in all (trials x kills per trial)",
    "env": f"the run killed: {', '.join(RUNS)}",
    "parallel": "trials side by side",
    "seed": "seed of the kill moments",
    "record": "write the result into BENCHMARKS.md",
    "double": "every double-th trial also kills its first resume (0: never)",
    "timeout": "seconds a run may take before the campaign counts it as hung",
}
MARK_BEGIN = "<!-- faults:begin -->"
MARK_END = "<!-- faults:end -->"


def _env() -> dict:
    env = dict(os.environ, SHRL_TEST_ENVS="1")  # the probe envs are valid env= values
    env.pop("XLA_FLAGS", None)
    env["JAX_NUM_CPU_DEVICES"] = "1"  # trials side by side: one core each
    return env


def run_args(env: str) -> list[str]:
    return [*RUNS[env], *COMMON]


def _start(out: Path, resume: bool, args: list[str] = ()) -> subprocess.Popen:
    words = [f"out={out}", "resume=true"] if resume else [*args, f"out={out}"]
    return subprocess.Popen([sys.executable, "-m", "experiments.run", *words], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str]:
    try:
        text, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        text, _ = proc.communicate()
        return 124, text
    return proc.returncode, text


def _kill_at(proc: subprocess.Popen, out: Path, kind: str, rng: random.Random,
             span_s: float, chunks: int, timeout: float) -> str:
    """SIGKILLs `proc` at a moment of `kind`; returns where it was (or that it ended)."""
    lines: list[str] = []
    progress = threading.Event()
    seen = {"chunks": 0}

    def read():
        for line in proc.stdout:
            lines.append(line)
            if "env steps/s" in line:
                seen["chunks"] += 1
                progress.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    start = time.monotonic()
    deadline = start + timeout
    if kind == "random":
        target = start + rng.uniform(0.0, span_s)
        while time.monotonic() < target and proc.poll() is None:
            time.sleep(0.005)
    elif kind in ("chunk", "summary"):
        want = chunks if kind == "summary" else rng.randint(1, chunks - 1)
        while seen["chunks"] < want and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        time.sleep(rng.uniform(0.0, 0.3 if kind == "chunk" else 1.0))
    else:  # a checkpoint being written: orbax's temporary folder is there
        ckpt = out / "checkpoints"
        while proc.poll() is None and time.monotonic() < deadline:
            if ckpt.exists() and any("tmp" in p.name for p in ckpt.iterdir()):
                time.sleep(rng.uniform(0.0, 0.05))
                break
            time.sleep(0.001)
    where = f"after {seen['chunks']} chunk line(s)"
    if proc.poll() is not None:
        reader.join(5)
        return f"ended first ({where})"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    reader.join(5)
    return f"killed {where}"


def _rows(path: Path, drop: tuple[str, ...]) -> list[tuple]:
    if not path.exists():
        return []
    with path.open() as f:
        return [tuple(v for k, v in r.items() if k not in drop) for r in csv.DictReader(f)]


def compare(out: Path, ref: Path) -> dict:
    """Row-for-row equality of a run's metrics with the reference's, and the rows it
    lacks or repeats (by seed, env and env step)."""
    a = _rows(out / "metrics.csv", ("wall_time_s",))
    b = _rows(ref / "metrics.csv", ("wall_time_s",))
    key = Counter((r[0], r[1], r[2]) for r in a)
    want = Counter((r[0], r[1], r[2]) for r in b)
    diag_equal = _rows(out / "train_metrics.csv", ()) == _rows(ref / "train_metrics.csv", ())
    return {"identical": a == b and diag_equal,
            "missing": sum((want - key).values()), "repeated": sum((key - want).values())}


def trial(i: int, kind: str, ref: Path, root: Path, rng: random.Random, opts: dict,
          span_s: float, chunks: int) -> dict:
    out = root / f"trial_{i:03d}"
    kills, notes = 0, []
    args = run_args(opts["env"])
    note = _kill_at(_start(out, False, args), out, kind, rng, span_s, chunks, opts["timeout"])
    kills += note.startswith("killed")
    notes.append(note)
    if opts["double"] and i % opts["double"] == opts["double"] - 1:
        note = _kill_at(_start(out, True), out, "random", rng, span_s, chunks,
                        opts["timeout"])
        kills += note.startswith("killed")
        notes.append(f"resume {note}")
    if (out / "config.json").exists():
        code, text = _finish(_start(out, True), opts["timeout"])
    else:  # killed before it wrote its config: a new start is the only way on
        code, text = _finish(_start(out, False, args), opts["timeout"])
        notes.append("restarted (no config.json yet)")
    result = {"trial": i, "kind": kind, "kills": kills, "notes": "; ".join(notes),
              "resumed": code == 0, "code": code,
              "damaged": text.count("is damaged"), **compare(out, ref)}
    if code != 0:
        result["tail"] = text[-600:]
    return result


def table(results: list[dict], ref_s: float, wall_s: float) -> list[str]:
    lines = ["| kill moment | trials | kills | resumed | identical metrics | rows missing | "
             "rows repeated | damaged checkpoints set aside |",
             "|---|---|---|---|---|---|---|---|"]
    for kind in (*KINDS, "all"):
        rs = [r for r in results if kind in ("all", r["kind"])]
        if not rs:
            continue
        lines.append(
            f"| {kind} | {len(rs)} | {sum(r['kills'] for r in rs)} | "
            f"{sum(r['resumed'] for r in rs)} | {sum(r['identical'] for r in rs)} | "
            f"{sum(r['missing'] for r in rs)} | {sum(r['repeated'] for r in rs)} | "
            f"{sum(r['damaged'] for r in rs)} |")
    lines.append("")
    lines.append(f"A run from start to end {ref_s:.0f} s (its programs cached); the campaign "
                 f"{wall_s / 60:.1f} min wall.")
    return lines


def record(lines: list[str], argv: list[str], env: str) -> None:
    path = Path(__file__).resolve().parents[1] / "BENCHMARKS.md"
    text = path.read_text()
    block = "\n".join([
        MARK_BEGIN,
        f"Made on {time.strftime('%Y-%m-%d')} ({os.cpu_count()} cores) by "
        f"`python -m experiments.faults {' '.join(argv)}`; each trial: "
        f"`python -m experiments.run {' '.join(run_args(env))}`, SIGKILLed, then "
        "`resume=true` to the end.",
        "", *lines, MARK_END])
    if MARK_BEGIN in text:
        head, rest = text.split(MARK_BEGIN, 1)
        text = head + block + rest.split(MARK_END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n## Faults: kill -9 and resume\n\n" + block + "\n"
    path.write_text(text)


def main(argv: list[str]) -> int:
    opts = parse_overrides(argv, DEFAULTS, DOCS)
    if opts["kills"] < 1 or opts["parallel"] < 1:
        raise SystemExit("error: kills and parallel must be at least 1")
    if opts["env"] not in RUNS:
        raise SystemExit(f"error: unknown env {opts['env']!r}; valid: {', '.join(RUNS)}")
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="shrl-faults-") as tmp:
        root = Path(tmp)
        ref = root / "reference"
        t0 = time.monotonic()
        args = run_args(opts["env"])
        code, text = _finish(_start(ref, False, args), opts["timeout"])
        ref_s = time.monotonic() - t0
        if code != 0:
            raise SystemExit(f"error: the reference run failed ({code}): {text[-400:]}")
        chunks = text.count("env steps/s")
        t0 = time.monotonic()  # the trials load the compiled programs from the cache
        _finish(_start(root / "timing", False, args), opts["timeout"])
        span_s = time.monotonic() - t0
        results: list[dict] = []
        lock = threading.Lock()
        state = {"next": 0, "kills": 0}

        def worker():
            while True:
                with lock:
                    if state["kills"] >= opts["kills"]:
                        return
                    i = state["next"]
                    state["next"] += 1
                    state["kills"] += 1 + bool(opts["double"] and i % opts["double"]
                                               == opts["double"] - 1)  # planned
                r = trial(i, KINDS[i % len(KINDS)], ref, root, random.Random(f"{opts['seed']}-{i}"),
                          opts, span_s, chunks)
                with lock:
                    state["kills"] -= 1 + bool(opts["double"] and i % opts["double"]
                                               == opts["double"] - 1)
                    state["kills"] += r["kills"]  # the ones that landed
                    results.append(r)
                    print(f"[faults] trial {i} {r['kind']}: {r['notes']} -> "
                          f"{'resumed' if r['resumed'] else 'FAILED ' + str(r['code'])}, "
                          f"{'identical' if r['identical'] else 'DIFFERENT'} "
                          f"(missing {r['missing']}, repeated {r['repeated']})", flush=True)
                    if "tail" in r:
                        print(r["tail"], flush=True)

        threads = [threading.Thread(target=worker) for _ in range(opts["parallel"])]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    results.sort(key=lambda r: r["trial"])
    lines = table(results, span_s, time.monotonic() - started)
    print("\n".join(lines))
    if opts["record"]:
        record(lines, argv, opts["env"])
    ok = all(r["resumed"] and r["identical"] for r in results)
    return 0 if ok else 1


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
