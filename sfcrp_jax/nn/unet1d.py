"""Conditional 1-D UNet with FiLM over an action sequence (Diffusion Policy's ConditionalUnet1D).

Layout as in Chi et al.'s ``ConditionalUnet1D`` (also DP3's decision head): a sinusoidal
diffusion-step embedding -> MLP, concatenated with a global condition vector; per resolution two
conditional residual blocks (Conv1d-GroupNorm-Mish, FiLM scale and bias from the condition
between the two convolutions) and a stride-2 down/up-sampling convolution; two middle blocks;
skip connections; final Conv1d block and a 1x1 projection. Sequences are channel-last:
(B, H, C). ``H`` must be divisible by ``2 ** (len(down_dims) - 1)``.

The FiLM projections depend only on (timestep, condition), not on the noisy sequence, so a
sampler can compute them for all of its steps before its loop (``x=None`` returns them, the
``films`` argument takes them): one (steps, D) x (D, 2C) matmul per block instead of one per
step, and the step embedding MLP leaves the loop too.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfcrp_jax.nn.conv1d import check_conv_impl, conv, conv_transpose
from sfcrp_jax.nn.fused_norm import GroupNormMish, check_norm_impl, mish


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """(B,) timesteps -> (B, dim) [sin, cos] embedding (Diffusion Policy's SinusoidalPosEmb)."""
    half = dim // 2
    freq = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / (half - 1))
    arg = jnp.asarray(t, jnp.float32)[:, None] * freq[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def film_condition(dense_0, dense_1, timesteps, global_cond, embed_dim: int) -> jax.Array:
    """timesteps (B,) or () int, global_cond (B, D) -> (B, embed_dim + D) float32: the vector
    every block's FiLM projects (after a Mish): the step's sinusoidal embedding through the
    MLP dense_0 -> Mish -> dense_1 (callables: the UNet's ``Dense_0`` / ``Dense_1``), then the
    global condition."""
    b = global_cond.shape[0]
    t = jnp.broadcast_to(jnp.asarray(timesteps), (b,))
    emb = dense_1(mish(dense_0(sinusoidal_embedding(t, embed_dim))))
    return jnp.concatenate([emb.astype(jnp.float32), global_cond.astype(jnp.float32)], -1)


class Conv1dBlock(nn.Module):
    """Conv1d (same padding) -> GroupNorm -> Mish on (B, L, C), then ``* mul + add`` (the
    FiLM of the first conv of a residual block, the residual of its second) in the same pass."""

    features: int
    kernel_size: int
    n_groups: int = 8
    dtype: Any = jnp.float32
    conv_impl: str = "xla"
    norm_impl: str = "xla"

    @nn.compact
    def __call__(self, x, mul=None, add=None):
        """x (B, L, Cin); mul (B, features) or None; add (B, features), (B, L, features) or
        None -> (B, L, features) float32."""
        x = conv(self.conv_impl, self.features, self.kernel_size, dtype=self.dtype)(x)
        return GroupNormMish(self.n_groups, self.norm_impl, name="GroupNorm_0")(x, mul, add)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1d blocks with FiLM (per-channel scale and bias from ``cond``) in between."""

    features: int
    kernel_size: int = 5
    n_groups: int = 8
    dtype: Any = jnp.float32
    conv_impl: str = "xla"
    norm_impl: str = "xla"

    @nn.compact
    def __call__(self, x, cond=None, film=None):
        """x (B, L, Cin), cond (B, D) -> (B, L, features).

        film: the block's FiLM projection (B, 2 * features) of ``cond``, when precomputed
        (then ``cond`` is unused); x None: return that projection of ``cond`` instead.
        """
        if film is None:
            film = nn.Dense(2 * self.features, dtype=self.dtype, name="Dense_0")(mish(cond))
        if x is None:
            return film
        block = (self.features, self.kernel_size, self.n_groups, self.dtype, self.conv_impl,
                 self.norm_impl)
        scale, bias = jnp.split(film, 2, axis=-1)
        out = Conv1dBlock(*block)(x, scale, bias)
        if x.shape[-1] != self.features:
            x = conv(self.conv_impl, self.features, 1, dtype=self.dtype)(x)
        return Conv1dBlock(*block)(out, add=x)


class ConditionalUnet1D(nn.Module):
    """Denoiser over (B, H, in_channels) sequences conditioned on step and a global vector.

    Attributes: out_channels (the action dim); down_dims per resolution; kernel_size;
    n_groups (GroupNorm); step_embed_dim (sinusoidal embedding size); dtype: compute dtype
    (params stay float32); conv_impl: "xla" (lax convolutions), "matmul" (im2col + one
    matmul) or "shift" (per-tap products summed shifted; both ``nn.conv1d``); norm_impl:
    "xla" or "pallas" (GroupNorm + Mish + FiLM/residual as one kernel, ``nn.fused_norm``);
    all give the same parameter tree and the same function.
    """

    out_channels: int
    down_dims: Sequence[int] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    dtype: Any = jnp.float32
    conv_impl: str = "xla"
    norm_impl: str = "xla"

    def block_features(self) -> list[int]:
        """Output channels of the conditional residual blocks, in call order."""
        dims = list(self.down_dims)
        ups = [dims[i - 1] for i in reversed(range(1, len(dims)))]
        return [d for d in dims + [dims[-1]] + ups for _ in range(2)]

    def check_inputs(self, horizon: int, n_films: int) -> None:
        """ValueError unless the horizon survives the down-sampling and there is one FiLM
        projection per residual block (shared by ``infer.unet_packed``)."""
        n_blocks = len(self.block_features())
        if n_films != n_blocks:
            raise ValueError(f"ConditionalUnet1D: {n_films} FiLM projections for "
                             f"{n_blocks} blocks")
        factor = 2 ** (len(self.down_dims) - 1)
        if horizon % factor:
            raise ValueError(f"ConditionalUnet1D: horizon {horizon} must be divisible by "
                             f"{factor} (down_dims={tuple(self.down_dims)})")

    @nn.compact
    def __call__(self, x, timesteps, global_cond, films=None):
        """x (B, H, Cin); timesteps (B,) or () int; global_cond (B, D) -> (B, H, out_channels).

        films: the FiLM projections of every block (a tuple as this returns with x None),
        precomputed for this step; then ``timesteps`` and ``global_cond`` are unused.
        x None: return that tuple for (timesteps, global_cond), each (B, 2 * block features),
        e.g. for all inference steps at once before the sampling loop.
        """
        impl = check_conv_impl(self.conv_impl)
        block = dict(kernel_size=self.kernel_size, n_groups=self.n_groups, dtype=self.dtype,
                     conv_impl=impl, norm_impl=check_norm_impl(self.norm_impl))
        # created in call order, so names (ConditionalResidualBlock1D_i) follow that order
        blocks = [ConditionalResidualBlock1D(f, **block) for f in self.block_features()]
        if films is None:
            e = self.step_embed_dim
            cond = film_condition(nn.Dense(4 * e, dtype=self.dtype, name="Dense_0"),
                                  nn.Dense(e, dtype=self.dtype, name="Dense_1"), timesteps,
                                  global_cond, e)
            films = tuple(blk(None, cond) for blk in blocks)
        if x is None:
            return films
        self.check_inputs(x.shape[1], len(films))
        step = iter(zip(blocks, films))

        def res_block(x):
            blk, film = next(step)
            return blk(x, film=film)

        x = x.astype(self.dtype)
        skips = []
        n = len(self.down_dims)
        for i, dim in enumerate(self.down_dims):
            x = res_block(res_block(x))
            skips.append(x)
            if i < n - 1:
                x = conv(impl, dim, 3, strides=2, padding=((1, 1),), dtype=self.dtype)(x)
        x = res_block(res_block(x))
        # As in Diffusion Policy, the full-resolution skip is never concatenated.
        for i in reversed(range(1, n)):
            x = jnp.concatenate([x, skips[i]], axis=-1)
            x = res_block(res_block(x))
            # named as flax auto-names nn.ConvTranspose, whichever class computes it
            x = conv_transpose(impl, self.down_dims[i - 1], 4, 2, dtype=self.dtype,
                               name=f"ConvTranspose_{n - 1 - i}")(x)
        x = Conv1dBlock(self.down_dims[0], self.kernel_size, self.n_groups, self.dtype, impl,
                        self.norm_impl)(x)
        x = conv(impl, self.out_channels, 1, dtype=self.dtype)(x)
        return x.astype(jnp.float32)
