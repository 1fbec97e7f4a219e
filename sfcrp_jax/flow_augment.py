"""Rigid scene augmentation of SFCr training batches (``sfcr.aug_shift``, ``sfcr.aug_yaw``).

A whole scene moved rigidly (a shift in the table plane and a turn about the vertical axis
through the world origin, the robot's base) is still a physical scene under gravity along z:
the cloud, the query starts and the offsets turn together, the shift moves positions only.
Distances are unchanged, so precomputed FPS/kNN group indices stay valid.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sfcrp_jax.config import SFCrConfig


def rigid_augment(key: jax.Array, batch: dict, config: SFCrConfig) -> dict:
    """``batch`` with every sample's ``points`` xyz (B,N,:3), ``query_points`` (B,Nq,3) and
    ``targets`` (B,Nq,T,3) moved by its own yaw in [-aug_yaw, aug_yaw] degrees and xy shift in
    [-aug_shift, aug_shift] m (uniform); other keys as given."""
    b = batch["points"].shape[0]
    k_yaw, k_shift = jax.random.split(key)
    yaw = jnp.deg2rad(config.aug_yaw) * jax.random.uniform(k_yaw, (b,), minval=-1.0, maxval=1.0)
    shift_xy = config.aug_shift * jax.random.uniform(k_shift, (b, 2), minval=-1.0, maxval=1.0)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    rot = jnp.stack([jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1),
                     jnp.stack([zero, zero, one], -1)], -2)  # (B,3,3)
    shift = jnp.concatenate([shift_xy, jnp.zeros((b, 1))], -1)  # (B,3)

    def turn(x):  # (B,...,3) rotated by each sample's matrix
        return jnp.einsum("bij,b...j->b...i", rot, x)

    pts = batch["points"]
    xyz = turn(pts[..., :3]) + shift[:, None, :]
    out = dict(batch)
    out["points"] = jnp.concatenate([xyz, pts[..., 3:]], -1)
    out["query_points"] = turn(batch["query_points"]) + shift[:, None, :]
    out["targets"] = turn(batch["targets"])
    return out


def augments(config: SFCrConfig) -> bool:
    return config.aug_shift > 0 or config.aug_yaw > 0
