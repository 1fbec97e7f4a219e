"""SFCr's training objective: batched offset predictions, the L1 (or squared-error) flow loss
and the jitted train step of a config (``build_flow_training``).

Batches are the store's flow samples (``sfcrp_jax.data.samples.flow_sample``), host-local numpy
with leading axis B; the keys used here (``TRAIN_KEYS``):
  points (B,N,7) f32, points_mask (B,N) bool, query_points (B,Nq,3) f32 starts F_0 (m),
  query_mask (B,Nq) bool, targets (B,Nq,T,3) f32 offsets F_i - F_0 (m), target_mask (B,Nq,T),
  task_id (B,) int32.
"""
from __future__ import annotations

from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp

from sfcrp_jax import flow
from sfcrp_jax.config import Config, ConfigError, SFCrConfig
from sfcrp_jax.nn.sfcr import GroupIndices, group_indices, init_sfcr, sfcr_offsets
from sfcrp_jax.train.device_frames import DeviceFrames, jit_train_step
from sfcrp_jax.train.optim import lr_schedule, make_optimizer
from sfcrp_jax.train.state import create_train_state, make_train_step

TRAIN_KEYS = ("points", "points_mask", "query_points", "query_mask", "targets", "target_mask",
              "task_id")


def batched_offsets(params, batch, config: SFCrConfig, train: bool = False, key=None):
    """(B,Nq,T,3) predicted offsets for a batch; one group-drop key per sample when training.
    A batch with ``groups`` (per-sample ``GroupIndices``, see ``frame_groups``) skips FPS/kNN."""
    b = batch["points"].shape[0]
    keys = jax.random.split(key, b) if key is not None else None
    groups = batch.get("groups")

    def one(cloud, mask, queries, qmask, task_id, k, indices):
        return sfcr_offsets(params, cloud, mask, queries, qmask, task_id, config=config,
                            train=train, key=k, indices=indices)

    args = (batch["points"], batch["points_mask"], batch["query_points"], batch["query_mask"],
            batch["task_id"], keys, groups)
    return jax.vmap(one, in_axes=(0, 0, 0, 0, 0, None if keys is None else 0,
                                  None if groups is None else 0))(*args)


def frame_groups(frames: DeviceFrames, config: SFCrConfig, chunk: int = 256) -> GroupIndices:
    """``GroupIndices`` (F-leading) of every cloud of the device frame table, computed once on
    the device, ``chunk`` frames at a time (same values as inside the step)."""
    fn = jax.jit(lambda p, m: jax.lax.map(lambda pm: group_indices(*pm, config), (p, m),
                                          batch_size=chunk))
    return fn(frames.points, frames.points_mask)


LOSSES = ("l1", "l2")


def flow_loss(params, batch, key, *, config: SFCrConfig):
    """Mean error over xyz of offsets ``F_i - F_0`` at valid (query, step): L1 (the paper's)
    or squared error in units of ``sfcr.offset_scale`` (``sfcr.loss``); metrics in cm."""
    pred = batched_offsets(params, batch, config, train=True, key=key)
    target = batch["targets"]
    valid = batch["target_mask"] & batch["query_mask"][:, :, None]
    diff = (pred - target) / config.offset_scale
    err = jnp.abs(diff) if config.loss == "l1" else jnp.square(diff)
    loss = jnp.sum(jnp.where(valid[..., None], err, 0.0)) / jnp.maximum(3 * jnp.sum(valid), 1)
    sums = flow.displacement_sums(pred, target, valid)
    return loss, {"ade_cm": flow.ade_fde(sums)["ade_cm"]}


def build_flow_training(cfg: Config, mesh, frames: Optional[DeviceFrames] = None):
    """(initial TrainState, jitted step) for ``cfg`` on ``mesh``; ``frames``: the device frame
    table when the step's batches carry frame rows (``train.device_frames``)."""
    check_flow_config(cfg)
    tc = cfg.flow_train
    params = init_sfcr(jax.random.PRNGKey(tc.seed), cfg.sfcr, cfg.data.n_points,
                       cfg.data.n_queries)
    tx = make_optimizer(tc.optim, tc.steps)
    state = create_train_state(params, tx, tc.seed + 1, use_ema=tc.ema)
    step = make_train_step(partial(flow_loss, config=cfg.sfcr), tx, lr_schedule(tc.optim, tc.steps),
                           ema=tc.optim if tc.ema else None)
    return state, jit_train_step(step, mesh, frames)


def check_flow_config(cfg: Config) -> None:
    if cfg.sfcr.loss not in LOSSES:
        raise ConfigError(f"sfcr.loss={cfg.sfcr.loss!r}: expected one of {LOSSES}")
    if cfg.sfcr.horizon != cfg.data.horizon:
        raise ConfigError(f"sfcr.horizon={cfg.sfcr.horizon} must equal data.horizon="
                          f"{cfg.data.horizon} (the flow target length T)")
    if cfg.sfcr.n_groups > cfg.data.n_points or cfg.sfcr.group_size > cfg.data.n_points:
        raise ConfigError(f"sfcr.n_groups/group_size must not exceed data.n_points="
                          f"{cfg.data.n_points}")
