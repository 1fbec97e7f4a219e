"""The device-resident frame table on the mesh, and the on-device gather of a batch's clouds.

Loaders built with a ``frame_table.FrameLayout`` send ``frame_rows`` (B,) or (B, S) int32
instead of ``points`` (B, [S,] N, 7) / ``points_mask`` (B, [S,] N); ``gather_frames`` turns
them back inside the jitted step, so the loss sees exactly the plain-path arrays. The table is
an argument of the jitted step (replicated over the mesh, not a closed-over constant: one
compile, no table inside the HLO).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
from jax.sharding import Mesh

from sfcrp_jax.data.frame_table import FrameTable
from sfcrp_jax.train.sharding import batch_sharded, jit_step, replicated

ROWS_KEY = "frame_rows"


class DeviceFrames(NamedTuple):
    """points (F, N, 7) float32 and points_mask (F, N) bool, replicated on every device;
    ``groups``: optional per-frame precomputed model inputs (a pytree of (F, ...) arrays, e.g.
    SFCr's group indices), gathered with the clouds into ``batch["groups"]``."""

    points: jax.Array
    points_mask: jax.Array
    groups: Optional[Any] = None


def put_frames(table: FrameTable, mesh: Mesh) -> DeviceFrames:
    """Copy the host table to every device of ``mesh`` (once per run)."""
    rep = replicated(mesh)
    return DeviceFrames(points=jax.device_put(table.points, rep),
                        points_mask=jax.device_put(table.points_mask, rep))


def gather_frames(batch: dict, frames: DeviceFrames) -> dict:
    """``batch`` with ``frame_rows`` replaced by the gathered ``points``/``points_mask``
    (a batch without frame rows is returned as is). Jittable."""
    if ROWS_KEY not in batch:
        return batch
    out = {k: v for k, v in batch.items() if k != ROWS_KEY}
    rows = batch[ROWS_KEY]
    out["points"] = frames.points[rows]
    out["points_mask"] = frames.points_mask[rows]
    if frames.groups is not None:
        out["groups"] = jax.tree.map(lambda a: a[rows], frames.groups)
    return out


def jit_step_with_frames(step: Callable, mesh: Mesh, frames: DeviceFrames) -> Callable:
    """``sharding.jit_step`` for batches of frame rows: jits ``step(state, gathered batch)``
    with the table as a third, replicated argument and returns ``(state, batch) -> (state,
    metrics)`` bound to ``frames``."""
    rep, bat = replicated(mesh), batch_sharded(mesh)
    jitted = jax.jit(lambda state, batch, table: step(state, gather_frames(batch, table)),
                     in_shardings=(rep, bat, rep), out_shardings=(rep, rep), donate_argnums=0)

    def bound(state, batch):
        return jitted(state, batch, frames)

    return bound


def jit_train_step(step: Callable, mesh: Mesh, frames: Optional[DeviceFrames] = None) -> Callable:
    """``sharding.jit_step`` for plain batches, ``jit_step_with_frames`` when ``frames`` is
    given (batches of frame rows)."""
    if frames is None:
        return jit_step(step, mesh)
    return jit_step_with_frames(step, mesh, frames)
