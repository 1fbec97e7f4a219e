"""GroupNorm -> Mish -> (x * mul + add) as one kernel (Pallas), for the UNet1D's conv blocks.

Why: at batch 1 the UNet's time outside its weight-bound matmuls is many tiny kernels; XLA
runs a GroupNorm as a statistics reduction plus an elementwise pass, and each of the 25 norms
runs 10 times per action chunk. ``norm_impl="pallas"`` computes one group of one sequence per
program: statistics, normalisation, affine, Mish and the FiLM / residual epilogue in one pass.

``group_norm_mish`` is the function both impls share: ``"xla"`` is plain jnp (flax
``nn.GroupNorm`` numerics: float32 statistics, E[x^2] - E[x]^2 clipped at 0, epsilon 1e-6);
``"pallas"`` the kernel: lowered for CUDA it is a Triton kernel (asked for explicitly: Pallas'
default GPU backend is Mosaic GPU, which rejects these small blocks), for any other platform
Pallas' interpreter runs it. The choice is made per lowering platform
(``lax.platform_dependent``), so a function lowered for CUDA on a CPU-only machine
(``jax.export``) carries the Triton kernel; the tests check that lowering there.
The kernel needs power-of-two block sizes (L and C / groups); other shapes use the jnp path.
"""
from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

NORM_IMPLS = ("xla", "pallas")
EPS = 1e-6  # flax nn.GroupNorm's default


def check_norm_impl(impl: str) -> str:
    """``impl`` if it is one of ``NORM_IMPLS``, else a ValueError naming the config field."""
    if impl not in NORM_IMPLS:
        raise ValueError(f"infer.norm_impl={impl!r}: expected one of {NORM_IMPLS}")
    return impl


def mish(h: jax.Array) -> jax.Array:
    """Mish, h * tanh(softplus(h)); softplus written out (max + log(1 + exp(-|h|))) so the
    Triton lowering of the Pallas kernel needs no log1p."""
    return h * jnp.tanh(jnp.maximum(h, 0.0) + jnp.log(1.0 + jnp.exp(-jnp.abs(h))))


def group_norm_mish_jnp(y, scale, bias, groups, mul, add):
    """The jnp path: y (B, L, C), scale/bias (1, C), mul (B, 1, C), add (B, 1 or L, C)."""
    b, length, c = y.shape
    g = y.astype(jnp.float32).reshape(b, length, groups, c // groups)
    mean = jnp.mean(g, axis=(1, 3), keepdims=True)
    var = jnp.maximum(jnp.mean(g * g, axis=(1, 3), keepdims=True) - mean * mean, 0.0)
    h = ((g - mean) * jax.lax.rsqrt(var + EPS)).reshape(b, length, c) * scale + bias
    return mish(h) * mul + add


def _kernel(y_ref, s_ref, b_ref, m_ref, a_ref, o_ref):
    y = y_ref[...].astype(jnp.float32)  # (L, C / groups): one group of one sequence
    mean = jnp.mean(y)
    var = jnp.maximum(jnp.mean(y * y) - mean * mean, 0.0)
    h = (y - mean) * jax.lax.rsqrt(var + EPS) * s_ref[...] + b_ref[...]
    o_ref[...] = (mish(h) * m_ref[...] + a_ref[...]).astype(o_ref.dtype)


def sm_count(fallback: int) -> int:
    """The first GPU's SM count; ``fallback`` without a GPU (or one that does not say)."""
    d = jax.devices()[0]
    return int(getattr(d, "core_count", 0) or fallback) if d.platform == "gpu" else fallback


def run_pallas(call, *args, warps: int = 4, stages: int = 1, interpret_call=None):
    """``call(**kw)(*args)`` for a ``functools.partial`` of ``pl.pallas_call``: lowered for
    CUDA with Triton compiler params (``warps`` per program, ``stages`` of software
    pipelining), for any other platform in Pallas' interpreter (``interpret_call`` instead
    where given: a kernel using Triton-only primitives)."""
    from jax.experimental.pallas import triton as pltriton

    triton = call(compiler_params=pltriton.CompilerParams(num_warps=warps,
                                                          num_stages=stages))
    default = (interpret_call or call)(interpret=True)
    return jax.lax.platform_dependent(*args, cuda=triton, default=default)


def _pallas_one(y, scale, bias, mul, add, groups: int):
    """One sequence: y (L, C), scale/bias/mul (1, C), add (1 or L, C) -> (L, C) float32."""
    from jax.experimental import pallas as pl

    length, c = y.shape
    cg = c // groups
    col = lambda i: (0, i)  # noqa: E731  (block i = channels of group i)
    call = functools.partial(
        pl.pallas_call, _kernel, out_shape=jax.ShapeDtypeStruct((length, c), jnp.float32),
        grid=(groups,),
        in_specs=[pl.BlockSpec((length, cg), col), pl.BlockSpec((1, cg), col),
                  pl.BlockSpec((1, cg), col), pl.BlockSpec((1, cg), col),
                  pl.BlockSpec((add.shape[0], cg), col)],
        out_specs=pl.BlockSpec((length, cg), col))
    return run_pallas(call, y, scale, bias, mul, add)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _fused(y, scale, bias, mul, add, groups: int):
    """The Pallas forward over a batch; the backward is the jnp path's (Pallas kernels have
    no transpose rule), so ``norm_impl="pallas"`` trains too."""
    one = functools.partial(_pallas_one, groups=groups)
    return jax.vmap(one, in_axes=(0, None, None, 0, 0))(y, scale, bias, mul, add)


def _fused_fwd(y, scale, bias, mul, add, groups):
    return _fused(y, scale, bias, mul, add, groups), (y, scale, bias, mul, add)


def _fused_bwd(groups, res, g):
    y, scale, bias, mul, add = res
    _, vjp = jax.vjp(lambda *a: group_norm_mish_jnp(*a[:3], groups, *a[3:]),
                     y, scale, bias, mul, add)
    return vjp(g)


_fused.defvjp(_fused_fwd, _fused_bwd)


def is_pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def group_norm_mish(impl: str, y, scale, bias, groups: int, mul=None, add=None) -> jax.Array:
    """mish(GroupNorm(y)) * mul + add, float32.

    y (B, L, C); scale, bias (C,) the norm's affine; mul (B, C) per-channel factor or None
    (1); add (B, C) per-channel or (B, L, C) (a residual) or None (0).
    """
    b, length, c = y.shape
    if c % groups:
        raise ValueError(f"group_norm_mish: {c} channels not divisible by {groups} groups")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    mul = jnp.ones((b, 1, c), jnp.float32) if mul is None else f32(mul).reshape(b, 1, c)
    add = jnp.zeros((b, 1, c), jnp.float32) if add is None else f32(add)
    add = add.reshape(b, 1, c) if add.ndim == 2 else add
    scale, bias = f32(scale).reshape(1, c), f32(bias).reshape(1, c)
    if check_norm_impl(impl) == "xla" or not (is_pow2(length) and is_pow2(c // groups)):
        return group_norm_mish_jnp(y, scale, bias, groups, mul, add)
    return _fused(y, scale, bias, mul, add, groups)


class GroupNormMish(nn.Module):
    """``group_norm_mish`` with flax ``nn.GroupNorm``'s parameters (``scale`` ones, ``bias``
    zeros, (C,) float32), so a module holding it as ``GroupNorm_0`` keeps its param tree."""

    num_groups: int
    impl: str = "xla"

    @nn.compact
    def __call__(self, y, mul=None, add=None):
        c = y.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        return group_norm_mish(self.impl, y, scale, bias, self.num_groups, mul, add)
