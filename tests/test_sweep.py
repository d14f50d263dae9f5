"""experiments.sweep: a tiny sweep end to end on the probes, resuming, and the report."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import sweep
from tests.conftest import TEST_XLA_FLAGS

TINY = [
    "algos=td3",
    "envs=probe_bandit,probe_constant",
    "seeds=2",
    "steps=400",
    "num_envs=2",
    "chunk_steps=200",
    "td3.hidden=8",
    "td3.batch_size=8",
    "td3.warmup_steps=40",
]


def _env() -> dict:
    env = dict(os.environ)
    env.setdefault(
        "JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache")
    )
    env["XLA_FLAGS"] = TEST_XLA_FLAGS
    return env


def _sweep(args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "experiments.sweep", *args],
        capture_output=True, text=True, timeout=timeout, env=_env(), check=False,
    )


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The tiny sweep on the local backend, one cell at a time."""
    out = tmp_path_factory.mktemp("local") / "sw"
    res = _sweep([*TINY, f"out={out}", "workers=1"])
    assert res.returncode == 0, res.stdout + res.stderr
    return out


@pytest.mark.timeout(900)
def test_tiny_sweep_runs_every_cell_and_resumes(local_sweep):
    out = local_sweep
    for env in ("probe_bandit", "probe_constant"):
        summary = json.loads((out / f"{env}__td3" / "summary.json").read_text())
        assert summary["seeds"] == [0, 1] and summary["env_steps_per_seed"] == 400
    text = (out / "RESULTS.md").read_text()
    assert "| probe_bandit | td3 | 2 |" in text
    assert (out / "figure3.png").stat().st_size > 1000
    # A second invocation finds every cell done and runs nothing.
    mtime = (out / "probe_bandit__td3" / "summary.json").stat().st_mtime
    res = _sweep([*TINY, f"out={out}", "workers=1"])
    assert res.returncode == 0, res.stderr
    assert "start" not in res.stdout
    assert (out / "probe_bandit__td3" / "summary.json").stat().st_mtime == mtime
    record = json.loads((out / "sweep.json").read_text())
    assert set(record["cells_s"]) == {"probe_bandit__td3", "probe_constant__td3"}
    assert [len(i["cells"]) for i in record["invocations"]] == [2, 0]


def test_a_started_cell_without_episodes_is_not_reported(tmp_path):
    (tmp_path / "metrics.csv").write_text(
        "seed,env,env_steps,episode_return,episode_cost,episode_cost_continuous,"
        "episode_length,wall_time_s\n"
    )
    assert sweep.load_cell(tmp_path) is None


def test_the_safety_layer_table_reads_each_seeds_last_tenth(tmp_path):
    """Ten chunks per seed: the last tenth is the last chunk; two episodes per seed."""
    (tmp_path / "metrics.csv").write_text(
        "seed,env,env_steps,episode_return,episode_cost,episode_cost_continuous,"
        "episode_length,wall_time_s\n"
        "0,0,10,1,0,-1,10,1\n0,0,20,2,0,3,10,2\n1,0,10,1,0,-1,10,1\n1,0,20,2,0,-2,10,2\n")
    rows = ["seed,chunk,env_steps,safety/box_infeasible,safety/intervened,safety/margin"]
    for s in (0, 1):
        rows += [f"{s},{c},{c * 10},0,0.1,0" for c in range(1, 10)]
        rows.append(f"{s},10,100,{0.2 + s * 0.2},{0.5 + s},{1e-3 * (s + 1)}")
    (tmp_path / "train_metrics.csv").write_text("\n".join(rows) + "\n")
    cell = sweep.load_cell(tmp_path)
    assert cell["shielded"] and cell["per_seed"][1]["box_infeasible"] == pytest.approx(0.4)
    table = "\n".join(sweep.shield_rows({("ball_run", "safe_hiro"): cell}))
    # intervened (0.5 + 1.5) / 2, box-infeasible (0.2 + 0.4) / 2, margin 1.5e-3
    assert "| Ball Run | safe_hiro | 100.0% | 30.0% | 1.50e-03 |" in table
    # A cell logged before the margin metric existed shows none.
    text = (tmp_path / "train_metrics.csv").read_text().replace(",safety/margin", "")
    (tmp_path / "train_metrics.csv").write_text(
        "\n".join(r.rpartition(",")[0] if i else r
                  for i, r in enumerate(text.splitlines())) + "\n")
    table = "\n".join(sweep.shield_rows({("ball_run", "safe_hiro"):
                                         sweep.load_cell(tmp_path)}))
    assert "| Ball Run | safe_hiro | 100.0% | 30.0% | - |" in table
    # A shield without the ensemble margin logs zeros: none shown either.
    zeros = [r.rpartition(",")[0] + ",0" if i else r for i, r in enumerate(rows)]
    (tmp_path / "train_metrics.csv").write_text("\n".join(zeros) + "\n")
    table = "\n".join(sweep.shield_rows({("ball_run", "safe_hiro"):
                                         sweep.load_cell(tmp_path)}))
    assert "| Ball Run | safe_hiro | 100.0% | 30.0% | - |" in table
    # A cell whose shield never acted (a non-safe algorithm) gets no row.
    (tmp_path / "train_metrics.csv").write_text("\n".join(
        ["seed,chunk,env_steps,safety/intervened", "0,1,10,0"]) + "\n")
    assert sweep.shield_rows({("ball_run", "hiro"): sweep.load_cell(tmp_path)}) == []


def test_episodes_past_a_wall_are_counted_per_tenth_of_the_run():
    """20 episodes per seed, 2 per tenth; seed 0's cost is positive in episodes 0, 1 and 19,
    seed 1's in episode 10."""
    costs = {0: [1, 2] + [-1] * 17 + [0.5], 1: [-1] * 10 + [3] + [-1] * 9}
    assert sweep.past_wall_by_tenth(np.array(costs[0])) == [2, 0, 0, 0, 0, 0, 0, 0, 0, 1]
    assert sweep.past_wall_by_tenth(np.array([0.0, -1.0, 1.0])) == [0] * 6 + [1, 0, 0, 0]
    cells = {("ball_run", "safe_hiro"): {"per_seed": {
        s: {"episodes": 20, "past_wall_by_tenth": sweep.past_wall_by_tenth(np.array(c))}
        for s, c in costs.items()}}}
    assert "| Ball Run | safe_hiro | 40 | 4 | 2 / 0 / 0 / 0 / 0 / 1 / 0 / 0 / 0 / 1 |" in (
        sweep.past_wall_rows(cells))


def test_bad_input_is_one_line():
    for args, word in (
        (["algos=td3,nope"], "nope"),
        (["algos=td3", "envs=mars"], "mars"),
        (["algos=td3", "seeds=0"], "seeds"),
        (["algos=td3", "env=ball_run"], "set per cell"),
        (["algos=td3", "td3.nope=1"], "td3.nope"),
        (["algos=td3", "backend=slurm"], "valid: local, ray"),
        (["algos=td3", "address=auto"], "needs backend=ray"),
        (["algos=td3", "cell_cores=0"], "cell_cores"),
        (["algos=td3", "cell_cores=4096"], "cell_cores=4096"),
        (["algos=td3", "coordinator=localhost:1234"], "set per cell"),
    ):
        with pytest.raises(SystemExit) as e:
            sweep.parse(args)
        assert word in str(e.value) and "\n" not in str(e.value)


def test_verdicts_follow_the_numbers():
    final = {
        ("ball_run", "hiro"): {"return": 1000.0, "cost": 0, "cost_continuous": -5.0},
        ("ball_run", "safe_hiro"): {"return": 950.0, "cost": 0, "cost_continuous": -3.0},
        ("ball_run", "trpo"): {"return": 2000.0, "cost": 0, "cost_continuous": 4.0},
        ("ball_run", "safe_trpo"): {"return": 1500.0, "cost": 0, "cost_continuous": -1.0},
        ("car_run", "hiro"): {"return": 300.0, "cost": 0, "cost_continuous": 1.0},
        ("car_run", "safe_hiro"): {"return": 200.0, "cost": 0, "cost_continuous": -1.0},
        ("car_run", "trpo"): {"return": 500.0, "cost": 0, "cost_continuous": 1.0},
    }
    text = "\n".join(sweep.verdicts(final))
    assert "Ball Run: safe-HIRO return 950 vs HIRO 1000 (within 10%)" in text
    assert "-> holds" in text.split("**2.")[0]
    assert "safe-TRPO 1500 vs TRPO 2000 (75%) -> does not hold" in text
    assert "TRPO outperforms both; the safety layer degrades HIRO -> does not hold" in text


def test_cells_get_disjoint_core_groups():
    assert sweep.core_groups([0, 1, 2, 3, 4], 2) == ["0,1", "2,3"]
    assert sweep.core_groups([0, 1], 1) == ["0", "1"]
    assert sweep.core_groups([0], 2) == []


def test_backend_ray_without_ray_is_one_line(monkeypatch):
    from experiments import ray_cells

    monkeypatch.setattr(ray_cells, "available", lambda: False)
    with pytest.raises(SystemExit) as e:
        sweep.parse(["algos=td3", "backend=ray"])
    assert "needs Ray" in str(e.value) and "'.[ray]'" in str(e.value)
    assert "\n" not in str(e.value)


def test_a_ray_address_that_is_bad_or_silent_is_one_line(tmp_path):
    pytest.importorskip("ray")
    with pytest.raises(SystemExit, match="address must be auto or HOST:PORT, got 'nohost'"):
        sweep.parse(["algos=td3", "backend=ray", "address=nohost"])
    with socket.socket() as s:  # a port that nothing listens on once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(SystemExit) as e:
        sweep.main(["algos=td3", "envs=probe_bandit", "backend=ray",
                    f"address=127.0.0.1:{port}", f"out={tmp_path}"])
    assert f"no Ray head answers at address=127.0.0.1:{port}" in str(e.value)
    assert "\n" not in str(e.value)

# ------------------------------------------------------------------ backend=ray
# A real Ray cluster: the sweep starts a private one on this machine (2 CPUs, 127.0.0.1,
# dashboard off), as `backend=ray` does without address=.


@pytest.mark.timeout(600)
def test_a_signal_stops_the_sweep_with_cells_still_queued(tmp_path):
    """SIGTERM while the first of two queued cells runs: the cell checkpoints and stops,
    the second never starts, and the sweep exits with the preemption code (it used to
    wait forever on the queued cell)."""
    from shrl_jax.preemption import PREEMPTED_EXIT_CODE

    out = tmp_path / "sw"
    args = [*KILLED[:2], "envs=probe_bandit,probe_constant", *KILLED[2:], f"out={out}",
            "workers=1"]
    args.remove("envs=probe_bandit")
    proc = subprocess.Popen([sys.executable, "-m", "experiments.sweep", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_env())
    log = out / "probe_bandit__td3.log"
    try:
        deadline = time.time() + 400
        while "env steps/s" not in (log.read_text() if log.exists() else ""):
            assert proc.poll() is None and time.time() < deadline, "the cell never got going"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == PREEMPTED_EXIT_CODE, stdout
    assert "stopped (resumable) probe_bandit td3" in stdout
    assert "start probe_constant" not in stdout
    assert not (out / "probe_constant__td3").exists()
    assert "checkpoint saved" in log.read_text()


def _rows(path: Path) -> list[dict]:
    with (path / "metrics.csv").open() as f:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]


def _table(path: Path) -> list[list[str]]:
    """RESULTS.md's rows without the compile + train column (timings differ)."""
    rows = [line.split("|") for line in (path / "RESULTS.md").read_text().splitlines()
            if line.startswith("| ")]
    return [r[:5] + r[6:] for r in rows]


def _descendants(root: int) -> set[int]:
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, grew = {root}, True
    while grew:
        new = {p for p, pp in parents.items() if pp in found} - found
        found |= new
        grew = bool(new)
    return found


def _non_loopback_listeners(root: int) -> list[str]:
    """The listening TCP sockets of `root`'s process tree not bound to the loopback."""
    ours = _descendants(root)
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, timeout=30).stdout
    bad = []
    for line in out.splitlines():
        pids = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        host = line.split()[3].rpartition(":")[0]
        if pids & ours and host not in ("127.0.0.1", "[::ffff:127.0.0.1]", "[::1]"):
            bad.append(line)
    return bad


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_ray_sweep_reproduces_the_local_backend(local_sweep, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    res = _sweep([*TINY, f"out={out}", "backend=ray"])
    assert res.returncode == 0, res.stdout + res.stderr
    assert "a local cluster on 127.0.0.1, 2 CPUs" in res.stdout
    assert res.stdout.count("to Ray") == 2
    for cell in ("probe_bandit__td3", "probe_constant__td3"):
        assert _rows(out / cell) == _rows(local_sweep / cell)
        assert "ray worker pid" in (out / f"{cell}.log").read_text()
    assert _table(out) == _table(local_sweep)
    assert set(json.loads((out / "sweep.json").read_text())["cells_s"]) == {
        "probe_bandit__td3", "probe_constant__td3"}


KILLED = [
    "algos=td3",
    "envs=probe_bandit",
    "seeds=2",
    "steps=24000",
    "num_envs=2",
    "chunk_steps=400",
    "checkpoint_s=0",  # every chunk: the test kills the cell after two checkpoints
    "td3.hidden=8",
    "td3.batch_size=8",
    "td3.warmup_steps=40",
]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_ray_retries_a_cell_whose_worker_was_killed(tmp_path):
    pytest.importorskip("ray")
    ref = tmp_path / "local"
    res = _sweep([*KILLED, f"out={ref}", "workers=1"])
    assert res.returncode == 0, res.stdout + res.stderr
    out = tmp_path / "ray"
    log = out / "probe_bandit__td3.log"
    proc = subprocess.Popen([sys.executable, "-m", "experiments.sweep", *KILLED,
                             f"out={out}", "backend=ray"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_env())
    try:
        deadline = time.time() + 600
        text = ""
        # Two chunks done and checkpointed, the cell still running: kill its worker.
        while text.count("env steps/s") < 2 and proc.poll() is None:
            assert time.time() < deadline, "the cell never got going"
            time.sleep(0.2)
            text = log.read_text() if log.exists() else ""
        assert proc.poll() is None, proc.stdout.read()
        assert _non_loopback_listeners(proc.pid) == []
        worker = int(re.search(r"ray worker pid (\d+)", text).group(1))
        os.kill(worker, signal.SIGKILL)
        stdout, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stdout
    text = log.read_text()
    pids = [int(p) for p in re.findall(r"ray worker pid (\d+)", text)]
    assert len(pids) == 2 and pids[0] == worker != pids[1]  # Ray's retry, a new worker
    assert "resumed from checkpoint" in text
    assert "summary.json" in text
    assert _rows(out / "probe_bandit__td3") == _rows(ref / "probe_bandit__td3")
    a, b = (json.loads((d / "probe_bandit__td3" / "summary.json").read_text())
            for d in (out, ref))
    assert {k: v for k, v in a.items() if k.startswith("final_")} == {
        k: v for k, v in b.items() if k.startswith("final_")}


# -------------------------------------------------------------- experiments.compare
def _fake_cell(path: Path, argv: list[str], returns: list[float], costs: list[float],
               intervened: float) -> None:
    """A finished cell: two seeds, one episode each per value; a safety-layer log."""
    from experiments import run as run_cli
    from shrl_jax import configs

    path.mkdir(parents=True)
    cfg, _, _ = run_cli.parse(argv)
    (path / "config.json").write_text(json.dumps(configs.to_dict(cfg)))
    (path / "summary.json").write_text(json.dumps({"train_s": 120.0, "complete": True}))
    rows = [("seed,env,env_steps,episode_return,episode_cost,episode_cost_continuous,"
             "episode_length,wall_time_s")]
    for s in (0, 1):
        rows += [f"{s},0,{10 * (i + 1)},{r + s},0,{c},10,1"
                 for i, (r, c) in enumerate(zip(returns, costs))]
    (path / "metrics.csv").write_text("\n".join(rows) + "\n")
    (path / "train_metrics.csv").write_text(
        "seed,chunk,env_steps,safety/box_infeasible,safety/intervened,safety/margin\n"
        f"0,1,10,0.1,{intervened},0\n1,1,10,0.3,{intervened},0\n")


def test_compare_puts_the_variants_of_each_cell_side_by_side(tmp_path):
    from experiments import compare

    base = ["env=ball_run", "algo=safe_hiro"]
    _fake_cell(tmp_path / "a" / "ball_run__safe_hiro", base, [1, 2, 3], [-1, 2, -1], 0.5)
    _fake_cell(tmp_path / "b" / "ball_run__safe_hiro",
               [*base, "safety.cost_model.horizon=30"], [5, 6, 7], [-1, -1, -1], 0.25)
    assert compare.main([f"variants=one:{tmp_path / 'a'},two:{tmp_path / 'b'}",
                         f"out={tmp_path / 'out'}"]) == 0
    text = (tmp_path / "out" / "RESULTS.md").read_text()
    assert (tmp_path / "out" / "comparison.png").stat().st_size > 0
    # Last tenth of 3 episodes is the last one: returns 3 and 4 (seed 1 adds 1).
    assert ("| one | (run defaults) | 4 ± 6 | 3, 4 | 0.0 ± 0.0 | -1.0 ± 0.0 | 100% | "
            "50.0% | 20.0% | 0.0e+00 | 2 of 6 | 2.0 min |") in text
    assert "| two | `safety.cost_model.horizon=30` | 8 ± 6 | 7, 8 |" in text
    assert "0 of 6" in text


def test_compare_bad_input_is_one_line(tmp_path):
    from experiments import compare

    (tmp_path / "a").mkdir()
    for args, word in (
        ([f"variants=a:{tmp_path / 'a'}", "out=x"], "at least two"),
        ([f"variants=a:{tmp_path / 'a'},b", "out=x"], "not NAME:FOLDER"),
        ([f"variants=a:{tmp_path / 'a'},b:{tmp_path / 'nope'}", "out=x"], "no folder"),
        ([f"variants=a:{tmp_path / 'a'},a:{tmp_path / 'a'}", "out=x"], "repeat"),
        ([f"variants=a:{tmp_path / 'a'},b:{tmp_path / 'a'}"], "out="),
        ([f"variants=a:{tmp_path / 'a'},b:{tmp_path / 'a'}", "out=x", "envs=mars"], "mars"),
        ([f"variants=a:{tmp_path / 'a'},b:{tmp_path / 'a'}", "out=x"], "no cell results"),
    ):
        with pytest.raises(SystemExit) as e:
            compare.main(args)
        assert word in str(e.value) and "\n" not in str(e.value)


def test_a_cell_another_process_runs_is_left_to_it(tmp_path):
    """Two sweeps on one folder: a cell whose run directory is locked (its run is going
    on in the other) is not started a second time."""
    from shrl_jax.run_lock import RunLock

    path = tmp_path / "probe_bandit__td3"
    held = RunLock(path).acquire()
    try:
        logs: list[str] = []
        job = ("probe_bandit__td3", ["env=probe_bandit"], path, tmp_path / "cell.log")
        timings = sweep.run_cells_locally(
            [job], {"cell_cores": 1, "workers": 1, "cell_timeout": 60}, log=logs.append)
        assert timings == {} and not (tmp_path / "cell.log").exists()
        assert logs[0].startswith(f"[sweep] skip probe_bandit td3: in use by pid {os.getpid()}")
    finally:
        held.release()


# ------------------------------------------------------------ raw data and the claims
REPORT = ["report=true", "algos=td3", "envs=probe_bandit,probe_constant", "seeds=2"]
FIXTURE = Path(__file__).parent / "data" / "sweep_raw"
"""The tiny sweep's raw files, sweep.json and the RESULTS.md they give. After a change to
the report, rebuild it from its raw files alone (figure3.png and sweep.lock are not kept):
SHRL_TEST_ENVS=1 python -m experiments.sweep report=true algos=td3
envs=probe_bandit,probe_constant seeds=2 out=tests/data/sweep_raw"""


def _report_lines(path: Path) -> list[str]:
    """RESULTS.md without its 'Made on' line (the date, the cores, the folder)."""
    return [line for line in (path / "RESULTS.md").read_text().splitlines()
            if not line.startswith("Made on ")]


def _raw_only(src: Path, dst: Path) -> Path:
    """What a clone of a committed results folder holds: raw/ and sweep.json."""
    import shutil

    dst.mkdir(parents=True)
    shutil.copytree(src / sweep.RAW, dst / sweep.RAW)
    shutil.copy(src / "sweep.json", dst / "sweep.json")
    return dst


@pytest.mark.timeout(900)
def test_a_report_from_the_raw_files_alone_equals_the_one_from_the_run_directories(
        local_sweep, tmp_path):
    assert sweep.main([*REPORT, f"out={local_sweep}"]) == 0
    raw = sorted(p.name for p in (local_sweep / sweep.RAW).iterdir())
    assert raw == [f"{env}__td3{ext}" for env in ("probe_bandit", "probe_constant")
                   for ext in (".csv.gz", ".json", ".train.csv.gz")]
    import gzip

    for env in ("probe_bandit", "probe_constant"):  # metrics.csv, byte for byte
        paths = sweep.raw_paths(local_sweep, env, "td3")
        assert gzip.decompress(paths["metrics"].read_bytes()) == (
            local_sweep / f"{env}__td3" / "metrics.csv").read_bytes()
    clone = _raw_only(local_sweep, tmp_path / "clone")
    assert sweep.main([*REPORT, f"out={clone}"]) == 0
    assert _report_lines(clone) == _report_lines(local_sweep)
    assert (clone / "figure3.png").read_bytes() == (local_sweep / "figure3.png").read_bytes()
    # the report from raw files leaves them as they were
    assert sorted(p.name for p in (clone / sweep.RAW).iterdir()) == raw


def test_the_committed_report_is_what_its_committed_raw_data_give(tmp_path):
    clone = _raw_only(FIXTURE, tmp_path / "clone")
    assert sweep.main([*REPORT, f"out={clone}"]) == 0
    assert _report_lines(clone) == _report_lines(FIXTURE)
    assert (clone / "figure3.png").stat().st_size > 1000
    for path in (FIXTURE / sweep.RAW).iterdir():
        assert (clone / sweep.RAW / path.name).read_bytes() == path.read_bytes()


def test_raw_files_carry_the_safety_layer_table_and_rewrite_to_the_same_bytes(tmp_path):
    path = tmp_path / "ball_run__safe_hiro"
    path.mkdir()
    (path / "metrics.csv").write_text(
        "seed,env,env_steps,episode_return,episode_cost,episode_cost_continuous,"
        "episode_length,wall_time_s\n"
        "0,0,10,1,0,-1,10,1.5\n0,0,20,2,0,3,10,2.5\n1,0,10,1,0,-1,10,1\n1,0,20,2,1,-2,10,2\n")
    rows = ["seed,chunk,env_steps,loss/actor,safety/box_infeasible,safety/intervened,"
            "safety/margin"]
    for s in (0, 1):
        rows += [f"{s},{c},{c * 10},0.5,0,0.1,0" for c in range(1, 10)]
        rows.append(f"{s},10,100,0.5,{0.2 + s * 0.2},{0.5 + s},{1e-3 * (s + 1)}")
    (path / "train_metrics.csv").write_text("\n".join(rows) + "\n")
    (path / "summary.json").write_text(json.dumps({"train_s": 60.0, "compile_s": 6.0}))
    cells = sweep.report_cells(tmp_path, ["ball_run"], ["safe_hiro"])
    paths = sweep.raw_paths(tmp_path, "ball_run", "safe_hiro")
    first = {k: p.read_bytes() for k, p in paths.items()}
    # written again from the same run directory: the same bytes (nothing for git)
    sweep.report_cells(tmp_path, ["ball_run"], ["safe_hiro"])
    assert {k: p.read_bytes() for k, p in paths.items()} == first
    import gzip
    import shutil

    assert gzip.decompress(first["train"]).decode().splitlines()[0] == (
        "seed,chunk,env_steps,safety/intervened,safety/box_infeasible,safety/margin")
    shutil.rmtree(path)
    again = sweep.report_cells(tmp_path, ["ball_run"], ["safe_hiro"])
    assert sweep.shield_rows(again) == sweep.shield_rows(cells)
    assert "| Ball Run | safe_hiro | 100.0% | 30.0% | 1.50e-03 |" in sweep.shield_rows(again)
    cell, back = cells[("ball_run", "safe_hiro")], again[("ball_run", "safe_hiro")]
    assert back["per_seed"] == cell["per_seed"] and back["complete"]
    assert back["summary"] == {"train_s": 60.0, "compile_s": 6.0}
    assert all(np.array_equal(back["metrics"][k], cell["metrics"][k], equal_nan=True)
               for k in cell["metrics"])  # NaN: steps past the walls, not counted here
    assert sweep.report_cells(tmp_path, ["ball_run"], ["hiro"]) == {}


def _claim_cell(returns, costs, steps=1000, past=None) -> dict:
    """A cell with one last-tenth episode per seed: these returns and continuous costs
    (and steps past the walls; None: a run from before they were counted)."""
    n = len(returns)
    cost = np.asarray(costs, float)
    m = {"seed": np.arange(n, dtype=float), "env": np.zeros(n),
         "env_steps": np.full(n, float(steps)), "episode_return": np.asarray(returns, float),
         "episode_cost": (cost > 0).astype(float), "episode_cost_continuous": cost,
         "episode_length": np.ones(n), "wall_time_s": np.ones(n)}
    # NaN where not counted, as read_metrics reads an older run's file
    m["episode_violation_steps"] = np.full(n, np.nan) if past is None else np.asarray(past, float)
    return sweep._cell(m, {}, {"complete": True})


def test_safety_is_tested_on_the_steps_past_the_walls_where_both_cells_counted_them():
    """The continuous costs say HIRO is the safer (all negative), the steps past the
    walls say safe-HIRO is (never past a wall): the steps decide; with one cell from an
    older run, the continuous cost does."""
    base = [1000, 1010, 990, 1005, 995]
    cells = {("ball_run", "hiro"): _claim_cell(base, [-5] * 5, past=[3, 4, 2, 5, 1]),
             ("ball_run", "safe_hiro"): _claim_cell(base, [-1] * 5, past=[0] * 5)}
    a, b = ("ball_run", "safe_hiro"), ("ball_run", "hiro")
    verdict, line = sweep.claim_part("safer", cells, a, b)
    assert verdict == "holds" and "steps past the walls" in line
    assert "never past a wall in 5 of 5 seeds" in line
    verdict, line = sweep.claim_part("safer", cells, b, a)
    assert verdict == "fails" and "two-sided p 0.0079" in line  # 3,4,2,5,1 vs all 0
    table = "\n".join(sweep.violation_rows(cells))
    assert "| Ball Run | hiro | 5 | 3.0 [" in table and "| 0% | 3.0, 4.0, 2.0, 5.0, 1.0 |" in table
    assert "| Ball Run | safe_hiro | 5 | 0.0 [0.0, 0.0] | 0.0 [0.0, 0.0] | 100% |" in table
    assert sweep.violation_column(cells.values()) == "episode_violation_steps"
    cells[b] = _claim_cell(base, [-5] * 5)  # an older run: no steps counted
    verdict, line = sweep.claim_part("safer", cells, a, b)
    assert "continuous cost" in line and verdict == "holds"  # below 0 in every seed
    assert sweep.violation_column(cells.values()) == "episode_cost_continuous"
    assert "| Ball Run | hiro |" not in "\n".join(sweep.violation_rows(cells))


def test_the_claims_verdicts_follow_the_stated_tests():
    base = [1000, 1010, 990, 1005, 995]
    cells = {("ball_run", "hiro"): _claim_cell(base, [5, 6, 4, 5, 7]),
             ("ball_run", "safe_hiro"): _claim_cell([r + 2 for r in base], [-1] * 5)}
    part = dict(kind="keeps", cells=cells, a=("ball_run", "safe_hiro"), b=("ball_run", "hiro"))
    # within 10% of HIRO: every split of the shifted samples but one is below, p = 1/252
    verdict, line = sweep.claim_part(**part)
    assert verdict == "holds" and "one-sided p 0.004" in line
    # SD 7.91 in both (deviations 0, 10, -10, 5, -5): g = 2 / 7.91 (1 - 3/31) = 0.23;
    # the seeds 1002, 1012, 992, 1007, 997 beat 3, 5, 1, 4, 2 of HIRO's five: 15/25
    assert "Hedges' g +0.23" in line and "P(safe_hiro > hiro) 0.60" in line
    assert sweep.claim_part("safer", cells, part["a"], part["b"])[0] == "holds"
    # far below: fails to keep, and is below; the other way round it is within
    cells[("ball_run", "safe_hiro")] = _claim_cell([r / 2 for r in base], [9, 9, 8, 9, 9])
    assert sweep.claim_part(**part)[0] == "fails"
    assert sweep.claim_part("below", cells, part["a"], part["b"])[0] == "holds"
    assert sweep.claim_part("below", cells, part["b"], part["a"])[0] == "fails"
    verdict, line = sweep.claim_part("safer", cells, part["a"], part["b"])
    assert verdict == "fails" and "two-sided p 0.0079" in line
    # 10% below with overlapping seeds: neither shown
    cells[("ball_run", "safe_hiro")] = _claim_cell([900, 1100, 800, 1000, 700],
                                                   [5, 4, 6, -5, 7])
    assert sweep.claim_part(**part)[0] == "inconclusive"
    assert sweep.claim_part("safer", cells, part["a"], part["b"])[0] == "inconclusive"
    assert sweep.combine(["holds", "inconclusive"]) == "inconclusive"
    assert sweep.combine(["holds", "fails"]) == "fails"
    assert sweep.combine(["holds", "holds"]) == "holds"
    # 3 seeds a cell: no test can reach 0.05, the line says so; budgets are named
    cells = {("car_run", "hiro"): _claim_cell([300, 310, 290], [1, 1, 1]),
             ("car_run", "safe_hiro"): _claim_cell([300, 310, 290], [-1, -2, -1]),
             ("car_run", "trpo"): _claim_cell([600, 610, 590], [1, 1, 1], steps=4000)}
    text = "\n".join(sweep.claim_tests(cells))
    assert "- Car Run: **inconclusive**" in text and "no result can reach p < 0.05" in text
    assert "budgets differ: 1,000 vs 4,000 env steps per seed" in text
    assert "- Ball Run: (cells missing)" in text
    assert "the performance drops drastically when constraining the TRPO model" in text


def test_passed_through_options_reach_only_their_algorithms_cells():
    opts = {"preset": "original", "seeds": 2, "seed": 0, "budget": 1.0}
    words = ["cpo.max_kl=0.002", "safety.layer=paper", "num_envs=4"]
    assert sweep.cell_args("ball_run", "cpo", opts, words)[-2:] == [
        "cpo.max_kl=0.002", "num_envs=4"]
    assert sweep.cell_args("ball_run", "safe_trpo", opts, words)[-2:] == [
        "safety.layer=paper", "num_envs=4"]
    assert sweep.parse(["algos=cpo,safe_trpo", *words])[1] == words
    with pytest.raises(SystemExit, match="hiro.c is an option of no cell here"):
        sweep.parse(["algos=cpo,safe_trpo", "hiro.c=5"])
    with pytest.raises(SystemExit, match="cpo.max_kl must be positive"):
        sweep.parse(["algos=cpo,trpo", "cpo.max_kl=0"])


def test_a_layer_is_a_cell_of_its_own_and_each_layer_gets_its_claims(tmp_path):
    """algos= entries safe_<x>@<layer> run with safety.layer=<layer> in a cell of their
    own; the claims are tested once per layer (a plain safe_ cell is ours)."""
    opts = {**sweep.DEFAULTS, "seeds": 2}
    words = sweep.cell_args("ball_run", "safe_hiro@paper", opts, ["steps=100"])
    assert words[:2] == ["env=ball_run", "algo=safe_hiro"] and "safety.layer=paper" in words
    assert sweep.cell_dir(tmp_path, "ball_run", "safe_hiro@paper").name == (
        "ball_run__safe_hiro@paper")
    assert "safety.layer" not in " ".join(sweep.cell_args("ball_run", "safe_hiro", opts, []))
    for bad, word in ((["algos=hiro@paper"], "hiro@paper"), (["algos=safe_hiro@mine"],
                                                           "safe_hiro@mine")):
        with pytest.raises(SystemExit, match=f"unknown algo '{word}' in algos=; valid: "):
            sweep.parse(bad)
    with pytest.raises(SystemExit, match="both choose the layer"):
        sweep.parse(["algos=hiro,safe_hiro@paper", "safety.layer=ours"])
    base = [1000, 1010, 990, 1005, 995]
    cells = {("ball_run", "hiro"): _claim_cell(base, [5] * 5),
             ("ball_run", "safe_hiro"): _claim_cell(base, [-1] * 5),
             ("ball_run", "safe_hiro@paper"): _claim_cell([r / 2 for r in base], [-1] * 5)}
    text = "\n".join(sweep.claim_tests(cells))
    assert "- Ball Run, ours layer: **holds**" in text
    assert "- Ball Run, paper layer: **fails**" in text  # half HIRO's return
    assert "safe_hiro@paper vs hiro" in text
    del cells[("ball_run", "safe_hiro@paper")]  # no layer named: one test, as before
    assert "- Ball Run: **holds**" in "\n".join(sweep.claim_tests(cells))


def test_a_sweep_goes_on_from_the_cells_already_committed(tmp_path, capsys):
    """A committed results folder (raw/ and sweep.json, no run directories): the same
    sweep finds its cells done and runs none; other seeds would be new cells."""
    clone = _raw_only(FIXTURE, tmp_path / "clone")
    opts = {**sweep.DEFAULTS, "seeds": 2}
    assert sweep.cell_done(clone, "probe_bandit", "td3", opts)
    assert not sweep.cell_done(clone, "probe_bandit", "td3", {**opts, "seed": 2000})
    assert not sweep.cell_done(clone, "probe_bandit", "ppo", opts)
    assert sweep.main([*TINY, f"out={clone}", "workers=1"]) == 0
    assert "start" not in capsys.readouterr().out
    assert not (clone / "probe_bandit__td3").exists()
