"""SFCr training: L1 flow loss, held-out ADE/FDE evaluation and the ``sfcrp train-flow`` command.

Batches are the store's flow samples (``sfcrp_jax.data.samples.flow_sample``), host-local numpy
with leading axis B; the keys used here:
  points (B,N,7) f32, points_mask (B,N) bool, query_points (B,Nq,3) f32 starts F_0 (m),
  query_mask (B,Nq) bool, targets (B,Nq,T,3) f32 offsets F_i - F_0 (m), target_mask (B,Nq,T),
  task_id (B,) int32.
Evaluation samples (``samples.window_samples`` of held-out robot episodes) carry every track:
  points, points_mask, tracks (S,M,T+1,3) f32 positions from the flow-state frame (m),
  track_visible (S,M,T+1), track_mask (S,M) usable at f, task_id (S,), gripper (S,3) gripper
  centre at the flow-state frame (m), has_gripper (S,).
"""
from __future__ import annotations

import sys
from functools import partial
from pathlib import Path
from typing import Iterator, Optional

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax import flow
from sfcrp_jax.config import Config, ConfigError, SFCrConfig
from sfcrp_jax.nn.sfcr import GroupIndices, group_indices, init_sfcr, sfcr_offsets
from sfcrp_jax.train import sharding
from sfcrp_jax.train.device_frames import DeviceFrames, jit_train_step, put_frames
from sfcrp_jax.train.loop import run_training
from sfcrp_jax.train.optim import lr_schedule, make_optimizer
from sfcrp_jax.train.run_dir import check_run_dir
from sfcrp_jax.train.state import TrainState, create_train_state, make_train_step

TRAIN_KEYS = ("points", "points_mask", "query_points", "query_mask", "targets", "target_mask",
              "task_id")


# ----------------------------------------------------------------------------- loss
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


# ----------------------------------------------------------------------------- evaluation
# Query subsets the held-out metrics are split into: every query, those whose true trajectory
# moves (width >= data.static_threshold), those that do not, and those starting on the robot /
# hand. Static points dominate random queries, so only the moving ones say whether SFCr
# predicts motion; "still" is the yardstick of predicting no motion at all for moving queries.
SUBSETS = ("all", "moving", "static", "effector")


@partial(jax.jit, static_argnames=("config", "qcfg", "n_random", "threshold"))
def eval_predictions(params, samples, key, *, config: SFCrConfig, qcfg, n_random: int,
                     threshold: float = 0.01):
    """Random and in-box query predictions for a chunk of evaluation samples.

    Returns {"random"|"box": {"query" (S,Q,3), "qmask" (S,Q), "pred" (S,Q,T,3) abs, "target"
    (S,Q,T,3) abs, "valid" (S,Q,T), "moving" (S,Q), "effector" (S,Q)}}: moving = the true
    trajectory's width over the horizon is at least ``threshold`` m; effector = the query
    starts on the robot / hand (``samples["track_effector"]``, all False when absent).
    """
    s = samples["points"].shape[0]
    usable = samples["track_mask"] & jnp.any(samples["track_visible"][:, :, 1:], -1)
    starts = samples["tracks"][:, :, 0]
    effector = samples.get("track_effector", jnp.zeros_like(usable))
    idx_r, qm_r = jax.vmap(partial(flow.random_queries, n_queries=n_random))(
        jax.random.split(key, s), usable)
    idx_b, qm_b = jax.vmap(partial(flow.box_track_queries, qcfg=qcfg))(
        starts, usable, samples["gripper"])
    qm_b = qm_b & samples["has_gripper"][:, None]  # no box without a gripper (human episodes)

    def run(idx, qmask):
        take = jax.vmap(lambda a, i: a[i])
        tracks, vis = take(samples["tracks"], idx), take(samples["track_visible"], idx)
        batch = {"points": samples["points"], "points_mask": samples["points_mask"],
                 "query_points": tracks[:, :, 0], "query_mask": qmask,
                 "task_id": samples["task_id"]}
        off = batched_offsets(params, batch, config)
        valid = vis & qmask[..., None]
        moving = jax.vmap(partial(flow.moving_tracks, threshold=threshold))(tracks, valid)
        return {"query": batch["query_points"], "qmask": qmask, "pred": tracks[:, :, :1] + off,
                "target": tracks[:, :, 1:], "valid": valid[:, :, 1:],
                "moving": moving & qmask, "effector": take(effector, idx) & qmask}

    return {"random": run(idx_r, qm_r), "box": run(idx_b, qm_b)}


def _subset_sums(out: dict) -> dict:
    """{subset: displacement sums (as ``flow.displacement_sums``, numpy)} of one kind's host
    predictions (``eval_predictions``), plus "still": predicting no motion for the moving
    queries."""
    valid, moving = out["valid"], out["moving"][..., None]
    masks = {"all": valid, "moving": valid & moving, "static": valid & ~moving,
             "effector": valid & out["effector"][..., None]}
    err = np.linalg.norm(out["pred"] - out["target"], axis=-1)
    still = np.linalg.norm(out["query"][:, :, None] - out["target"], axis=-1)

    def sums(e, m):
        return {"ade_sum": float(np.sum(e[m])), "ade_count": float(np.sum(m)),
                "fde_sum": float(np.sum(e[..., -1][m[..., -1]])),
                "fde_count": float(np.sum(m[..., -1]))}

    out_sums = {k: sums(err, m) for k, m in masks.items()}
    out_sums["still"] = sums(still, masks["moving"])
    return out_sums


def _add(acc: dict, sums: dict) -> None:
    for k, v in sums.items():
        acc[k] = acc.get(k, 0.0) + float(v)


def _means(sums: dict) -> dict:
    return {k: float(v) for k, v in flow.ade_fde({k: jnp.asarray(v) for k, v in sums.items()}
                                                 ).items() if k.endswith("_cm")}


def make_flow_eval(cfg: Config, samples: dict, workdir: Path | str,
                   task_names: Optional[dict] = None):
    """``eval_fn(state, step)``: held-out ADE/FDE (m, cm) for random and in-box queries on
    ``samples`` (evaluation format, see module doc), split by ``SUBSETS`` ("box_ade_cm",
    "box_moving_ade_cm", "box_effector_fde_cm", "box_still_ade_cm", ...) and per (task,
    setting) ("pick_bowl#3/box_moving_ade_cm"; ``task_names``: task id -> name), and a PNG of
    the first ``plot_samples`` predictions. Samples go through the model ``data.batch_size``
    at a time."""
    n = len(samples["task_id"])
    tc = cfg.flow_train
    chunk = cfg.data.batch_size
    names = task_names or {}
    settings = samples.get("setting", np.zeros(n, np.int32))
    label = [f"{names.get(int(t), int(t))}#{int(s)}" for t, s in zip(samples["task_id"], settings)]

    def eval_fn(state: TrainState, step: int) -> dict:
        params = state.ema_params if tc.ema else state.params
        key = jax.random.PRNGKey(tc.seed + 7)
        totals: dict = {}
        first = None
        for lo in range(0, n, chunk):
            part = {k: v[lo:lo + chunk] for k, v in samples.items()}
            out = eval_predictions(params, part, jax.random.fold_in(key, lo), config=cfg.sfcr,
                                   qcfg=cfg.query, n_random=cfg.data.n_queries,
                                   threshold=cfg.data.static_threshold)
            out = jax.device_get(out)
            first = out if first is None else first
            for kind, o in out.items():
                for i in range(len(o["qmask"])):  # per sample: settings differ within a chunk
                    one = {k: v[i:i + 1] for k, v in o.items()}
                    for sub, sums in _subset_sums(one).items():
                        _add(totals.setdefault((None, kind, sub), {}), sums)
                        _add(totals.setdefault((label[lo + i], kind, sub), {}), sums)
        metrics = {}
        for (group, kind, sub), sums in sorted(totals.items(), key=lambda kv: str(kv[0])):
            if group is not None and sub not in ("all", "moving", "effector"):
                continue
            if sub != "all" and sums["ade_count"] == 0:  # no such query: no number, not 0
                continue
            for k, v in _means(sums).items():
                name = f"{kind}_{k}" if sub == "all" else f"{kind}_{sub}_{k}"
                metrics[name if group is None else f"{group}/{name}"] = v
            if group is None and sub == "all":
                metrics.update({f"{kind}_{k}": float(v) for k, v in flow.ade_fde(
                    {k: jnp.asarray(v) for k, v in sums.items()}).items() if k.endswith("_m")})
        if tc.plot_samples > 0 and jax.process_index() == 0:
            from sfcrp_jax.viz import plot_flows

            m = min(tc.plot_samples, n)
            r = first["box"] if first["box"]["qmask"][:m].any() else first["random"]
            plot_flows(Path(workdir) / "plots" / f"flow_step{step:07d}.png",
                       samples["points"][:m], samples["points_mask"][:m], r["query"][:m],
                       r["pred"][:m], r["target"][:m], r["qmask"][:m],
                       titles=[f"step {step} {label[i]}" for i in range(m)])
        return metrics

    return eval_fn


# ----------------------------------------------------------------------------- synthetic data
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


# ----------------------------------------------------------------------------- run + CLI
def train_flow(cfg: Config, batches: Iterator, eval_samples: Optional[dict] = None,
               workdir: Optional[str] = None, resume: bool = False, mesh=None,
               frame_table=None, task_names: Optional[dict] = None,
               allow_config_change: bool = False) -> TrainState:
    """Train SFCr on ``batches`` (host-local numpy batches of ``data.batch_size / processes``);
    ``frame_table``: the ``data.frame_table.FrameTable`` of a loader built with its layout;
    ``task_names``: task id -> name, for the per-setting evaluation metrics."""
    sharding.maybe_initialize_distributed()
    mesh = mesh if mesh is not None else sharding.make_mesh()
    sharding.check_batch_size(cfg.data.batch_size, mesh)
    workdir = Path(workdir or cfg.flow_train.workdir)
    # fail before compiling anything when the run directory is taken
    check_run_dir(workdir, cfg, "flow_train", resume, allow_config_change, "sfcrp train-flow")
    frames = put_frames(frame_table, mesh) if frame_table is not None else None
    if frames is not None and cfg.sfcr.precompute_groups:
        frames = frames._replace(groups=frame_groups(frames, cfg.sfcr))
    state, step = build_flow_training(cfg, mesh, frames)
    eval_fn = (make_flow_eval(cfg, eval_samples, workdir, task_names)
               if eval_samples is not None else None)
    return run_training(cfg=cfg.flow_train, workdir=workdir, state=state, step_fn=step,
                        batches=batches, mesh=mesh, resume=resume, eval_fn=eval_fn, config=cfg,
                        desc="train-flow", section="flow_train",
                        allow_config_change=allow_config_change)


def dataset_inputs(cfg: Config):
    """(training batch iterator, held-out evaluation samples or None, device frame table or
    None) from ``cfg.data.path``.

    Training uses the store's flow loader on the "train" episodes (each process reads its
    share of the global batch); evaluation uses ``eval_samples`` windows spread evenly over the
    held-out robot episodes (``selection.select_episodes``).
    """
    from sfcrp_jax.data.loader import flow_loader, training_frame_table
    from sfcrp_jax.data.samples import window_samples
    from sfcrp_jax.data.selection import select_episodes
    from sfcrp_jax.data.store import DatasetReader

    reader = DatasetReader(cfg.data.path)
    layout, table = training_frame_table(reader, cfg.data, "flow", command="sfcrp train-flow")
    batches = iter(flow_loader(reader, cfg.data, layout=layout))
    heldout = list(select_episodes(reader, cfg.data).heldout)
    tc = cfg.flow_train
    if not heldout or tc.eval_samples <= 0:
        print(f"sfcrp train-flow: no held-out robot episodes in {cfg.data.path}; "
              "training without evaluation", file=sys.stderr)
        return batches, None, table
    per_episode = -(-tc.eval_samples // len(heldout))
    held = window_samples(reader, heldout, cfg.data, per_episode, tc.eval_tracks,
                          seed=cfg.data.seed)
    return batches, held, table
