"""A watchdog for jitted work: a hang becomes a reported failure, never a silent wait.

XLA's CPU runtime has been seen to wedge on 2-core machines (every thread idle in its Eigen
pool, `block_until_ready` never returning). Python cannot interrupt a thread blocked inside
XLA, so the watchdog runs beside it: when a guarded call outlives its deadline it prints what
was running and ends the process with exit code HANG_EXIT_CODE, which a supervisor (the stress
script, a resumable run) reads as "hung: restart from the last checkpoint".

    dog = Watchdog(first_deadline_s=600)
    with dog.guard("chunk 3 of td3 ball_run"):
        out = jax.block_until_ready(train_chunk(state))

After the first guarded call, the deadline adapts: `factor` times the slowest call so far,
never below `min_deadline_s` (the first call includes compilation, so it has its own bound).
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time

HANG_EXIT_CODE = 75


class Watchdog:
    def __init__(self, first_deadline_s: float = 900.0, factor: float = 10.0,
                 min_deadline_s: float = 60.0, on_hang=None):
        self.first_deadline_s = first_deadline_s
        self.factor = factor
        self.min_deadline_s = min_deadline_s
        self.durations: list[float] = []
        self._on_hang = on_hang or self._exit

    @property
    def deadline_s(self) -> float:
        if not self.durations:
            return self.first_deadline_s
        return max(self.min_deadline_s, self.factor * max(self.durations))

    @staticmethod
    def _exit(what: str, waited: float) -> None:
        print(f"watchdog: {what!r} still running after {waited:.0f} s; "
              f"treating it as an XLA hang (exit {HANG_EXIT_CODE})", file=sys.stderr, flush=True)
        os._exit(HANG_EXIT_CODE)

    @contextlib.contextmanager
    def guard(self, what: str, deadline_s: float | None = None):
        """Guards the body; `deadline_s` overrides the adaptive deadline (e.g. for a compile)."""
        deadline = self.deadline_s if deadline_s is None else deadline_s
        done = threading.Event()
        start = time.monotonic()

        def watch():
            if not done.wait(deadline):
                self._on_hang(what, time.monotonic() - start)

        thread = threading.Thread(target=watch, daemon=True, name="shrl-watchdog")
        thread.start()
        try:
            yield
        finally:
            done.set()
            if deadline_s is None:
                self.durations.append(time.monotonic() - start)
