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
deploy time (``infer.inference_params`` with ``InferConfig.unet = "packed"``), never per
call, and ``apply_packed`` is the same function as ``ConditionalUnet1D.apply`` with
precomputed FiLM projections (tests: the whole UNet against the flax module).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from sfcrp_jax.config import InferConfig
from sfcrp_jax.nn.conv1d import conv_transpose_padding
from sfcrp_jax.infer.conv_epilogue import conv_block_epilogue, unsplit
from sfcrp_jax.nn.fused_norm import mish
from sfcrp_jax.nn.unet1d import ConditionalUnet1D, film_condition

BLOCK = "ConditionalResidualBlock1D_{}"
_DEFAULTS = InferConfig()  # apply_packed's split_k / warps: the config's defaults


def _taps(*kernels, dtype) -> jax.Array:
    """Kernels (K_i, Cin, Cout) -> (Cin, sum K_i * Cout): every tap's (Cin, Cout) side by side."""
    w = jnp.concatenate(kernels, axis=0)  # (T, Cin, Cout)
    return jnp.transpose(w, (1, 0, 2)).reshape(w.shape[1], -1).astype(dtype)


def _f32(v) -> jax.Array:
    return jnp.asarray(v, jnp.float32)


def _conv_block(p, dtype, res=None) -> dict:
    """A Conv1dBlock's params {Conv_0, GroupNorm_0} (+ a residual 1x1 conv) packed; the
    vectors in float32, as the epilogue computes (no cast inside the sampling loop); the
    kernels' taps side by side."""
    kernels = [p["Conv_0"]["kernel"]] + ([res["kernel"]] if res is not None else [])
    out = dict(w=_taps(*kernels, dtype=dtype),
               b=_f32(p["Conv_0"]["bias"]),
               scale=_f32(p["GroupNorm_0"]["scale"]), gbias=_f32(p["GroupNorm_0"]["bias"]))
    if res is not None:
        out["res_b"] = _f32(res["bias"])
    return out


def pack_unet(params, unet: ConditionalUnet1D) -> dict:
    """The packed inference weights of ``unet``'s params (its ``{"params": ...}`` contents):
    conv kernels in the module's compute dtype, biases and norm affines in float32. Pure
    (jittable): run it once, outside the sampler. Every conv's taps side by side."""
    dt = unet.dtype
    blocks = []
    for i in range(len(unet.block_features())):
        p = params[BLOCK.format(i)]
        blocks.append(dict(c1=_conv_block(p["Conv1dBlock_0"], dt, p.get("Conv_0")),
                           c2=_conv_block(p["Conv1dBlock_1"], dt)))
    n = len(unet.down_dims)

    def resample(q):
        return dict(w=_taps(q["kernel"], dtype=dt), b=_f32(q["bias"]))

    return dict(blocks=blocks,
                down=[resample(params[f"Conv_{i}"]) for i in range(n - 1)],
                up=[resample(params[f"ConvTranspose_{i}"]) for i in range(n - 1)],
                final=_conv_block(params["Conv1dBlock_0"], dt),
                out=resample(params[f"Conv_{n - 1}"]))


# split_k applies to GEMMs of at most this many rows (B (L + 2 pad)): batch-1 sizes, where a
# wide conv's GEMM has too few output tiles to keep every SM streaming weights
SPLIT_MAX_ROWS = 64
SPLIT_MIN_CIN = 2048


def conv_split(rows: int, cin: int, split_k: int) -> int:
    """The K split of a conv GEMM of ``rows`` rows and ``cin`` input channels under
    ``InferConfig.packed_split_k``: split_k for the widest convs (Cin >= SPLIT_MIN_CIN, divisible)
    at <= SPLIT_MAX_ROWS rows, else 1."""
    ok = rows <= SPLIT_MAX_ROWS and cin >= SPLIT_MIN_CIN and cin % split_k == 0
    return split_k if ok else 1


def _gemm(x, w, n_taps: int, dtype, split_k: int = 1) -> jax.Array:
    """x (B, Lp, Cin) @ w (Cin, T * Cout) -> (B, Lp, T, Cout) in ``dtype``: the compute
    dtype, as the module's convs store their outputs (accumulated in float32 either way), so
    in bf16 the tap tensor, T times the conv's output, costs half the bytes; its readers sum
    it in float32. With ``conv_split(B Lp, Cin, split_k)`` = S > 1: the S partial products
    over Cin's S slices, (S, B, Lp, T, Cout) in ``dtype`` too, one batched GEMM whose partials
    the epilogue adds (XLA's own split-K adds float32 partials in a separate kernel; in bf16
    the partials, as the taps, cost half the bytes, which the split convs' epilogues read
    twice)."""
    b, lp, cin = x.shape
    s = conv_split(b * lp, cin, split_k)
    if s == 1:
        y = lax.dot_general(x, w, (((2,), (0,)), ((), ())), preferred_element_type=dtype)
        return y.reshape(x.shape[:2] + (n_taps, -1))
    xs = x.reshape(b * lp, s, cin // s)
    y = lax.dot_general(xs, w.reshape(s, cin // s, -1), (((2,), (1,)), ((1,), (0,))),
                        preferred_element_type=dtype)  # (S, B Lp, T Cout)
    return y.reshape((s, b, lp, n_taps, -1))


def _pad(y, pad: int, dtype) -> jax.Array:
    return jnp.pad(y.astype(dtype), ((0, 0), (pad, pad), (0, 0)))


def down_conv(p, xp, pad: int, dtype, split_k: int = 1) -> jax.Array:
    """The down-sampling Conv(3, stride 2, padding 1) of a padded sequence xp (B, L + 2 pad,
    C) -> (B, L / 2 + 2 pad, C): out[i] = sum_j x[2i + j - 1] W[j], a GEMM plus one fusion."""
    t = unsplit(_gemm(xp, p["w"], 3, dtype, split_k))
    lo = (xp.shape[1] - 2 * pad) // 2
    y = sum(t[:, pad - 1 + j:pad - 1 + j + 2 * lo - 1:2, j] for j in range(3)) + p["b"]
    return _pad(y, pad, dtype)


def up_conv(p, xp, pad: int, dtype, split_k: int = 1) -> jax.Array:
    """The up-sampling ConvTranspose(4, stride 2, 'SAME') of xp (B, L + 2 pad, C) ->
    (B, 2 L + 2 pad, C): out[2i + r] = sum x[i + d] W[k], a GEMM plus one fusion."""
    kt = p["w"].shape[1] // p["b"].shape[0]
    t = unsplit(_gemm(xp, p["w"], kt, dtype, split_k))
    length, (lo, _) = xp.shape[1] - 2 * pad, conv_transpose_padding(kt, 2, "SAME")
    phases = []
    for r in range(2):
        terms = [(kk, (r + kk - lo) // 2) for kk in range(kt) if (r + kk - lo) % 2 == 0]
        phases.append(sum(t[:, pad + d:pad + d + length, kk] for kk, d in terms))
    y = jnp.stack(phases, axis=2).reshape(xp.shape[0], 2 * length, -1) + p["b"]
    return _pad(y, pad, dtype)


def pack_films(params, unet: ConditionalUnet1D) -> dict:
    """The FiLM weights of ``unet``'s params for ``packed_films``: the step MLP (Dense_0,
    Dense_1) and every block's FiLM Dense side by side, one (E + D, sum 2 C_i) kernel, so a
    sampler's FiLMs are one GEMM on a weight laid out once (XLA merges the blocks' GEMMs into
    one anyway, but then concatenates their 22 MB of kernels (DP3 dims, bf16) in every call)."""
    denses = [params[BLOCK.format(i)]["Dense_0"] for i in range(len(unet.block_features()))]
    return dict(Dense_0=params["Dense_0"], Dense_1=params["Dense_1"],
                films=dict(kernel=jnp.concatenate([d["kernel"] for d in denses], axis=-1),
                           bias=jnp.concatenate([d["bias"] for d in denses], axis=-1)))


def packed_films(p, unet: ConditionalUnet1D, timesteps, global_cond) -> jax.Array:
    """timesteps (B,) or (), global_cond (B, D) -> (B, sum 2 C_i): every block's FiLM
    projection side by side, as ``concatenate(unet.apply(..., None, timesteps, global_cond))``
    (p: ``pack_films``'s)."""
    def dense(name):
        q = p[name]
        layer = nn.Dense(q["kernel"].shape[-1], dtype=unet.dtype)
        return lambda v: layer.apply({"params": q}, v)

    e = unet.step_embed_dim
    cond = film_condition(dense("Dense_0"), dense("Dense_1"), timesteps, global_cond, e)
    return dense("films")(mish(cond))


def film_offsets(widths) -> list[int]:
    """Where each block's FiLM (scale | bias) starts in ``concatenate(films, -1)`` (widths:
    2 C_i per block): one array per step feeds every epilogue."""
    offsets = [0]
    for w in widths[:-1]:
        offsets.append(offsets[-1] + w)
    return offsets


def repacked_inputs(unet: ConditionalUnet1D, x, films, who: str):
    """The checks of a UNet on repacked weights (odd kernel, horizon, one FiLM per block);
    returns (every block's FiLM side by side, (B, sum 2 C_i), and ``film_offsets``). films:
    one (B, 2 C_i) array per block, or them side by side already (``packed_films``)."""
    if unet.kernel_size % 2 == 0:
        raise ValueError(f"{who}: kernel_size must be odd, got {unet.kernel_size}")
    widths = [2 * c for c in unet.block_features()]
    if isinstance(films, (tuple, list)):
        unet.check_inputs(x.shape[1], len(films))
        films = jnp.concatenate(films, axis=-1)
    else:
        unet.check_inputs(x.shape[1], len(widths))
        if films.shape[-1] != sum(widths):
            raise ValueError(f"{who}: FiLM projections of width {films.shape[-1]}, expected "
                             f"{sum(widths)} (every block's 2 x channels side by side)")
    return films, film_offsets(widths)


def apply_packed(packed: dict, unet: ConditionalUnet1D, x: jax.Array, films,
                 split_k: int = _DEFAULTS.packed_split_k,
                 warps: int = _DEFAULTS.epilogue_warps) -> jax.Array:
    """x (B, H, Cin) -> (B, H, out_channels) float32, as ``unet.apply(..., films=films)``.

    films: the FiLM projections of every block ((B, 2 C_i) each, ``unet`` with x None).
    ``unet.norm_impl`` picks the epilogue ("pallas": one kernel per conv block, ``warps``
    Triton warps per program); split_k: the K split of the widest convs' GEMMs at batch-1
    sizes (``conv_split``; their epilogues add the partials).
    """
    k, dt, impl, groups = unet.kernel_size, unet.dtype, unet.norm_impl, unet.n_groups
    film_all, offsets = repacked_inputs(unet, x, films, "apply_packed")
    pad, n = k // 2, len(unet.down_dims)
    step = iter(zip(packed["blocks"], offsets))

    def epilogue(p, taps, **kw):
        return conv_block_epilogue(impl, taps, k, p["b"], p["scale"], p["gbias"], groups, pad,
                                   out_dtype=dt, warps=warps, **kw)

    def res_block(xp):
        blk, film_offset = next(step)
        c1, c2 = blk["c1"], blk["c2"]
        t1 = _gemm(xp, c1["w"], c1["w"].shape[1] // c2["w"].shape[0], dt, split_k)
        h = epilogue(c1, t1, film=film_all, film_offset=film_offset)
        if "res_b" in c1:  # the residual 1x1 conv is tap K of the first GEMM
            res, res_tap, res_b = t1, k, c1["res_b"]
        else:
            res, res_tap, res_b = xp[:, :, None], 0, None
        return epilogue(c2, _gemm(h, c2["w"], k, dt, split_k), res=res, res_tap=res_tap,
                        res_bias=res_b)

    h = x.shape[1]
    xp = _pad(x, pad, dt)
    skips = []
    for i in range(n):
        xp = res_block(res_block(xp))
        skips.append(xp)
        if i < n - 1:
            xp = down_conv(packed["down"][i], xp, pad, dt, split_k)
    xp = res_block(res_block(xp))
    for j, i in enumerate(reversed(range(1, n))):
        xp = res_block(res_block(jnp.concatenate([xp, skips[i]], axis=-1)))
        xp = up_conv(packed["up"][j], xp, pad, dt, split_k)
    fin = packed["final"]
    xp = epilogue(fin, _gemm(xp, fin["w"], k, dt, split_k))
    y = _gemm(xp, packed["out"]["w"], 1, jnp.float32)[:, pad:pad + h, 0] + packed["out"]["b"]
    return y
