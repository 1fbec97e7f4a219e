"""Static / moving tracks by trajectory width (numpy only).

The width of a trajectory is the largest distance between two of its points over the horizon
window (the paper's noise-robust motion statistic); a track is static when its width is below
DataConfig.static_threshold and moving otherwise (width >= threshold, here, in ``flow`` and in
``data_pipeline``). The window at flow-state frame f holds frames f, f+s, ..., f+T*s
that lie inside the episode (later ones would repeat the last frame, which leaves the width
unchanged).

The axis-aligned extent of the window bounds the width: largest side <= width <= diagonal. So
``window_motion`` settles almost every (track, frame) once per episode from sliding-window
extents, and only the few undecided ones need pairwise distances (``static_tracks``).
"""
from __future__ import annotations

import numpy as np

STATIC, MOVING, UNSURE = 0, 1, 2


def trajectory_width(tracks: np.ndarray, visible: np.ndarray | None = None) -> np.ndarray:
    """(M, W, 3), (M, W) bool or None -> (M,) float32: largest distance (m) between two visible
    points of each track; 0 with fewer than two. ``flow.trajectory_width`` is its jax twin."""
    vis = np.ones(tracks.shape[:2], bool) if visible is None else np.asarray(visible, bool)
    width = np.zeros(len(tracks), np.float32)
    for t in range(tracks.shape[1]):  # W passes of (M, W): no (M, W, W) buffer
        d = np.linalg.norm(tracks - tracks[:, t:t + 1], axis=-1)
        width = np.maximum(width, np.where(vis & vis[:, t:t + 1], d, 0.0).max(axis=1))
    return width


def static_tracks(tracks: np.ndarray, threshold: float) -> np.ndarray:
    """(M, W, 3) -> (M,) bool: width (max pairwise distance) below ``threshold``; exact."""
    ext = tracks.max(1) - tracks.min(1)
    static = np.linalg.norm(ext, axis=-1) < threshold
    unsure = np.flatnonzero(~static & (ext.max(-1) < threshold))
    if unsure.size:
        tr = tracks[unsure]
        d2 = np.sum((tr[:, :, None] - tr[:, None]) ** 2, -1).max((1, 2))
        static[unsure] = d2 < threshold ** 2
    return static


def window_extent(tracks: np.ndarray, horizon: int, stride: int) -> np.ndarray:
    """(M, T_ep, 3) -> (M, T_ep, 3): per-axis extent (max - min) of every flow window.

    Window f = frames f + stride * i, i = 0..horizon, clipped to the episode. Computed by
    doubling (sparse-table) max/min over the edge-padded sequence: O(M T log horizon).
    """
    m, n, _ = tracks.shape
    length = horizon + 1
    pad = np.concatenate([tracks, np.repeat(tracks[:, -1:], stride * horizon, 1)], 1)
    hi, lo, span = pad, pad, 1
    while 2 * span <= length:
        k = hi.shape[1] - span * stride
        hi = np.maximum(hi[:, :k], hi[:, span * stride:span * stride + k])
        lo = np.minimum(lo[:, :k], lo[:, span * stride:span * stride + k])
        span *= 2
    off = (length - span) * stride
    return (np.maximum(hi[:, :n], hi[:, off:off + n])
            - np.minimum(lo[:, :n], lo[:, off:off + n]))


def window_motion(tracks: np.ndarray, horizon: int, stride: int,
                  threshold: float) -> np.ndarray:
    """(M, T_ep, 3) -> (M, T_ep) int8: STATIC, MOVING or UNSURE for the window at each frame."""
    ext = window_extent(tracks, horizon, stride)
    out = np.full(ext.shape[:2], UNSURE, np.int8)
    out[np.linalg.norm(ext, axis=-1) < threshold] = STATIC
    out[ext.max(-1) >= threshold] = MOVING
    return out
