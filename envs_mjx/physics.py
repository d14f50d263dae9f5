"""The two physics backends that step a task's MJCF inside a jitted program.

- `mjx`: MuJoCo MJX, the model traced into XLA. The backend for accelerators, and the one
  that can vmap over models (fidelity calibration).
- `mujoco`: MuJoCo C through `mujoco.batch` (many simulations of one model on a thread
  pool), called from the jitted program with `jax.pure_callback`. On a CPU, XLA's MJX pays
  for every contact the model could make on every step and for dense solver rows, while
  MuJoCo C handles only the contacts that exist; this backend runs the same model at
  MuJoCo C's speed per core. The default wherever JAX runs on the CPU.

Both read the same MJCF, apply the agent's controls and per-substep wrench from the same
functions (`agents.py`, written for jax.numpy and numpy alike) and present the state as an
object with `qpos` and `qvel`, so the env above them does not know which one runs.
"""

from __future__ import annotations

import os
import threading
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import batch as mj_batch

from envs_mjx._mjx import mjx

BACKENDS = ("auto", "mjx", "mujoco")
"""Valid `backend=` values; `auto` is `mujoco` where JAX's default device is a CPU, else `mjx`."""


def resolve_backend(name: str) -> str:
    if name not in BACKENDS:
        raise ValueError(f"unknown physics backend {name!r}; valid: {', '.join(BACKENDS)}")
    if name == "auto":
        return "mujoco" if jax.default_backend() == "cpu" else "mjx"
    return name


class MjxPhysics:
    """dt of MJX physics per call; the state is `mjx.Data`."""

    name = "mjx"

    def __init__(self, mj_model: mujoco.MjModel, agent, n_substeps: int):
        self.agent = agent
        self.n_substeps = n_substeps
        # MJX's default is jax.devices()[0]; in a run over several processes that one
        # belongs to process 0, and the others cannot hold arrays on it.
        device = jax.local_devices()[0]
        self.model = mjx.put_model(mj_model, device=device)
        self._data0 = mjx.make_data(self.model, device=device)
        self._body_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "agent")

    def init(self, qpos: jax.Array, model=None):
        """The state at rest at `qpos` (positions and velocities derived)."""
        model = self.model if model is None else model
        data = self._data0.replace(qpos=qpos, qvel=jnp.zeros_like(self._data0.qvel))
        return mjx.forward(model, data)

    def step(self, data, action: jax.Array, model=None, active=None):
        """`model` (default: the env's) lets calibration vmap over MJX models. `active` is
        ignored: XLA computes every lane anyway."""
        del active
        model = self.model if model is None else model
        data = data.replace(ctrl=self.agent.controls(action))

        def substep(data, _):
            wrench = self.agent.wrench(data.qpos, data.qvel, action)
            data = data.replace(xfrc_applied=data.xfrc_applied.at[self._body_id].set(wrench))
            return mjx.step(model, data), None

        data, _ = jax.lax.scan(substep, data, None, length=self.n_substeps)
        return data


@struct.dataclass
class MujocoState:
    """What MuJoCo C needs to continue a simulation exactly (its integration state, less
    the controls and wrench that every step sets anew). float32, as the MJX state."""

    qpos: jax.Array
    qvel: jax.Array
    act: jax.Array
    qacc_warmstart: jax.Array
    time: jax.Array


_CARRIED = ("qpos", "qvel", "act", "qacc_warmstart")


def _batch_threads() -> int:
    """Threads per simulation batch: the cores shared by the XLA devices that may call at
    once (one per core by default, see `experiments.use_every_core`). SHRL_MUJOCO_THREADS
    overrides."""
    override = os.environ.get("SHRL_MUJOCO_THREADS")
    if override:
        return max(1, int(override))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, (cores or 1) // max(1, jax.local_device_count()))


class _BatchPool:
    """`mujoco.batch.Batch`es of one model by size. A batch serves one caller at a time;
    XLA's devices call from their own threads, so each concurrent caller takes its own."""

    def __init__(self, mj_model: mujoco.MjModel):
        self._model = mj_model
        self._free: dict[int, list[Any]] = {}
        self._lock = threading.Lock()

    def acquire(self, nsim: int):
        with self._lock:
            free = self._free.setdefault(nsim, [])
            if free:
                return free.pop()
        b = mj_batch.Batch(self._model, nsim=nsim, nthread=_batch_threads())
        views = {name: b.bind(name) for name in (*_CARRIED, "time", "ctrl", "xfrc_applied")}
        return b, views

    def release(self, nsim: int, item) -> None:
        with self._lock:
            self._free[nsim].append(item)


class MujocoPhysics:
    """dt of MuJoCo C physics per call, the batch stepped on the host by `mujoco.batch`.

    A simulation MuJoCo flags as unstable (it resets such a simulation to the model's
    initial state, with a bad-acceleration warning) comes back as NaN positions, so the
    env's divergence guard keeps its previous state and counts it, as it does for MJX."""

    name = "mujoco"

    def __init__(self, mj_model: mujoco.MjModel, agent, n_substeps: int):
        self.agent = agent
        self.n_substeps = n_substeps
        self._body_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "agent")
        self._pool = _BatchPool(mj_model)
        f32 = jnp.float32
        self._zero = MujocoState(
            qpos=jnp.zeros(mj_model.nq, f32),
            qvel=jnp.zeros(mj_model.nv, f32),
            act=jnp.zeros(mj_model.na, f32),
            qacc_warmstart=jnp.zeros(mj_model.nv, f32),
            time=jnp.zeros((), f32),
        )

    def init(self, qpos: jax.Array, model=None) -> MujocoState:
        _no_models(model)
        return self._zero.replace(qpos=qpos.astype(jnp.float32))

    def step(self, state: MujocoState, action: jax.Array, model=None, active=None):
        """`active` (bool, per simulation): only those are stepped, the others come back
        as they were (a restart under vmap, whose result is kept only where an episode
        ended, costs no physics elsewhere)."""
        _no_models(model)
        active = jnp.ones((), bool) if active is None else jnp.asarray(active, bool)
        shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.float32), state)
        return jax.pure_callback(
            self._host_step, shapes, state, action.astype(jnp.float32), active,
            vmap_method="broadcast_all",
        )

    def _host_step(self, state: MujocoState, action: np.ndarray, active) -> MujocoState:
        """Steps the active simulations of the (possibly nested) batch on the host."""
        lead = state.time.shape
        nsim = int(np.prod(lead, dtype=np.int64))
        ids = np.flatnonzero(np.broadcast_to(np.asarray(active), lead))
        if ids.size == 0:
            return jax.tree.map(lambda x: np.asarray(x, np.float32), state)
        action = np.asarray(action, np.float64).reshape(nsim, -1)
        every = ids.size == nsim
        batch, views = self._pool.acquire(nsim)
        try:
            for name in _CARRIED:
                views[name][:] = np.asarray(getattr(state, name)).reshape(views[name].shape)
            views["time"][:] = np.asarray(state.time).reshape(nsim)
            views["ctrl"][:] = self.agent.controls(action, np)
            warnings = batch.warning[:, mujoco.mjtWarning.mjWARN_BADQACC, 1].copy()
            failed = np.zeros(nsim, bool)
            for _ in range(self.n_substeps):
                views["xfrc_applied"][:, self._body_id] = self.agent.wrench(
                    views["qpos"], views["qvel"], action, np
                )
                try:
                    batch.step(None if every else ids)
                except mj_batch.SimulationError as error:  # the others ran on
                    failed[error.ids] = True
            unstable = failed | (batch.warning[:, mujoco.mjtWarning.mjWARN_BADQACC, 1] != warnings)
            out = {name: views[name].astype(np.float32) for name in _CARRIED}
            out["qpos"][unstable] = np.nan
            time = views["time"].astype(np.float32)
        finally:
            self._pool.release(nsim, (batch, views))
        return MujocoState(
            time=time.reshape(lead),
            **{name: out[name].reshape(lead + out[name].shape[1:]) for name in _CARRIED},
        )


def _no_models(model) -> None:
    if model is not None:
        raise ValueError("stepping other models needs backend='mjx' (MuJoCo C steps the env's own)")


def make_physics(backend: str, mj_model: mujoco.MjModel, agent, n_substeps: int):
    cls = {"mjx": MjxPhysics, "mujoco": MujocoPhysics}[resolve_backend(backend)]
    return cls(mj_model, agent, n_substeps)
