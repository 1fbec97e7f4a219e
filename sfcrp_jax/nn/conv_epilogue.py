"""The epilogue of one UNet conv block on the packed inference path (``nn/unet1d_packed.py``):
sum of the shifted tap products -> + bias -> GroupNorm -> Mish -> * mul + add (FiLM)
-> + residual, stored zero-padded for the next convolution. One kernel (Pallas) per call.

Layout: a stride-1 convolution with K taps and padding p = K // 2 on a sequence kept
zero-padded, x (B, L + 2p, Cin), is one GEMM with the packed kernel (Cin, T * Cout) (the K taps
side by side, then an optional residual 1x1 conv): ``taps`` (B, L + 2p, T, Cout), and output
row l is sum_k taps[l + k, k]. Every slice the epilogue reads or writes is static and in
bounds, which is why activations stay padded between blocks.

``impl`` "xla": jnp (XLA fuses it into a statistics pass and an elementwise pass);
"pallas": one program per (sequence, group) does all of it; lowered for CUDA it is a Triton
kernel, elsewhere Pallas' interpreter runs it (as ``nn/fused_norm.py``). Triton arrays have
power-of-two shapes: the kernel reads any L as power-of-two row chunks (48 = 32 + 16); it needs
a power-of-two C / groups, other group sizes take the jnp path.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from sfcrp_jax.nn.fused_norm import EPS, check_norm_impl, group_norm_mish_jnp, mish


def _pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def _epilogue_jnp(taps, n_taps, bias, scale, gbias, groups, pad, mul, add, res, res_tap,
                  res_bias, out_dtype):
    length = taps.shape[1] - 2 * pad
    y = sum(taps[:, k:k + length, k] for k in range(n_taps)) + bias
    h = group_norm_mish_jnp(y, scale, gbias, groups, mul[:, None], add[:, None])
    if res is not None:
        h = h + res[:, pad:pad + length, res_tap].astype(jnp.float32) + res_bias
    return jnp.pad(h.astype(out_dtype), ((0, 0), (pad, pad), (0, 0)))


def pow2_chunks(n: int) -> list[tuple[int, int]]:
    """(start, size) row chunks of power-of-two sizes covering [0, n), largest first: Triton
    arrays must have power-of-two shapes, so a length like 48 is read as 32 + 16 rows."""
    out, start = [], 0
    for bit in reversed(range(n.bit_length())):
        if n >> bit & 1:
            out.append((start, 1 << bit))
            start += 1 << bit
    return out


def _kernel(*refs, n_taps: int, length: int, pad: int, res_tap: int | None):
    if res_tap is None:
        t_ref, b_ref, s_ref, g_ref, m_ref, a_ref, o_ref = refs
    else:
        t_ref, b_ref, s_ref, g_ref, m_ref, a_ref, r_ref, rb_ref, o_ref = refs
    from jax.experimental import pallas as pl

    def conv_rows(start, size):  # (size, C / groups) rows of one group of one sequence
        y = t_ref[0, pl.ds(start, size), 0, :]
        for k in range(1, n_taps):
            y = y + t_ref[0, pl.ds(start + k, size), k, :]
        return y + b_ref[...]

    chunks = pow2_chunks(length)
    ys = [conv_rows(*c) for c in chunks]
    mean = sum(jnp.sum(y) for y in ys) / (length * ys[0].shape[1])
    var = jnp.maximum(sum(jnp.sum(y * y) for y in ys) / (length * ys[0].shape[1])
                      - mean * mean, 0.0)
    rstd = jax.lax.rsqrt(var + EPS)
    for (start, size), y in zip(chunks, ys):
        h = (y - mean) * rstd * s_ref[...] + g_ref[...]
        h = mish(h) * m_ref[...] + a_ref[...]
        if res_tap is not None:
            h = h + (r_ref[0, pl.ds(pad + start, size), res_tap, :].astype(jnp.float32)
                     + rb_ref[...])
        o_ref[0, pl.ds(pad + start, size), :] = h.astype(o_ref.dtype)
    zero = jnp.zeros(o_ref.shape[-1:], o_ref.dtype)
    for r in range(pad):  # the zero border rows, one at a time (pad need not be a power of 2)
        o_ref[0, r, :] = zero
        o_ref[0, pad + length + r, :] = zero


def _epilogue_pallas(taps, n_taps, bias, scale, gbias, groups, pad, mul, add, res, res_tap,
                     res_bias, out_dtype):
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    b, lp, t, c = taps.shape
    cg = c // groups
    chan = pl.BlockSpec((1, cg), lambda i, g: (0, g))
    per_seq = pl.BlockSpec((1, cg), lambda i, g: (i, g))
    args = [taps, bias.reshape(1, c), scale.reshape(1, c), gbias.reshape(1, c), mul, add]
    specs = [pl.BlockSpec((1, lp, t, cg), lambda i, g: (i, 0, 0, g)), chan, chan, chan,
             per_seq, per_seq]
    if res is not None:
        args += [res, res_bias.reshape(1, c)]
        specs += [pl.BlockSpec((1, lp, res.shape[2], cg), lambda i, g: (i, 0, 0, g)), chan]
    kernel = functools.partial(_kernel, n_taps=n_taps, length=lp - 2 * pad, pad=pad,
                               res_tap=None if res is None else res_tap)
    call = functools.partial(
        pl.pallas_call, kernel, out_shape=jax.ShapeDtypeStruct((b, lp, c), out_dtype),
        grid=(b, groups), in_specs=specs,
        out_specs=pl.BlockSpec((1, lp, cg), lambda i, g: (i, 0, g)))
    triton = call(compiler_params=pltriton.CompilerParams(num_warps=4, num_stages=1))
    return jax.lax.platform_dependent(*args, cuda=triton, default=call(interpret=True))


def conv_block_epilogue(impl: str, taps, n_taps: int, bias, scale, gbias, groups: int,
                        pad: int, mul=None, add=None, res=None, res_tap: int = 0,
                        res_bias=None, out_dtype=jnp.float32) -> jax.Array:
    """(B, L + 2 pad, C) in ``out_dtype``, rows [pad, pad + L) =
    mish(GroupNorm(sum_k taps[:, k:k + L, k] + bias)) * mul + add + res[:, pad:pad + L, res_tap]
    + res_bias, the other rows zero.

    taps (B, L + 2 pad, T, C) float32 (T >= n_taps); bias, scale, gbias (C,) (the conv bias and
    the norm's affine); mul, add (B, C) or None (1, 0); res (B, L + 2 pad, Tr, C) or None (a
    padded sequence or another GEMM's taps), res_bias (C,) or None (0).
    """
    b, lp, _, c = taps.shape
    if c % groups:
        raise ValueError(f"conv_block_epilogue: {c} channels not divisible by {groups} groups")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    mul = jnp.ones((b, c), jnp.float32) if mul is None else f32(mul)
    add = jnp.zeros((b, c), jnp.float32) if add is None else f32(add)
    if res is not None:
        res_bias = jnp.zeros((c,), jnp.float32) if res_bias is None else f32(res_bias)
    fn = _epilogue_jnp
    if check_norm_impl(impl) == "pallas" and _pow2(c // groups):
        fn = _epilogue_pallas
    return fn(f32(taps), n_taps, f32(bias), f32(scale), f32(gbias), groups, pad, mul, add, res,
              res_tap, res_bias, out_dtype)
