"""Checksums of a run's orbax checkpoints, written once a save has completed.

Orbax commits a checkpoint atomically (a temporary folder renamed when complete), but a
file changed or cut short afterwards (a disk error, a copy interrupted, a kill -9 on a
filesystem that loses unflushed pages) restores silently into wrong arrays. Each saved
step gets `checkpoint_sums/<step>.json`: the size and SHA-256 of every file in it. A
resume checks the newest step against it and falls back to an older one if it differs;
a damaged step moves to `damaged_checkpoints/` for inspection.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

SUMS_DIR = "checkpoint_sums"
DAMAGED_DIR = "damaged_checkpoints"


def _files(step_dir: Path) -> dict[str, Path]:
    return {str(p.relative_to(step_dir)): p for p in sorted(step_dir.rglob("*")) if p.is_file()}


def _digest(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def write(run_dir: Path, step: int) -> None:
    """Records the files of checkpoint `step` (call after its save has completed)."""
    step_dir = Path(run_dir) / "checkpoints" / str(step)
    sums = {name: [p.stat().st_size, _digest(p)] for name, p in _files(step_dir).items()}
    out = Path(run_dir) / SUMS_DIR
    out.mkdir(exist_ok=True)
    tmp = out / f"{step}.json.tmp"
    with tmp.open("w") as f:
        json.dump(sums, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, out / f"{step}.json")


def check(run_dir: Path, step: int) -> str | None:
    """Why checkpoint `step` is damaged, or None: intact, or saved before checksums
    existed (or killed between its commit and its checksum), which only a restore tests."""
    path = Path(run_dir) / SUMS_DIR / f"{step}.json"
    if not path.exists():
        return None
    try:
        sums = json.loads(path.read_text())
    except ValueError:
        return None  # its checksum file was cut short, not the checkpoint
    files = _files(Path(run_dir) / "checkpoints" / str(step))
    for name, (size, digest) in sums.items():
        if name not in files:
            return f"{name} is missing"
        if files[name].stat().st_size != size:
            return f"{name} has {files[name].stat().st_size} bytes, {size} when saved"
        if _digest(files[name]) != digest:
            return f"{name} differs from the file saved (SHA-256)"
    return None


def quarantine(run_dir: Path, step: int) -> Path:
    """Moves checkpoint `step` out of the checkpoints (kept for inspection)."""
    run_dir = Path(run_dir)
    dest = run_dir / DAMAGED_DIR / f"{step}-{time.strftime('%Y%m%d-%H%M%S')}"
    dest.parent.mkdir(exist_ok=True)
    shutil.move(str(run_dir / "checkpoints" / str(step)), dest)
    (run_dir / SUMS_DIR / f"{step}.json").unlink(missing_ok=True)
    return dest


def prune(run_dir: Path, kept: set[int]) -> None:
    """Drops the checksums of steps orbax has deleted."""
    for path in (Path(run_dir) / SUMS_DIR).glob("*.json"):
        if path.stem.isdigit() and int(path.stem) not in kept:
            path.unlink(missing_ok=True)
