"""``ConditionalUnet1D`` for small-batch inference on weight-streaming convolutions
(``nn/stream_conv.py``): one Pallas kernel per conv. It streams the conv's pre-tiled weights,
sums the taps (plus the residual 1x1 conv) in registers, stores one float32 partial per K split,
and the program that completes a GroupNorm unit adds the unit's partials and applies bias,
GroupNorm, Mish, FiLM and the residual; the down- and up-sampling convs end with the bias and
the resampled row layout instead.

Against ``nn/unet1d_packed.py`` (same parameters, same function): one kernel per conv instead
of a GEMM, its split-K reduction, an epilogue and (resampling) a slicing fusion, and no tap
tensor, and the skip connections are read next to the activations, not concatenated.
Activations stay in the flat row layout (``stream_conv.RowLayout``) between blocks; only the
output projection (a few output channels) is an XLA GEMM.
Built for a policy deployed at batch 1 (``FCrPConfig.unet_infer = "stream"``), but measured no
faster than the packed path there (DP3 dims, bf16: 4.8 vs 3.9 ms per chunk on an H200, 4.64
vs 4.56 on an H100 at 64 columns x 3 stages; per conv its weight stream runs 5-15 % below
XLA's GEMM and its completion tail costs more than the separate epilogue kernel it replaces;
benchmarks/README.md, "FCrP"); at batch > 1 it loses more. With
``norm_impl = "xla"`` (or group sizes that are not powers of two) the taps kernels are
followed by jnp epilogues.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from sfcrp_jax.nn.fused_norm import check_norm_impl, is_pow2
from sfcrp_jax.nn.stream_conv import (TARGET_PROGRAMS, TILE_COLS, RowLayout, counters_for,
                                      resample_epilogue, resample_spec, resampled, stream_conv,
                                      stream_epilogue, stream_resample, stream_taps,
                                      tile_weights)
from sfcrp_jax.nn.unet1d import ConditionalUnet1D
from sfcrp_jax.nn.unet1d_packed import pack_unet, repacked_inputs


def pack_stream(params, unet: ConditionalUnet1D, cols: int = TILE_COLS) -> dict:
    """``pack_unet`` with the conv blocks' weights tiled for ``stream_taps``, ``cols`` output
    channels per program (``stream_conv.tile_cols``). Run it once, outside the sampler."""
    return pack_unet(params, unet, lay=functools.partial(tile_weights, cols=cols))


def apply_stream(packed: dict, unet: ConditionalUnet1D, x: jax.Array, films,
                 programs: int = TARGET_PROGRAMS, stages: int = 2) -> jax.Array:
    """x (B, H, Cin) -> (B, H, out_channels) float32, as ``unet.apply(..., films=films)``.

    films: the FiLM projections of every block ((B, 2 C_i) each). ``unet.norm_impl``
    "pallas": one kernel per conv block (``stream_conv``: taps and epilogue; needs
    power-of-two group sizes, else as "xla"), "xla": the taps kernel then a jnp epilogue.
    programs, stages: ~programs per conv kernel, software-pipeline depth
    (``stream_conv.default_tiles``; the tiling only, the result is the same up to the order
    of float32 sums).
    """
    k, dt, impl, groups = unet.kernel_size, unet.dtype, unet.norm_impl, unet.n_groups
    film_all, offsets = repacked_inputs(unet, x, films, "apply_stream")
    pad, n, (b, h, _) = k // 2, len(unet.down_dims), x.shape
    step = iter(zip(packed["blocks"], offsets))

    widths = unet.block_features()
    fused = check_norm_impl(impl) == "pallas" and all(is_pow2(c // groups) for c in widths)
    counters = [counters_for(max(widths))]  # threaded through every fused conv

    def conv(p, a, lay, res_tap=False, **kw):
        """(next input, the conv's partials)."""
        vecs = (p["b"], p["scale"], p["gbias"])
        if fused:
            out, parts, counters[0] = stream_conv(a, p["w"], *vecs, groups, lay, counters[0],
                                                  res_tap=res_tap, out_dtype=dt,
                                                  programs=programs, stages=stages, **kw)
            return out, parts
        parts = stream_taps(a, p["w"], lay, res_tap, programs=programs, stages=stages)
        return stream_epilogue(parts, *vecs, groups, lay, out_dtype=dt, **kw), parts

    def res_block(a, lay, skip=None):
        blk, film_offset = next(step)
        c1, c2 = blk["c1"], blk["c2"]
        has_res = "res_b" in c1
        if skip is not None and not (fused and has_res):  # identity residual: [a, skip]
            a, skip = jnp.concatenate([a, skip], axis=-1), None
        kw = dict(skip=skip) if skip is not None else {}
        hid, p1 = conv(c1, a, lay, has_res, film=film_all, film_offset=film_offset, **kw)
        res, res_b = (p1, c1["res_b"]) if has_res else (a, None)
        return conv(c2, hid, lay, res=res, res_bias=res_b)[0]

    def resample(kind, p, a, lay):
        if fused:
            out, counters[0] = stream_resample(a, p["w"], p["b"], lay, kind, counters[0],
                                               out_dtype=dt, programs=programs,
                                               stages=stages)
        else:
            spec = resample_spec(kind, p["w"].shape[1], pad)
            parts = stream_taps(a, p["w"], lay, spec=spec, programs=programs, stages=stages)
            out = resample_epilogue(parts, p["b"], lay, kind, out_dtype=dt)
        return out, resampled(lay, kind)

    lay = RowLayout(b, h, pad)
    a, lay = walk_blocks(packed, n, flat_input(packed, lay, x, dt), lay, res_block, resample)
    a, _ = conv(packed["final"], a, lay)
    return project_out(packed, lay, a, h)


def flat_input(packed: dict, lay: RowLayout, x: jax.Array, dtype) -> jax.Array:
    """x (B, H, Cin) -> the first conv's input (lay.rows, Cin') in ``dtype``: the flat row
    layout, input channels zero-padded to the packed weights' Cin'."""
    cin_w = packed["blocks"][0]["c1"]["w"].shape[2]
    return lay.to_flat(jnp.pad(x, ((0, 0), (0, 0), (0, cin_w - x.shape[-1]))).astype(dtype))


def walk_blocks(packed: dict, n: int, a, lay: RowLayout, res_block, resample):
    """The UNet's conv blocks in order on the flat layout, for ``n`` levels: per down level
    two residual blocks (the second's output kept as that level's skip) and, but for the
    last, a down-sampling; two mid blocks; per up level two residual blocks (the first also
    reading the skip) and an up-sampling. res_block(a, lay, skip=None) -> a,
    resample(kind, p, a, lay) -> (a, lay). Returns (a, lay) before the final conv."""
    skips = []
    for i in range(n):
        a = res_block(res_block(a, lay), lay)
        skips.append(a)
        if i < n - 1:
            a, lay = resample("down", packed["down"][i], a, lay)
    a = res_block(res_block(a, lay), lay)
    for j, i in enumerate(reversed(range(1, n))):
        a = res_block(res_block(a, lay, skips[i]), lay)
        a, lay = resample("up", packed["up"][j], a, lay)
    return a, lay


def project_out(packed: dict, lay: RowLayout, a: jax.Array, h: int) -> jax.Array:
    """The final conv's flat rows (lay.rows, C) -> (B, H, out_channels) float32 through the
    output projection (an XLA GEMM, a few output channels)."""
    pad = lay.pad
    seqs = lay.to_padded(a)[:, pad:pad + h]
    out = packed["out"]
    y = jax.lax.dot_general(seqs, out["w"], (((2,), (0,)), ((), ())),
                            preferred_element_type=jnp.float32)
    return y + out["b"]
