"""Seeds over devices: the seed axis of a run's state is split over a 1-d mesh of the
devices (one XLA CPU device per core by default, see `experiments.runtime.setup`)
with `shard_map`; seeds are independent, so no device talks to another. Over several
processes (`jax.distributed.initialize()`, one per host) the mesh spans every process's
devices, the same program runs on each, and only process 0 writes files: `gather` brings
every seed's values to the host, `broadcast` sends process 0's to the others."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import PartitionSpec as P


def is_writer() -> bool:
    return jax.process_index() == 0


def gather(tree):
    """Every seed's values of a seed-sharded tree, as host arrays on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def broadcast(tree):
    """Process 0's host values of `tree` on every process (the others pass a template of
    the same shapes); unchanged in a single process."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(tree))


def broadcast_text(text: str) -> str:
    """Process 0's `text` on every process (what the others pass is ignored)."""
    if jax.process_count() == 1:
        return text
    data = np.frombuffer(text.encode(), np.uint8) if is_writer() else np.zeros(0, np.uint8)
    size = int(broadcast(np.int32(data.size)))
    buf = np.zeros(size, np.uint8)
    buf[: data.size] = data
    return bytes(broadcast(buf)).decode()


def check_seeds(num_seeds: int) -> None:
    """Over several processes every process must hold seeds: ValueError (one line) when
    the seeds do not split evenly over all the devices."""
    n, procs = jax.device_count(), jax.process_count()
    if procs > 1 and num_seeds % n:
        raise ValueError(f"seeds ({num_seeds}) must be a multiple of the {n} devices of "
                         f"the {procs} processes")


def seed_mesh(num_seeds: int) -> jax.sharding.Mesh:
    """A 1-d mesh over the most devices that divide the seeds evenly."""
    devices = jax.devices()
    n = max(d for d in range(1, len(devices) + 1) if num_seeds % d == 0)
    return jax.make_mesh(
        (n,), ("seed",), (jax.sharding.AxisType.Auto,), devices=devices[:n]
    )


def sharded_chunk(trainer, mesh: jax.sharding.Mesh):
    """trainer.chunk jitted with its seed axis split over `mesh` (no cross-device traffic).

    The outputs' shardings are pinned to the inputs': left to XLA, a zero-size leaf of
    the state (MJX's empty fields) comes back replicated, and the next chunk's call
    then disagrees with the shardings the program was compiled for."""
    seed = jax.sharding.NamedSharding(mesh, P("seed"))
    return jax.jit(
        jax.shard_map(
            trainer.chunk,
            mesh=mesh,
            in_specs=(P("seed"), P()),
            out_specs=(P("seed"), P("seed")),
            check_vma=False,
        ),
        in_shardings=(seed, jax.sharding.NamedSharding(mesh, P())),
        out_shardings=(seed, seed),
        donate_argnums=0,
    )
