"""``ConditionalUnet1D`` for inference on packed weights: one GEMM and one fused epilogue per
conv block.

Why: at batch 1 the UNet's time outside its weight reads is ~150 small kernels per evaluation
(im2col copies, GroupNorm statistics and elementwise passes, residual convs), 10 evaluations
per action chunk. Here the sequence stays zero-padded by p = K // 2 between blocks, so a
stride-1 convolution needs no im2col copy: ``pack_unet`` lays each conv kernel (K, Cin, Cout)
out once as (Cin, K * Cout) (the taps side by side; a residual block's 1x1 conv appended as
one more "tap"), the conv is ONE GEMM of the padded input with it, and
``conv_epilogue.conv_block_epilogue`` sums the shifted taps and applies bias, GroupNorm, Mish,
FiLM and the residual in one kernel that writes the next padded input. The down- and
up-sampling convs are a GEMM plus one elementwise XLA fusion (strided / interleaved slices of
their taps). Per evaluation: one GEMM and one epilogue per conv block, ~60 kernels.

The packed weights are a different layout of the same parameters: ``pack_unet`` runs once at
deploy time (``policy.inference_params`` with ``FCrPConfig.unet_infer = "packed"``), never per
call, and ``apply_packed`` is the same function as ``ConditionalUnet1D.apply`` with
precomputed FiLM projections (tests: the whole UNet against the flax module).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sfcrp_jax.nn.conv1d import conv_transpose_padding
from sfcrp_jax.nn.conv_epilogue import conv_block_epilogue
from sfcrp_jax.nn.hopper_gemm import gemm as matmul
from sfcrp_jax.nn.unet1d import ConditionalUnet1D

BLOCK = "ConditionalResidualBlock1D_{}"


def _taps(*kernels, dtype) -> jax.Array:
    """Kernels (K_i, Cin, Cout) -> (Cin, sum K_i * Cout): every tap's (Cin, Cout) side by side."""
    w = jnp.concatenate(kernels, axis=0)  # (T, Cin, Cout)
    return jnp.transpose(w, (1, 0, 2)).reshape(w.shape[1], -1).astype(dtype)


def _f32(v) -> jax.Array:
    return jnp.asarray(v, jnp.float32)


def _conv_block(p, dtype, res=None, lay=None) -> dict:
    """A Conv1dBlock's params {Conv_0, GroupNorm_0} (+ a residual 1x1 conv) packed; the
    vectors in float32, as the epilogue computes (no cast inside the sampling loop).
    lay(kernels, dtype): the weights' layout (default: the taps side by side)."""
    kernels = [p["Conv_0"]["kernel"]] + ([res["kernel"]] if res is not None else [])
    out = dict(w=lay(kernels, dtype) if lay else _taps(*kernels, dtype=dtype),
               b=_f32(p["Conv_0"]["bias"]),
               scale=_f32(p["GroupNorm_0"]["scale"]), gbias=_f32(p["GroupNorm_0"]["bias"]))
    if res is not None:
        out["res_b"] = _f32(res["bias"])
    return out


def pack_unet(params, unet: ConditionalUnet1D, lay=None) -> dict:
    """The packed inference weights of ``unet``'s params (its ``{"params": ...}`` contents):
    conv kernels in the module's compute dtype, biases and norm affines in float32. Pure
    (jittable): run it once, outside the sampler. lay(kernels, dtype): the weight layout of
    every conv but the output projection (``nn.unet1d_stream`` tiles them); by default, and
    for the projection, the taps side by side."""
    dt = unet.dtype
    blocks = []
    for i in range(len(unet.block_features())):
        p = params[BLOCK.format(i)]
        blocks.append(dict(c1=_conv_block(p["Conv1dBlock_0"], dt, p.get("Conv_0"), lay),
                           c2=_conv_block(p["Conv1dBlock_1"], dt, lay=lay)))
    n = len(unet.down_dims)
    taps = lambda ks, dt_: _taps(*ks, dtype=dt_)  # noqa: E731

    def resample(q, lay_):
        return dict(w=(lay_ or taps)([q["kernel"]], dt), b=_f32(q["bias"]))

    return dict(blocks=blocks,
                down=[resample(params[f"Conv_{i}"], lay) for i in range(n - 1)],
                up=[resample(params[f"ConvTranspose_{i}"], lay) for i in range(n - 1)],
                final=_conv_block(params["Conv1dBlock_0"], dt, lay=lay),
                out=resample(params[f"Conv_{n - 1}"], None))


def _gemm(x, w, n_taps: int, dtype, impl: str = "xla") -> jax.Array:
    """x (B, Lp, Cin) @ w (Cin, T * Cout) -> (B, Lr, T, Cout) in ``dtype``: the compute
    dtype, as the module's convs store their outputs (accumulated in float32 either way), so
    in bf16 the tap tensor, T times the conv's output, costs half the bytes; its readers sum
    it in float32. impl: ``nn.hopper_gemm.gemm``'s ("mosaic": the small bf16 convs on the
    Hopper Mosaic GPU matmul). Lr = Lp, except for a single sequence on that kernel: its
    64-row tile, Lr = 64 (rows Lp.. zero), which the readers take as it is (every one slices
    the rows it needs), so no copy cuts it to Lp."""
    b, lp, cin = x.shape
    y = matmul(x.reshape(b * lp, cin), w, dtype, impl, tile_rows=b == 1)
    return y.reshape((b, y.shape[0] // b, n_taps, -1))


def _pad(y, pad: int, dtype) -> jax.Array:
    return jnp.pad(y.astype(dtype), ((0, 0), (pad, pad), (0, 0)))


def down_conv(p, xp, pad: int, dtype, gemm: str = "xla") -> jax.Array:
    """The down-sampling Conv(3, stride 2, padding 1) of a padded sequence xp (B, L + 2 pad,
    C) -> (B, L / 2 + 2 pad, C): out[i] = sum_j x[2i + j - 1] W[j], a GEMM plus one fusion."""
    t = _gemm(xp, p["w"], 3, dtype, gemm).astype(jnp.float32)
    lo = (xp.shape[1] - 2 * pad) // 2
    y = sum(t[:, pad - 1 + j:pad - 1 + j + 2 * lo - 1:2, j] for j in range(3)) + p["b"]
    return _pad(y, pad, dtype)


def up_conv(p, xp, pad: int, dtype, gemm: str = "xla") -> jax.Array:
    """The up-sampling ConvTranspose(4, stride 2, 'SAME') of xp (B, L + 2 pad, C) ->
    (B, 2 L + 2 pad, C): out[2i + r] = sum x[i + d] W[k], a GEMM plus one fusion."""
    kt = p["w"].shape[1] // p["b"].shape[0]
    t = _gemm(xp, p["w"], kt, dtype, gemm).astype(jnp.float32)
    length, (lo, _) = xp.shape[1] - 2 * pad, conv_transpose_padding(kt, 2, "SAME")
    phases = []
    for r in range(2):
        terms = [(kk, (r + kk - lo) // 2) for kk in range(kt) if (r + kk - lo) % 2 == 0]
        phases.append(sum(t[:, pad + d:pad + d + length, kk] for kk, d in terms))
    y = jnp.stack(phases, axis=2).reshape(xp.shape[0], 2 * length, -1) + p["b"]
    return _pad(y, pad, dtype)


def film_offsets(films) -> list[int]:
    """Where each block's FiLM (scale | bias) starts in ``concatenate(films, -1)``: one array
    per step feeds every epilogue."""
    offsets = [0]
    for f in films[:-1]:
        offsets.append(offsets[-1] + f.shape[-1])
    return offsets


def repacked_inputs(unet: ConditionalUnet1D, x, films, who: str):
    """The checks of a UNet on repacked weights (odd kernel, horizon, one FiLM per block);
    returns (every block's FiLM side by side, (B, sum 2 C_i), and ``film_offsets``)."""
    if unet.kernel_size % 2 == 0:
        raise ValueError(f"{who}: kernel_size must be odd, got {unet.kernel_size}")
    unet.check_inputs(x.shape[1], len(films))
    return jnp.concatenate(films, axis=-1), film_offsets(films)


def apply_packed(packed: dict, unet: ConditionalUnet1D, x: jax.Array, films,
                 gemm: str = "xla") -> jax.Array:
    """x (B, H, Cin) -> (B, H, out_channels) float32, as ``unet.apply(..., films=films)``.

    films: the FiLM projections of every block ((B, 2 C_i) each, ``unet`` with x None).
    ``unet.norm_impl`` picks the epilogue ("pallas": one kernel per conv block); ``gemm``
    the convs' GEMMs (``nn.hopper_gemm.GEMM_IMPLS``; the output projection's is XLA's).
    """
    k, dt, impl, groups = unet.kernel_size, unet.dtype, unet.norm_impl, unet.n_groups
    film_all, offsets = repacked_inputs(unet, x, films, "apply_packed")
    pad, n = k // 2, len(unet.down_dims)
    step = iter(zip(packed["blocks"], offsets))

    def epilogue(p, taps, rows, **kw):
        return conv_block_epilogue(impl, taps, k, p["b"], p["scale"], p["gbias"], groups, pad,
                                   out_dtype=dt, rows=rows, **kw)

    def res_block(xp):
        blk, film_offset = next(step)
        c1, c2 = blk["c1"], blk["c2"]
        t1 = _gemm(xp, c1["w"], c1["w"].shape[1] // c2["w"].shape[0], dt, gemm)
        h = epilogue(c1, t1, xp.shape[1], film=film_all, film_offset=film_offset)
        if "res_b" in c1:  # the residual 1x1 conv is tap K of the first GEMM
            res, res_tap, res_b = t1, k, c1["res_b"]
        else:
            res, res_tap, res_b = xp[:, :, None], 0, None
        return epilogue(c2, _gemm(h, c2["w"], k, dt, gemm), xp.shape[1], res=res, res_tap=res_tap, res_bias=res_b)

    h = x.shape[1]
    xp = _pad(x, pad, dt)
    skips = []
    for i in range(n):
        xp = res_block(res_block(xp))
        skips.append(xp)
        if i < n - 1:
            xp = down_conv(packed["down"][i], xp, pad, dt, gemm)
    xp = res_block(res_block(xp))
    for j, i in enumerate(reversed(range(1, n))):
        xp = res_block(res_block(jnp.concatenate([xp, skips[i]], axis=-1)))
        xp = up_conv(packed["up"][j], xp, pad, dt, gemm)
    fin = packed["final"]
    xp = epilogue(fin, _gemm(xp, fin["w"], k, dt, gemm), xp.shape[1])
    y = _gemm(xp, packed["out"]["w"], 1, jnp.float32)[:, pad:pad + h, 0] + packed["out"]["b"]
    return y
