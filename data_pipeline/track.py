"""Point tracking: grid queries, pyramidal Lucas-Kanade with forward-backward checks, import of
CoTracker-style 2D tracks, and lifting of 2D tracks to 3D with gap interpolation."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from data_pipeline.backproject import in_box, transform
from data_pipeline.recording import RecordingError


def grid_pixels(height: int, width: int, stride: int) -> np.ndarray:
    """(Q, 2) float32 pixel (x, y) of a regular grid, ``stride`` px apart, offset half a stride."""
    ys, xs = np.mgrid[stride // 2:height:stride, stride // 2:width:stride]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)


def _lk_step(src, dst, p, window, levels, fb_threshold):
    params = dict(winSize=(window, window), maxLevel=levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    p0 = np.ascontiguousarray(p.reshape(-1, 1, 2), dtype=np.float32)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(src, dst, p0, None, **params)
    pb, stb, _ = cv2.calcOpticalFlowPyrLK(dst, src, p1, None, **params)
    p1 = p1.reshape(-1, 2)
    h, w = src.shape
    fb = np.linalg.norm(pb.reshape(-1, 2) - p, axis=1)
    inside = (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
    return p1, st.ravel().astype(bool) & stb.ravel().astype(bool) & (fb < fb_threshold) & inside


def lk_track(gray: np.ndarray, query_frame: int, queries: np.ndarray, window: int, levels: int,
             fb_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Track pixels from ``query_frame`` forwards and backwards through a video.

    Each frame-to-frame step runs LK both ways; a point whose round trip misses its start by
    ``fb_threshold`` px or more (or fails, or leaves the image) is lost from then on.
    Args:
      gray: (T, H, W) uint8. queries: (Q, 2) pixel (x, y) at ``query_frame``.
    Returns:
      pixels (T, Q, 2) float32 (lost points hold their last position), visible (T, Q) bool.
    """
    t_len = len(gray)
    q = len(queries)
    pix = np.zeros((t_len, q, 2), np.float32)
    vis = np.zeros((t_len, q), bool)
    pix[query_frame] = queries
    vis[query_frame] = True
    for step in (1, -1):
        alive = np.ones(q, bool)
        cur = queries.astype(np.float32).copy()
        t = query_frame
        while 0 <= t + step < t_len and alive.any():
            nxt, ok = _lk_step(gray[t], gray[t + step], cur[alive], window, levels, fb_threshold)
            idx = np.flatnonzero(alive)
            cur[idx[ok]] = nxt[ok]
            alive[idx[~ok]] = False
            t += step
            pix[t] = cur
            vis[t] = alive
        for rest in range(t + step, t_len if step > 0 else -1, step):
            pix[rest] = cur
    return pix, vis


def _squeeze_batch(a: np.ndarray, ndim: int) -> np.ndarray:
    return a[0] if a.ndim == ndim + 1 and a.shape[0] == 1 else a


def load_tracks(path: str | Path, n_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read CoTracker-style 2D tracks.

    ``path`` is either an ``.npz`` with ``tracks`` (or ``pred_tracks``) (T, N, 2) pixels (x, y),
    ``visibility`` (or ``pred_visibility``) (T, N), and optionally ``queries`` (N, 3) as (t, x, y)
    or ``query_frame`` (N,); or a folder with ``tracks.npy``, ``visibility.npy`` [, ``queries.npy``].
    A leading batch axis of size 1 (CoTracker's output) is dropped. Without queries, a track's
    query frame is its first visible frame.
    Returns pixels (T, N, 2) float32, visible (T, N) bool, query_frame (N,) int32.
    """
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        elif path.is_dir():
            arrays = {p.stem: np.load(p, allow_pickle=False) for p in path.glob("*.npy")}
        else:
            raise RecordingError(f"{path}: tracks must be an .npz file or a folder of .npy files")
    except (ValueError, OSError, EOFError) as e:
        raise RecordingError(f"{path}: unreadable tracks: {e}") from None
    tr = arrays.get("tracks", arrays.get("pred_tracks"))
    vi = arrays.get("visibility", arrays.get("pred_visibility"))
    if tr is None or vi is None:
        raise RecordingError(f"{path}: needs 'tracks' (T, N, 2) and 'visibility' (T, N); has {sorted(arrays)}")
    tr, vi = _squeeze_batch(tr, 3), _squeeze_batch(vi, 2)
    if tr.ndim != 3 or tr.shape[0] != n_frames or tr.shape[2] != 2:
        raise RecordingError(f"{path}: 'tracks' shape {tr.shape}, expected ({n_frames}, N, 2)")
    if vi.shape != tr.shape[:2]:
        raise RecordingError(f"{path}: 'visibility' shape {vi.shape}, expected {tr.shape[:2]}")
    if not np.all(np.isfinite(tr)):
        raise RecordingError(f"{path}: 'tracks' has non-finite pixels")
    vis = vi > 0.5 if np.issubdtype(vi.dtype, np.floating) else vi.astype(bool)
    if "queries" in arrays:
        qf = _squeeze_batch(arrays["queries"], 2)[:, 0]
    elif "query_frame" in arrays:
        qf = arrays["query_frame"]
    else:
        qf = np.argmax(vis, axis=0)
    qf = np.asarray(qf).astype(np.int32)
    if qf.shape != (tr.shape[1],) or qf.min(initial=0) < 0 or qf.max(initial=0) >= n_frames:
        raise RecordingError(f"{path}: query frames must be (N,) in [0, {n_frames}), got shape {qf.shape}")
    return tr.astype(np.float32), vis, qf


def lift_tracks(pixels: np.ndarray, visible: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray,
                extrinsics: np.ndarray, min_depth: float, max_depth: float, workspace_min,
                workspace_max) -> tuple[np.ndarray, np.ndarray]:
    """Lift 2D tracks to world-frame 3D with the depth at each tracked pixel.

    The depth is read at the nearest pixel (no blending across object edges); x, y use the
    sub-pixel track position. Invalid depth or a point outside the workspace box -> not visible.
    Args:
      pixels: (T, M, 2) px (x, y). visible: (T, M). depth: (T, H, W) metres.
    Returns:
      xyz (M, T, 3) float32 world metres (undefined where not visible), visible (M, T) bool.
    """
    t_len, h, w = depth.shape
    x, y = pixels[..., 0], pixels[..., 1]
    u, v = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z = depth[np.arange(t_len)[:, None], np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)]
    ok = visible & inside & (z >= min_depth) & (z <= max_depth)
    k = np.asarray(intrinsics, np.float64)
    yc = (y - k[1, 2]) / k[1, 1]
    xc = (x - k[0, 2] - k[0, 1] * yc) / k[0, 0]
    cam = np.stack([xc * z, yc * z, z], axis=-1).astype(np.float32)
    xyz = transform(cam, extrinsics)
    ok &= in_box(xyz, workspace_min, workspace_max)
    return np.ascontiguousarray(xyz.transpose(1, 0, 2)), np.ascontiguousarray(ok.T)


def fill_gaps(xyz: np.ndarray, visible: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linearly interpolate invisible runs of at most ``max_gap`` frames between two visible frames.

    Args: xyz (M, T, 3), visible (M, T).
    Returns xyz (M, T, 3) (remaining invisible frames hold the nearest visible position, so all
    values are finite), visible (M, T) including filled frames, interpolated (M, T) flags.
    """
    m, t_len = visible.shape
    idx = np.broadcast_to(np.arange(t_len), (m, t_len))
    prev = np.maximum.accumulate(np.where(visible, idx, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(visible, idx, t_len)[:, ::-1], axis=1)[:, ::-1]
    has_prev, has_next = prev >= 0, nxt < t_len
    filled = ~visible & has_prev & has_next & (nxt - prev - 1 <= max_gap)
    pi, ni = np.clip(prev, 0, t_len - 1), np.clip(nxt, 0, t_len - 1)
    rows = np.arange(m)[:, None]
    a, b = xyz[rows, pi], xyz[rows, ni]
    frac = ((idx - prev) / np.maximum(nxt - prev, 1)).astype(np.float32)[..., None]
    hold = np.where(has_prev[..., None], a, b)
    hold = np.where((has_prev | has_next)[..., None], hold, 0.0)
    out = np.where(visible[..., None], xyz, np.where(filled[..., None], a + frac * (b - a), hold))
    return out.astype(np.float32), visible | filled, filled
