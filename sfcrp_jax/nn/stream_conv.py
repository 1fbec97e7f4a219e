"""Weight-streaming convolution for the UNet at small batch (``nn/unet1d_stream.py``): one
Pallas kernel computes a conv block's K shifted taps (and its residual 1x1 conv) straight from
the padded activations, and one epilogue kernel sums them, normalises and writes the next
padded input.

Why: at batch 1 a conv is a read of its weights (a 2048 -> 2048, K = 5 conv: 42 MB in bf16
against 16 rows of activations). XLA runs the packed path's GEMM (``nn/unet1d_packed.py``) as
a split-K Triton GEMM plus a reduction kernel and stores a tap tensor T times the output; here
each program streams one contiguous slab of pre-tiled weights, sums its taps' products in
registers and writes one float32 partial of the conv output per K split, which the epilogue
adds up (no reduction kernel, no tap tensor, deterministic).

Layout ("flat"): the activations of B sequences of length L, zero-padded by p = K // 2 each
side, are rows b * (L + 2p) + r of one (R, C) array, with zero slack rows after the last
sequence so that every program reads ``rows`` (a power of two >= 16: Triton's dot) rows at
each shift in bounds (``flat_rows``). Output row r of a stride-1 conv is
sum_k a[r + k] @ W[k]; rows r = b * (L + 2p) + l, l < L, are sequence b's outputs, the others
are never read.

``stream_taps`` lowers for CUDA to a Triton kernel (``fused_norm.run_pallas``) and runs in
Pallas' interpreter elsewhere (tests); ``stream_epilogue`` has a jnp twin for group sizes that
are not a power of two.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from sfcrp_jax.nn.conv_epilogue import pow2_chunks
from sfcrp_jax.nn.fused_norm import EPS, group_norm_mish_jnp, is_pow2, mish, run_pallas

MIN_DOT = 16  # Triton's smallest dot operand side


def next_pow2(n: int) -> int:
    return 1 << max(n - 1, 0).bit_length()


@dataclasses.dataclass(frozen=True)
class RowLayout:
    """Rows of B padded sequences of length L in the flat layout (see the module doc)."""

    batch: int
    length: int
    pad: int

    @property
    def seq(self) -> int:  # rows per padded sequence
        return self.length + 2 * self.pad

    @property
    def out_rows(self) -> int:  # rows a conv computes (a power of two, >= 16)
        return next_pow2(max(MIN_DOT, self.batch * self.seq - 2 * self.pad))

    @property
    def rows(self) -> int:  # rows of the flat array: every shifted read in bounds
        return max(self.batch * self.seq, self.out_rows + 2 * self.pad)

    def to_flat(self, x: jax.Array) -> jax.Array:
        """(B, L, C) -> (rows, C): zero-padded sequences, then zero slack rows."""
        xp = jnp.pad(x, ((0, 0), (self.pad, self.pad), (0, 0))).reshape(-1, x.shape[-1])
        return jnp.pad(xp, ((0, self.rows - xp.shape[0]), (0, 0)))

    def to_padded(self, a: jax.Array) -> jax.Array:
        """(rows, C) -> (B, L + 2p, C)."""
        return a[:self.batch * self.seq].reshape(self.batch, self.seq, a.shape[-1])


@dataclasses.dataclass(frozen=True)
class Tiles:
    """How ``stream_taps`` splits one conv: ``split`` K slices of Cin / split input channels,
    read ``bk`` at a time (a software-pipelined loop of ``stages``), times Cout / bn output
    tiles, one program each; ``warps`` per program."""

    split: int
    bk: int
    warps: int = 4
    stages: int = 3


TARGET_PROGRAMS = 256  # ~2 per SM of an H100 (132 SMs): enough weight bytes in flight


def tile_cols(cout: int) -> int:
    """Output channels per program (the weights' tiling, fixed when they are packed)."""
    return min(cout, 32)


def default_tiles(cin: int, cout: int) -> Tiles:
    """A split of Cin giving ~TARGET_PROGRAMS programs, at most 8 partials for the
    epilogue to add, and >= 16 channels per read."""
    n_tiles = cout // tile_cols(cout)
    split = min(8, max(1, cin // MIN_DOT), next_pow2(-(-TARGET_PROGRAMS // n_tiles)))
    return Tiles(split=split, bk=min(64, cin // split))


def tile_weights(kernels, dtype, bn: int | None = None) -> jax.Array:
    """Kernels (K_i, Cin, Cout) (a conv's taps, then a residual 1x1 conv) -> (Cout / bn, Cin',
    T, bn) in ``dtype`` (bn: ``tile_cols`` unless given): each program's slab of weights is
    contiguous. Cin' = Cin when it is
    a power of two >= 16, else the next one (zero rows: the first block's few input channels,
    which ``unet1d_stream`` pads with zeros too)."""
    w = jnp.concatenate(kernels, axis=0)  # (T, Cin, Cout)
    t, cin, cout = w.shape
    w = jnp.pad(w, ((0, 0), (0, max(MIN_DOT, next_pow2(cin)) - cin), (0, 0)))
    cin = w.shape[1]
    bn = bn or tile_cols(cout)
    if cout % bn:
        raise ValueError(f"tile_weights: {cout} output channels in tiles of {bn}")
    return jnp.transpose(w.reshape(t, cin, cout // bn, bn), (2, 1, 0, 3)).astype(dtype)


def _taps_kernel(a_ref, w_ref, o_ref, *, shifts, slots, rows, per_split, bk):
    from jax.experimental import pallas as pl

    s0 = pl.program_id(1) * per_split
    n_slots = o_ref.shape[2]

    def body(i, accs):
        c0 = s0 + i * bk
        accs = list(accs)
        for t, (shift, slot) in enumerate(zip(shifts, slots)):
            a = a_ref[pl.ds(shift, rows), pl.ds(c0, bk)]
            accs[slot] += jnp.dot(a, w_ref[0, pl.ds(c0, bk), t, :],
                                  preferred_element_type=jnp.float32)
        return tuple(accs)

    init = tuple(jnp.zeros((rows, o_ref.shape[-1]), jnp.float32) for _ in range(n_slots))
    accs = jax.lax.fori_loop(0, per_split // bk, body, init)
    for slot in range(n_slots):
        o_ref[0, :, slot, :] = accs[slot]


def stream_taps(a, w, layout: RowLayout, res_tap: bool = False,
                tiles: Tiles | None = None) -> jax.Array:
    """Partial conv outputs (split, out_rows, 1 + res_tap, Cout) float32: summed over the
    first axis, [:, :, 0] is sum_k a[r + k] @ W[k] (the conv, no bias) and [:, :, 1] (with
    ``res_tap``) a[r + p] @ W[K], the residual 1x1 conv of the same input.

    a (layout.rows, Cin) in the compute dtype; w (Cout / bn, Cin, T, bn) from
    ``tile_weights`` (T = K + res_tap taps).
    """
    from jax.experimental import pallas as pl

    n_tiles, cin, t, bn = w.shape
    if a.shape != (layout.rows, cin):
        raise ValueError(f"stream_taps: activations {a.shape}, expected {(layout.rows, cin)} "
                         f"for {layout} and the weights' {cin} input channels")
    k = t - res_tap
    if k != 2 * layout.pad + 1:
        raise ValueError(f"stream_taps: {k} taps for padding {layout.pad}")
    tiles = tiles or default_tiles(cin, n_tiles * bn)
    per_split = cin // tiles.split
    if cin % tiles.split or per_split % tiles.bk or not is_pow2(tiles.bk) or tiles.bk < MIN_DOT:
        raise ValueError(f"stream_taps: {tiles} does not tile {cin} input channels")
    shifts = tuple(range(k)) + ((layout.pad,) if res_tap else ())
    slots = (0,) * k + ((1,) if res_tap else ())
    rows = layout.out_rows
    kernel = functools.partial(_taps_kernel, shifts=shifts, slots=slots, rows=rows,
                               per_split=per_split, bk=tiles.bk)
    call = functools.partial(
        pl.pallas_call, kernel, grid=(n_tiles, tiles.split),
        out_shape=jax.ShapeDtypeStruct((tiles.split, rows, 1 + res_tap, n_tiles * bn),
                                       jnp.float32),
        in_specs=[pl.BlockSpec(a.shape, lambda j, s: (0, 0)),
                  pl.BlockSpec((1, cin, t, bn), lambda j, s: (j, 0, 0, 0))],
        out_specs=pl.BlockSpec((1, rows, 1 + res_tap, bn), lambda j, s: (s, 0, 0, j)))
    return run_pallas(call, a, w, warps=tiles.warps, stages=tiles.stages)


def _film(film, offset, c, b):
    if film is None:
        return jnp.ones((b, 1, c), jnp.float32), jnp.zeros((b, 1, c), jnp.float32)
    f = film[:, None, offset:offset + 2 * c].astype(jnp.float32)
    return f[..., :c], f[..., c:]


def _epilogue_jnp(parts, bias, scale, gbias, groups, layout, film, film_offset, res,
                  res_bias, out_dtype):
    b, length, pad, c = layout.batch, layout.length, layout.pad, parts.shape[-1]

    def seqs(p_sum, row0):  # (B, L, C) rows b * seq + row0 + l of a flat (., C) array
        rows = jnp.pad(p_sum, ((0, max(0, b * layout.seq - p_sum.shape[0])), (0, 0)))
        return rows[:b * layout.seq].reshape(b, layout.seq, c)[:, row0:row0 + length]

    total = parts.sum(0)
    y = seqs(total[:, 0], 0) + bias
    mul, add = _film(film, film_offset, c, b)
    h = group_norm_mish_jnp(y, scale.reshape(1, c), gbias.reshape(1, c), groups, mul, add)
    if res is not None:
        h = h + (seqs(res.sum(0)[:, 1], 0) if res.ndim == 4
                 else seqs(res, pad).astype(jnp.float32))
    if res_bias is not None:
        h = h + res_bias
    return layout.to_flat(h.astype(out_dtype))


def _epilogue_kernel(*refs, layout: RowLayout, channels: int, film_offset, res_kind,
                     res_bias: bool):
    from jax.experimental import pallas as pl

    refs = list(refs)
    p_ref, b_ref, s_ref, g_ref = refs[:4]
    f_ref = refs.pop(4) if film_offset is not None else None
    r_ref = refs.pop(4) if res_kind is not None else None
    rb_ref = refs.pop(4) if res_bias else None
    o_ref = refs[4]
    cg, pad, length, seq = o_ref.shape[-1], layout.pad, layout.length, layout.seq
    chunks = pow2_chunks(length)
    zero_rows = []  # (start, count): borders of every sequence, then the slack rows
    for i in range(layout.batch):
        row0 = i * seq
        ys = [jnp.sum(p_ref[:, pl.ds(row0 + st, sz), 0, :], axis=0) + b_ref[...]
              for st, sz in chunks]
        mean = sum(jnp.sum(y) for y in ys) / (length * cg)
        var = jnp.maximum(sum(jnp.sum(y * y) for y in ys) / (length * cg) - mean * mean, 0.0)
        rstd = jax.lax.rsqrt(var + EPS)
        if f_ref is not None:
            c0 = film_offset + pl.program_id(0) * cg
            mul = f_ref[pl.ds(i, 1), pl.ds(c0, cg)].astype(jnp.float32)
            add = f_ref[pl.ds(i, 1), pl.ds(c0 + channels, cg)].astype(jnp.float32)
        for (st, sz), y in zip(chunks, ys):
            h = mish((y - mean) * rstd * s_ref[...] + g_ref[...])
            if f_ref is not None:
                h = h * mul + add
            if res_kind == "act":  # the block input: same rows, shifted by the padding
                h = h + r_ref[pl.ds(row0 + pad + st, sz), :].astype(jnp.float32)
            elif res_kind == "parts":  # a residual 1x1 conv's partials
                h = h + jnp.sum(r_ref[:, pl.ds(row0 + st, sz), 1, :], axis=0)
            if rb_ref is not None:
                h = h + rb_ref[...]
            o_ref[pl.ds(row0 + pad + st, sz), :] = h.astype(o_ref.dtype)
        zero_rows += [(row0, pad), (row0 + pad + length, pad)]
    zero_rows.append((layout.batch * seq, layout.rows - layout.batch * seq))
    for start, count in zero_rows:
        for st, sz in pow2_chunks(count):
            o_ref[pl.ds(start + st, sz), :] = jnp.zeros((sz, cg), o_ref.dtype)


def stream_epilogue(impl: str, parts, bias, scale, gbias, groups: int, layout: RowLayout,
                    film=None, film_offset: int = 0, res=None, res_bias=None,
                    out_dtype=jnp.float32) -> jax.Array:
    """The next conv's input (layout.rows, C) in ``out_dtype``: sequence rows
    mish(GroupNorm(conv + bias)) * mul + add + residual, zero border and slack rows.

    parts (S, out_rows, slots, C) float32 from ``stream_taps`` (the conv is slot 0); bias,
    scale, gbias (C,) float32; film (B, F) or None: several blocks' FiLM projections side by
    side, this block's mul = film[:, film_offset:+C], add the next C columns; res None, the
    block input (layout.rows, C) (identity residual) or another conv's partials (slot 1: its
    residual 1x1 conv); res_bias (C,) or None. impl "pallas": one program per group (needs a
    power-of-two C / groups); "xla": jnp.
    """
    c = parts.shape[-1]
    if c % groups:
        raise ValueError(f"stream_epilogue: {c} channels not divisible by {groups} groups")
    if film is not None and film.shape[1] < film_offset + 2 * c:
        raise ValueError(f"stream_epilogue: FiLM width {film.shape[1]} < offset "
                         f"{film_offset} + 2 x {c} channels")
    if impl != "pallas" or not is_pow2(c // groups):
        return _epilogue_jnp(parts, bias, scale, gbias, groups, layout, film, film_offset,
                             res, res_bias, out_dtype)
    from jax.experimental import pallas as pl

    cg = c // groups
    chan = pl.BlockSpec((1, cg), lambda g: (0, g))
    args = [parts, bias.reshape(1, c), scale.reshape(1, c), gbias.reshape(1, c)]
    specs = [pl.BlockSpec(parts.shape[:3] + (cg,), lambda g: (0, 0, 0, g)), chan, chan, chan]
    if film is not None:
        args.append(film)
        specs.append(pl.BlockSpec(film.shape, lambda g: (0, 0)))
    res_kind = None if res is None else ("parts" if res.ndim == 4 else "act")
    if res is not None:
        args.append(res)
        specs.append(pl.BlockSpec(res.shape[:-1] + (cg,),
                                  lambda g: (0,) * (res.ndim - 1) + (g,)))
    if res_bias is not None:
        args.append(res_bias.reshape(1, c))
        specs.append(chan)
    kernel = functools.partial(
        _epilogue_kernel, layout=layout, channels=c,
        film_offset=None if film is None else film_offset, res_kind=res_kind,
        res_bias=res_bias is not None)
    call = functools.partial(
        pl.pallas_call, kernel, grid=(groups,), in_specs=specs,
        out_shape=jax.ShapeDtypeStruct((layout.rows, c), out_dtype),
        out_specs=pl.BlockSpec((layout.rows, cg), lambda g: (0, g)))
    return run_pallas(call, *args)
