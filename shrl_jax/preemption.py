"""Graceful preemption: SIGTERM or SIGINT asks a run to stop at the end of its chunk.

Clusters send SIGTERM some seconds before they kill (SLURM, Kubernetes, Ray); a terminal
sends SIGINT. The first such signal sets `requested`; the run checkpoints after the chunk
in flight and exits with PREEMPTED_EXIT_CODE. A second signal exits at once (the run then
resumes from its previous checkpoint). Python runs signal handlers in the main thread
only between bytecodes, so the blocking work (a compile, a chunk) goes through
`wait_for`, which runs it in a worker thread while the main thread waits interruptibly.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

PREEMPTED_EXIT_CODE = 79
"""A run stopped by a signal after checkpointing: resume it (distinct from the
watchdog's hang code 75, an error's 1 and a kill's 128 + signal)."""
SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Preempted(Exception):
    """Raised by a run that stopped for a signal after saving its checkpoint."""

    def __init__(self, signame: str, env_steps: int, saved: bool):
        self.signame, self.env_steps, self.saved = signame, env_steps, saved
        super().__init__(f"stopped by {signame} at {env_steps:,} env steps per seed")


class StopSignals:
    """While entered, SIGTERM / SIGINT request a stop instead of ending the process.

    Outside the main thread (where handlers cannot be installed) it does nothing and
    `requested` stays None."""

    def __init__(self, log=print):
        self.log = log
        self.requested: str | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.requested is not None:
            print(f"second {name}: exiting now; the run resumes from its last checkpoint",
                  file=sys.stderr, flush=True)
            os._exit(128 + signum)
        self.requested = name
        self.log(f"{name} received: checkpointing at the end of this chunk, then "
                 f"exiting (send it again to exit at once)")

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def wait_for(fn, *args):
    """fn(*args) in a worker thread; the main thread waits where signals reach it."""
    result: dict = {}

    def work():
        try:
            result["value"] = fn(*args)
        except BaseException as e:  # re-raised in the caller's thread
            result["error"] = e

    thread = threading.Thread(target=work, name="shrl-work", daemon=True)
    thread.start()
    thread.join()  # an interruptible wait on POSIX: handlers run while it blocks
    if "error" in result:
        raise result["error"]
    return result["value"]
