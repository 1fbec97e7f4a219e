"""Synthetic episodes with known motion, for tests and loader benchmarks (numpy only).

A table of static points plus one object that a gripper (robot) or hand (human) carries along
a straight line from ``grasp_frame`` on. ``moving_fraction`` of the tracks lie on the object
(they move several cm), the others on the table (jitter well below the 1 cm static threshold).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from sfcrp_jax.data.store import Episode


def synthetic_episode(rng: np.random.Generator, n_frames: int = 20, n_points: int = 256,
                      n_tracks: int = 64, embodiment: str = "robot", task_id: int = 0,
                      task_name: str = "pick_bowl", setting: int = 0, split: str = "train",
                      moving_fraction: float = 0.5, valid_fraction: float = 0.9,
                      jitter: float = 5e-4, action_dim: int = 4,
                      grasp_frame: Optional[int] = None) -> Episode:
    """An Episode of the store's schema (float32, finite) with a carried object."""
    t = np.arange(n_frames)
    grasp = n_frames // 3 if grasp_frame is None else grasp_frame
    lift = np.clip(t - grasp, 0, None)[:, None] * np.array([0.004, 0.0, 0.006])  # m per frame
    obj_centre = np.array([0.45, 0.0, 0.05])
    approach = np.clip(grasp - t, 0, None)[:, None] * np.array([0.0, 0.0, 0.01])
    gripper = (obj_centre + lift + approach).astype(np.float32)  # (T, 3)

    n_obj = int(round(moving_fraction * n_tracks))
    starts = np.concatenate([
        obj_centre + rng.uniform(-0.04, 0.04, (n_obj, 3)),
        np.c_[rng.uniform(0.1, 0.8, (n_tracks - n_obj, 2)), np.zeros(n_tracks - n_obj)],
    ])
    on_obj = np.arange(n_tracks) < n_obj
    tracks = starts[:, None] + on_obj[:, None, None] * lift[None]
    tracks = tracks + rng.normal(0.0, jitter, tracks.shape)
    visible = rng.random((n_tracks, n_frames)) < 0.9
    query = rng.integers(0, n_frames, n_tracks).astype(np.int32)
    visible[np.arange(n_tracks), query] = True

    pts = np.zeros((n_frames, n_points, 7), np.float32)
    n_cloud_obj = n_points // 4
    obj_pts = obj_centre + rng.uniform(-0.04, 0.04, (n_cloud_obj, 3))
    table = np.c_[rng.uniform(0.1, 0.8, (n_points - n_cloud_obj, 2)),
                  np.zeros(n_points - n_cloud_obj)]
    pts[:, :n_cloud_obj, :3] = obj_pts[None] + lift[:, None]
    pts[:, n_cloud_obj:, :3] = table[None]
    pts[..., 3:6] = rng.random((1, n_points, 3))
    hand = rng.random(n_points) < 0.05
    pts[:, hand, 3:6] = (1.0, 0.0, 1.0)
    pts[:, hand, 6] = 1.0
    mask = rng.random((n_frames, n_points)) < valid_fraction
    pts[~mask] = 0.0

    robot = embodiment == "robot"
    fingers = np.array([[0.0, 0.0, 0.0], [0.0, 0.03, -0.02], [0.0, -0.03, -0.02]])
    proprio = (gripper[:, None] + fingers[None]).astype(np.float32) if robot else None
    action = None
    if robot:
        action = np.zeros((n_frames, action_dim), np.float32)
        action[:, :3] = np.r_[gripper[1:], gripper[-1:]]
        action[:, 3:] = (t >= grasp)[:, None]
    return Episode(
        points=pts, points_mask=mask, tracks=tracks.astype(np.float32), track_visible=visible,
        track_query_frame=query, embodiment=embodiment, task_id=task_id, task_name=task_name,
        setting=setting, intrinsics=np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]),
        extrinsics=np.eye(4), fps=10.0, proprio=proprio, action=action, split=split)
