"""FPS and FPS + kNN grouping timings; one JSON line per case.

    python benchmarks/geometry.py            # the issue's three cases
    python benchmarks/geometry.py --small    # quick CPU check
"""
from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(__file__))
from common import emit, time_fn  # noqa: E402

from sfcrp_jax import geometry as geo  # noqa: E402

CASES = [(1, 50000, 1024, 32), (64, 4096, 256, 32), (256, 4096, 256, 32)]
SMALL = [(1, 4096, 256, 32), (8, 1024, 64, 16)]


def fps_only(points, mask, n):
    return jax.vmap(geo.farthest_point_sample, in_axes=(0, 0, None))(points, mask, n)


def fps_group(points, mask, n, k):
    def one(p, m):
        idx, _ = geo.farthest_point_sample(p, m, n)
        centres = p[idx, :3]
        nb, _, nb_valid = geo.knn(centres, p, m, k)
        return geo.group(p, centres, nb), nb_valid
    return jax.vmap(one)(points, mask)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    args = ap.parse_args()
    key = jax.random.PRNGKey(0)
    for b, n_pts, n, k in SMALL if args.small else CASES:
        k1, k2, key = jax.random.split(key, 3)
        points = jax.random.normal(k1, (b, n_pts, 7))
        mask = jax.random.uniform(k2, (b, n_pts)) < 0.9
        f1 = jax.jit(fps_only, static_argnums=2)
        f2 = jax.jit(fps_group, static_argnums=(2, 3))
        emit(bench="fps", batch=b, n_points=n_pts, n_samples=n,
             ms=round(time_fn(f1, points, mask, n, warmup=args.warmup, iters=args.iters), 3))
        emit(bench="fps+knn_group", batch=b, n_points=n_pts, n_samples=n, k=k,
             ms=round(time_fn(f2, points, mask, n, k, warmup=args.warmup, iters=args.iters), 3))


if __name__ == "__main__":
    main()
