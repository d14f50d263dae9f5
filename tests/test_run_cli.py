"""`python -m experiments.run` end to end, on a probe env and a tiny budget.

One uninterrupted reference run (a subprocess, module fixture) is compared with a run
killed by SIGKILL and resumed, and with the same run sharded over 2 simulated CPU devices.
What only a process shows (a kill, a signal, the device count, an error's one line and
exit status) runs in subprocesses; resumes, and errors whose text is the SystemExit that
`main` raises, run in this process (each interpreter start costs seconds of imports).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import run as run_cli
from tests.conftest import TEST_XLA_FLAGS

ARGS = [
    "env=probe_bandit",
    "seeds=2",
    "steps=2400",
    "num_envs=2",
    "chunk_steps=200",
    "checkpoint_s=0",  # every chunk: the kill tests count checkpointed chunks
    "keep_checkpoints=2",
    "td3.hidden=16,16",
    "td3.batch_size=32",
    "td3.warmup_steps=100",
]
TIMEOUT = 300


def _env(devices: int = 1) -> dict:
    env = dict(os.environ)
    env.setdefault(
        "JAX_COMPILATION_CACHE_DIR",
        str(Path(__file__).resolve().parents[1] / ".jax_cache"),
    )
    # Compiled as the in-process runs are: tests here compare the two row for row.
    env["XLA_FLAGS"] = TEST_XLA_FLAGS
    if devices > 1:
        env["XLA_FLAGS"] += f" --xla_force_host_platform_device_count={devices}"
    return env


def _run(args, devices: int = 1) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.run", *args],
        env=_env(devices),
        check=False,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )


def _main(argv, capsys) -> str:
    """`experiments.run` in this process (no interpreter start and imports): what a
    subprocess would print on stdout, after asserting that it succeeded."""
    capsys.readouterr()
    assert run_cli.main(argv) == 0
    return capsys.readouterr().out


def _rows(out: Path) -> list[dict]:
    with (out / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def _without_wall_time(rows):
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "reference"
    proc = _run([*ARGS, f"out={out}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_run_directory(reference):
    out, proc = reference
    assert {
        "config.json",
        "metrics.csv",
        "curve.png",
        "summary.json",
        "checkpoints",
    } <= {p.name for p in out.iterdir()}
    rows = _rows(out)
    assert list(rows[0]) == [
        "seed",
        "env",
        "env_steps",
        "episode_return",
        "episode_cost",
        "episode_cost_continuous",
        "episode_violation_steps",
        "episode_length",
        "wall_time_s",
    ]
    # Bandit episodes last one step: one row per env step of every env of every seed.
    assert len(rows) == 2 * 2400
    assert {r["seed"] for r in rows} == {"0", "1"}
    # one-step episodes: a step past the wall is an episode whose continuous cost is > 0
    assert [int(r["episode_violation_steps"]) for r in rows] == [
        int(float(r["episode_cost_continuous"]) > 0) for r in rows]
    assert sum(int(r["episode_violation_steps"]) for r in rows) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["env_steps_per_seed"] == 2400
    assert summary["final_episode_return"] > -0.2  # learnt: random actions average -1.0
    config = json.loads((out / "config.json").read_text())
    assert config["td3"]["hidden"] == [16, 16] and config["seeds"] == 2
    kept = [p.name for p in (out / "checkpoints").iterdir() if p.name.isdigit()]
    assert sorted(map(int, kept)) == [11, 12]  # the latest two of 12 chunks
    assert "env steps/s" in proc.stdout and "compiled" in proc.stdout
    assert "summary:" in proc.stdout


def _scalars(out: Path, seed: int, tag: str) -> list[tuple[int, float]]:
    """(step, value) of one tag, read back by TensorBoard's own event reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out / "tensorboard" / f"seed_{seed}"))
    acc.Reload()
    return [(e.step, round(e.value, 5)) for e in acc.Scalars(tag)]


def test_tensorboard_holds_the_csv_metrics(reference):
    out, _ = reference
    rows = _rows(out)
    with (out / "train_metrics.csv").open() as f:
        train = list(csv.DictReader(f))
    for seed in (0, 1):
        got = _scalars(out, seed, "episode/return")
        assert [step for step, _ in got] == [200 * i for i in range(1, 13)]  # each chunk
        for step, value in got:  # the chunk's mean over its episodes in metrics.csv
            mine = [float(r["episode_return"]) for r in rows
                    if r["seed"] == str(seed) and step - 200 < int(r["env_steps"]) <= step]
            assert value == pytest.approx(np.mean(mine), abs=1e-4)
        mine = [r for r in train if r["seed"] == str(seed)]
        for key in ("loss/critic", "train/reward"):
            got = np.asarray(_scalars(out, seed, key))
            want = np.asarray([(int(r["env_steps"]), float(r[key])) for r in mine])
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=key)


def _wandb_records(path: Path):
    """The protobuf records of an offline run's .wandb file, decoded with wandb's own
    schema. The file is a 7-byte header (`:W&B`, magic, version) and then LevelDB's log
    format: 32 KiB blocks of records, each a 7-byte header (crc, length, type: 1 whole,
    2 first, 3 middle, 4 last piece) and its bytes."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, block, pending = 7, 32768, b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a header: padding
            pos += block - pos % block
            continue
        length, kind = int.from_bytes(data[pos + 4 : pos + 6], "little"), data[pos + 6]
        pending += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            yield record
            pending = b""


def test_wandb_offline_logs_what_tensorboard_has(tmp_path):
    """wandb=true offline (no network): one wandb run per seed whose history, read back
    from the .wandb file, holds the same values at the same env steps as TensorBoard."""
    pytest.importorskip("wandb", reason="the wandb extra is not installed")
    out, wandb_dir = tmp_path / "run", tmp_path / "wandb"
    wandb_dir.mkdir()
    env = {**_env(), "WANDB_MODE": "offline", "WANDB_DIR": str(wandb_dir),
           "WANDB_SILENT": "true", "WANDB_ERROR_REPORTING": "false"}
    env.pop("WANDB_API_KEY", None)
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.run", *ARGS, "wandb=true", "wandb_project=t",
         f"out={out}"],
        env=env, check=False, capture_output=True, text=True, timeout=TIMEOUT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    files = sorted(wandb_dir.glob("wandb/offline-run-*/run-*.wandb"))
    assert len(files) == 2  # one per seed
    history = {}
    for path in files:
        records = list(_wandb_records(path))
        run = next(r.run for r in records if r.WhichOneof("record_type") == "run")
        assert run.run_group == "run" and run.project == "t"
        seed = int(run.display_name.rpartition("seed_")[2])
        history[seed] = [
            {i.key or ".".join(i.nested_key): json.loads(i.value_json)
             for i in r.history.item}
            for r in records if r.WhichOneof("record_type") == "history"
        ]
    assert sorted(history) == [0, 1]
    for seed, rows in history.items():
        assert [r["env_steps"] for r in rows] == [200 * i for i in range(1, 13)]
        for tag in ("episode/return", "episode/cost", "loss/critic", "train/reward"):
            got = [(r["env_steps"], round(r[tag], 5)) for r in rows]
            assert np.allclose(got, _scalars(out, seed, tag), atol=2e-5), tag


def test_wandb_without_wandb_installed_is_one_line_and_makes_no_dir(tmp_path,
                                                                    monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb -> ImportError
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        run_cli.main([*ARGS, "wandb=true", f"out={out}"])
    msg = str(e.value.code)
    assert msg.startswith("error: wandb=true needs wandb") and "\n" not in msg
    assert "pip install 'wandb==" in msg and "make wandb" in msg
    assert not out.exists()


def test_refuses_to_overwrite(reference, capsys):
    out, _ = reference
    with pytest.raises(SystemExit, match="already exists"):
        run_cli.main([*ARGS, f"out={out}"])
    # A resume of a complete run reports it and changes nothing.
    assert run_cli.main([f"out={out}", "resume=true"]) == 0
    assert "already complete" in capsys.readouterr().out


def _kill_and_resume(args, out: Path, ref_out: Path, kill_after: int, capsys) -> None:
    """Runs `args`, SIGKILLs it after `kill_after` chunks, resumes (in this process),
    compares with ref_out."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.run", *args, f"out={out}"],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    progress = 0
    try:
        for line in proc.stdout:
            progress += "env steps/s" in line
            if progress == kill_after:  # chunks done and checkpointed, the next running
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        proc.wait(timeout=TIMEOUT)
    assert progress == kill_after, "the run ended before it could be killed"
    assert not (out / "summary.json").exists()  # not marked complete
    assert "resumed from checkpoint" in _main([f"out={out}", "resume=true"], capsys)
    assert _without_wall_time(_rows(out)) == _without_wall_time(_rows(ref_out))
    a = json.loads((out / "summary.json").read_text())
    b = json.loads((ref_out / "summary.json").read_text())
    for key in a:
        if key.startswith("final_"):
            assert a[key] == b[key], key
    # TensorBoard: what the killed run wrote after its checkpoint is purged on resume
    for seed in (0, 1):
        assert _scalars(out, seed, "episode/return") == _scalars(ref_out, seed, "episode/return")


def test_kill_and_resume_matches_uninterrupted(reference, tmp_path, capsys):
    _kill_and_resume(ARGS, tmp_path / "killed", reference[0], kill_after=3, capsys=capsys)


@pytest.mark.slow
def test_kill_and_resume_on_a_real_task(tmp_path, capsys):
    """The same on ball_run: MJX state (zero-size leaves included) through orbax."""
    args = [
        "env=ball_run",
        "seeds=2",
        "steps=900",
        "chunk_steps=300",
        "checkpoint_s=0",
        "td3.hidden=16,16",
        "td3.batch_size=32",
        "td3.warmup_steps=200",
    ]
    ref = tmp_path / "reference"
    proc = _run([*args, f"out={ref}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(_rows(ref)) == 2 * (900 // 250)  # original preset: 250-step episodes
    _kill_and_resume(args, tmp_path / "killed", ref, kill_after=1, capsys=capsys)


def test_seeds_sharded_over_two_devices(reference, tmp_path):
    ref_out, _ = reference
    out = tmp_path / "two_devices"
    proc = _run([*ARGS, f"out={out}"], devices=2)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "on 2 device(s)" in proc.stdout
    assert json.loads((out / "summary.json").read_text())["devices"] == 2
    # Each device runs one seed instead of a vmapped pair: the same run up to float
    # rounding (compared on the early episodes, before rounding differences can grow).
    a, b = _rows(out), _rows(ref_out)
    assert len(a) == len(b)
    early = [i for i, r in enumerate(b) if int(r["env_steps"]) <= 400]
    for col in ("episode_return", "episode_cost_continuous"):
        np.testing.assert_allclose(
            [float(a[i][col]) for i in early],
            [float(b[i][col]) for i in early],
            rtol=1e-4,
            atol=1e-4,
        )


def test_checkpoints_are_spaced_by_checkpoint_s(reference, tmp_path):
    """A run whose checkpoint_s outlasts it saves its last chunk only (saving a full replay
    buffer is slow) and trains exactly what the every-chunk reference trained."""
    ref_out, _ = reference
    out = tmp_path / "sparse"
    args = [a for a in ARGS if not a.startswith("checkpoint_s=")]
    assert run_cli.main([*args, "checkpoint_s=1e9", f"out={out}"]) == 0
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["12"]  # 2400 / 200
    assert sorted(p.name for p in (ref_out / "checkpoints").iterdir()) == ["11", "12"]
    assert _without_wall_time(_rows(out)) == _without_wall_time(_rows(ref_out))


def test_resume_must_not_change_the_config(reference, capsys):
    out, _ = reference
    with pytest.raises(SystemExit, match="seeds=3 differs from the run being resumed"):
        run_cli.main([f"out={out}", "resume=true", "seeds=3"])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["env=ball_rn"], "unknown env 'ball_rn'; valid: ball_run"),
        (["algo=tdd3"], "unknown algo 'tdd3'; valid: td3"),
        (
            ["td3.batch_sise=3"],
            "unknown option 'td3.batch_sise'; valid: td3.batch_size",
        ),
        (["td3.batch_size=lots"], "td3.batch_size must be an integer, got 'lots'"),
        (["td3.hidden=64,x"], "td3.hidden must be comma-separated integers"),
        (["steps=-5"], "steps must not be negative"),
        (["seeds=0"], "seeds must be at least 1"),
        (["checkpoint_s=-1"], "checkpoint_s must not be negative"),
        (["resume=maybe"], "resume must be true or false"),
        (["env=probe_bandit", "seed=12345", "resume=true"], "no unfinished run"),
        (["out=/nonexistent/run", "resume=true"], "nothing to resume"),
        (["preset=bsg"], "unknown preset 'bsg'; valid: bsg14"),
        (["coordinator=nohost"], "coordinator must be HOST:PORT or auto, got 'nohost'"),
        (["num_processes=2"], "num_processes=2 process_id=0 need coordinator=HOST:PORT"),
        (
            ["coordinator=127.0.0.1:1", "num_processes=2", "process_id=2"],
            "process_id must be in 0..1 for num_processes=2, got 2",
        ),
    ],
)
def test_bad_input(argv, message):
    with pytest.raises(SystemExit) as info:
        run_cli.main(argv)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_an_option_with_a_negative_default_takes_negative_values():
    cfg, _, _ = run_cli.parse(["algo=trpo_lag", "trpo_lag.init_log_std=-0.69",
                               "trpo_lag.std_schedule=anneal"])
    assert cfg.trpo_lag.init_log_std == -0.69 and cfg.trpo_lag.std_schedule == "anneal"
    with pytest.raises(SystemExit, match="trpo_lag.final_std must not be negative"):
        run_cli.parse(["algo=trpo_lag", "trpo_lag.final_std=-0.1"])


def test_bad_input_in_a_subprocess_is_one_line():
    proc = _run(["env=car_rum"])
    assert proc.returncode == 1
    lines = [line for line in proc.stderr.splitlines() if "warp" not in line]
    assert lines == ["error: unknown env 'car_rum'; valid: car_run"]


def test_help_prints_the_resolved_config(capsys):
    assert run_cli.main(["help", "td3.hidden=32,32", "seeds=4"]) == 0
    out = capsys.readouterr().out
    assert "seeds=4  # Number of seeds" in out
    assert "td3.hidden=32,32  # Hidden layer widths" in out
    assert "td3.tau=0.005  # Polyak rate" in out
    assert "coordinator=  # HOST:PORT of process 0" in out
    # Only the run's own algorithm's options: no other algorithm's, no safety layer.
    keys = {line.partition("=")[0] for line in out.splitlines() if "=" in line}
    assert {k.partition(".")[0] for k in keys if "." in k} == {"td3"}
    run_cli.main(["help", "algo=safe_trpo"])
    keys = {line.partition("=")[0] for line in capsys.readouterr().out.splitlines()}
    assert {k.partition(".")[0] for k in keys if "." in k} == {"trpo", "safety"}


def test_another_algorithms_option_is_a_one_line_error():
    for argv, words in (
        (["algo=td3", "trpo.max_kl=0.1"],
         "error: trpo.max_kl is an option of trpo, not of algo=td3 (its options are td3.*)"),
        (["algo=hiro", "safety.layer=paper"],
         "error: safety.layer sets the safety layer, which algo=hiro does not have (its "
         "safe_ variant does: algo=safe_hiro)"),
    ):
        with pytest.raises(SystemExit) as e:
            run_cli.parse(argv)
        assert str(e.value) == words
    assert run_cli.parse(["algo=safe_trpo_lag", "trpo_lag.cost_limit=5", "safety.kappa=1"])


def test_config_json_holds_the_algorithms_own_sections_and_old_ones_still_load(tmp_path):
    """config.json keeps RunSettings and only the sections the algorithm reads; one
    written with every algorithm's section (as before) reads back the same config."""
    from shrl_jax import configs
    from shrl_jax.run_files import read_config, write_config

    cfg = run_cli.parse(["algo=safe_cpo", "cpo.max_kl=0.002", "seeds=3"])[0]
    write_config(cfg, tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert {"cpo", "safety"} <= set(saved) and not {"td3", "trpo", "hiro"} & set(saved)
    assert read_config(tmp_path) == cfg
    (tmp_path / "config.json").write_text(json.dumps(configs.to_dict(cfg)))
    assert read_config(tmp_path) == cfg


def test_resume_without_out_picks_the_latest_unfinished_default_run(
    tmp_path, monkeypatch
):
    monkeypatch.setattr(run_cli, "RUNS_DIR", str(tmp_path))
    for stamp, finished in (
        ("20260101-000000", False),
        ("20260102-000000", False),
        ("20260103-000000", True),
    ):
        d = tmp_path / f"probe_bandit__td3__7__{stamp}"
        d.mkdir()
        (d / "config.json").write_text("{}")
        if finished:
            (d / "summary.json").write_text("{}")
    cfg = run_cli.RunConfig(env="probe_bandit", seed=7, resume=True)
    assert (
        run_cli.latest_incomplete(cfg).name == "probe_bandit__td3__7__20260102-000000"
    )


def test_overwrite_refuses_a_directory_that_is_not_a_run(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(SystemExit, match="not a run directory"):
        run_cli.main(["env=probe_bandit", f"out={tmp_path}", "overwrite=true"])
    assert (tmp_path / "precious.txt").exists()


# --------------------------------------------------------------------------- faults
def _popen(words, launcher: bool = False) -> subprocess.Popen:
    prefix = [sys.executable, "-m", "experiments.launch", "--"] if launcher else []
    return subprocess.Popen(
        [*prefix, sys.executable, "-m", "experiments.run", *words],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for_chunks(proc: subprocess.Popen, n: int) -> list[str]:
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if sum("env steps/s" in x for x in lines) == n:
            return lines
    raise AssertionError("the run ended first:\n" + "".join(lines[-20:]))


def test_one_writer_and_sigterm_checkpoints_for_a_resume_to_the_same_metrics(
        reference, tmp_path, capsys):
    """A second process on a running run's directory gets a one-line error naming the
    holder; SIGTERM to its supervisor (experiments.launch passes it on) makes the run
    save the chunk it is in, though checkpoint_s would not have saved it, and exit 79;
    the resume ends where the uninterrupted run did."""
    out = tmp_path / "preempted"
    args = [a for a in ARGS if not a.startswith("checkpoint_s=")] + ["checkpoint_s=1e9"]
    proc = _popen([*args, f"out={out}"], launcher=True)
    try:
        _wait_for_chunks(proc, 1)
        with pytest.raises(SystemExit, match=r"is in use by pid \d+ on .* since") as info:
            run_cli.main([f"out={out}", "resume=true"])
        assert "\n" not in str(info.value)
        os.kill(proc.pid, signal.SIGTERM)
        rest, _ = proc.communicate(timeout=TIMEOUT)
    finally:
        proc.kill()
    assert proc.returncode == 79, rest[-2000:]
    assert "SIGTERM received" in rest and "Traceback" not in rest
    assert f"continue with: python -m experiments.run out={out} resume=true" in rest
    assert not (out / "summary.json").exists()
    saved = [int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit()]
    assert saved and max(saved) < 12  # stopped early, and saved where it stopped
    resumed = _main([f"out={out}", "resume=true"], capsys)
    assert f"resumed from checkpoint {max(saved)} (chunk {max(saved)} of 12)" in resumed
    assert _without_wall_time(_rows(out)) == _without_wall_time(_rows(reference[0]))


def test_a_second_signal_exits_at_once(tmp_path):
    out = tmp_path / "twice"
    proc = _popen([*ARGS, "steps=2400000", f"out={out}"])
    try:
        _wait_for_chunks(proc, 1)
        os.kill(proc.pid, signal.SIGINT)
        for line in proc.stdout:
            if "SIGINT received" in line:
                break
        os.kill(proc.pid, signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGINT, rest[-2000:]
    assert "second SIGINT: exiting now" in rest


def test_a_finished_run_extends_to_a_longer_one(reference, tmp_path):
    """resume=true steps=<more>: the same rows as a run launched at the longer length
    (TD3's replay buffer, capped at the shorter run's length, grows on restore)."""
    out = tmp_path / "short"
    assert run_cli.main([*ARGS, "steps=1200", f"out={out}"]) == 0
    with pytest.raises(SystemExit, match="steps=600 is less than the run being resumed"):
        run_cli.main([f"out={out}", "resume=true", "steps=600"])
    assert run_cli.main([f"out={out}", "resume=true", "steps=2400"]) == 0
    assert json.loads((out / "config.json").read_text())["steps"] == 2400
    assert _without_wall_time(_rows(out)) == _without_wall_time(_rows(reference[0]))
    a = (out / "train_metrics.csv").read_text()
    assert a == (reference[0] / "train_metrics.csv").read_text()
    assert json.loads((out / "summary.json").read_text())["env_steps_per_seed"] == 2400


def _copy_unfinished(ref_out: Path, dest: Path) -> Path:
    import shutil

    shutil.copytree(ref_out, dest)
    (dest / "summary.json").unlink()
    return dest


def _cut_short(step_dir: Path) -> None:
    data = max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])


def test_a_damaged_newest_checkpoint_is_set_aside_and_the_one_before_used(
        reference, tmp_path, capsys):
    out = _copy_unfinished(reference[0], tmp_path / "damaged")
    _cut_short(out / "checkpoints" / "12")
    assert run_cli.main([f"out={out}", "resume=true"]) == 0
    text = capsys.readouterr().out
    assert "checkpoint 12 is damaged:" in text and "trying the one before it" in text
    assert "resumed from checkpoint 11 (chunk 11 of 12) at 2,200 of 2,400" in text
    assert [p.name.split("-")[0] for p in (out / "damaged_checkpoints").iterdir()] == ["12"]
    assert _without_wall_time(_rows(out)) == _without_wall_time(_rows(reference[0]))
    # with every checkpoint damaged the run starts again, and says so
    out = _copy_unfinished(reference[0], tmp_path / "all_damaged")
    for step in ("11", "12"):
        _cut_short(out / "checkpoints" / step)
    assert run_cli.main([f"out={out}", "resume=true"]) == 0
    assert "no intact checkpoint to resume from" in capsys.readouterr().out
    assert _without_wall_time(_rows(out)) == _without_wall_time(_rows(reference[0]))


@pytest.fixture
def small_disk(tmp_path):
    """A real filesystem of 640 KiB (tmpfs), where mounting is allowed (root)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=640k", "tmpfs", str(mnt)],
                          capture_output=True, check=False)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_is_one_line_and_leaves_the_run_resumable(reference, small_disk, capsys):
    out = small_disk / "run"
    proc = _run([*ARGS, f"out={out}"])
    assert proc.returncode == 1, proc.stdout[-2000:]
    assert "Traceback" not in proc.stdout + proc.stderr
    err = [line for line in proc.stderr.splitlines() if line.strip()]
    assert err[-1].startswith("error: No space left on device"), err[-5:]
    assert f"{out} is resumable" in err[-1] and len(err) == 1, err
    assert not (out / "summary.json").exists()
    # the resume on the still-full disk is the same one-line error (in this process:
    # main's SystemExit is what the command prints), then room makes it complete
    with pytest.raises(SystemExit, match="^error: No space left on device") as info:
        run_cli.main([f"out={out}", "resume=true"])
    assert "\n" not in str(info.value) and f"{out} is resumable" in str(info.value)
    subprocess.run(["mount", "-o", "remount,size=8m", str(small_disk)], check=True)
    _main([f"out={out}", "resume=true"], capsys)
    assert _without_wall_time(_rows(out)) == _without_wall_time(_rows(reference[0]))


def test_a_read_only_folder_is_one_line(small_disk):
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    with pytest.raises(SystemExit) as info:  # in this process: what the command prints
        run_cli.main([*ARGS, f"out={small_disk / 'run'}"])
    assert str(info.value) == f"error: Read-only file system ({small_disk / 'run'})"


def test_the_papers_layer_is_one_key_and_the_users_keys_win():
    """safety.layer=paper switches off every departure from the paper (project then clip,
    no drift term, the task's own starts, the full observation); a key given beside it
    wins; an unknown layer is a one-line error naming the valid ones."""
    from shrl_jax.safety.shield import SafetyConfig

    ours = run_cli.parse(["algo=safe_hiro", "env=ball_run"])[0].safety
    paper = run_cli.parse(["algo=safe_hiro", "env=ball_run", "safety.layer=paper"])[0].safety
    assert (ours.layer, ours.bounds, ours.cost_model.drift, ours.cost_model.spawn,
            ours.cost_model.drop_invariant) == ("ours", "box", True, "wide", True)
    assert (paper.layer, paper.bounds, paper.cost_model.drift, paper.cost_model.spawn,
            paper.cost_model.drop_invariant) == ("paper", "clip", False, "env", False)
    assert paper == SafetyConfig.named("paper") and ours == SafetyConfig.named("ours")
    assert (paper.cost_model.ensemble, paper.cost_model.horizon, paper.kappa) == (1, 1, 0.0)
    mixed = run_cli.parse(["algo=safe_hiro", "safety.layer=paper", "safety.bounds=box"])[0]
    assert mixed.safety.bounds == "box" and mixed.safety.cost_model.spawn == "env"
    with pytest.raises(SystemExit, match="unknown safety.layer 'papr'; valid: paper"):
        run_cli.parse(["algo=safe_hiro", "safety.layer=papr"])
    with pytest.raises(ValueError, match="safety.layer must be one of ours, paper"):
        SafetyConfig.named("mine")
