"""The hang watchdog, the supervising launcher and the shared key=value parser."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments.cli import parse_overrides
from experiments.launch import placed_command, placed_env
from shrl_jax.watchdog import HANG_EXIT_CODE, Watchdog


def test_watchdog_fires_on_a_stall_and_not_on_fast_work():
    fired = []
    dog = Watchdog(first_deadline_s=0.2, factor=3, min_deadline_s=0.2,
                   on_hang=lambda what, waited: fired.append((what, waited)))
    with dog.guard("fast"):
        pass
    assert fired == []
    with dog.guard("stalled"):
        time.sleep(0.6)
    assert fired and fired[0][0] == "stalled" and fired[0][1] >= 0.2


def test_watchdog_deadline_adapts_to_past_calls():
    dog = Watchdog(first_deadline_s=100, factor=10, min_deadline_s=1)
    assert dog.deadline_s == 100
    dog.durations = [0.5, 0.3]
    assert dog.deadline_s == pytest.approx(5.0)
    dog.durations = [0.01]
    assert dog.deadline_s == 1  # never below the floor


def test_watchdog_ends_a_hung_process_with_its_exit_code():
    code = (
        "import time\nfrom shrl_jax.watchdog import Watchdog\n"
        "dog = Watchdog(first_deadline_s=0.3)\n"
        "with dog.guard('sleeping chunk'):\n    time.sleep(30)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == HANG_EXIT_CODE
    assert "sleeping chunk" in out.stderr


def test_launcher_places_only_when_asked(monkeypatch):
    assert placed_command(["python", "-V"], None) == ["python", "-V"]
    assert placed_command(["python", "-V"], "0,2-3") == ["taskset", "-c", "0,2-3", "python", "-V"]
    monkeypatch.delenv("JAX_NUM_CPU_DEVICES", raising=False)
    assert placed_env("0,2-3")["JAX_NUM_CPU_DEVICES"] == "3"  # one XLA device per core
    assert "JAX_NUM_CPU_DEVICES" not in placed_env(None)
    monkeypatch.setenv("JAX_NUM_CPU_DEVICES", "1")  # the user's count wins
    assert placed_env("0,1")["JAX_NUM_CPU_DEVICES"] == "1"


DEFAULTS = {"env": "ball_run", "steps": 100, "lr": 0.001, "resume": False}
DOCS = {k: k for k in DEFAULTS}


def test_parser_types_and_choices():
    cfg = parse_overrides(["steps=5", "lr=3e-4", "resume=true"], DEFAULTS, DOCS)
    assert cfg == {"env": "ball_run", "steps": 5, "lr": 3e-4, "resume": True}


@pytest.mark.parametrize("argv,message", [
    (["stpes=5"], "unknown option 'stpes'; valid: steps"),
    (["steps=five"], "steps must be an integer, got 'five'"),
    (["steps=-1"], "steps must not be negative, got -1"),
    (["resume=maybe"], "resume must be true or false"),
    (["env=ball_rn"], "unknown env 'ball_rn'; valid: ball_run"),
    (["steps"], "expected key=value"),
])
def test_parser_errors_are_one_line(argv, message):
    with pytest.raises(SystemExit) as err:
        parse_overrides(argv, DEFAULTS, DOCS, {"env": ("ball_run", "car_run")})
    assert message in str(err.value) and "\n" not in str(err.value)


def test_run_cli_bad_input_exits_nonzero_without_traceback():
    out = subprocess.run([sys.executable, "-m", "experiments.run", "env=ball_walk"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "unknown env 'ball_walk'" in out.stderr and "Traceback" not in out.stderr


def test_launcher_restarts_a_hung_command_with_resume(tmp_path):
    marker = tmp_path / "attempts"
    script = tmp_path / "flaky.py"
    script.write_text(
        "import sys, pathlib\n"
        f"p = pathlib.Path({str(marker)!r})\n"
        "p.write_text(p.read_text() + ' '.join(sys.argv[1:]) + '\\n' if p.exists() else "
        "' '.join(sys.argv[1:]) + '\\n')\n"
        f"sys.exit(0 if 'resume=true' in sys.argv else {HANG_EXIT_CODE})\n"
    )
    out = subprocess.run(
        [sys.executable, "-m", "experiments.launch", "retries=2", "retry_append=resume=true",
         "--", sys.executable, str(script), "out=x"],
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert marker.read_text().splitlines() == ["out=x", "out=x resume=true"]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").exists(), reason="Linux only (PR_SET_PDEATHSIG)")
def test_a_supervised_command_dies_with_its_supervisor():
    """A supervisor killed outright (a lost Ray worker) must not leave its run behind."""
    child = "import os, time; print(os.getpid(), flush=True); time.sleep(120)"
    code = ("import sys\nfrom experiments.launch import supervise\n"
            f"sys.exit(supervise([sys.executable, '-c', {child!r}]))\n")
    sup = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    pid = None
    try:
        pid = int(sup.stdout.readline())
        assert _alive(pid)
        os.kill(sup.pid, signal.SIGKILL)
        sup.wait(timeout=30)
        deadline = time.time() + 20
        while _alive(pid) and time.time() < deadline:
            time.sleep(0.1)
        assert not _alive(pid)
    finally:
        if sup.poll() is None:
            sup.kill()
        if pid is not None and _alive(pid):  # the failure above: leave nothing behind
            os.kill(pid, signal.SIGKILL)
