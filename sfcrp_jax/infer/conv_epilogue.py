"""The epilogue of one UNet conv block on the packed inference path (``infer/unet_packed.py``):
sum of the shifted tap products -> + bias -> GroupNorm -> Mish -> * mul + add (FiLM)
-> + residual, stored zero-padded for the next convolution. One kernel (Pallas) per call.

Layout: a stride-1 convolution with K taps and padding p = K // 2 on a sequence kept
zero-padded, x (B, L + 2p, Cin), is one GEMM with the packed kernel (Cin, T * Cout) (the K taps
side by side, then an optional residual 1x1 conv): ``taps`` (B, L + 2p, T, Cout), and output
row l is sum_k taps[l + k, k]. A GEMM split over K gives S partial tap tensors
(S, B, L + 2p, T, Cout) instead; the epilogue adds them (so no separate reduction kernel).
Every slice the epilogue reads or writes is static and in bounds, which is why activations
stay padded between blocks.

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

from sfcrp_jax.nn.fused_norm import (EPS, check_norm_impl, group_norm_mish_jnp, is_pow2, mish,
                                     run_pallas)


def film_mul_add(film, offset: int, c: int):
    """The FiLM (mul, add) of a block from the concatenated projections, (B, 1, C) float32."""
    if film is None:
        return jnp.ones((1, 1, c), jnp.float32), jnp.zeros((1, 1, c), jnp.float32)
    f = film[:, None, offset:offset + 2 * c].astype(jnp.float32)
    return f[..., :c], f[..., c:]


def unsplit(t: jax.Array) -> jax.Array:
    """Tap tensors (B, Lp, T, C), or S split-K partials of one (S, B, Lp, T, C) -> their sum
    (B, Lp, T, C) in float32."""
    return t.astype(jnp.float32).sum(0) if t.ndim == 5 else t.astype(jnp.float32)


def _epilogue_jnp(taps, n_taps, bias, scale, gbias, groups, pad, film, film_offset, res,
                  res_tap, res_bias, out_dtype, warps):
    del warps
    taps, res = unsplit(taps), None if res is None else unsplit(res)
    length, c = taps.shape[1] - 2 * pad, taps.shape[-1]
    y = sum(taps[:, k:k + length, k] for k in range(n_taps)) + bias  # float32 (unsplit)
    mul, add = film_mul_add(film, film_offset, c)
    h = group_norm_mish_jnp(y, scale.reshape(1, c), gbias.reshape(1, c), groups, mul, add)
    if res is not None:
        h = h + res[:, pad:pad + length, res_tap]
    if res_bias is not None:
        h = h + res_bias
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


def _kernel(*refs, n_taps: int, length: int, pad: int, channels: int,
            film_offset: int | None, res_tap: int | None, res_bias: bool):
    from jax.experimental import pallas as pl

    refs = list(refs)
    t_ref, b_ref, s_ref, g_ref = refs[:4]
    f_ref = refs.pop(4) if film_offset is not None else None
    r_ref = refs.pop(4) if res_tap is not None else None
    rb_ref = refs.pop(4) if res_bias else None
    o_ref = refs[4]
    cg = o_ref.shape[-1]

    def rows(ref, start, size, tap):  # summed over the split-K partials of a 5-D ref
        if len(ref.shape) == 4:
            return ref[0, pl.ds(start, size), tap, :].astype(jnp.float32)
        return sum(ref[s, 0, pl.ds(start, size), tap, :].astype(jnp.float32)
                   for s in range(ref.shape[0]))

    def conv_rows(start, size):  # (size, C / groups) rows of one group of one sequence
        y = rows(t_ref, start, size, 0)
        for k in range(1, n_taps):
            y = y + rows(t_ref, start + k, size, k)
        return y + b_ref[...]

    chunks = pow2_chunks(length)
    ys = [conv_rows(*c) for c in chunks]
    mean = sum(jnp.sum(y) for y in ys) / (length * cg)
    var = jnp.maximum(sum(jnp.sum(y * y) for y in ys) / (length * cg) - mean * mean, 0.0)
    rstd = jax.lax.rsqrt(var + EPS)
    if f_ref is not None:  # this group's FiLM scale and bias in the concatenated projections
        c0 = film_offset + pl.program_id(1) * cg
        mul = f_ref[:, pl.ds(c0, cg)].astype(jnp.float32)
        add = f_ref[:, pl.ds(c0 + channels, cg)].astype(jnp.float32)
    for (start, size), y in zip(chunks, ys):
        h = mish((y - mean) * rstd * s_ref[...] + g_ref[...])
        if f_ref is not None:
            h = h * mul + add
        if r_ref is not None:
            h = h + rows(r_ref, pad + start, size, res_tap)
        if rb_ref is not None:
            h = h + rb_ref[...]
        o_ref[0, pl.ds(pad + start, size), :] = h.astype(o_ref.dtype)
    zero = jnp.zeros((cg,), o_ref.dtype)
    for r in range(pad):  # the zero border rows, one at a time (pad need not be a power of 2)
        o_ref[0, r, :] = zero
        o_ref[0, pad + length + r, :] = zero


def _group_spec(t, cg: int):
    """The BlockSpec of sequence i, group g (cg channels) of a tap tensor (B, Lp, T, C) or of
    its split-K partials (S, B, Lp, T, C) (every partial: the kernel adds them)."""
    from jax.experimental import pallas as pl

    *lead, lp, t_, _ = t.shape
    if len(lead) == 2:
        return pl.BlockSpec((lead[0], 1, lp, t_, cg), lambda i, g: (0, i, 0, 0, g))
    return pl.BlockSpec((1, lp, t_, cg), lambda i, g: (i, 0, 0, g))


def _epilogue_pallas(taps, n_taps, bias, scale, gbias, groups, pad, film, film_offset, res,
                     res_tap, res_bias, out_dtype, warps):
    from jax.experimental import pallas as pl

    *_, b, lp, t, c = taps.shape
    cg = c // groups
    chan = pl.BlockSpec((1, cg), lambda i, g: (0, g))
    args = [taps, bias.reshape(1, c), scale.reshape(1, c), gbias.reshape(1, c)]
    specs = [_group_spec(taps, cg), chan, chan, chan]
    if film is not None:  # the whole row of sequence i; the kernel slices its group
        args.append(film)
        specs.append(pl.BlockSpec((1, film.shape[1]), lambda i, g: (i, 0)))
    if res is not None:
        args.append(res)
        specs.append(_group_spec(res, cg))
    if res_bias is not None:
        args.append(res_bias.reshape(1, c))
        specs.append(chan)
    kernel = functools.partial(
        _kernel, n_taps=n_taps, length=lp - 2 * pad, pad=pad, channels=c,
        film_offset=None if film is None else film_offset,
        res_tap=None if res is None else res_tap, res_bias=res_bias is not None)
    call = functools.partial(
        pl.pallas_call, kernel, out_shape=jax.ShapeDtypeStruct((b, lp, c), out_dtype),
        grid=(b, groups), in_specs=specs,
        out_specs=pl.BlockSpec((1, lp, cg), lambda i, g: (i, 0, g)))
    return run_pallas(call, *args, warps=warps)


def conv_block_epilogue(impl: str, taps, n_taps: int, bias, scale, gbias, groups: int,
                        pad: int, film=None, film_offset: int = 0, res=None, res_tap: int = 0,
                        res_bias=None, out_dtype=jnp.float32, warps: int = 8) -> jax.Array:
    """(B, L + 2 pad, C) in ``out_dtype``, rows [pad, pad + L) =
    mish(GroupNorm(sum_k taps[:, k:k + L, k] + bias)) * mul + add + res[:, pad:pad + L, res_tap]
    + res_bias, the other rows zero.

    taps (B, L + 2 pad, T, C) float32 or bfloat16 (T >= n_taps; summed in float32), or the
    split-K partials of one, (S, B, L + 2 pad, T, C), which are added first; bias,
    scale, gbias (C,) float32 (the conv bias and the norm's affine); film (B, F) or None
    (mul 1, add 0): FiLM projections of several blocks side by side, this block's
    mul = film[:, film_offset:film_offset + C] and add the next C columns (so one array per
    step feeds every block, no per-block slices); res (B, L + 2 pad, Tr, C) or None (a
    padded sequence or another GEMM's taps or partials); res_bias (C,) float32 or None.
    warps: Triton warps per program of the Pallas kernel (one program per (sequence, group)).
    """
    c = taps.shape[-1]
    if taps.ndim not in (4, 5) or (res is not None and res.ndim not in (4, 5)):
        raise ValueError(f"conv_block_epilogue: taps {taps.shape} / res "
                         f"{None if res is None else res.shape}: expected (B, Lp, T, C) or "
                         "split-K partials (S, B, Lp, T, C)")
    if c % groups:
        raise ValueError(f"conv_block_epilogue: {c} channels not divisible by {groups} groups")
    if film is not None and film.shape[1] < film_offset + 2 * c:
        raise ValueError(f"conv_block_epilogue: FiLM width {film.shape[1]} < offset "
                         f"{film_offset} + 2 x {c} channels")
    fn = _epilogue_jnp
    if check_norm_impl(impl) == "pallas" and is_pow2(c // groups):
        fn = _epilogue_pallas
    return fn(taps, n_taps, bias, scale, gbias, groups, pad, film, film_offset, res, res_tap,
              res_bias, out_dtype, warps)
