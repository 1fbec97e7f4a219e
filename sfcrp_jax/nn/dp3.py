"""DP3's point-cloud encoder and the small MLP encoders of the FCrP condition."""
from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

from sfcrp_jax.nn.pointnet import masked_max


class DP3PointEncoder(nn.Module):
    """DP3 (Ze et al. 2024) ``PointNetEncoderXYZ``: per-point MLP (Dense + LayerNorm + ReLU per
    layer, ``3 -> dims``), masked max-pool over points, then Dense(out_dim) + LayerNorm.

    ``__call__(points (..., P, 3) metres, mask (..., P)) -> (..., out_dim)``; an all-masked set
    pools to zeros before the projection.
    """

    dims: Sequence[int] = (64, 128, 256)
    out_dim: int = 64
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, points, mask):
        h = points.astype(self.dtype)
        for d in self.dims:
            h = nn.relu(nn.LayerNorm(dtype=jnp.float32)(nn.Dense(d, dtype=self.dtype)(h)))
        h = masked_max(h, mask)
        return nn.LayerNorm(dtype=jnp.float32)(nn.Dense(self.out_dim, dtype=self.dtype)(h))


class MLP(nn.Module):
    """Dense layers, ReLU between them (none after the last): ``(..., C) -> (..., dims[-1])``."""

    dims: Sequence[int]
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        for i, d in enumerate(self.dims):
            x = nn.Dense(d, dtype=self.dtype)(x)
            if i < len(self.dims) - 1:
                x = nn.relu(x)
        return x.astype(jnp.float32)


class FlowEncoder(nn.Module):
    """Shared MLP per trajectory (flattened ``T * 3 -> dim``), masked max-pool over queries.

    ``__call__(flow (..., Q, T, 3), mask (..., Q)) -> (..., dim)``; no valid query -> zeros.
    """

    dim: int = 128
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, flow, mask):
        x = flow.reshape(flow.shape[:-2] + (-1,))
        x = nn.relu(nn.LayerNorm(dtype=jnp.float32)(nn.Dense(self.dim, dtype=self.dtype)(x)))
        x = nn.Dense(self.dim, dtype=self.dtype)(x)
        return masked_max(x.astype(jnp.float32), mask)
