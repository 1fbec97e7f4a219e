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
    """(n_query,) int32 query frames spread evenly over ``[0, n_frames)``, starting at 0."""
    if n_frames <= 0 or n_query <= 0:
        raise ValueError(f"need n_frames > 0 and n_query > 0, got {n_frames} and {n_query}")
    n_query = min(n_query, n_frames)
    return (np.arange(n_query) * n_frames // n_query).astype(np.int32)


def _sample_frame(key: jax.Array, mask: jax.Array, n: int) -> jax.Array:
    """(n,) indices of valid entries of ``mask`` (N,): without replacement while enough are valid,
    then cycling through them again; index of a padding entry only if none is valid."""
    prio = jnp.where(mask, jax.random.uniform(key, mask.shape), 2.0)
    order = jnp.argsort(prio)
    n_valid = jnp.maximum(jnp.sum(mask), 1)
    return order[jnp.arange(n) % n_valid]


def sample_tracks(key: jax.Array, clouds: Cloud, n_tracks: int, n_query: int):
    """Sample ``n_tracks`` points of an episode's clouds (leading axis T) at ``n_query`` frames.

    The tracks are split evenly over the query frames (the last gets fewer when M is not a
    multiple of their number) and drawn uniformly among that frame's valid points. Returns body (M,) int32, local (M, 3),
    query_frame (M,) int32.
    """
    n_frames = clouds.mask.shape[0]
    q = query_frames(n_frames, n_query)
    per = -(-n_tracks // len(q))
    idx = jax.vmap(lambda k, t: _sample_frame(k, clouds.mask[t], per))(
        jax.random.split(key, len(q)), jnp.asarray(q))  # (Q, per)
    rows = jnp.repeat(jnp.asarray(q), per)[:n_tracks]
    cols = idx.reshape(-1)[:n_tracks]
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
                   n_tracks: int, n_query: int, tol: float) -> Tracks:
    """Ground-truth tracks of one episode: sample at query frames, carry, check visibility.

    clouds: the episode's clouds (leading axis T); xpos (T, nbody, 3), xquat (T, nbody, 4) body
    poses and geom_xpos (T, ngeom, 3), geom_xmat (T, ngeom, 3, 3) geom poses at the same frames
    (what ``env.Frame`` records). Batch episodes with ``jax.vmap``.
    """
    body, local, qf = sample_tracks(key, clouds, n_tracks, n_query)
    pts = carry(body, local, xpos, quat_to_mat(xquat))
    vis = visibility(cam, m, d, geom_xpos, geom_xmat, body, pts, tol)
    return Tracks(tracks=pts, visible=vis, query_frame=qf, body=body, local=local)
