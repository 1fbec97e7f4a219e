"""Synthetic rigid-motion scenes for SFCr (``sfcrp train-flow --synthetic N``, tests): scenes in
the evaluation format of ``sfcrp_jax.flow_eval``, training samples drawn from them and a grain
iterator over in-memory samples. Unlike the rest of ``sfcrp_jax.data`` this module imports jax
(``training_samples`` draws queries with ``flow.select_queries``)."""
from __future__ import annotations

from functools import partial
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax import flow


def synthetic_flow_scenes(n_scenes: int, n_points: int, horizon: int, n_tasks: int,
                          seed: int = 0, pad_fraction: float = 0.1) -> dict:
    """Scenes whose points move with known rigid motions, in evaluation format (numpy).

    Each scene: a static table (grey, z = 0), a cube (random colour) and a gripper above it
    (flag 1) at a random place; the cube and gripper move together rigidly, by a rotation about
    the vertical axis through the cube centre plus a translation, both set by the task id.
    Every point is a track; the last ``pad_fraction`` of the points are padding.
    """
    rng = np.random.default_rng(seed)
    n_valid = int(round(n_points * (1 - pad_fraction)))
    n_table, n_cube = int(0.55 * n_valid), int(0.3 * n_valid)
    n_grip = n_valid - n_table - n_cube
    task_rate = rng.uniform(-0.1, 0.1, n_tasks)  # rad per step
    task_vel = rng.uniform(-0.03, 0.03, (n_tasks, 3)) + np.array([0.0, 0.0, 0.02])  # m per step
    out = {k: [] for k in ("points", "points_mask", "tracks", "track_visible", "task_id",
                           "gripper")}
    for _ in range(n_scenes):
        task = rng.integers(n_tasks)
        centre = np.array([*rng.uniform(-0.15, 0.15, 2), 0.05])
        table = np.c_[rng.uniform(-0.3, 0.3, (n_table, 2)), np.zeros(n_table)]
        cube = centre + rng.uniform(-0.05, 0.05, (n_cube, 3))
        grip = centre + np.array([0, 0, 0.09]) + rng.uniform(-0.03, 0.03, (n_grip, 3))
        xyz = np.concatenate([table, cube, grip])
        rgb = np.concatenate([np.full((n_table, 3), 0.5), np.tile(rng.uniform(0, 1, 3), (n_cube, 1)),
                              np.tile([0.2, 0.2, 0.8], (n_grip, 1))])
        flag = np.r_[np.zeros(n_table + n_cube), np.ones(n_grip)]
        moving = np.r_[np.zeros(n_table, bool), np.ones(n_cube + n_grip, bool)]
        steps = np.arange(horizon + 1)
        ang = task_rate[task] * steps
        c, s = np.cos(ang), np.sin(ang)
        rel = xyz - centre
        rot = np.stack([c[:, None] * rel[:, 0] - s[:, None] * rel[:, 1],
                        s[:, None] * rel[:, 0] + c[:, None] * rel[:, 1],
                        np.broadcast_to(rel[:, 2], (horizon + 1, n_valid))], -1)
        moved = centre + rot + steps[:, None, None] * task_vel[task]
        tracks = np.where(moving[None, :, None], moved, xyz[None]).transpose(1, 0, 2)
        cloud = np.zeros((n_points, 7), np.float32)
        cloud[:n_valid] = np.c_[xyz, rgb, flag]
        full_tracks = np.zeros((n_points, horizon + 1, 3), np.float32)
        full_tracks[:n_valid] = tracks
        mask = np.arange(n_points) < n_valid
        out["points"].append(cloud)
        out["points_mask"].append(mask)
        out["tracks"].append(full_tracks)
        out["track_visible"].append(np.repeat(mask[:, None], horizon + 1, 1))
        out["task_id"].append(np.int32(task))
        out["gripper"].append(centre + np.array([0, 0, 0.09]))
    dtypes = {"points_mask": bool, "track_visible": bool, "task_id": np.int32}
    out = {k: np.stack(v).astype(dtypes.get(k, np.float32)) for k, v in out.items()}
    out["track_mask"] = out["points_mask"].copy()
    out["track_effector"] = out["points"][:, :, 6] > 0.5
    out["setting"] = out["task_id"].copy()
    out["has_gripper"] = np.ones(n_scenes, bool)
    return out


def training_samples(scenes: dict, n_queries: int, threshold: float, seed: int = 0) -> list[dict]:
    """Training samples (one per scene, flow-sample keys) with the paper's moving/static query
    split (``flow.select_queries``)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), len(scenes["task_id"]))
    usable = jnp.asarray(scenes["track_mask"])
    idx, qmask, _ = jax.jit(jax.vmap(partial(flow.select_queries, n_queries=n_queries,
                                             threshold=threshold)))(
        keys, jnp.asarray(scenes["tracks"]), jnp.asarray(scenes["track_visible"]), usable)
    idx, qmask = np.asarray(idx), np.asarray(qmask)
    take = lambda a: np.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), 1)
    tracks, vis = take(scenes["tracks"]), take(scenes["track_visible"])
    tmask = vis[:, :, 1:] & qmask[..., None]
    batch = {"points": scenes["points"], "points_mask": scenes["points_mask"],
             "query_points": tracks[:, :, 0], "query_mask": qmask,
             "targets": np.where(tmask[..., None], tracks[:, :, 1:] - tracks[:, :, :1], 0.0),
             "target_mask": tmask, "task_id": scenes["task_id"]}
    return [{k: v[i] for k, v in batch.items()} for i in range(len(qmask))]


def grain_batches(samples: list[dict], batch_size: int, seed: int) -> Iterator:
    """Shuffled, repeated grain iterator over in-memory samples (has get_state/set_state)."""
    import grain

    ds = grain.MapDataset.source(samples).shuffle(seed=seed).repeat().batch(
        batch_size, drop_remainder=True)
    return iter(ds.to_iter_dataset())
