"""Camera frame -> fixed-size scene cloud: workspace crop, voxel downsampling, pad to N.

Static shapes throughout, so it jits and vmaps over environments and frames:

1. pixels that are valid and inside the workspace box get an integer voxel key (the voxel grid
   starts at ``workspace_min``); the rest get a sentinel key;
2. a stable sort by key keeps the first pixel (lowest pixel index) of every occupied voxel, so
   a voxel's point is a real surface point with its own colour, body and local coordinates;
3. if more than N voxels are occupied, N of them are kept: evenly strided over the voxel order
   without a key, uniformly at random without replacement with one;
4. the kept points, in voxel order, fill the first entries; the rest is zero padding with
   ``mask`` False and ``body`` -1.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax.sim.mjx_quiet import mjx

from sfcrp_jax.sim.camera import Camera, Frame, posed, render

_SENTINEL = np.iinfo(np.int32).max


class Cloud(NamedTuple):
    """points (N, 7) [xyz (m, world), rgb in [0, 1], seg flag]; mask (N,) bool; body (N,) int32
    (-1 in padding); local (N, 3) point in its body's frame (m). Batches add leading axes."""

    points: jax.Array
    mask: jax.Array
    body: jax.Array
    local: jax.Array


def voxel_grid(cam: Camera) -> np.ndarray:
    """(3,) int number of voxels per axis of the camera's workspace box."""
    ext = np.asarray(cam.workspace_max) - np.asarray(cam.workspace_min)
    dims = np.ceil(ext / cam.voxel_size).astype(np.int64)
    if np.prod(dims) >= _SENTINEL:
        raise ValueError(f"workspace {cam.workspace_min}..{cam.workspace_max} at voxel size "
                         f"{cam.voxel_size} m has {np.prod(dims)} voxels; at most 2^31 - 2 fit")
    return dims


def voxel_keys(cam: Camera, xyz: jax.Array, keep: jax.Array) -> jax.Array:
    """(P,) int32 voxel index of each point of ``xyz`` (P, 3); sentinel where ``keep`` is False
    or the point lies outside the workspace box."""
    dims = voxel_grid(cam)
    lo, hi = jnp.asarray(cam.workspace_min), jnp.asarray(cam.workspace_max)
    inside = keep & jnp.all((xyz >= lo) & (xyz <= hi), axis=-1)
    ijk = jnp.clip(jnp.floor((xyz - lo) / cam.voxel_size).astype(jnp.int32), 0,
                   jnp.asarray(dims - 1, jnp.int32))
    key = (ijk[:, 0] * int(dims[1]) + ijk[:, 1]) * int(dims[2]) + ijk[:, 2]
    return jnp.where(inside, key, _SENTINEL)


def _choose(n_first: jax.Array, first: jax.Array, n: int, key: Optional[jax.Array]) -> jax.Array:
    """(n,) positions (in sorted order, ascending) of the kept voxels: all of them if <= n, else
    n of them; entries past min(n_first, n) are filler (masked by the caller)."""
    size = first.shape[0]
    if key is None:
        rank = jnp.cumsum(first)  # 1-based rank of each first-of-voxel
        j = jnp.arange(n)
        target = jnp.where(n_first > n, (j * n_first) // n, j) + 1
    else:
        prio = jnp.where(first, jax.random.uniform(key, (size,)), 2.0)
        chosen = jnp.zeros((size,), bool).at[jnp.argsort(prio)[:n]].set(True) & first
        rank = jnp.cumsum(chosen)
        target = jnp.arange(n) + 1
    pos = jnp.searchsorted(rank, target, side="left")
    return jnp.clip(pos, 0, size - 1)


def frame_to_cloud(cam: Camera, frame: Frame, n_points: int,
                   key: Optional[jax.Array] = None) -> Cloud:
    """Crop, voxel-downsample and pad one rendered frame (P pixels) to ``n_points`` points."""
    vkey = voxel_keys(cam, frame.xyz, frame.valid)
    order = jnp.argsort(vkey, stable=True)
    skey = vkey[order]
    first = (skey != _SENTINEL) & jnp.concatenate([jnp.ones((1,), bool), skey[1:] != skey[:-1]])
    n_first = jnp.sum(first)
    pos = _choose(n_first, first, n_points, key)
    mask = jnp.arange(n_points) < jnp.minimum(n_first, n_points)
    src = order[pos]
    feats = jnp.concatenate([frame.xyz, frame.rgb, frame.seg[:, None].astype(frame.xyz.dtype)], -1)
    m1 = mask[:, None]
    return Cloud(
        points=jnp.where(m1, feats[src], 0.0),
        mask=mask,
        body=jnp.where(mask, frame.body[src], -1),
        local=jnp.where(m1, frame.local[src], 0.0),
    )


def episode_clouds(cam: Camera, m: mjx.Model, d: mjx.Data, geom_xpos: jax.Array,
                   geom_xmat: jax.Array, xpos: jax.Array, xquat: jax.Array, n_points: int,
                   key: Optional[jax.Array] = None) -> Cloud:
    """Clouds (leading axis T) of one episode's recorded poses, e.g. ``env.Frame`` fields:
    geom_xpos (T, ngeom, 3), geom_xmat (T, ngeom, 3, 3), xpos (T, nbody, 3), xquat (T, nbody, 4).

    d: any MJX data of the model (poses are replaced per frame). Frames are rendered one at a
    time (lax.map), so per-pixel buffers never exist for the whole episode. With ``key``, each
    frame gets its own depth noise and subsampling keys. Batch episodes with ``jax.vmap``.
    """
    n_frames = xpos.shape[0]
    keys = None if key is None else jax.random.split(key, (n_frames, 2))

    def one(args):
        gx, gm, xp, xq, k = args
        frame = render(cam, m, posed(d, gx, gm, xp, xq), None if k is None else k[0])
        return frame_to_cloud(cam, frame, n_points, None if k is None else k[1])

    return jax.lax.map(one, (geom_xpos, geom_xmat, xpos, xquat, keys))
