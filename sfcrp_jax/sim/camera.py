"""Fixed third-person pinhole depth camera for MJX scenes: one ``mjx.ray`` per pixel.

Conventions (as the real pipeline's RGB-D frames):

- camera frame is OpenCV's: x right, y down, z forward; ``extrinsics`` maps camera -> world;
- pixel ``(u, v)`` (column, row) looks along ``K^-1 [u, v, 1]``; ``K`` has square pixels, the
  principal point at the image centre ``((W-1)/2, (H-1)/2)`` and ``fy = H / (2 tan(fovy/2))``;
- pixels are flattened row-major, ``p = v * W + u``;
- depth is the z coordinate in the camera frame (m), not the distance along the ray: every ray
  direction is scaled to unit camera-z, so ``mjx.ray``'s distance is the depth itself.

A geom's colour is its material's rgba when it has a material and its own rgba is MuJoCo's
default (0.5, 0.5, 0.5, 1), else its own rgba (textures are not sampled). Only the geom groups
on in ``CameraConfig.geomgroup`` are ray-tested: invisible helper geoms in other groups cost
nothing. The MJX model must use the JAX implementation (``impl="jax"``).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from sfcrp_jax.sim.mjx_quiet import mjx

from sfcrp_jax.config import CameraConfig

_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


@dataclasses.dataclass(frozen=True)
class Camera:
    """A fixed camera baked for one model; a pytree (arrays are leaves, the rest is static).

    Arrays: ``origin`` (3,) world position (m); ``dirs`` (H*W, 3) world ray directions with
    unit camera-z; ``intrinsics`` (3, 3); ``extrinsics`` (4, 4) camera -> world;
    ``geom_rgb`` (ngeom, 3) in [0, 1]; ``geom_seg`` (ngeom,) bool robot/hand geom;
    ``geom_body`` (ngeom,) int32 body of each geom.
    """

    origin: jax.Array
    dirs: jax.Array
    intrinsics: jax.Array
    extrinsics: jax.Array
    geom_rgb: jax.Array
    geom_seg: jax.Array
    geom_body: jax.Array
    width: int
    height: int
    max_depth: float
    depth_noise: float
    geomgroup: Tuple[int, ...]
    workspace_min: Tuple[float, float, float]
    workspace_max: Tuple[float, float, float]
    voxel_size: float

    @property
    def n_pixels(self) -> int:
        return self.width * self.height


jax.tree_util.register_dataclass(
    Camera,
    data_fields=["origin", "dirs", "intrinsics", "extrinsics", "geom_rgb", "geom_seg", "geom_body"],
    meta_fields=["width", "height", "max_depth", "depth_noise", "geomgroup", "workspace_min",
                 "workspace_max", "voxel_size"],
)


class Frame(NamedTuple):
    """One rendered frame, per pixel (P = H*W, row-major); batched frames add leading axes.

    depth (P,) camera-z in m, 0 where not valid (noisy when noise is on); xyz (P, 3) world
    point of the (noisy) depth, 0 where not valid; rgb (P, 3) in [0, 1]; seg (P,) bool robot/hand;
    valid (P,) bool hit within max_depth; geom (P,) int32 hit geom or -1; body (P,) int32 hit
    body or -1; local (P, 3) noise-free hit point in its body's frame (m), for tracks.
    """

    depth: jax.Array
    xyz: jax.Array
    rgb: jax.Array
    seg: jax.Array
    valid: jax.Array
    geom: jax.Array
    body: jax.Array
    local: jax.Array


def intrinsics(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """(3, 3) pinhole matrix K for a vertical field of view ``fovy_deg`` (square pixels)."""
    if width <= 0 or height <= 0:
        raise ValueError(f"camera resolution must be positive, got width={width} height={height}")
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"camera fovy must be in (0, 180) degrees, got {fovy_deg}")
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def look_at(pos, lookat, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) camera -> world transform of an OpenCV camera at ``pos`` looking at ``lookat``."""
    pos, lookat, up = (np.asarray(a, np.float64) for a in (pos, lookat, up))
    fwd = lookat - pos
    if np.linalg.norm(fwd) < 1e-9:
        raise ValueError(f"camera pos {pos.tolist()} and lookat {lookat.tolist()} coincide")
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"camera looks along the up axis {up.tolist()}: pose is ambiguous")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    ext = np.eye(4)
    ext[:3, :3] = np.stack([right, down, fwd], axis=1)
    ext[:3, 3] = pos
    return ext


def pixel_rays(k: np.ndarray, extrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H*W, 3) world ray directions of the pixel centres, scaled to unit camera-z."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    cam = pix @ np.linalg.inv(k).T
    return cam @ extrinsics[:3, :3].T


def geom_colours(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom, 3) rgb of each geom: material rgba unless the geom's rgba is set (see module doc)."""
    rgba = np.asarray(model.geom_rgba, np.float32)
    matid = np.asarray(model.geom_matid)
    use_mat = (matid >= 0) & np.all(rgba == _DEFAULT_RGBA, axis=1)
    mat_rgba = np.asarray(model.mat_rgba, np.float32).reshape(-1, 4)
    rgb = rgba[:, :3].copy()
    rgb[use_mat] = mat_rgba[matid[use_mat], :3]
    return rgb


def _default_seg_geoms(model: mujoco.MjModel) -> np.ndarray:
    from sfcrp_jax.sim.embodiments import seg_geoms

    return seg_geoms(model)


def make_camera(cfg: CameraConfig, model: mujoco.MjModel,
                seg_geoms: Optional[np.ndarray] = None) -> Camera:
    """Bake the camera of ``cfg`` for ``model`` (a C ``mujoco.MjModel``).

    seg_geoms: (ngeom,) bool robot/hand geoms; default ``embodiments.seg_geoms(model)``.
    """
    if len(cfg.geomgroup) != mujoco.mjNGROUP:
        raise ValueError(f"camera.geomgroup needs {mujoco.mjNGROUP} entries, got {cfg.geomgroup}")
    if cfg.max_depth <= 0 or cfg.depth_noise < 0 or cfg.voxel_size <= 0:
        raise ValueError("camera.max_depth and camera.voxel_size must be > 0 and depth_noise >= 0, "
                         f"got {cfg.max_depth}, {cfg.voxel_size}, {cfg.depth_noise}")
    if np.any(np.asarray(cfg.workspace_max) <= np.asarray(cfg.workspace_min)):
        raise ValueError(f"camera.workspace_max {cfg.workspace_max} must exceed "
                         f"camera.workspace_min {cfg.workspace_min} on every axis")
    seg = _default_seg_geoms(model) if seg_geoms is None else np.asarray(seg_geoms, bool)
    if seg.shape != (model.ngeom,):
        raise ValueError(f"seg_geoms must have shape ({model.ngeom},) (one flag per geom), "
                         f"got {seg.shape}")
    k = intrinsics(cfg.width, cfg.height, cfg.fovy)
    ext = look_at(cfg.pos, cfg.lookat)
    return Camera(
        origin=jnp.asarray(cfg.pos, jnp.float32),
        dirs=jnp.asarray(pixel_rays(k, ext, cfg.width, cfg.height), jnp.float32),
        intrinsics=jnp.asarray(k, jnp.float32),
        extrinsics=jnp.asarray(ext, jnp.float32),
        geom_rgb=jnp.asarray(geom_colours(model)),
        geom_seg=jnp.asarray(seg),
        geom_body=jnp.asarray(model.geom_bodyid, jnp.int32),
        width=cfg.width,
        height=cfg.height,
        max_depth=float(cfg.max_depth),
        depth_noise=float(cfg.depth_noise),
        geomgroup=tuple(int(g) for g in cfg.geomgroup),
        workspace_min=tuple(float(x) for x in cfg.workspace_min),
        workspace_max=tuple(float(x) for x in cfg.workspace_max),
        voxel_size=float(cfg.voxel_size),
    )


def quat_to_mat(q: jax.Array) -> jax.Array:
    """(..., 4) unit quaternions (w, x, y, z), MuJoCo's order -> (..., 3, 3) rotation matrices."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def posed(d: mjx.Data, geom_xpos: jax.Array, geom_xmat: jax.Array, xpos: jax.Array,
          xquat: jax.Array) -> mjx.Data:
    """``d`` carrying recorded poses of one frame (what ``render`` reads), to render after a
    rollout: geom_xpos (ngeom, 3), geom_xmat (ngeom, 3, 3), xpos (nbody, 3), xquat (nbody, 4)."""
    return d.replace(geom_xpos=geom_xpos, geom_xmat=geom_xmat, xpos=xpos, xquat=xquat,
                     xmat=quat_to_mat(xquat))


def cast(cam: Camera, m: mjx.Model, d: mjx.Data, dirs: jax.Array) -> Tuple[jax.Array, jax.Array]:
    """Rays from the camera origin along ``dirs`` (R, 3) -> (distance (R,) in units of each dir,
    -1 on a miss; geom id (R,) int32, -1 on a miss). Only ``d.geom_xpos/geom_xmat`` are read."""
    def one(vec):
        return mjx.ray(m, d, cam.origin, vec, geomgroup=cam.geomgroup, flg_static=True)

    dist, geom = jax.vmap(one)(dirs)
    return dist, geom.astype(jnp.int32)


def render(cam: Camera, m: mjx.Model, d: mjx.Data, key: Optional[jax.Array] = None) -> Frame:
    """Render one environment. Depth noise N(0, cam.depth_noise^2) is added iff ``key`` is given.

    m, d: MJX model and data after kinematics (``geom_xpos/xmat``, ``xpos/xmat`` current).
    """
    dist, geom = cast(cam, m, d, cam.dirs)
    hit = geom >= 0
    valid = hit & (dist <= cam.max_depth)
    depth = jnp.where(valid, dist, 0.0)
    if key is not None and cam.depth_noise > 0:
        noise = cam.depth_noise * jax.random.normal(key, depth.shape, depth.dtype)
        depth_obs = jnp.where(valid, jnp.maximum(depth + noise, 0.0), 0.0)
    else:
        depth_obs = depth
    safe = jnp.where(valid, geom, 0)
    body = jnp.where(valid, cam.geom_body[safe], -1)
    clean = cam.origin + depth[:, None] * cam.dirs
    b = jnp.maximum(body, 0)
    local = jnp.einsum("pji,pj->pi", d.xmat[b], clean - d.xpos[b])
    v3 = valid[:, None]
    return Frame(
        depth=depth_obs,
        xyz=jnp.where(v3, cam.origin + depth_obs[:, None] * cam.dirs, 0.0),
        rgb=jnp.where(v3, cam.geom_rgb[safe], 0.0),
        seg=valid & cam.geom_seg[safe],
        valid=valid,
        geom=jnp.where(valid, geom, -1),
        body=body,
        local=jnp.where(v3, local, 0.0),
    )


def render_batch(cam: Camera, m: mjx.Model, d: mjx.Data, key: Optional[jax.Array] = None,
                 chunk: int = 0) -> Frame:
    """Render a batch of environments (``d`` with a leading batch axis B; ``key`` (B,) keys or
    None) -> Frame with leading axis B. ``chunk`` > 0 renders that many at a time (lax.map),
    bounding the (B, P, ngeom) intermediates; 0 renders the whole batch in one vmap."""
    if key is None:
        fn = lambda dd: render(cam, m, dd)  # noqa: E731
        xs = d
    else:
        fn = lambda a: render(cam, m, a[0], a[1])  # noqa: E731
        xs = (d, key)
    if chunk and chunk > 0:
        return jax.lax.map(fn, xs, batch_size=chunk)
    return jax.vmap(fn)(xs)


def image(cam: Camera, x: jax.Array) -> jax.Array:
    """Per-pixel array to image layout: (..., P) -> (..., H, W); (..., P, C) -> (..., H, W, C)."""
    p = cam.n_pixels
    if x.shape[-1] == p:
        return x.reshape(x.shape[:-1] + (cam.height, cam.width))
    if x.ndim >= 2 and x.shape[-2] == p:
        return x.reshape(x.shape[:-2] + (cam.height, cam.width, x.shape[-1]))
    raise ValueError(f"array of shape {x.shape} has no pixel axis of size {p}")
