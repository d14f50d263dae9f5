"""The orbax cache of trained cost models, keyed by task, preset, config and a fingerprint
of the env (shapes, timing, physics), so a stale or mismatched entry is never loaded."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path

# envs_mjx first: it imports mujoco.mjx quietly, before brax would print warp noise.
import jax
import mujoco
import numpy as np


from shrl_jax.safety.cost_model import FORMAT_VERSION, CostModelConfig


# ---------------------------------------------------------------------------- cache
SHIPPED_DIR = Path(__file__).parent / "shipped"
"""Cost models shipped with the package (entries like the cache's, read only): a first
run loads them instead of training, where their key (config, env fingerprint) matches."""


def default_cache_dir() -> Path:
    """``$SHRL_CACHE_DIR`` if set, else ``~/.cache/shrl_jax/cost_models``."""
    env = os.environ.get("SHRL_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "shrl_jax" / "cost_models"


def env_fingerprint(env) -> dict:
    """What a cached model depends on besides its config: shapes, timing and physics.

    ``physics`` hashes MuJoCo's binary model (every physical parameter and the
    timestep) and the Python agent and task parameters, so an edited XML or agent
    constant makes cached models stale.
    """
    buf = np.zeros(mujoco.mj_sizeModel(env.mj_model), np.uint8)
    mujoco.mj_saveModel(env.mj_model, None, buf)
    h = hashlib.sha256(buf.tobytes())
    h.update(repr((env.agent, env.task, env.config, env.n_substeps)).encode())
    return {
        "obs_size": int(env.observation_size),
        "num_constraints": int(env.num_constraints),
        "action_size": int(env.action_size),
        "dt": float(env.dt),
        "episode_length": int(env.episode_length),
        "physics": h.hexdigest()[:16],
    }


def cache_key(
    env_name: str, preset: str, config: CostModelConfig, fingerprint: dict
) -> str:
    """Directory name ``<env>__<preset>__<hash>``; hashes version, config and env."""
    blob = json.dumps(
        {
            "format_version": FORMAT_VERSION,
            "env": env_name,
            "preset": preset,
            "config": config.to_json(),
            "env_fingerprint": fingerprint,
        },
        sort_keys=True,
    )
    return f"{env_name}__{preset}__{hashlib.sha256(blob.encode()).hexdigest()[:16]}"


def _checkpointer():
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer()


def save_entry(path: Path, params: dict, metadata: dict) -> None:
    """Writes ``path/params`` (orbax) and ``path/metadata.json`` atomically.

    Both go to a temporary sibling directory first, metadata last; the directory is
    then renamed into place (an existing entry is moved aside and deleted), so a
    reader sees a complete entry or none.
    """
    path = Path(path).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".tmp-{path.name}-{uuid.uuid4().hex[:8]}"
    try:
        ckptr = _checkpointer()
        ckptr.save(tmp / "params", jax.device_get(params))
        ckptr.wait_until_finished()
        ckptr.close()
        with open(tmp / "metadata.json", "w") as f:
            json.dump(metadata, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        if path.exists():
            old = path.parent / f".old-{path.name}-{uuid.uuid4().hex[:8]}"
            os.rename(path, old)
            shutil.rmtree(old, ignore_errors=True)
        os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def load_entry(path: Path, expected: dict, template: dict) -> tuple[dict, dict]:
    """Restores an entry, or raises ValueError saying why it cannot be used.

    ``expected``: metadata fields that must match exactly (version, key, config,
    env fingerprint); ``template``: a params tree whose structure, shapes and dtypes
    the restored tree must have.
    """
    path = Path(path).absolute()
    meta_file = path / "metadata.json"
    if not meta_file.is_file():
        raise ValueError("no metadata.json (incomplete entry)")
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"unreadable metadata.json ({e})") from None
    for field, want in expected.items():
        if meta.get(field) != want:
            raise ValueError(
                f"metadata {field} is {meta.get(field)!r}, expected {want!r}"
            )
    if not (path / "params").is_dir():
        raise ValueError("no params checkpoint")
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), template)
    try:
        ckptr = _checkpointer()
        params = ckptr.restore(path / "params", abstract)
        ckptr.close()
    except Exception as e:  # orbax raises many types for a damaged or foreign tree
        raise ValueError(
            f"checkpoint does not restore ({type(e).__name__}: {e})"
        ) from None
    if jax.tree.structure(params) != jax.tree.structure(template):
        raise ValueError("checkpoint tree differs from the model's")
    for got, want in zip(
        jax.tree.leaves(params), jax.tree.leaves(template), strict=True
    ):
        if got.shape != want.shape or got.dtype != want.dtype:
            raise ValueError(
                f"checkpoint leaf {got.shape} {got.dtype}, expected {want.shape}"
            )
        if not np.all(np.isfinite(np.asarray(got))):
            raise ValueError("checkpoint holds non-finite parameters")
    return params, meta


