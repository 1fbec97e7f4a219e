"""The DP3 UNet's batch-1 conv GEMMs by XLA and by jax's Hopper Mosaic GPU matmul.

Why: at batch 1 the packed UNet's conv GEMMs (``infer/unet_packed._gemm``) have M = L + 4 rows
(8-20), K = Cin and N = T * Cout (the taps side by side); they are the bulk of the bf16 chunk
(~2.5 of ~3.9 ms on an H100, at 62 % of its bandwidth). XLA's reach 2.6 TB/s on the 42-50 MB
convs but less on the 3-25 MB ones. jax ships a Hopper matmul written in Pallas' Mosaic GPU
backend (``jax.experimental.pallas.ops.gpu.hopper_matmul_mgpu``: one CTA per SM looping over
output tiles, a warp-specialised TMA ring of ``steps`` stages feeding two wgmma warpgroups of
64 x ``tile_n``). Its M tile is wgmma's 64 rows, so at 8-20 rows most of it is padding, and it
has no split-K, so a narrow conv has few output tiles. ``split`` s puts the padding to work as
split-K: rows pad to Mp = 64 / s and

    A' (s Mp, K / s): the s K-slices of x stacked;  W' (K / s, s N): those of W side by side

(W' a re-layout made once, as packing does), so the product A' W' holds each slice's partial
x_i W_i on its diagonal blocks, which a small XLA fusion sums. The weights are still read
once, s times as many tiles keep the SMs busy, and the off-diagonal blocks cost compute (free
at this M) and s x the output bytes.

The other way round (``mgpu_t``, "swap AB"): out^T = W^T x^T, the weight (T Cout, Cin) as
the wgmma's 64-row A operand, so its many rows tile the SMs with no padding, and x^T (Cin,
Mp) as B, its rows padded to one B tile (Mp = 64 with the two warpgroups splitting the
weight's rows, ``wg=M``; 128 with them splitting x's columns, ``wg=N``). W^T is a one-off
re-layout; x^T and the transpose back are two small XLA fusions that the UNet would fold into
its epilogues (``top_kernel_us`` is the GEMM alone).

Variants, one JSON row each per conv shape (``conv_shapes.DP3_SHAPES``):
  xla          the packed path's GEMM (XLA's autotuned Triton/cuBLAS GEMM, its own split-K);
  xla_split    XLA's GEMM on the split layout (s > 1) and the diagonal sum;
  mgpu         the Hopper matmul on the split layout (s >= 1) and, for s > 1, the sum, at
               each (tile_n, tile_k) with its deepest ring that fits shared memory (every
               depth with --every-depth; CUDA only);
  mgpu_t       the Hopper matmul on W^T x^T at each (wg, tile_k) and its deepest ring.
``us`` is per conv: the kernels' busy time in a ``jax.profiler`` trace of --iters calls over
``copies`` weight copies (> 4x the L2 cache, so each call reads HBM) / (iters x copies), as in
the other GEMM benchmarks; ``top_kernel_us`` the same for its longest kernel alone (the GEMM without
the split's sum, which the UNet would fold into its epilogue); ``rel_err``: max error of copy
0 against float32 numpy, relative to its largest value. On a machine without a GPU the trace
has only host events and ``us`` means nothing; there only the XLA rows run.

    python benchmarks/skinny_gemm.py                           # H100/H200, bf16, every conv
    python benchmarks/skinny_gemm.py --shapes 2048x2048 1024x1024 --budget-s 60
    python benchmarks/skinny_gemm.py --small                   # CPU check (XLA rows)
"""
from __future__ import annotations

import argparse
import functools
import itertools
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import emit, traced  # noqa: E402
from conv_shapes import K, copies, select_shapes  # noqa: E402

from sfcrp_jax.nn.fused_norm import sm_count  # noqa: E402
from sfcrp_jax.infer.unet_packed import _gemm  # noqa: E402

WGMMA_M = 64  # wgmma's M: the kernel's row tile
H100_SMS = 132  # the grid when lowering for CUDA on a machine without a GPU to ask


def mosaic_matmul(a: jax.Array, b: jax.Array, cfg) -> jax.Array:
    """a (64 i, K) @ b (K, N) -> (64 i, N) in a's dtype by jax's Hopper Mosaic GPU matmul
    (CUDA, sm_90a only) with TuningConfig ``cfg``, one persistent CTA per SM
    (``hopper_matmul_mgpu.matmul`` asks the default device for the SM count, which a CPU
    lowering for CUDA cannot)."""
    from jax.experimental.pallas import mosaic_gpu as plgpu
    from jax.experimental.pallas.ops.gpu import hopper_matmul_mgpu as hm

    call = plgpu.kernel(functools.partial(hm.kernel, config=cfg),
                        out_type=jax.ShapeDtypeStruct((a.shape[0], b.shape[1]), a.dtype),
                        grid=(sm_count(H100_SMS),), grid_names=("cluster_grid",), cluster=(1,),
                        cluster_names=("cluster",), num_threads=3, thread_name="wg",
                        compiler_params=plgpu.CompilerParams(
                            lowering_semantics=plgpu.LoweringSemantics.Warpgroup))
    return call(a, b, None)


SMEM_BYTES = 220 * 1024  # of the H100's 227 KiB per block, a margin for barriers


def split_rows(x: jax.Array, s: int) -> jax.Array:
    """x (M, K) -> A' (s Mp, K / s), Mp = 64 / s: row block i is x's i-th K-slice, its rows
    zero-padded from M to Mp."""
    m, k = x.shape
    mp = WGMMA_M // s
    x = jnp.pad(x, ((0, mp - m), (0, 0)))
    return x.reshape(mp, s, k // s).transpose(1, 0, 2).reshape(s * mp, k // s)


def split_weights(w: jax.Array, s: int) -> jax.Array:
    """W (K, N) -> W' (K / s, s N): column block j is W's j-th K-slice."""
    k, n = w.shape
    return w.reshape(s, k // s, n).transpose(1, 0, 2).reshape(k // s, s * n)


def diagonal_sum(p: jax.Array, s: int, m: int, dtype) -> jax.Array:
    """(A' W') (s Mp, s N) -> x W (M, N): the sum of its s diagonal blocks' first M rows, in
    float32, cast to ``dtype``."""
    mp, n = p.shape[0] // s, p.shape[1] // s
    p = p.reshape(s, mp, s, n)
    return sum(p[i, :m, i].astype(jnp.float32) for i in range(s)).astype(dtype)


def split_product(dot, x: jax.Array, w_split: jax.Array, s: int, dtype) -> jax.Array:
    """x (M, K) @ W through the split layout (w_split = split_weights(W, s)); dot(a, b) is
    the GEMM, writing ``dtype``."""
    p = dot(split_rows(x, s), w_split)
    return diagonal_sum(p, s, x.shape[0], dtype) if s > 1 else p[:x.shape[0]]


def xla_dot(a, b, dtype):
    return jnp.dot(a, b, preferred_element_type=dtype)


def mgpu_dot(a, b, tile_n: int, tile_k: int, steps: int):
    """a (64 k, K') @ b (K', N') by jax's Hopper Mosaic GPU matmul (CUDA, sm_90a)."""
    from jax.experimental.pallas.ops.gpu import hopper_matmul_mgpu as hm

    cfg = hm.TuningConfig(tile_m=WGMMA_M, tile_n=tile_n, tile_k=tile_k,
                          max_concurrent_steps=steps, epi_tile_m=WGMMA_M, epi_tile_n=64)
    return mosaic_matmul(a, b, cfg)


def mgpu_t_dot(x, w_t, wg: str, tile_k: int, steps: int, dtype):
    """x (M, K) @ W through W^T (N, K): (W^T x^T)^T by jax's Hopper Mosaic GPU matmul, x^T's
    columns zero-padded to one CTA's B tile (64 for wg "M", 128 for wg "N")."""
    from jax.experimental.pallas.ops.gpu import hopper_matmul_mgpu as hm

    dim = hm.MatmulDimension[wg]
    mp = WGMMA_M * (2 if dim == hm.MatmulDimension.N else 1)
    cfg = hm.TuningConfig(tile_m=WGMMA_M, tile_n=WGMMA_M, tile_k=tile_k,
                          max_concurrent_steps=steps, epi_tile_m=WGMMA_M, epi_tile_n=WGMMA_M,
                          grid_minor_dim=hm.MatmulDimension.M, wg_dimension=dim)
    b = jnp.pad(x, ((0, mp - x.shape[0]), (0, 0))).T
    return mosaic_matmul(w_t, b, cfg)[:, :x.shape[0]].T.astype(dtype)


def mgpu_t_configs(k: int, n: int, itemsize: int) -> list[tuple[str, int, int]]:
    """(wg, tile_k, steps) for W^T (n, k): the weight's rows a multiple of the CTA's, the
    deepest ring in shared memory per (wg, tile_k)."""
    out = []
    for wg, tk in itertools.product(("N", "M"), (128, 64)):
        a_rows, b_cols = (WGMMA_M, 2 * WGMMA_M) if wg == "N" else (2 * WGMMA_M, WGMMA_M)
        stage = (a_rows + b_cols) * tk * itemsize
        epilogue = 2 * WGMMA_M * WGMMA_M * itemsize
        steps = min(8, (SMEM_BYTES - epilogue) // stage)
        if n % a_rows == 0 and k % tk == 0 and steps >= 2:
            out.append((wg, tk, steps))
    return out


def splits(rows: int) -> list[int]:
    """The splits s whose Mp = 64 / s holds ``rows`` (a multiple of 8: TMA's row tile)."""
    return [s for s in (1, 2, 4, 8) if WGMMA_M // s >= -(-rows // 8) * 8]


def mgpu_configs(k: int, n: int, s: int, itemsize: int,
                 every_depth: bool = False) -> list[tuple[int, int, int]]:
    """(tile_n, tile_k, steps) for a (K / s, s N) weight: tiles dividing it, the ring and the
    epilogue's buffers within shared memory, most bytes in flight first; per (tile_n, tile_k)
    only its deepest ring unless ``every_depth``."""
    out = []
    for tn, tk, steps in itertools.product((64, 128), (64, 128), (8, 6, 4, 3, 2)):
        stage = (WGMMA_M * tk + tk * 2 * tn) * itemsize  # two warpgroups: a CTA is 2 tile_n
        epilogue = 2 * min(2, tn // 64) * WGMMA_M * 64 * itemsize
        if (s * n) % (2 * tn) or (k // s) % tk or steps * stage + epilogue > SMEM_BYTES:
            continue
        if every_depth or not any(c[:2] == (tn, tk) for c in out):
            out.append((tn, tk, steps))
    return sorted(out, key=lambda c: -c[2] * c[1] * c[0])


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shapes", nargs="+", metavar="CINxCOUT",
                   help="only these convs of the shape list (default: all)")
    p.add_argument("--splits", nargs="+", type=int, choices=[1, 2, 4, 8],
                   help="only these splits (default: every one the rows allow)")
    p.add_argument("--budget-s", type=float, default=90.0,
                   help="per conv shape: stop its mgpu sweep after this")
    p.add_argument("--every-depth", action="store_true",
                   help="every ring depth that fits, not only the deepest per tile shape")
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--small", action="store_true", help="tiny shapes, XLA rows (CPU check)")
    args = p.parse_args(argv)
    args.shape_list = select_shapes(p, args.shapes, args.small)
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    dt = jnp.bfloat16  # wgmma on float32 is TF32: only bf16 compares like for like
    on_gpu = jax.default_backend() == "gpu"
    r = np.random.default_rng(0)
    for cin, cout, res, length, per_eval in args.shape_list:
        t = K + res
        rows, n_cols = length + 2 * (K // 2), t * cout
        n = copies(cin, cout, t, 2, args.small)
        ws = [jnp.asarray(0.02 * r.standard_normal((cin, n_cols), np.float32), dt)
              for _ in range(n)]
        # one x per weight copy: GEMMs sharing an operand would be merged by XLA into one
        # GEMM on the concatenated weights (its dot merger), a weight copy per call
        xs = [jnp.asarray(r.standard_normal((rows, cin)), dt) for _ in range(n)]
        ref = np.asarray(xs[0], np.float32) @ np.asarray(ws[0], np.float32)
        w_bytes = cin * n_cols * 2
        base = dict(bench="skinny_gemm", dtype="bf16", cin=cin, cout=cout, taps=t, m=rows,
                    k=cin, n=n_cols, convs_per_eval=per_eval, weight_MB=w_bytes / 1e6,
                    copies=n)

        def row(variant, fn, weights, xla_us=None, **extra):
            f = jax.jit(lambda w_all: [fn(x, w) for x, w in zip(xs, w_all)])
            out = np.asarray(f(weights)[0], np.float32).reshape(ref.shape)
            jax.block_until_ready(f(weights))
            with tempfile.TemporaryDirectory() as d:
                tr = traced(lambda: f(weights), args.iters, d, top=3)
            us = tr["busy_ms_per_call"] * 1e3 / n
            top = tr["top"][0] if tr["top"] else dict(name=None, total_ms=0.0)
            err = float(np.max(np.abs(out - ref)) / np.max(np.abs(ref)))
            emit(**base, variant=variant, **extra, us=round(us, 2),
                 GB_s=round(w_bytes / us / 1e3, 1),
                 us_vs_xla=None if xla_us is None else round(us - xla_us, 2),
                 kernels_per_conv=round(tr["kernels_per_call"] / n, 2),
                 top_kernel=str(top["name"])[:60],
                 top_kernel_us=round(top["total_ms"] * 1e3 / (args.iters * n), 2),
                 rel_err=round(err, 5), timer=tr["source"])
            return us

        xla_us = row("xla", lambda x, w: _gemm(x[None], w, t, dt), ws, split=1)
        if on_gpu and rows <= WGMMA_M:
            w_t = [w.T for w in ws]  # (N, K): a layout made once, as packing does
            for wg, tk, steps in mgpu_t_configs(cin, n_cols, 2):
                cfg = dict(split=1, wg=wg, tile_k=tk, steps=steps)
                dot = functools.partial(mgpu_t_dot, wg=wg, tile_k=tk, steps=steps, dtype=dt)
                try:
                    row("mgpu_t", dot, w_t, xla_us, **cfg)
                except Exception as e:  # a tiling Mosaic GPU rejects
                    emit(**base, variant="mgpu_t", **cfg, error=str(e)[:200])
        t0 = time.perf_counter()
        for s in args.splits or splits(rows):
            if s not in splits(rows) or cin % s:
                emit(**base, variant="split", split=s,
                     error=f"split {s}: {rows} rows need <= 64 / {s} and Cin {cin} a multiple")
                continue
            w_split = [split_weights(w, s) for w in ws]
            if s > 1:
                row("xla_split", lambda x, w, s=s: split_product(
                    functools.partial(xla_dot, dtype=dt), x, w, s, dt), w_split, xla_us, split=s)
            if not on_gpu:
                continue
            for tn, tk, steps in mgpu_configs(cin, n_cols, s, 2, args.every_depth):
                if time.perf_counter() - t0 > args.budget_s:
                    emit(**base, variant="mgpu", split=s, stopped="budget")
                    break
                dot = functools.partial(mgpu_dot, tile_n=tn, tile_k=tk, steps=steps)
                cfg = dict(split=s, tile_n=tn, tile_k=tk, steps=steps)
                try:
                    row("mgpu", lambda x, w, s=s, dot=dot: split_product(dot, x, w, s, dt),
                        w_split, xla_us, **cfg)
                except Exception as e:  # a tiling Mosaic GPU rejects
                    emit(**base, variant="mgpu", **cfg, error=str(e)[:200])


if __name__ == "__main__":
    main()
