"""Skinny bf16 GEMMs on jax's Hopper Mosaic GPU matmul, for the packed UNet's small convs.

Why: at batch 1 a packed conv is one GEMM of M = L + 4 rows (8-20) against a (Cin, T * Cout)
weight. XLA streams the 25-50 MB weights at 2.4-2.6 TB/s on an H100, better than the kernel
here, but by the whole chunk's GEMMs (62 % of the bandwidth) the 3-13 MB ones well below
that; jax's own Hopper matmul (``jax.experimental.pallas.ops.gpu.hopper_matmul_mgpu``: one CTA
per SM looping over output tiles, a warp-specialised TMA ring feeding two wgmma warpgroups)
streams those at 0.5-1.3 TB/s (``benchmarks/skinny_gemm.py``). Its M tile is wgmma's 64 rows,
so the rows are zero-padded to 64 (free: the weight stream is the cost at this M).

``gemm(x, w, dtype, impl)`` is the packed UNet's GEMM: with ``impl = "mosaic"``, for a bf16
weight of at most ``MOSAIC_MAX_BYTES`` whose shape tiles, the Mosaic kernel when lowered for
CUDA and XLA's dot for any other platform (``lax.platform_dependent``: the same function
runs on a CPU in tests and lowers for an H100 there); every other GEMM is XLA's.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

GEMM_IMPLS = ("xla", "mosaic")
WGMMA_M = 64
# the DP3 UNet's convs below this weight size are its 2.6-12.6 MB ones; from 25 MB up XLA's
# GEMM beats the kernel (H100; benchmarks/README.md, "Thirty-second session")
MOSAIC_MAX_BYTES = 16 * 2 ** 20
H100_SMS = 132  # the grid when lowering for CUDA on a machine without a GPU to ask


def mosaic_fits(m: int, k: int, n: int, dtype) -> bool:
    """Whether an (m, k) @ (k, n) GEMM in ``dtype`` goes to the Mosaic kernel: bf16 (its
    float32 wgmma would be TF32), rows within one 64-row tile, a weight of at most
    MOSAIC_MAX_BYTES whose K and N tile (64 and 128)."""
    return (jnp.dtype(dtype) == jnp.bfloat16 and m <= WGMMA_M and k % 64 == 0
            and n % 128 == 0 and k * n * 2 <= MOSAIC_MAX_BYTES)


def sm_count(fallback: int) -> int:
    """The first GPU's SM count; ``fallback`` without a GPU (or one that does not say)."""
    d = jax.devices()[0]
    return int(getattr(d, "core_count", 0) or fallback) if d.platform == "gpu" else fallback


def mosaic_matmul(a: jax.Array, b: jax.Array, cfg=None) -> jax.Array:
    """a (64 i, K) @ b (K, N) -> (64 i, N) in a's dtype by the Hopper Mosaic GPU kernel (CUDA,
    sm_90a only), one persistent CTA per SM (``hopper_matmul_mgpu.matmul`` asks the default
    device for the SM count, which a CPU lowering for CUDA cannot). cfg: its
    ``TuningConfig``; by default 64 x 64 tiles per warpgroup, K tiles of 128 (64 where K is
    not a multiple), the deepest ring that the H100's shared memory holds."""
    from jax.experimental.pallas import mosaic_gpu as plgpu
    from jax.experimental.pallas.ops.gpu import hopper_matmul_mgpu as hm

    if cfg is None:
        tile_k = 128 if a.shape[1] % 128 == 0 else 64
        cfg = hm.TuningConfig(tile_m=WGMMA_M, tile_n=64, tile_k=tile_k,
                              max_concurrent_steps=4 if tile_k == 128 else 8,
                              epi_tile_m=WGMMA_M, epi_tile_n=64)
    call = plgpu.kernel(functools.partial(hm.kernel, config=cfg),
                        out_type=jax.ShapeDtypeStruct((a.shape[0], b.shape[1]), a.dtype),
                        grid=(sm_count(H100_SMS),), grid_names=("cluster_grid",), cluster=(1,),
                        cluster_names=("cluster",), num_threads=3, thread_name="wg",
                        compiler_params=plgpu.CompilerParams(
                            lowering_semantics=plgpu.LoweringSemantics.Warpgroup))
    return call(a, b, None)


def gemm(x: jax.Array, w: jax.Array, dtype, impl: str = "xla",
         tile_rows: bool = False) -> jax.Array:
    """x (M, K) @ w (K, N) -> (M, N) in ``dtype`` (accumulated in float32), by ``impl``
    ("xla" | "mosaic", see the module docstring). tile_rows: where the Mosaic kernel takes
    it, its whole (64, N) tile (rows M.. zero), so a reader of the first M rows needs no
    slice copy; the XLA dot's (M, N) otherwise."""
    if impl not in GEMM_IMPLS:
        raise ValueError(f"gemm impl must be one of {GEMM_IMPLS}, got {impl!r}")

    def xla(x, w):
        return jnp.dot(x, w, preferred_element_type=dtype)

    (m, k), n = x.shape, w.shape[1]
    if impl == "xla" or w.dtype != x.dtype or not mosaic_fits(m, k, n, dtype):
        return xla(x, w)

    def pad(x):
        return jnp.pad(x, ((0, WGMMA_M - m), (0, 0)))

    def mosaic(x, w):
        y = mosaic_matmul(pad(x), w)
        return y if tile_rows else y[:m]

    def xla_rows(x, w):  # the same shape off CUDA, as platform_dependent's branches must be
        return pad(xla(x, w)) if tile_rows else xla(x, w)

    return lax.platform_dependent(x, w, cuda=mosaic, default=xla_rows)
