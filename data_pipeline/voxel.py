"""Voxel-grid downsampling, fixed-size sampling and optional statistical outlier removal."""
from __future__ import annotations

import numpy as np

# Voxel keys are int64; grids with more cells than this cannot be linearised.
_MAX_CELLS = 2 ** 62


def voxel_downsample(xyz: np.ndarray, features: np.ndarray, voxel_size: float,
                     labels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average the points (and their features) falling into each occupied voxel.

    The grid is anchored at the world origin: voxel index = floor(xyz / voxel_size). Points with
    different ``labels`` (e.g. the robot/hand seg flag) are never merged, so a voxel on the
    boundary between the robot and the scene yields one point of each.

    Args:
      xyz: (N, 3) metres. features: (N, C) averaged per voxel (e.g. rgb).
      voxel_size: metres, > 0. labels: optional (N,) non-negative ints kept apart.
    Returns:
      xyz (V, 3) float32 voxel means, features (V, C) float32 means, labels (V,) int64, sorted by
      voxel key (deterministic).
    """
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    xyz = np.asarray(xyz, np.float32)
    features = np.asarray(features, np.float32).reshape(len(xyz), -1)
    labels = np.zeros(len(xyz), np.int64) if labels is None else np.asarray(labels, np.int64)
    if len(xyz) == 0:
        return xyz.reshape(0, 3), features.reshape(0, features.shape[1]), labels
    # Axis-major (3, N) so every pass below reads contiguous memory.
    cell = np.empty((3, len(xyz)), np.float32)  # C order: a plain xyz.T / v would stay strided
    np.divide(xyz.T, np.float32(voxel_size), out=cell)
    np.floor(cell, out=cell)
    cell -= cell.min(axis=1, keepdims=True)
    dims = tuple(int(d) + 1 for d in cell.max(axis=1)) + (int(labels.max()) + 1,)
    if float(np.prod(np.asarray(dims, np.float64))) >= _MAX_CELLS:
        raise ValueError(f"voxel grid too large ({list(dims[:3])} cells at voxel_size {voxel_size})")
    key = np.ravel_multi_index((*cell.astype(np.intp), labels), dims).astype(np.int64, copy=False)
    sorted_key, order = _sort_keys(key)
    new_cell = np.r_[True, sorted_key[1:] != sorted_key[:-1]]
    inverse = np.empty(len(key), np.int64)
    inverse[order] = np.cumsum(new_cell) - 1  # voxel id of every input point
    n_vox = int(inverse.max()) + 1 if len(key) else 0
    counts = np.bincount(inverse, minlength=n_vox)
    means = np.stack([np.bincount(inverse, weights=a[:, c], minlength=n_vox)
                      for a in (xyz, features) for c in range(a.shape[1])], axis=1)
    means = (means / counts[:, None]).astype(np.float32)
    return means[:, :3], means[:, 3:], sorted_key[new_cell] % dims[3]


def _sort_keys(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted keys, stable argsort) of non-negative int64 keys.

    When key and row index fit together in 63 bits, one plain integer sort of the packed values
    gives both, several times faster than an argsort.
    """
    index_bits = max(int(len(key) - 1).bit_length(), 1)
    if int(key.max()).bit_length() + index_bits <= 63:
        packed = np.sort((key << index_bits) | np.arange(len(key), dtype=np.int64))
        return packed >> index_bits, packed & ((1 << index_bits) - 1)
    order = np.argsort(key, kind="stable")
    return key[order], order


def sample_fixed(points: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Exactly ``n`` rows: a uniform random subset (order kept) if there are more, zero-padded if fewer.

    Returns (n, C) points and an (n,) bool mask of real rows.
    """
    v = len(points)
    mask = np.zeros(n, bool)
    out = np.zeros((n,) + points.shape[1:], np.float32)
    if v > n:
        idx = np.sort(rng.choice(v, size=n, replace=False))
        out[:] = points[idx]
        mask[:] = True
    else:
        out[:v] = points
        mask[:v] = True
    return out, mask


def statistical_outliers(xyz: np.ndarray, nb_neighbors: int, std_ratio: float) -> np.ndarray:
    """(N,) bool keep-mask from open3d's statistical outlier removal (the optional open3d extra).

    A point is dropped when its mean distance to ``nb_neighbors`` neighbours exceeds the global
    mean by more than ``std_ratio`` standard deviations.
    """
    try:
        import open3d as o3d
    except ImportError as e:
        raise RuntimeError(
            "pipeline.outlier_removal=true needs open3d: pip install 'sfcrp_jax[open3d]' "
            f"(import failed: {e})"
        ) from None
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    keep = np.zeros(len(xyz), bool)
    keep[np.asarray(kept, np.int64)] = True
    return keep
