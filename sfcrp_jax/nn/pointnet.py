"""PointNet over local groups: a shared per-point MLP followed by a masked max-pool."""
from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp


def masked_max(x: jnp.ndarray, mask: jnp.ndarray, axis: int = -2) -> jnp.ndarray:
    """Max over ``axis`` of ``x (..., K, C)`` counting only ``mask (..., K)`` entries.

    A set with no valid entry pools to zeros (not -inf), so downstream layers stay finite.
    """
    m = jnp.expand_dims(mask, -1)
    neg = jnp.asarray(jnp.finfo(x.dtype).min, x.dtype)
    pooled = jnp.max(jnp.where(m, x, neg), axis=axis)
    return jnp.where(jnp.any(m, axis=axis), pooled, jnp.zeros_like(pooled))


class PointNet(nn.Module):
    """Shared MLP ``C -> dims[0] -> ... -> dims[-1]`` per point, then a masked max-pool.

    Hidden layers are Dense + ReLU; the last layer is linear (its max-pool is the feature).
    ``__call__(points (..., K, C), mask (..., K)) -> (..., dims[-1])``.
    """

    dims: Sequence[int]
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, points: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
        h = points
        for i, d in enumerate(self.dims):
            h = nn.Dense(d, dtype=self.dtype, name=f"mlp_{i}")(h)
            if i < len(self.dims) - 1:
                h = nn.relu(h)
        return masked_max(h, mask)
