"""The run-directory lock, the checkpoint checksums and the replay buffer's growth: the
pieces under a run's fault handling, checked without a training run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from shrl_jax import checkpoint_sums, replay
from shrl_jax.run_lock import RunLock, RunLocked

HOLD = """
import sys, time
from shrl_jax.run_lock import RunLock
RunLock(sys.argv[1]).acquire()
print("held", flush=True)
time.sleep(600)
"""


def test_a_second_holder_is_refused_by_name_and_the_lock_dies_with_its_process(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        lock = RunLock(tmp_path)
        assert lock.is_held_elsewhere()
        with pytest.raises(RunLocked, match=rf"in use by pid {holder.pid} on .* since"):
            lock.acquire()
        start = time.monotonic()
        with pytest.raises(RunLocked):
            lock.acquire(wait_s=0.5)
        assert time.monotonic() - start >= 0.5
        os.kill(holder.pid, signal.SIGKILL)  # no clean-up: the OS releases the lock
        holder.wait()
        with lock:
            assert lock.held
            with pytest.raises(RunLocked):  # another open of the file is another holder
                RunLock(tmp_path).acquire()
        assert not lock.held and not lock.is_held_elsewhere()
    finally:
        holder.kill()


def test_checksums_find_a_changed_a_cut_and_a_missing_file(tmp_path):
    step = tmp_path / "checkpoints" / "3"
    (step / "d").mkdir(parents=True)
    (step / "d" / "a").write_bytes(b"x" * 100)
    (step / "meta").write_text("{}")
    checkpoint_sums.write(tmp_path, 3)
    assert checkpoint_sums.check(tmp_path, 3) is None
    (step / "d" / "a").write_bytes(b"y" * 100)
    assert "differs" in checkpoint_sums.check(tmp_path, 3)
    (step / "d" / "a").write_bytes(b"x" * 10)
    assert "has 10 bytes, 100 when saved" in checkpoint_sums.check(tmp_path, 3)
    (step / "d" / "a").unlink()
    assert "d/a is missing" in checkpoint_sums.check(tmp_path, 3)
    assert checkpoint_sums.check(tmp_path, 4) is None  # no sums: only a restore can tell
    moved = checkpoint_sums.quarantine(tmp_path, 3)
    assert moved.parent.name == "damaged_checkpoints" and (moved / "meta").exists()
    assert not step.exists() and not (tmp_path / "checkpoint_sums" / "3.json").exists()


def test_a_grown_buffer_is_the_buffer_a_larger_one_would_have_been():
    example = {"x": jnp.zeros(2)}
    small, large = replay.init(example, 4), replay.init(example, 10)
    for i in range(4):  # fills the small buffer exactly: its write position wraps to 0
        batch = {"x": jnp.full((1, 2), float(i))}
        small, large = replay.add(small, batch), replay.add(large, batch)
    assert int(small.pos) == 0
    grown = replay.grow(small, 10)
    for a, b in ((grown.data["x"], large.data["x"]), (grown.pos, large.pos),
                 (grown.size, large.size)):
        np.testing.assert_array_equal(a, b)
    batch = {"x": jnp.full((1, 2), 9.0)}
    np.testing.assert_array_equal(replay.add(grown, batch).data["x"],
                                  replay.add(large, batch).data["x"])
    # with a leading seed axis
    seeds = replay.ReplayState(data={"x": jnp.stack([small.data["x"]] * 3)},
                               pos=jnp.zeros(3, jnp.int32), size=jnp.full(3, 4, jnp.int32))
    grown = replay.grow(seeds, 10, batch_dims=1)
    assert grown.data["x"].shape == (3, 10, 2) and list(grown.pos) == [4, 4, 4]
    with pytest.raises(ValueError, match="cannot shrink"):
        replay.grow(small, 2)
