"""One writer per run directory: an advisory `flock` on a file inside it.

A run (and a sweep, per cell and around its report) holds the lock for as long as it may
write; the OS releases it when the holder exits or dies, so a `kill -9` never leaves a
stale lock behind. The file names its holder (pid, host, start time, command), which is
what a second process's error shows.

    with RunLock(out).acquire():          # RunLocked (one line) if another process has it
        ...
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

LOCK_NAME = "run.lock"
"""The lock file's name inside the locked directory (never part of a run's results)."""


class RunLocked(RuntimeError):
    """Another process holds the directory's lock; the message is one line naming it."""


class RunLock:
    """The lock of `directory` (created if missing). Re-entrant within one object only."""

    def __init__(self, directory: str | os.PathLike, name: str = LOCK_NAME):
        self.directory = Path(directory)
        self.path = self.directory / name
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def holder(self) -> str:
        """Who wrote the lock file last (the holder, while it is held), in words."""
        try:
            info = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return "another process"
        if not info:
            return "another process"
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("since", 0)))
        return f"pid {info.get('pid')} on {info.get('host')} since {since}"

    def acquire(self, wait_s: float = 0.0) -> RunLock:
        """Takes the lock, waiting up to `wait_s` seconds for a holder to let go.

        RunLocked when another process keeps it; OSError when the directory cannot hold
        a lock file (missing parent, read-only, full)."""
        if self._fd is not None:
            return self
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    os.close(fd)
                    raise RunLocked(
                        f"{self.directory} is in use by {self.holder()} "
                        f"(lock {self.path}); wait for it to end or stop it"
                    ) from None
                time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(),
                "argv": sys.argv}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        except OSError:
            pass  # the lock holds without its note (a full disk); the holder reads "another"
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def is_held_elsewhere(self) -> bool:
        """Whether another process holds the lock now (without taking it)."""
        if self._fd is not None or not self.path.exists():
            return False
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return False
        except BlockingIOError:
            return True
        finally:
            os.close(fd)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
