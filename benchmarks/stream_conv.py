"""Weight-streaming conv kernel (``sfcrp_jax/nn/stream_conv.py``) against XLA's GEMM on the
DP3 UNet's conv shapes at batch 1: microseconds per conv and weight bytes per second.

For each conv of the UNet (Cin -> Cout, K = 5 taps, + residual 1x1 conv where the block
changes width, L rows per sequence) it times ``n`` calls in one jitted function on ``n``
different weight copies (together > 4x the L2 cache, so every call reads HBM), for
  xla     the packed path's GEMM (``nn/unet1d_packed._gemm``: a Triton/cuBLAS GEMM chosen by
          XLA's autotuner, split-K reduction included; taps written in the compute dtype);
  xla+epilogue   that GEMM and the packed path's Pallas epilogue: a whole conv block;
  stream_conv    the same block as one ``stream_conv`` kernel (default tiling);
  stream  ``stream_taps`` at every tiling of a sweep (bn output channels per program, split,
          bk, Triton stages and warps): phase 1 sweeps (bn, split, bk), phase 2 the stages and
          warps of the two best.
The default tiling (``default_tiles``, what ``nn/unet1d_stream`` runs) is timed first. One
JSON line per (shape, variant); --budget-s (per dtype) stops the sweep early (rows say so);
--shapes CINxCOUT ... times only those convs (e.g. the big ones, which hold most of the bytes).
``us`` is per conv: the device time of the variant's kernels (``jax.profiler`` trace of
--iters calls, ``common.traced``; ``busy`` = the union of kernel intervals, so launch gaps
are not counted) / (iters x copies). Wall time cannot say it: the twenty-fifth session's
rows, wall time minus the dispatch cost of a near-empty call, read up to 27 TB/s, the
~100 us dispatch of a call with 4-64 weight arguments swamping 4-64 kernels of 10-60 us.
On a machine without a GPU the trace has only host events and ``us`` means nothing.

  python benchmarks/stream_conv.py --dtypes bf16 fp32          # GPU
  python benchmarks/stream_conv.py --dtypes bf16 --shapes 2048x2048 4096x1024 1024x2048
  python benchmarks/stream_conv.py --small                     # quick CPU check (interpreter)
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import emit, traced  # noqa: E402

from sfcrp_jax.nn.conv_epilogue import conv_block_epilogue  # noqa: E402
from sfcrp_jax.nn.stream_conv import (RowLayout, Tiles, counters_for, default_tiles,  # noqa: E402
                                      stream_conv, stream_taps, tile_cols, tile_weights)
from sfcrp_jax.nn.unet1d_packed import _gemm, _taps  # noqa: E402

K = 5
# (Cin, Cout, residual 1x1 conv, L, convs of this shape per UNet evaluation) of the DP3 UNet
# (down dims 512, 1024, 2048) at horizon 16
DP3_SHAPES = [(512, 512, False, 16, 6), (512, 1024, True, 8, 1), (1024, 1024, False, 8, 5),
              (1024, 2048, True, 4, 1), (2048, 2048, False, 4, 7), (4096, 1024, True, 8, 1),
              (2048, 512, True, 16, 1)]
SMALL_SHAPES = [(32, 32, False, 16, 1), (32, 64, True, 8, 1)]
L2_BYTES = 50 * 2 ** 20


def select_shapes(parser: argparse.ArgumentParser, names, small: bool) -> list[tuple]:
    """The conv shapes named CINxCOUT in ``names`` (all of them if None), in that order, from
    SMALL_SHAPES or DP3_SHAPES; a name not among them is a parser error listing those."""
    shapes = SMALL_SHAPES if small else DP3_SHAPES
    if not names:
        return shapes
    known = {f"{sh[0]}x{sh[1]}": sh for sh in shapes}
    unknown = sorted(set(names) - set(known))
    if unknown:
        parser.error(f"--shapes {' '.join(unknown)}: not among {' '.join(known)}")
    return [known[name] for name in names]


def copies(cin, cout, t, itemsize, small) -> int:
    if small:
        return 2
    return int(min(64, max(4, np.ceil(4 * L2_BYTES / (cin * cout * t * itemsize)))))


def sweep(cin, cout, small):
    """Phase-1 tilings (bn, Tiles) of a Cin -> Cout conv."""
    out = []
    for bn, split, bk in itertools.product((16, 32, 64), (1, 2, 4, 8, 16), (16, 32, 64, 128)):
        if bn > cout or cin % split or (cin // split) % bk or cin // split < bk:
            continue
        if not small and (bk == 16 or not 128 <= (cout // bn) * split <= 1024):
            continue
        out.append((bn, Tiles(split=split, bk=bk)))
    # most promising first (~2 programs per SM), so a --budget-s cut keeps the likely best
    out.sort(key=lambda bt: abs(np.log2((cout // bt[0]) * bt[1].split / 256)))
    return out[:2] if small else out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dtypes", nargs="+", default=["bf16"], choices=["bf16", "fp32"])
    p.add_argument("--budget-s", type=float, default=400.0, help="stop sweeping after this")
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--small", action="store_true", help="tiny shapes (CPU check)")
    p.add_argument("--shapes", nargs="+", metavar="CINxCOUT",
                   help="only these convs of the shape list (default: all)")
    args = p.parse_args()
    shapes = select_shapes(p, args.shapes, args.small)
    r = np.random.default_rng(0)
    for dt_name in args.dtypes:
        dt = jnp.bfloat16 if dt_name == "bf16" else jnp.float32
        t_start = time.perf_counter()
        for cin, cout, res, length, per_eval in shapes:
            t = K + res
            lay = RowLayout(1, length, K // 2)
            n = copies(cin, cout, t, jnp.dtype(dt).itemsize, args.small)
            w_all = 0.02 * r.standard_normal((n, t, cin, cout), np.float32)
            kernels = [jnp.asarray(w_all[i], dt) for i in range(n)]
            a = jnp.asarray(r.normal(size=(lay.rows, cin)), dt)
            # the XLA rows: one input per weight copy, as XLA merges GEMMs that share an
            # operand into one on the concatenated weights (a weight copy per call)
            xps = [lay.to_padded(jnp.asarray(r.normal(size=(lay.rows, cin)), dt))
                   for _ in range(n)]
            w_bytes = cin * cout * t * jnp.dtype(dt).itemsize
            base = dict(bench="stream_conv", dtype=dt_name, cin=cin, cout=cout, res=res,
                        length=length, convs_per_eval=per_eval, weight_MB=w_bytes / 1e6,
                        copies=n)

            def row(variant, fn, ws, **extra):
                f = jax.jit(fn)
                for _ in range(2):  # compile, warm up
                    jax.block_until_ready(f(ws))
                with tempfile.TemporaryDirectory() as d:
                    s = traced(lambda: f(ws), args.iters, d, top=3)
                us = s["busy_ms_per_call"] * 1e3 / n
                emit(**base, variant=variant, us=round(us, 2), GB_s=round(w_bytes / us / 1e3, 1),
                     kernels_per_conv=round(s["kernels_per_call"] / n, 2),
                     timer=s["source"], **extra)
                return us

            taps = [_taps(w, dtype=dt) for w in kernels]
            row("xla", lambda ws: [_gemm(xp, w, t, dt) for xp, w in zip(xps, ws)], taps)
            vecs = [jnp.full((cout,), v, jnp.float32) for v in (0.0, 1.0, 0.0)]
            # the whole conv block: GEMM + the packed path's Pallas epilogue (GroupNorm 8)
            row("xla+epilogue", lambda ws: [conv_block_epilogue(
                "pallas", _gemm(xp, w, t, dt), K, *vecs, 8, K // 2, out_dtype=dt)
                for xp, w in zip(xps, ws)], taps)

            def fused(ws):  # the same block as one stream_conv kernel, counters threaded
                outs, cnt = [], counters_for(cout)
                for w in ws:
                    out, _, cnt = stream_conv(a, w, *vecs, 8, lay, cnt, res_tap=res,
                                              out_dtype=dt)
                    outs.append(out)
                return outs
            results = []
            tiled = {}
            d = default_tiles(cin, cout, t, jnp.dtype(dt).itemsize)
            tiled[tile_cols(cout)] = [tile_weights([w], dt) for w in kernels]
            row("stream_conv", fused, tiled[tile_cols(cout)], bn=tile_cols(cout),
                split=d.split, bk=d.bk, stages=d.stages, warps=d.warps)
            for bn, tiles in [(tile_cols(cout), d)] + sweep(cin, cout, args.small):
                if time.perf_counter() - t_start > args.budget_s:
                    emit(**base, variant="stream", stopped="budget")
                    break
                if bn not in tiled:
                    tiled[bn] = [tile_weights([w], dt, bn)
                                 for w in kernels]
                fn = lambda ws, tl=tiles: [stream_taps(a, w, lay, res, tl) for w in ws]  # noqa
                try:
                    us = row("stream", fn, tiled[bn], bn=bn, split=tiles.split, bk=tiles.bk,
                             stages=tiles.stages, warps=tiles.warps,
                             default=(bn, tiles) == (tile_cols(cout), d))
                    results.append((us, bn, tiles))
                except Exception as e:  # a tiling Triton rejects (shared memory, ...)
                    emit(**base, variant="stream", bn=bn, split=tiles.split, bk=tiles.bk,
                         error=str(e)[:200])
            for _, bn, tiles in sorted(results, key=lambda x: x[0])[:2]:
                for stages, warps in ((2, 4), (4, 4), (3, 2), (3, 8)):
                    if time.perf_counter() - t_start > args.budget_s or args.small:
                        break
                    tl = Tiles(tiles.split, tiles.bk, warps, stages)
                    fn = lambda ws, tl=tl: [stream_taps(a, w, lay, res, tl) for w in ws]  # noqa
                    try:
                        row("stream", fn, tiled[bn], bn=bn, split=tl.split, bk=tl.bk,
                            stages=stages, warps=warps)
                    except Exception as e:
                        emit(**base, variant="stream", bn=bn, split=tl.split, bk=tl.bk,
                             stages=stages, warps=warps, error=str(e)[:200])


if __name__ == "__main__":
    main()
