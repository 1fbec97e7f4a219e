"""Ground-truth 3D tracks: visible points carried rigidly along their bodies' poses.

A rendered point keeps the body it lies on and its coordinates in that body's frame
(``Frame.body`` / ``Frame.local``, carried through ``Cloud``); its position at frame t is
``xpos[t, body] + xmat[t, body] @ local``. This is the simulator's exact counterpart of 2D
tracking + depth lifting. A track is visible at frame t when it lies in the camera's view and
the camera ray towards it hits its own body within ``tol`` of its depth (occluded points and
points on the far side of their own body are not).

Output layout is the dataset store's: ``tracks (M, T, 3)``, ``track_visible (M, T)``,
``track_query_frame (M,)``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from sfcrp_jax.sim.mjx_quiet import mjx

from sfcrp_jax.sim.camera import Camera, cast, quat_to_mat
from sfcrp_jax.sim.cloud import Cloud


class Tracks(NamedTuple):
    """tracks (M, T, 3) world positions (m); visible (M, T) bool; query_frame (M,) int32;
    body (M,) int32 (-1: no point was available); local (M, 3) body-frame coordinates (m)."""

    tracks: jax.Array
    visible: jax.Array
    query_frame: jax.Array
    body: jax.Array
    local: jax.Array


def carry(body: jax.Array, local: jax.Array, xpos: jax.Array, xmat: jax.Array) -> jax.Array:
    """Positions over time of body-fixed points.

    body (M,) int32 (-1 reads as the world body); local (M, 3) m; xpos (T, nbody, 3) and
    xmat (T, nbody, 3, 3) body poses -> (M, T, 3) world positions (m).
    """
    b = jnp.maximum(body, 0)
    world = xpos[:, b] + jnp.einsum("tmij,mj->tmi", xmat[:, b], local)
    return jnp.swapaxes(world, 0, 1)


def query_frames(n_frames: int, n_query: int) -> np.ndarray:
    """(n_query,) int32 query frames spread evenly over ``[0, n_frames)``, starting at 0
    (min(n_query, n_frames) of them). Numpy; ``query_frames_jnp`` is its traced twin."""
    if n_frames <= 0 or n_query <= 0:
        raise ValueError(f"need n_frames > 0 and n_query > 0, got {n_frames} and {n_query}")
    n_query = min(n_query, n_frames)
    return (np.arange(n_query) * n_frames // n_query).astype(np.int32)


def query_frames_jnp(n_frames, n_query: int):
    """``query_frames`` for a length that may be traced: n_frames () int >= 1 (a Python int or
    a traced array), n_query a static int >= 1.

    Returns (frames (n_query,) int32, count () int32): count = min(n_query, n_frames), the
    first count entries of frames equal ``query_frames(n_frames, n_query)`` and the rest are 0
    (padding, a valid frame)."""
    if n_query <= 0:
        raise ValueError(f"need n_query > 0, got {n_query}")
    if isinstance(n_frames, (int, np.integer)) and n_frames <= 0:
        raise ValueError(f"need n_frames > 0, got {n_frames}")
    length = jnp.asarray(n_frames, jnp.int32)
    count = jnp.minimum(jnp.int32(n_query), length)
    i = jnp.arange(n_query, dtype=jnp.int32)
    frames = jnp.where(i < count, i * length // jnp.maximum(count, 1), 0)
    return frames.astype(jnp.int32), count


def _sample_frame(key: jax.Array, mask: jax.Array, n: int) -> jax.Array:
    """(n,) indices of valid entries of ``mask`` (N,): without replacement while enough are valid,
    then cycling through them again; index of a padding entry only if none is valid."""
    prio = jnp.where(mask, jax.random.uniform(key, mask.shape), 2.0)
    order = jnp.argsort(prio)
    n_valid = jnp.maximum(jnp.sum(mask), 1)
    return order[jnp.arange(n) % n_valid]


def sample_tracks(key: jax.Array, clouds: Cloud, n_tracks: int, n_query: int,
                  n_frames=None):
    """Sample ``n_tracks`` points of an episode's clouds (leading axis T) at ``n_query`` frames.

    The query frames are ``query_frames(L, n_query)`` of the episode's length L: ``n_frames``,
    an int or a traced () int in [1, T] (the clouds past it are padding and are never
    sampled), or T when None. The tracks are split evenly over the query frames (the last gets
    fewer when M is not a multiple of their number) and drawn uniformly among that frame's
    valid points. Returns body (M,) int32, local (M, 3), query_frame (M,) int32.
    """
    q, count = query_frames_jnp(clouds.mask.shape[0] if n_frames is None else n_frames,
                                n_query)
    per = (n_tracks + count - 1) // count  # tracks per query frame (traced)
    # each query frame draws as many points as the most it can get (n_tracks, one query frame)
    idx = jax.vmap(lambda k, t: _sample_frame(k, clouds.mask[t], n_tracks))(
        jax.random.split(key, n_query), q)  # (n_query, M)
    j = jnp.arange(n_tracks)
    slot = j // per  # < count
    rows = q[slot]
    cols = idx[slot, j - slot * per]
    ok = clouds.mask[rows, cols]
    body = jnp.where(ok, clouds.body[rows, cols], -1)
    local = jnp.where(ok[:, None], clouds.local[rows, cols], 0.0)
    return body, local, rows.astype(jnp.int32)


def visibility(cam: Camera, m: mjx.Model, d: mjx.Data, geom_xpos: jax.Array,
               geom_xmat: jax.Array, body: jax.Array, points: jax.Array, tol: float) -> jax.Array:
    """(M, T) bool: track m seen by the camera at frame t.

    d: any MJX data of the model (its geom poses are replaced frame by frame);
    geom_xpos (T, ngeom, 3), geom_xmat (T, ngeom, 3, 3) geom poses; body (M,) int32;
    points (M, T, 3) carried positions (m); tol: depth tolerance (m). Frames are processed one
    at a time (lax.map), M rays each.
    """
    rot = cam.extrinsics[:3, :3]
    fx, fy, cx, cy = cam.intrinsics[0, 0], cam.intrinsics[1, 1], cam.intrinsics[0, 2], cam.intrinsics[1, 2]

    def frame(args):
        gpos, gmat, pts = args
        dt = d.replace(geom_xpos=gpos, geom_xmat=gmat)
        pc = (pts - cam.origin) @ rot  # camera coordinates
        z = pc[:, 2]
        front = z > 1e-6
        zs = jnp.where(front, z, 1.0)
        u, v = fx * pc[:, 0] / zs + cx, fy * pc[:, 1] / zs + cy
        in_view = (front & (z <= cam.max_depth) & (u >= -0.5) & (u <= cam.width - 0.5)
                   & (v >= -0.5) & (v <= cam.height - 0.5))
        dist, geom = cast(cam, m, dt, (pts - cam.origin) / zs[:, None])
        same = (geom >= 0) & (cam.geom_body[jnp.maximum(geom, 0)] == body)
        return in_view & same & (jnp.abs(dist - z) <= tol)

    vis = jax.lax.map(frame, (geom_xpos, geom_xmat, jnp.swapaxes(points, 0, 1)))
    return vis.T


def episode_tracks(key: jax.Array, cam: Camera, m: mjx.Model, d: mjx.Data, clouds: Cloud,
                   xpos: jax.Array, xquat: jax.Array, geom_xpos: jax.Array, geom_xmat: jax.Array,
                   n_tracks: int, n_query: int, tol: float, n_frames=None) -> Tracks:
    """Ground-truth tracks of one episode: sample at query frames, carry, check visibility.

    clouds: the episode's clouds (leading axis T); xpos (T, nbody, 3), xquat (T, nbody, 4) body
    poses and geom_xpos (T, ngeom, 3), geom_xmat (T, ngeom, 3, 3) geom poses at the same frames
    (what ``env.Frame`` records). n_frames: the episode's length L when only its first L of the
    T frames belong to it (an int or a traced () int in [1, T]; None: T): the query frames
    are spread over [0, L) (``sample_tracks``); tracks and visibility still cover all T frames,
    the caller cuts them to L. Batch episodes with ``jax.vmap``.
    """
    body, local, qf = sample_tracks(key, clouds, n_tracks, n_query, n_frames)
    pts = carry(body, local, xpos, quat_to_mat(xquat))
    vis = visibility(cam, m, d, geom_xpos, geom_xmat, body, pts, tol)
    return Tracks(tracks=pts, visible=vis, query_frame=qf, body=body, local=local)
