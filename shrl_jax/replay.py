"""A replay buffer as fixed-size arrays: pure `init / add / sample` over a pytree state.

The buffer lives inside the trainer's scan carry, so its shapes are static: `capacity`
slots of each leaf of an example transition, a write position and a fill count. Sampling is
uniform with `randint` over the filled slots (O(batch), not O(capacity)).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayState:
    data: Any
    """Pytree of arrays shaped [capacity, ...]."""
    pos: jax.Array
    """[] int32: the next slot written."""
    size: jax.Array
    """[] int32: how many slots hold data (at most capacity)."""

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def init(example: Any, capacity: int) -> ReplayState:
    """An empty buffer for transitions shaped like `example` (one transition, no batch axis)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return ReplayState(
        data=data, pos=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32)
    )


def add(state: ReplayState, batch: Any) -> ReplayState:
    """Writes a batch of transitions (leading axis n) over the oldest slots."""
    n = jax.tree.leaves(batch)[0].shape[0]
    cap = state.capacity
    idx = (state.pos + jnp.arange(n, dtype=jnp.int32)) % cap
    data = jax.tree.map(lambda buf, x: buf.at[idx].set(x), state.data, batch)
    return ReplayState(
        data=data, pos=(state.pos + n) % cap, size=jnp.minimum(state.size + n, cap)
    )


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Any:
    """`batch_size` transitions drawn uniformly (with replacement) from the filled slots."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree.map(lambda buf: buf[idx], state.data)


def add_masked(state: ReplayState, batch: Any, mask: jax.Array):
    """Writes the rows of `batch` where `mask` is set over the oldest slots, in order.

    The others are scattered out of bounds and dropped, so a fixed-shape batch of
    windows adds only the windows that ended. Needs capacity >= the batch size.
    """
    cap = state.capacity
    m = mask.astype(jnp.int32)
    offset = jnp.cumsum(m) - m
    idx = jnp.where(mask, (state.pos + offset) % cap, cap)
    data = jax.tree.map(
        lambda buf, x: buf.at[idx].set(x, mode="drop"), state.data, batch
    )
    n = jnp.sum(m)
    return ReplayState(
        data=data, pos=(state.pos + n) % cap, size=jnp.minimum(state.size + n, cap)
    )


def grow(state: ReplayState, capacity: int, batch_dims: int = 0) -> ReplayState:
    """The same buffer with `capacity` slots (more than it has), as if it had been made
    that large: what a run extended past the length that capped its buffer restores.

    A capped buffer never overwrote (its capacity was what the run could write), so its
    data keeps its slots and the next write goes after the last one (`pos = size`, where
    a full buffer's `pos` had wrapped to 0). `batch_dims` leading axes (the seed axis of
    a runner's state) come before the slot axis.
    """
    axis = batch_dims
    old = jax.tree.leaves(state.data)[0].shape[axis]
    if capacity < old:
        raise ValueError(f"a replay buffer cannot shrink ({old} -> {capacity} slots)")

    def pad(x):
        widths = [(0, 0)] * x.ndim
        widths[axis] = (0, capacity - old)
        return jnp.pad(x, widths)

    return ReplayState(data=jax.tree.map(pad, state.data), pos=state.size, size=state.size)
