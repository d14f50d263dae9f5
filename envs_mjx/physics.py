"""The two physics backends that step a task's MJCF inside a jitted program.

- `mjx`: MuJoCo MJX, the model traced into XLA. The backend for accelerators, and the one
  that can vmap over models (fidelity calibration).
- `mujoco`: MuJoCo C through `mujoco.batch` (many simulations of one model on a thread
  pool), called from the jitted program as a host callback (`host_call`). On a CPU, XLA's MJX pays
  for every contact the model could make on every step and for dense solver rows, while
  MuJoCo C handles only the contacts that exist; this backend runs the same model at
  MuJoCo C's speed per core. The default wherever JAX runs on the CPU.

Both read the same MJCF, apply the controls and per-substep wrench from the same jitted
functions (`env.Drive`: the agent's, and the ball's contacts of `contacts.py`) and present
the state as an object with `qpos` and `qvel`, so the env above them does not know which
one runs.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax._src import callback as _jax_callback
from jax._src import core as _jax_core
from jax._src.interpreters import batching
from jax.interpreters import mlir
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

    def __init__(self, mj_model: mujoco.MjModel, drive, n_substeps: int):
        self.drive = drive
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
        data = data.replace(ctrl=self.drive.controls(action))

        def substep(data, _):
            wrench = self.drive.wrench(data.qpos, data.qvel, action)
            data = data.replace(xfrc_applied=data.xfrc_applied.at[self._body_id].set(wrench))
            return mjx.step(model, data), None

        data, _ = jax.lax.scan(substep, data, None, length=self.n_substeps)
        return data


# ------------------------------------------------------------------- the host callback
# `jax.pure_callback` first copies every argument into a jax.Array on the CPU device
# (`device_put`, then the callee's np.asarray), tens of microseconds per argument; for the
# 7 arrays of a physics step that overhead was most of a small batch's env step. This
# primitive lowers to the same XLA host callback and hands the callee the numpy views of
# XLA's buffers. It uses jax's private lowering helpers (jax is pinned, pyproject.toml);
# `tests/test_envs.py` checks it against `jax.pure_callback`.
_host_call_p = _jax_core.Primitive("shrl_host_call")
_host_call_p.multiple_results = True


def _host_call_abstract(*args, fn, results):
    del args, fn
    return [_jax_core.ShapedArray(r.shape, r.dtype) for r in results]


def _host_call_impl(*args, fn, results):
    return _call_host(fn, results, *(np.asarray(a) for a in args))


def _call_host(fn, results, *args):
    out = jax.tree.leaves(fn(*args))
    return [np.asarray(o, r.dtype).reshape(r.shape) for o, r in zip(out, results)]


def _host_call_lowering(ctx, *args, fn, results):
    sharding = _jax_callback._callback_op_sharding(
        ctx.module_context.axis_context, None, ctx.avals_out
    )
    out, _, _ = _jax_callback.emit_python_callback(
        ctx,
        lambda *a: tuple(_call_host(fn, results, *a)),
        None,
        list(args),
        ctx.avals_in,
        ctx.avals_out,
        has_side_effect=False,
        returns_token=False,
        sharding=sharding,
    )
    return out


def _host_call_batching(args, dims, *, fn, results):
    """vmap: every argument gets the batch axis in front (broadcast where it has none),
    and so does every result; `fn` must accept leading batch axes (as pure_callback's
    vmap_method="broadcast_all")."""
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    moved = [
        jnp.broadcast_to(a, (size,) + a.shape)
        if d is None
        else jnp.moveaxis(a, d, 0)
        for a, d in zip(args, dims)
    ]
    batched = tuple(jax.ShapeDtypeStruct((size,) + r.shape, r.dtype) for r in results)
    out = _host_call_p.bind(*moved, fn=fn, results=batched)
    return out, [0] * len(out)


_host_call_p.def_abstract_eval(_host_call_abstract)
_host_call_p.def_impl(_host_call_impl)
mlir.register_lowering(_host_call_p, _host_call_lowering, cacheable=False)
batching.primitive_batchers[_host_call_p] = _host_call_batching


@dataclasses.dataclass(frozen=True)
class _Flat:
    """The callee on flat arguments (a hashable primitive parameter, as jit needs)."""

    fn: Any
    in_tree: Any

    def __call__(self, *flat):
        return self.fn(*jax.tree.unflatten(self.in_tree, flat))


def host_call(fn, result_shapes, *args):
    """`jax.pure_callback(fn, result_shapes, *args, vmap_method="broadcast_all")` without
    its per-argument copies: `fn` gets the pytrees `args` with numpy leaves and returns a
    pytree shaped like `result_shapes` (jax.ShapeDtypeStruct leaves)."""
    flat, in_tree = jax.tree.flatten(args)
    leaves, out_tree = jax.tree.flatten(result_shapes)
    results = tuple(jax.ShapeDtypeStruct(r.shape, r.dtype) for r in leaves)
    out = _host_call_p.bind(
        *(jnp.asarray(a) for a in flat), fn=_Flat(fn, in_tree), results=results
    )
    return jax.tree.unflatten(out_tree, out)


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
    once (one per core by default, see `experiments.runtime.setup`). SHRL_MUJOCO_THREADS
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

    def __init__(self, mj_model: mujoco.MjModel, drive, n_substeps: int):
        self.drive = drive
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
        ended, costs no physics elsewhere).

        One host call per substep: the controls and each substep's wrench are computed
        in the jitted program (fused kernels, where numpy on the host pays per operation
        on small batches), the host only steps MuJoCo."""
        _no_models(model)
        active = jnp.ones((), bool) if active is None else jnp.asarray(active, bool)
        action = action.astype(jnp.float32)
        controls = self.drive.controls(action)
        shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.float32), state)
        for _ in range(self.n_substeps):
            wrench = self.drive.wrench(state.qpos, state.qvel, action)
            state = host_call(self._host_step, shapes, state, controls, wrench, active)
        return state

    def _host_step(self, state: MujocoState, controls, wrench, active) -> MujocoState:
        """One substep of the active simulations of the (possibly nested) batch, on the host."""
        lead = state.time.shape
        nsim = int(np.prod(lead, dtype=np.int64))
        active = np.asarray(active)
        every = bool(active.all())
        ids = None if every else np.flatnonzero(np.broadcast_to(active, lead))
        if ids is not None and ids.size == 0:
            return state
        batch, views = self._pool.acquire(nsim)
        try:
            for name in _CARRIED:
                views[name][:] = getattr(state, name).reshape(views[name].shape)
            views["time"][:] = state.time.reshape(nsim)
            views["ctrl"][:] = controls.reshape(views["ctrl"].shape)
            views["xfrc_applied"][:, self._body_id] = wrench.reshape(nsim, -1)
            warnings = batch.warning[:, mujoco.mjtWarning.mjWARN_BADQACC, 1].copy()
            failed = np.zeros(nsim, bool)
            try:
                batch.step(ids)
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


def make_physics(backend: str, mj_model: mujoco.MjModel, drive, n_substeps: int):
    """`drive`: the controls and per-substep wrench (`envs_mjx.env.Drive`)."""
    cls = {"mjx": MjxPhysics, "mujoco": MujocoPhysics}[resolve_backend(backend)]
    return cls(mj_model, drive, n_substeps)
