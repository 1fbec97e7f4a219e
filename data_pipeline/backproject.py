"""Depth image -> world-frame point cloud, and the workspace crop (numpy, vectorised)."""
from __future__ import annotations

import numpy as np


def pixel_rays(height: int, width: int, intrinsics: np.ndarray) -> np.ndarray:
    """(H*W, 3) float32 camera-frame rays with z = 1 through every pixel centre, row-major.

    OpenCV pinhole convention: x right, y down, z forward; pixel (u, v) is centred at integer (u, v).
    """
    k = np.asarray(intrinsics, np.float64)
    v, u = np.mgrid[0:height, 0:width]
    # Solving K [x, y, 1]^T = [u, v, 1]^T handles a skew term too.
    y = (v - k[1, 2]) / k[1, 1]
    x = (u - k[0, 2] - k[0, 1] * y) / k[0, 0]
    rays = np.stack([x, y, np.ones_like(x)], axis=-1).reshape(-1, 3)
    return rays.astype(np.float32)


def transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (..., 3) points."""
    pose = np.asarray(pose, np.float32)
    return points @ pose[:3, :3].T + pose[:3, 3]


def backproject(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, min_depth: float,
                max_depth: float, rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World-frame points of every pixel.

    Args:
      depth: (H, W) metres along the optical axis; 0 or out of [min_depth, max_depth] = invalid.
      intrinsics: (3, 3) pixels. extrinsics: (4, 4) camera -> world.
      rays: optional cached ``pixel_rays(H, W, intrinsics)``.
    Returns:
      xyz (H*W, 3) float32 metres in the world frame (row-major pixels), valid (H*W,) bool.
    """
    h, w = depth.shape
    if rays is None:
        rays = pixel_rays(h, w, intrinsics)
    z = depth.reshape(-1).astype(np.float32)
    valid = np.isfinite(z) & (z >= min_depth) & (z <= max_depth)
    xyz = transform(rays * z[:, None], extrinsics)
    return xyz.astype(np.float32, copy=False), valid


def in_box(xyz: np.ndarray, lo, hi) -> np.ndarray:
    """(N,) bool: points inside the axis-aligned world box [lo, hi] (metres)."""
    inside = np.ones(xyz.shape[:-1], bool)
    for axis in range(3):  # per axis: cheaper than a (N, 3) comparison reduced over its last axis
        c = xyz[..., axis]
        inside &= (c >= np.float32(lo[axis])) & (c <= np.float32(hi[axis]))
    return inside
