"""One run over two processes (`jax.distributed`, coordinator on 127.0.0.1), 4 seeds
between them, against one process training the same 4 seeds: the same metrics, only
process 0 writes the run directory, and a run whose processes were both killed resumes.

Each process has one XLA device and the single process two, so every device runs the
same program on 2 seeds: the metrics must match exactly."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import TEST_XLA_FLAGS

ARGS = [
    "env=probe_bandit",
    "seeds=4",
    "steps=2400",
    "num_envs=2",
    "chunk_steps=200",
    "checkpoint_s=0",  # every chunk: the kill tests count checkpointed chunks
    "td3.hidden=16,16",
    "td3.batch_size=32",
    "td3.warmup_steps=100",
]
TIMEOUT = 300
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def _env(devices: int) -> dict:
    env = dict(os.environ)
    env.setdefault(
        "JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache")
    )
    env["XLA_FLAGS"] = TEST_XLA_FLAGS
    env["JAX_NUM_CPU_DEVICES"] = str(devices)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args, process_id: int, port: int, cwd: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "experiments.run", *args, f"coordinator=127.0.0.1:{port}",
           "num_processes=2", f"process_id={process_id}"]
    return subprocess.Popen(cmd, cwd=cwd, env=_env(1), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _pair(args0, args1, tmp_path: Path):
    """Both processes, process 1 in a working directory of its own."""
    port = _free_port()
    cwd1 = tmp_path / "process1_cwd"
    cwd1.mkdir(exist_ok=True)
    return _start(args0, 0, port, Path.cwd()), _start(args1, 1, port, cwd1), cwd1


def _rows(out: Path) -> list[dict]:
    with (out / "metrics.csv").open() as f:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "run"
    proc = subprocess.run([sys.executable, "-m", "experiments.run", *ARGS, f"out={out}"],
                          env=_env(2), capture_output=True, text=True, timeout=TIMEOUT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "on 2 device(s)" in proc.stdout
    return out


def test_two_processes_train_what_one_does_and_only_process_0_writes(reference, tmp_path):
    out, elsewhere = tmp_path / "run", tmp_path / "process1_out"
    # Process 1 is told another directory: it must take process 0's config and write
    # nothing, neither there nor in its working directory.
    p0, p1, cwd1 = _pair([*ARGS, f"out={out}"], [*ARGS, f"out={elsewhere}"], tmp_path)
    out0, _ = p0.communicate(timeout=TIMEOUT)
    out1, _ = p1.communicate(timeout=TIMEOUT)
    assert p0.returncode == 0 and p1.returncode == 0, out0[-3000:] + out1[-3000:]
    assert "on 2 device(s)" in out0 and "(process 1 of 2)" in out1
    assert _rows(out) == _rows(reference)
    assert {p.name for p in out.iterdir()} == {p.name for p in reference.iterdir()}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["devices"] == 2 and summary["seeds"] == [0, 1, 2, 3]
    ref = json.loads((reference / "summary.json").read_text())
    assert {k: v for k, v in summary.items() if k.startswith("final_")} == {
        k: v for k, v in ref.items() if k.startswith("final_")}
    assert not elsewhere.exists() and list(cwd1.iterdir()) == []


def test_two_processes_killed_mid_run_resume_to_the_same_metrics(reference, tmp_path):
    out = tmp_path / "run"
    p0, p1, _ = _pair([*ARGS, f"out={out}"], [*ARGS, f"out={out}"], tmp_path)
    progress = 0
    try:
        for line in p0.stdout:
            progress += "env steps/s" in line
            if progress == 3:  # three chunks checkpointed, the fourth running
                break
    finally:
        for p in (p0, p1):
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=TIMEOUT)
    assert progress == 3, "the run ended before it could be killed"
    assert not (out / "summary.json").exists()
    # The resumed processes are given only where the run is; process 0 reads its config.
    again = [f"out={out}", "resume=true"]
    p0, p1, _ = _pair(again, again, tmp_path)
    out0, _ = p0.communicate(timeout=TIMEOUT)
    out1, _ = p1.communicate(timeout=TIMEOUT)
    assert p0.returncode == 0 and p1.returncode == 0, out0[-3000:] + out1[-3000:]
    assert "resumed from checkpoint" in out0 and "resumed from checkpoint" in out1
    assert _rows(out) == _rows(reference)


def test_seeds_that_do_not_split_over_the_processes_are_one_line(tmp_path):
    args = [*ARGS[:1], "seeds=3", *ARGS[2:], f"out={tmp_path / 'run'}"]
    p0, p1, _ = _pair(args, args, tmp_path)
    outs = [p.communicate(timeout=TIMEOUT)[0] for p in (p0, p1)]
    for p, text in zip((p0, p1), outs):
        assert p.returncode == 1, text
        assert "error: seeds (3) must be a multiple of the 2 devices of the 2 processes" \
            in text
    assert not (tmp_path / "run").exists()


def test_two_processes_on_a_real_task(tmp_path):
    """ball_run: MJX builds its model and data on a device of each process's own."""
    out = tmp_path / "run"
    args = ["env=ball_run", "seeds=2", "steps=1000", "chunk_steps=500", "td3.hidden=16,16",
            "td3.batch_size=32", "td3.warmup_steps=100", f"out={out}"]
    p0, p1, _ = _pair(args, args, tmp_path)
    out0, _ = p0.communicate(timeout=600)
    out1, _ = p1.communicate(timeout=600)
    assert p0.returncode == 0 and p1.returncode == 0, out0[-3000:] + out1[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["devices"] == 2 and summary["episodes"] == 2 * (1000 // 250)
