"""``chunked_vmap``: a vmap over a leading batch axis, optionally in chunks (``lax.map``)."""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def chunked_vmap(fn: Callable, chunk: int) -> Callable:
    """``jax.vmap(fn)`` over the leading axis of every argument; with 0 < ``chunk`` < batch,
    ``lax.map`` over vmapped chunks of ``chunk`` and one vmap of the rest (``lax.map``'s
    ``batch_size``, with explicit shapes: leaves with a zero-size axis, as in MJX data, cannot
    be split by its ``-1`` reshape). The same per-element results either way."""
    def batched(*xs):
        n = jax.tree.leaves(xs)[0].shape[0]
        if chunk <= 0 or n <= chunk:
            return jax.vmap(fn)(*xs)
        k = n // chunk
        head = jax.tree.map(lambda x: x[:k * chunk].reshape((k, chunk) + x.shape[1:]), xs)
        out = jax.lax.map(lambda a: jax.vmap(fn)(*a), head)
        out = jax.tree.map(lambda y: y.reshape((k * chunk,) + y.shape[2:]), out)
        if k * chunk == n:
            return out
        tail = jax.vmap(fn)(*jax.tree.map(lambda x: x[k * chunk:], xs))
        return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), out, tail)

    return batched
