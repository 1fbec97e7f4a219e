"""Import a DP3-style zarr dataset into the store (numpy + zarr only).

DP3 (3D Diffusion Policy) datasets hold every episode back to back::

    data/point_cloud (K, P, 3 or 6)   xyz [+ rgb], fixed P points per frame
    data/state       (K, D)           the robot state ("agent_pos"); its meaning varies by task
    data/action      (K, A)
    meta/episode_ends (E,)            exclusive end index of each episode in K

Each episode becomes a robot Episode without tracks (M = 0). Choices, since DP3 lacks fields:
- points: xyz; rgb as stored, divided by 255 when the file's colours exceed 1 (DP3's real-robot
  data uses 0-255); clouds of 3 channels get rgb 0; seg flag 0 (no robot segmentation); every
  point valid except non-finite ones (zeroed, masked out).
- state: stored losslessly as ``extras["state"]`` (T, D) float32, so a DP3-style baseline can
  condition on it.
- proprio: DP3's state does not say where the gripper is. With ``gripper_columns`` (three state
  columns holding the gripper centre xyz in the cloud's frame) all three proprio points are that
  centre (fingertips unknown); without them proprio is zeros and ``extras["proprio_known"]`` is
  [False], so no consumer mistakes it for a position.
- camera: intrinsics and extrinsics identity (clouds are already in the world/robot frame).
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

import numpy as np
import zarr

from sfcrp_jax.config import DataConfig
from sfcrp_jax.data.errors import StoreError
from sfcrp_jax.data.store import DatasetWriter, Episode

REQUIRED = ("data/point_cloud", "data/state", "data/action", "meta/episode_ends")


def _open_dp3(path: Path) -> dict[str, zarr.Array]:
    if not path.is_dir():
        raise StoreError(f"{path}: no DP3 zarr directory here")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as e:  # zarr raises several types for a non-zarr directory
        raise StoreError(f"{path}: not a zarr group ({type(e).__name__}: {e})") from None
    arrays = {}
    for key in REQUIRED:
        try:
            arr = root[key]
        except KeyError:
            raise StoreError(f"{path}: not a DP3-style dataset: array {key!r} is missing "
                             f"(needs {', '.join(REQUIRED)})") from None
        if not isinstance(arr, zarr.Array):
            raise StoreError(f"{path}: {key!r} is a group, expected an array")
        arrays[key] = arr
    pc, state, action, ends = (arrays[k] for k in REQUIRED)
    if pc.ndim != 3 or pc.shape[2] not in (3, 6):
        raise StoreError(f"{path}: data/point_cloud has shape {pc.shape}; expected (K, P, 3|6)")
    for key, arr in (("data/state", state), ("data/action", action)):
        if arr.ndim != 2 or arr.shape[0] != pc.shape[0]:
            raise StoreError(f"{path}: {key} has shape {arr.shape}; expected ({pc.shape[0]}, ?)")
    e = np.asarray(ends[:])
    if e.ndim != 1 or e.size == 0 or np.any(np.diff(e) <= 0) or e[0] <= 0 \
            or e[-1] != pc.shape[0]:
        raise StoreError(f"{path}: meta/episode_ends must increase strictly from > 0 to "
                         f"{pc.shape[0]}, got {e[:5].tolist()}{'...' if e.size > 5 else ''}")
    return arrays


def _colour_scale(pc: zarr.Array) -> float:
    if pc.shape[2] < 6:
        return 1.0
    sample = np.asarray(pc[: min(pc.shape[0], 64), :, 3:6])
    return 255.0 if np.nanmax(sample) > 1.0 else 1.0


def dp3_episodes(path: str | os.PathLike, task_name: str, task_id: int = 0, setting: int = 0,
                 fps: Optional[float] = None, gripper_columns: Optional[Sequence[int]] = None
                 ) -> tuple[int, Iterable[Episode]]:
    """(number of episodes, lazy iterator of Episodes) of the DP3 zarr at ``path``."""
    path = Path(path)
    fps = DataConfig().dp3_fps if fps is None else fps
    arrays = _open_dp3(path)
    pc, state, action, ends_arr = (arrays[k] for k in REQUIRED)
    ends = np.asarray(ends_arr[:]).astype(np.int64)
    if gripper_columns is not None:
        cols = list(gripper_columns)
        if len(cols) != 3 or min(cols) < 0 or max(cols) >= state.shape[1]:
            raise StoreError(f"{path}: gripper columns {cols} must be 3 indices into the "
                             f"{state.shape[1]} state columns")
    scale = _colour_scale(pc)
    starts = np.r_[0, ends[:-1]]

    def episodes() -> Iterable[Episode]:
        for lo, hi in zip(starts, ends):
            raw = np.asarray(pc[lo:hi], dtype=np.float32)
            t, p, c = raw.shape
            pts = np.zeros((t, p, 7), np.float32)
            pts[..., :c] = raw
            if c == 6:
                pts[..., 3:6] /= scale
            mask = np.all(np.isfinite(pts), -1)
            pts[~mask] = 0.0
            pts[..., 3:6] = np.clip(pts[..., 3:6], 0.0, 1.0)
            st = np.asarray(state[lo:hi], dtype=np.float32)
            known = gripper_columns is not None
            proprio = np.zeros((t, 3, 3), np.float32)
            if known:
                proprio[:] = st[:, cols][:, None, :]
            yield Episode(
                points=pts, points_mask=mask, tracks=np.zeros((0, t, 3), np.float32),
                track_visible=np.zeros((0, t), bool), track_query_frame=np.zeros(0, np.int32),
                embodiment="robot", task_id=task_id, task_name=task_name, setting=setting,
                intrinsics=np.eye(3), extrinsics=np.eye(4), fps=fps, proprio=proprio,
                action=np.asarray(action[lo:hi], dtype=np.float32),
                extras={"state": st, "proprio_known": np.array([known])})

    return len(ends), episodes()


def import_dp3(src: str | os.PathLike, out: str | os.PathLike, task_name: str,
               task_id: int = 0, setting: int = 0, fps: Optional[float] = None,
               gripper_columns: Optional[Sequence[int]] = None,
               progress: Optional[Callable[[Iterable, int], Iterable]] = None) -> list[str]:
    """Append every episode of DP3 zarr ``src`` to store ``out``; returns the new names.

    All or nothing: every episode is validated and staged before one commit lists them all, so
    a bad episode (e.g. a NaN action), an error or a kill leaves ``out`` as it was (a store
    this call created is removed again). ``progress(iterable, total)`` wraps the episode loop.
    """
    n, eps = dp3_episodes(src, task_name, task_id, setting, fps, gripper_columns)
    out = Path(out)
    created = not out.exists()
    try:
        with DatasetWriter(out) as writer:
            return writer.append_all(progress(eps, n) if progress else eps)
    except BaseException:
        if created and out.is_dir() and _empty_store(out):
            shutil.rmtree(out, ignore_errors=True)
        raise


def _empty_store(path: Path) -> bool:
    from sfcrp_jax.data.store import DatasetReader

    try:
        return len(DatasetReader(path)) == 0
    except StoreError:
        return False
