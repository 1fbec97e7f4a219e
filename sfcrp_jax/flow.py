"""Scene-flow targets, the moving/static query split, in-box queries and ADE/FDE (pure jax).

Shapes are single-instance; batch with ``jax.vmap``. A track here is a trajectory
``(T+1, 3)`` in metres starting at the flow-state frame f: index 0 is the query start F_0 and
indices 1..T are the targets F_1..F_T.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sfcrp_jax import geometry
from sfcrp_jax.config import QueryConfig


def flow_offsets(tracks: jnp.ndarray) -> jnp.ndarray:
    """Training target ``F_i - F_0`` for i = 1..T: (..., T+1, 3) -> (..., T, 3)."""
    return tracks[..., 1:, :] - tracks[..., :1, :]


def trajectory_width(track: jnp.ndarray, valid: jnp.ndarray) -> jnp.ndarray:
    """Largest distance (m) between any two valid points of one trajectory (T, 3), (T,) -> ().

    The paper's noise-robust "is it moving" statistic; 0 for fewer than two valid points.
    """
    d = jnp.sqrt(jnp.sum((track[:, None] - track[None]) ** 2, -1) + 1e-20)
    pair = valid[:, None] & valid[None, :]
    return jnp.max(jnp.where(pair, d, 0.0))


def moving_tracks(tracks: jnp.ndarray, valid: jnp.ndarray, threshold: float) -> jnp.ndarray:
    """(M, T+1, 3), (M, T+1) -> (M,) bool: trajectory width at or above ``threshold`` metres
    (static = below it, as in ``data.track_motion``)."""
    return jax.vmap(trajectory_width)(tracks, valid) >= threshold


def _rank_within(category: jnp.ndarray, u: jnp.ndarray) -> jnp.ndarray:
    """Rank of each element among those of its category by ascending ``u`` (others: large)."""
    key = jnp.where(category, u, 2.0)
    return jnp.argsort(jnp.argsort(key))


def _gather_selected(selected: jnp.ndarray, u: jnp.ndarray, n: int):
    """Indices (n,) of the selected elements first (random order), then padding; and their mask."""
    score = jnp.where(selected, 1.0 + u, u - 2.0)
    _, idx = jax.lax.top_k(score, n)
    return idx.astype(jnp.int32), selected[idx]


def select_queries(key: jax.Array, tracks: jnp.ndarray, visible: jnp.ndarray,
                   track_mask: jnp.ndarray, n_queries: int, threshold: float):
    """The paper's training query subset: p_m ~ U(0,1), round(p_m Nq) moving tracks, rest static.

    If one category is short the other fills in; with fewer than Nq usable tracks the tail is
    padding (mask false).
    Args:
      tracks: (M, T+1, 3) m; visible: (M, T+1) bool; track_mask: (M,) usable tracks.
      n_queries: Nq (static); threshold: static/moving width threshold (m).
    Returns:
      idx (Nq,) int32 into the tracks, qmask (Nq,) bool, moving (Nq,) bool.
    """
    k_u, k_p = jax.random.split(key)
    u = jax.random.uniform(k_u, track_mask.shape)
    moving = moving_tracks(tracks, visible & track_mask[:, None], threshold) & track_mask
    static = track_mask & ~moving
    n_mov_avail, n_sta_avail = jnp.sum(moving), jnp.sum(static)
    n_mov = jnp.round(jax.random.uniform(k_p) * n_queries).astype(jnp.int32)
    n_mov = jnp.minimum(jnp.maximum(n_mov, n_queries - n_sta_avail), n_mov_avail)
    selected = (moving & (_rank_within(moving, u) < n_mov)) | (
        static & (_rank_within(static, u) < n_queries - n_mov))
    idx, qmask = _gather_selected(selected, u, n_queries)
    return idx, qmask, moving[idx] & qmask


def random_queries(key: jax.Array, track_mask: jnp.ndarray, n_queries: int):
    """Uniformly random subset of usable tracks: idx (Q,) int32, qmask (Q,) bool with
    Q = min(n_queries, M)."""
    u = jax.random.uniform(key, track_mask.shape)
    return _gather_selected(track_mask, u, min(n_queries, track_mask.shape[0]))


def box_track_queries(starts: jnp.ndarray, track_mask: jnp.ndarray, gripper: jnp.ndarray,
                      qcfg: QueryConfig):
    """Evaluation's "Box" queries: tracks chosen as execution chooses its queries.

    The track starts inside the box around the gripper are grid-sampled (one per occupied
    ``grid_voxel``, at most ``max_queries``, ``geometry.grid_queries``) and mapped back to their
    track index. starts (M, 3) m, track_mask (M,), gripper (3,) -> idx (Q,) int32, qmask (Q,)
    with Q = min(max_queries, M).
    """
    n = min(qcfg.max_queries, starts.shape[0])
    half = jnp.broadcast_to(jnp.asarray(qcfg.box_half_extent, jnp.float32), (3,))
    inside = track_mask & jnp.all(jnp.abs(starts - gripper) <= half, axis=-1)
    queries, qmask = geometry.grid_queries(starts, inside, qcfg.grid_voxel, n)
    idx, _, _ = geometry.knn(queries, starts, inside, 1)  # grid picks are track starts: exact
    return idx[:, 0], qmask


def box_queries(cloud: jnp.ndarray, mask: jnp.ndarray, gripper: jnp.ndarray, qcfg: QueryConfig,
                n_crop: int):
    """Execution-time queries: grid-sampled from the box crop of the cloud around the gripper.

    cloud (N, C), mask (N,), gripper (3,) m -> queries (max_queries, 3), qmask (max_queries,).
    ``n_crop`` (static) bounds the number of cropped points considered.
    """
    crop, crop_mask, _ = geometry.crop_box(cloud, mask, gripper, qcfg.box_half_extent, n_crop)
    return geometry.grid_queries(crop, crop_mask, qcfg.grid_voxel, qcfg.max_queries)


def displacement_sums(pred: jnp.ndarray, target: jnp.ndarray, valid: jnp.ndarray) -> dict:
    """Sums and counts for ADE/FDE over absolute positions (m).

    pred, target (..., Q, T, 3) future positions F_1..F_T; valid (..., Q, T) bool.
    ADE averages the error over every valid (query, step); FDE over queries whose final step
    is valid. Sums aggregate over batches; ``ade_fde`` turns them into means.
    """
    err = jnp.sqrt(jnp.sum((pred - target) ** 2, -1) + 1e-20)
    last = valid[..., -1]
    return {
        "ade_sum": jnp.sum(jnp.where(valid, err, 0.0)),
        "ade_count": jnp.sum(valid),
        "fde_sum": jnp.sum(jnp.where(last, err[..., -1], 0.0)),
        "fde_count": jnp.sum(last),
    }


def ade_fde(sums: dict) -> dict:
    """ADE and FDE in metres and centimetres from (summed) ``displacement_sums``."""
    ade = sums["ade_sum"] / jnp.maximum(sums["ade_count"], 1)
    fde = sums["fde_sum"] / jnp.maximum(sums["fde_count"], 1)
    return {"ade_m": ade, "fde_m": fde, "ade_cm": 100.0 * ade, "fde_cm": 100.0 * fde}
