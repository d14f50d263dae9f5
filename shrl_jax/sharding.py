"""Seeds over devices: the seed axis of a run's state is split over a 1-d mesh of the
devices (one XLA CPU device per core by default, see `experiments.use_every_core`)
with `shard_map`; seeds are independent, so no device talks to another. With several hosts
after `jax.distributed.initialize()` the same code runs and only process 0 writes files."""

from __future__ import annotations

import jax
from jax.sharding import PartitionSpec as P


def is_writer() -> bool:
    return jax.process_index() == 0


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
