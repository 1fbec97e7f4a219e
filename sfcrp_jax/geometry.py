"""Point-cloud geometry: FPS, kNN, ball query, grouping, box crop and grid query sampling.

Every function works on ONE cloud with static shapes: a padded array plus a boolean mask, where
masked entries never influence the result. Batch with ``jax.vmap``; all functions are jitted with
their size arguments static, so they inline into larger jitted programs. Units are metres; a point
array has xyz in its first three channels and any further channels (rgb, seg flag) after them.
"""
from __future__ import annotations

from functools import partial
from typing import Optional, Union

import jax
import jax.numpy as jnp

Array = jax.Array

# Larger than any squared distance in a scene, small enough to stay finite in float32 sums.
_FAR = jnp.float32(1e30)


def _sqdist(a: Array, b: Array) -> Array:
    """(A, 3), (B, 3) -> (A, B) squared distances, computed exactly (no |a|^2 - 2ab + |b|^2
    cancellation) and element-wise (no reduction over xyz), so XLA can fuse it into a consumer
    reduction without materialising the (A, B) array."""
    d = [a[:, None, c] - b[None, :, c] for c in range(3)]
    return d[0] * d[0] + d[1] * d[1] + d[2] * d[2]


@partial(jax.jit, static_argnames=("n",))
def farthest_point_sample(
    points: Array, mask: Array, n: int, key: Optional[Array] = None
) -> tuple[Array, Array]:
    """Farthest point sampling.

    Args:
      points: (N, C) with xyz in ``[..., :3]``.
      mask: (N,) bool, valid points.
      n: number of samples (static).
      key: optional PRNG key; without it the first valid point starts, with it a random valid one.
    Returns:
      idx (n,) int32 and valid (n,) bool. Valid entries are distinct valid points; when fewer than n
      points are valid, the surplus entries are marked invalid (their index repeats the start).
    """
    xyz = points[:, :3].astype(jnp.float32)
    mask = mask.astype(bool)
    num = xyz.shape[0]
    if key is None:
        start = jnp.argmax(mask)
    else:
        start = jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf))
        start = jnp.where(mask.any(), start, 0)
    n_valid = jnp.sum(mask)
    # Masked points sit at -inf so they are never the farthest; chosen points at -1 so that
    # duplicates of chosen coordinates (distance 0) are preferred over re-choosing.
    dist = jnp.where(mask, jnp.inf, -jnp.inf)

    def body(i, carry):
        idx, dist, last = carry
        d = jnp.sum((xyz - xyz[last]) ** 2, axis=-1)
        dist = jnp.minimum(dist, d).at[last].set(-1.0)
        nxt = jnp.argmax(dist).astype(jnp.int32)
        return idx.at[i].set(nxt), dist, nxt

    idx0 = jnp.zeros((n,), jnp.int32).at[0].set(start)
    idx, _, _ = jax.lax.fori_loop(1, n, body, (idx0, dist, start.astype(jnp.int32)))
    valid = jnp.arange(n) < n_valid
    idx = jnp.where(valid, idx, start).astype(jnp.int32)
    return idx, valid


KNN_METHODS = ("fused_min", "fused_lex", "rounds", "top_k")
# Per backend, the fastest for SFCr's grouping (256 queries x 4096 points, k = 32) by
# benchmarks/knn_variants.py (numbers: benchmarks/RESULTS.md): on a CPU fused_min, which never
# materialises the (Q, N) matrix; on a GPU rounds (the matrix is cheap in HBM, while
# recomputing it per round is not). All methods give identical results, so this is purely a
# speed choice.
KNN_DEFAULT = {"cpu": "fused_min", "gpu": "rounds"}


def default_knn_method() -> str:
    """The ``knn`` method used when none is given, for the default backend."""
    return KNN_DEFAULT.get(jax.default_backend(), "fused_min")


def _after_previous(prev, q: Array, p: Array, mask: Array, extra: tuple = ()):
    """Distances (Q, N) (masked points at _FAR) and whether each point comes after the previous
    pick ``prev = (sqdist (Q,), idx (Q,))`` in (distance, index) order.

    The optimisation barrier ties the coordinates to the loop state (and to ``extra``), so XLA
    can neither hoist the distances out of the loop as an invariant nor share one copy between
    two reductions: either would materialise the (Q, N) array this exists to avoid.
    """
    d_prev, i_prev, q, p, *extra = jax.lax.optimization_barrier((*prev, q, p, *extra))
    d = jnp.where(mask[None, :], _sqdist(q, p), _FAR)
    cols = jnp.arange(p.shape[0], dtype=jnp.int32)[None, :]
    after = (d > d_prev[:, None]) | ((d == d_prev[:, None]) & (cols > i_prev[:, None]))
    return d, cols, after, extra


def _lex_min(a, b):
    """Lexicographic minimum of (distance, index) pairs."""
    (da, ia), (db, ib) = a, b
    take_a = (da < db) | ((da == db) & (ia < ib))
    return jnp.where(take_a, da, db), jnp.where(take_a, ia, ib)


def _knn_fused(q: Array, p: Array, mask: Array, k: int, lex: bool) -> tuple[Array, Array]:
    """k rounds, each taking the smallest (distance, index) after the previous pick, with the
    distances recomputed from the coordinates inside every reduction, so nothing of size
    (Q, N) is carried between rounds; where XLA fuses element-wise producers into reductions
    (GPU; on CPU only the variadic one) each reduction is one pass over the (N, 3) points.

    ``lex``: one variadic (distance, index) reduction per round; otherwise two plain ones
    (the smallest eligible distance, then the lowest index at it), cheaper per element.
    """
    num = p.shape[0]

    def pick(prev, _):
        d, cols, after, _ = _after_previous(prev, q, p, mask)
        if lex:
            nxt = jax.lax.reduce((jnp.where(after, d, jnp.inf), jnp.where(after, cols, num)),
                                 (jnp.float32(jnp.inf), jnp.int32(num)), _lex_min, (1,))
            return nxt, nxt
        d_next = jnp.min(jnp.where(after, d, jnp.inf), axis=1)
        d, cols, after, (d_next,) = _after_previous(prev, q, p, mask, (d_next,))
        i_next = jnp.min(jnp.where(after & (d == d_next[:, None]), cols, num), axis=1)
        return (d_next, i_next), (d_next, i_next)

    rows = q.shape[0]
    start = (jnp.full((rows,), -jnp.inf, jnp.float32), jnp.full((rows,), -1, jnp.int32))
    _, (sq, idx) = jax.lax.scan(pick, start, None, length=k)
    return idx.T, sq.T


def _knn_rounds(q: Array, p: Array, mask: Array, k: int) -> tuple[Array, Array]:
    """k rounds of argmin + knock-out on the materialised (Q, N) distance matrix."""
    d2 = jnp.where(mask[None, :], _sqdist(q, p), _FAR)
    rows = jnp.arange(d2.shape[0])

    def pick(dist, _):
        i = jnp.argmin(dist, axis=1)
        return dist.at[rows, i].set(jnp.inf), (i, dist[rows, i])

    _, (idx, sq) = jax.lax.scan(pick, d2, None, length=k)
    return idx.T, sq.T


def _knn_top_k(q: Array, p: Array, mask: Array, k: int) -> tuple[Array, Array]:
    """``lax.top_k`` of the negated (Q, N) distance matrix (ties: lower index first)."""
    neg, idx = jax.lax.top_k(-jnp.where(mask[None, :], _sqdist(q, p), _FAR), k)
    return idx, -neg


_KNN_IMPLS = {"fused_min": partial(_knn_fused, lex=False),
              "fused_lex": partial(_knn_fused, lex=True),
              "rounds": _knn_rounds, "top_k": _knn_top_k}


@partial(jax.jit, static_argnames=("k", "method"))
def knn(
    queries: Array, points: Array, mask: Array, k: int, method: Optional[str] = None
) -> tuple[Array, Array, Array]:
    """k nearest valid neighbours of each query.

    Args:
      queries: (Q, 3); points: (N, 3+) (xyz used); mask: (N,) bool; k: static, k <= N.
      method: the algorithm, all with identical results: "fused_min" / "fused_lex" (k rounds
        that recompute the distances from the coordinates, nothing of size (Q, N) stored; two
        plain reductions or one (distance, index) reduction per round), "rounds" (k argmin
        rounds over a materialised (Q, N) distance matrix) or "top_k" (``lax.top_k`` of that
        matrix). Default: ``default_knn_method()``.
    Returns:
      idx (Q, k) int32 sorted by distance, ties by lower index; sqdist (Q, k) in m^2 (its
      gradient flows to the coordinates, the selection is piecewise constant); valid (Q, k)
      bool. With fewer than k valid points the surplus entries are invalid, repeat the nearest
      index and have sqdist 0.
    """
    num = points.shape[0]
    if k > num:
        raise ValueError(f"knn: k={k} exceeds the number of points N={num}")
    method = method or default_knn_method()
    if method not in _KNN_IMPLS:
        raise ValueError(f"knn: unknown method {method!r} (one of {', '.join(KNN_METHODS)})")
    q = queries[:, :3].astype(jnp.float32)
    p = points[:, :3].astype(jnp.float32)
    idx, sq = _KNN_IMPLS[method](jax.lax.stop_gradient(q), jax.lax.stop_gradient(p), mask, k)
    # value = the search's own sqdist (bit-identical across methods); gradient = that of the
    # recomputed distance (the search itself is not differentiated, so it keeps no residuals)
    redo = jnp.sum((q[:, None, :] - p[idx]) ** 2, axis=-1)
    sq = sq + (redo - jax.lax.stop_gradient(redo))
    valid = jnp.broadcast_to(jnp.arange(k)[None, :] < jnp.sum(mask), idx.shape)
    idx = jnp.where(valid, idx, idx[:, :1]).astype(jnp.int32)
    sq = jnp.where(valid, sq, 0.0)
    return idx, sq, valid


@partial(jax.jit, static_argnames=("k",))
def ball_query(
    queries: Array, points: Array, mask: Array, radius: float, k: int
) -> tuple[Array, Array]:
    """Up to k valid points within ``radius`` (strict) of each query, in index order.

    PointNet++ convention: missing slots repeat the first neighbour found. A query with no
    neighbour gets index 0 everywhere and an all-false mask.
    Returns idx (Q, k) int32 and valid (Q, k) bool.
    """
    d2 = _sqdist(queries[:, :3].astype(jnp.float32), points[:, :3].astype(jnp.float32))
    num = points.shape[0]
    inside = mask[None, :] & (d2 < jnp.float32(radius) ** 2)
    order = jnp.where(inside, jnp.arange(num, dtype=jnp.int32)[None, :], num)
    first = -jax.lax.top_k(-order, k)[0]  # k smallest indices, ascending
    valid = first < num
    pad = jnp.where(valid[:, :1], first[:, :1], 0)
    idx = jnp.where(valid, first, pad).astype(jnp.int32)
    return idx, valid


@jax.jit
def group(points: Array, centres: Array, idx: Array) -> Array:
    """Gather neighbourhoods: (N, C), (G, 3), (G, k) -> (G, k, C), xyz relative to each centre,
    the other channels unchanged."""
    g = points[idx]
    rel = g[..., :3] - centres[:, None, :3]
    return jnp.concatenate([rel, g[..., 3:]], axis=-1)


@partial(jax.jit, static_argnames=("n_out", "method"))
def crop_box(
    points: Array,
    mask: Array,
    centre: Array,
    half_extent: Union[float, Array],
    n_out: int,
    key: Optional[Array] = None,
    method: Optional[str] = None,
) -> tuple[Array, Array, Array]:
    """Fixed-size crop of the valid points inside an axis-aligned box.

    Args:
      points: (N, C), xyz first; mask: (N,) bool; centre: (3,); half_extent: scalar or (3,) metres.
      n_out: output size (static).
      key: PRNG key for ``method="random"``.
      method: how to subsample when more than n_out points are inside: "random" (needs key),
        "fps" (farthest point sampling, deterministic) or "first" (lowest indices). Default:
        "random" if a key is given, else "fps".
    Returns:
      crop (n_out, C) (NOT re-centred; invalid rows are zero), crop_mask (n_out,) bool and the
      source indices (n_out,) int32. An empty box gives an all-false mask and zeros, never NaN.
    """
    method = method or ("random" if key is not None else "fps")
    half = jnp.broadcast_to(jnp.asarray(half_extent, jnp.float32), (3,))
    inside = mask & jnp.all(jnp.abs(points[:, :3] - centre[None, :3]) <= half, axis=-1)
    num = points.shape[0]
    if method == "random":
        if key is None:
            raise ValueError("crop_box(method='random') needs a PRNG key")
        score = jnp.where(inside, jax.random.uniform(key, (num,)), -1.0)
        top, idx = jax.lax.top_k(score, n_out)
        valid = top >= 0.0
    elif method == "fps":
        idx, valid = farthest_point_sample(points, inside, n_out)
    elif method == "first":
        order = jnp.where(inside, jnp.arange(num, dtype=jnp.int32), num)
        first = -jax.lax.top_k(-order, n_out)[0]
        valid = first < num
        idx = jnp.where(valid, first, 0)
    else:
        raise ValueError(f"crop_box: unknown method {method!r} (random, fps, first)")
    idx = idx.astype(jnp.int32)
    crop = jnp.where(valid[:, None], points[idx], 0.0)
    return crop, valid, idx


@partial(jax.jit, static_argnames=("max_q",))
def grid_queries(points: Array, mask: Array, voxel: float, max_q: int) -> tuple[Array, Array]:
    """One query per occupied voxel: the valid point nearest its voxel's centre.

    Args:
      points: (N, 3+) (xyz used); mask: (N,) bool; voxel: edge length in metres; max_q: static.
    Returns:
      queries (max_q, 3) and qmask (max_q,) bool. If more than max_q voxels are occupied, max_q of
      them are chosen by farthest point sampling (deterministic, spatially even). Invalid rows are 0.
    """
    xyz = points[:, :3].astype(jnp.float32)
    cell = jnp.floor(xyz / voxel)
    dist_c = jnp.sum((xyz - (cell + 0.5) * voxel) ** 2, axis=-1)
    cell = cell.astype(jnp.int32)
    big = jnp.int32(2**30)  # masked points sort last, after every real voxel
    cx, cy, cz = (jnp.where(mask, cell[:, i], big) for i in range(3))
    order = jnp.lexsort((dist_c, cz, cy, cx))
    sc = jnp.stack([cx[order], cy[order], cz[order]], axis=-1)
    new_voxel = jnp.concatenate([jnp.array([True]), jnp.any(sc[1:] != sc[:-1], axis=-1)])
    rep = new_voxel & mask[order]
    sxyz = xyz[order]
    idx, valid = farthest_point_sample(sxyz, rep, max_q)
    q = jnp.where(valid[:, None], sxyz[idx], 0.0)
    return q, valid
