"""kNN forms at SFCr's grouping size: milliseconds per vmapped call (median after warm-up).

Variants: the three ``geometry.knn`` methods, which give identical results,
  fused    k passes that recompute the distances from the coordinates (nothing (Q, N) kept)
  rounds   k argmin passes over a materialised (Q, N) distance matrix
  top_k    ``lax.top_k`` of that matrix
and, for reference, ``lax.approx_min_k`` of the matrix (recall target 1.0; not exact on ties).
One JSON line per (variant, batch), with the device kind, the check that the exact methods
agree with each other, and from the compiled HLO whether a while loop carries
(``loop_carries_qn``) or writes per iteration (``loop_writes_qn``) an array of B x Q x N
elements, i.e. materialises the distance matrix on this backend (the fused methods should do
neither where XLA fuses the distances into the reductions).

    python benchmarks/knn_variants.py                  # GPU: batches 64 and 256 (~1 min)
    python benchmarks/knn_variants.py --small          # CPU check: batch 2, 1024 points
"""
from __future__ import annotations

import argparse
import math
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import emit, time_fn  # noqa: E402

from sfcrp_jax import geometry as geo  # noqa: E402


def approx_min_k(q, p, m, k):
    d2 = jnp.where(m[None], geo._sqdist(q, p[:, :3]), 1e30)
    v, i = jax.lax.approx_min_k(d2, k, recall_target=1.0)
    return i, v


def loop_buffers(hlo: str) -> tuple[int, int]:
    """(elements of the largest array any while loop of a compiled module carries in its
    state, of the largest one its body writes per iteration): outputs of top-level body
    instructions, fused internals excluded."""

    def largest(text: str) -> int:
        dims = re.findall(r"\w+\[([\d,]+)\]", text)
        return max((math.prod(int(d) for d in ds.split(",")) for ds in dims), default=0)

    blocks = {}
    for block in re.split(r"\n(?=\S)", hlo):
        m = re.match(r"(?:ENTRY )?%(\S+) ", block)
        if m:
            blocks[m.group(1)] = block
    lines = hlo.splitlines()
    carried = max((largest(ln.split(" while(")[0]) for ln in lines if " while(" in ln), default=0)
    written = 0
    for body in re.findall(r"body=%([\w.\-]+)", hlo):
        for ln in blocks.get(body, "").splitlines()[1:]:
            if " = " in ln and "parameter(" not in ln and "get-tuple-element(" not in ln:
                written = max(written, largest(ln.split(" = ", 1)[1].split("(", 1)[0]))
    return carried, written


def variants(k: int) -> dict:
    out = {m: (lambda q, p, mk, m=m: geo.knn(q, p, mk, k, method=m)[:2]) for m in geo.KNN_METHODS}
    out["approx_min_k"] = lambda q, p, mk: approx_min_k(q, p, mk, k)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="CPU-sized check")
    ap.add_argument("--batches", type=int, nargs="*", default=None)
    ap.add_argument("--n-points", type=int, default=None)
    ap.add_argument("--n-queries", type=int, default=256)
    ap.add_argument("--k", type=int, default=32)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--variants", nargs="*", default=None, help="subset of the variant names")
    args = ap.parse_args()
    batches = args.batches or ([2] if args.small else [64, 256])
    n = args.n_points or (1024 if args.small else 4096)
    iters = 3 if args.small else args.iters
    kind = jax.devices()[0].device_kind
    for b in batches:
        key = jax.random.PRNGKey(0)
        p = jax.random.normal(key, (b, n, 3))
        m = jax.random.uniform(jax.random.PRNGKey(1), (b, n)) < 0.95
        q = p[:, : args.n_queries]
        ref = None
        qn = b * args.n_queries * n
        for name, f in variants(args.k).items():
            if args.variants and name not in args.variants:
                continue
            fn = jax.jit(jax.vmap(f))
            carried, written = loop_buffers(fn.lower(q, p, m).compile().as_text())
            ms = time_fn(fn, q, p, m, warmup=2, iters=iters)
            idx = np.asarray(fn(q, p, m)[0])
            same = None
            if name in geo.KNN_METHODS:
                ref = idx if ref is None else ref
                same = bool((idx == ref).all())
            emit(bench="knn_variant", variant=name, default=name == geo.default_knn_method(),
                 batch=b, n_points=n, n_queries=args.n_queries, k=args.k, ms=round(ms, 3),
                 same_idx_as_first_exact=same, loop_carries_qn=carried >= qn,
                 loop_writes_qn=written >= qn, device_kind=kind)


if __name__ == "__main__":
    main()
