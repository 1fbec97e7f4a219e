"""FCrP training: limits-normaliser fitting, the train state/step, held-out action evaluation,
the loaders of a run (``policy_data``) and ``train_policy`` on the shared machinery of
``sfcrp_jax.train`` (sharding, orbax resume, metrics, NaN guard, progress bar).

Batches are the store's policy samples (``sfcrp_jax.data.samples``; layout in
``sfcrp_jax.policy``). The normaliser is fitted once per run and written to
``WORKDIR/normalizer.npz`` next to ``checkpoints/``; a resumed run reads it back.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Optional

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax import normalizer as nz
from sfcrp_jax.config import Config, ConfigError
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.policy import (batch_relative_actions, init_params, jitted_act_fn,
                              make_loss_fn, observe)
from sfcrp_jax.policy_obs import flow_anchor
from sfcrp_jax.run_checks import check_cadence
from sfcrp_jax.runs import NORMALIZER_FILE
from sfcrp_jax.train import sharding
from sfcrp_jax.train.device_frames import DeviceFrames, jit_train_step, put_frames
from sfcrp_jax.train.loop import run_training
from sfcrp_jax.train.optim import lr_schedule, make_optimizer
from sfcrp_jax.train.run_dir import check_run_dir, checkpoint_steps
from sfcrp_jax.train.state import TrainState, create_train_state, make_train_step

OBS_FIELDS = ("points", "proprio", "flow")


def check_policy_config(cfg: Config) -> None:
    f = cfg.fcrp
    if f.n_obs_states not in (2, 3):
        raise ConfigError(f"fcrp.n_obs_states must be 2 or 3, got {f.n_obs_states}")
    if f.horizon % (2 ** (len(f.down_dims) - 1)):
        raise ConfigError(f"fcrp.horizon={f.horizon} must be divisible by "
                          f"{2 ** (len(f.down_dims) - 1)} (fcrp.down_dims={list(f.down_dims)})")
    if f.max_offset + f.n_action > f.horizon and f.fixed_offset < 0:
        raise ConfigError(f"fcrp.horizon={f.horizon} must cover max_offset + n_action = "
                          f"{f.max_offset + f.n_action} actions from s_f")
    if f.crop_method not in ("random", "fps", "first"):
        raise ConfigError(f"fcrp.crop_method must be random|fps|first, got {f.crop_method!r}")
    if f.action_anchor != "none" and not f.use_flow:
        raise ConfigError(f"fcrp.action_anchor={f.action_anchor!r} needs fcrp.use_flow=true "
                          "(actions anchored on a flow the policy does not get)")
    check_cadence(f)  # the deploy cadence re-plans only at offsets it trains on


def flow_key(cfg: Config) -> str:
    """Derived-array key of the flows the policy trains on ("" = ground-truth tracks)."""
    f = cfg.fcrp
    if not (f.use_flow and f.use_predicted_flow):
        return ""
    key = f.flow_id or cfg.data.predicted_flow_key
    if not key:
        raise ConfigError("fcrp.use_predicted_flow=true (PF) needs fcrp.flow_id: the id printed "
                          "by `sfcrp predict-flows FLOW_CKPT DATASET`; or set "
                          "fcrp.use_predicted_flow=false to train on ground-truth flow")
    return key


# ----------------------------------------------------------------------------- normaliser
def action_proprio_limits(reader, episodes, cfg: Config, acc: nz.LimitsAccumulator) -> None:
    """Exact limits of the s_f-relative actions and proprio over every (episode, f) window.
    Actions anchored on the flow (``fcrp.action_anchor="flow"``) use the stored predicted flows
    of every f (PF); on ground-truth flow, drawn per sample, only the batches fit them."""
    f = cfg.fcrp
    key = flow_key(cfg)
    anchored = f.action_anchor != "none"
    anchor = jax.jit(jax.vmap(lambda fl, m: flow_anchor(fl, m, f.horizon)))
    for info in episodes:
        if info.action_dim == 0 or not info.has_proprio:
            continue
        action = reader.read(info, "action")
        proprio = reader.read(info, "proprio")
        n = len(action)
        frames = np.arange(n)
        ref = proprio[:, 0] if f.local_frame else np.zeros_like(proprio[:, 0])
        win = np.minimum(frames[:, None] + np.arange(f.horizon)[None], n - 1)
        rel = action[win].copy()
        rel[..., :3] -= ref[:, None]
        if anchored and key:
            flows = reader.load_derived(info, key)
            rel[..., :3] -= np.asarray(anchor(flows["flow"], flows["flow_mask"]))
        if key or not anchored:
            acc.update("action", rel)
        off = np.minimum(frames[:, None] + np.arange(f.max_offset)[None], n - 1)
        acc.update("proprio", proprio[off] - ref[:, None, None])


def fit_normalizer(batches: Iterator, n_samples: int, cfg: Config, reader=None,
                   episodes=()) -> nz.Normalizer:
    """Limits normaliser: actions and proprio exactly from ``episodes`` of ``reader`` (when
    given) and from the batches; points and flow from up to ``n_samples`` samples of
    ``batches`` (raw observations built as in training, without MP)."""
    acc = nz.LimitsAccumulator()
    if reader is not None:
        action_proprio_limits(reader, episodes, cfg, acc)
    build = jax.jit(lambda b, k: observe(b, k, cfg.fcrp, None, train=False))
    seen = 0
    key = jax.random.PRNGKey(cfg.policy_train.seed)
    rel = jax.jit(lambda b: batch_relative_actions(b, cfg.fcrp))
    while seen < n_samples:
        try:
            batch = next(batches)
        except StopIteration:
            break
        obs = jax.device_get(build(batch, jax.random.fold_in(key, seen)))
        acc.update("points", obs.points, obs.points_mask)
        acc.update("proprio", obs.proprio.reshape(obs.proprio.shape[:-1] + (3, 3)))
        acc.update("flow", obs.flow, obs.flow_mask)
        acc.update("action", np.asarray(rel(batch)), batch["action_mask"])
        seen += len(batch["offset"])
    if seen == 0:
        raise ValueError("fit_normalizer: no training samples to fit the limits on")
    for field, dims in (("points", 3), ("flow", 3)):
        if field not in acc.lo:  # no valid entries at all (e.g. w/o flow): leave unscaled
            acc.lo[field], acc.hi[field] = np.full(dims, -1.0), np.full(dims, 1.0)
    return acc.fit(cfg.fcrp.normalizer_range_eps)


# ----------------------------------------------------------------------------- state + step
def build_policy_training(cfg: Config, mesh, example_batch: dict, norm: nz.Normalizer,
                          frames: Optional[DeviceFrames] = None):
    """(model, initial TrainState with EMA, jitted step) for ``cfg`` on ``mesh``.

    ``example_batch``: a plain-path batch (clouds); ``frames``: the device frame table when
    the step's batches carry frame rows (``train.device_frames``)."""
    check_policy_config(cfg)
    tc = cfg.policy_train
    model = FCrPNet(cfg.fcrp)
    small = jax.tree.map(lambda x: np.asarray(x)[:1], example_batch)
    params = jax.jit(lambda b, k: init_params(model, b, k, norm))(
        small, jax.random.PRNGKey(tc.seed))
    tx = make_optimizer(tc.optim, tc.steps)
    state = create_train_state(params, tx, tc.seed + 1, use_ema=tc.ema)
    step = make_train_step(make_loss_fn(model, cfg.diffusion, norm), tx,
                           lr_schedule(tc.optim, tc.steps), ema=tc.optim if tc.ema else None)
    return model, state, jit_train_step(step, mesh, frames)


def eval_params(state: TrainState, cfg: Config):
    """The parameters used for evaluation and deployment: EMA when kept."""
    return state.ema_params if cfg.policy_train.ema and state.ema_params else state.params


def action_errors(pred: jax.Array, batch: dict, cfg: Config) -> dict:
    """Scalar metrics of sampled vs demonstrated absolute actions (B, H, A).

    pos_err_cm: mean gripper-target distance over valid actions; exec_pos_err_cm: the same over
    the n_action actions executed after the offset; grip_acc: command agreement (closed iff
    above ``gripper_closed_above``) over valid actions."""
    f = cfg.fcrp
    demo, valid = batch["action"], batch["action_mask"]
    dist = jnp.linalg.norm(pred[..., :3] - demo[..., :3], axis=-1)
    h = jnp.arange(f.horizon)[None]
    off = batch["offset"][:, None]
    ex = valid & (h >= off) & (h < off + f.n_action)
    thr = f.gripper_closed_above
    agree = (pred[..., 3] > thr) == (demo[..., 3] > thr)
    mean = lambda x, m: jnp.sum(jnp.where(m, x, 0.0)) / jnp.maximum(jnp.sum(m), 1)  # noqa: E731
    return {"pos_err_cm": 100 * mean(dist, valid), "exec_pos_err_cm": 100 * mean(dist, ex),
            "grip_acc": mean(agree.astype(jnp.float32), valid)}


def make_policy_eval(cfg: Config, model: FCrPNet, samples: dict, norm: nz.Normalizer):
    """``eval_fn(state, step)``: action errors of the evaluation params on ``samples``."""
    act = jitted_act_fn(model.cfg, cfg.diffusion)
    key = jax.random.PRNGKey(cfg.policy_train.seed + 7)

    def eval_fn(state: TrainState, step: int) -> dict:
        pred = act(eval_params(state, cfg), norm, samples, key)
        return {k: float(v) for k, v in action_errors(pred, samples, cfg).items()}

    return eval_fn


def train_policy(cfg: Config, batches: Iterator, norm: nz.Normalizer, example_batch: dict,
                 eval_samples: Optional[dict] = None, workdir: Optional[str] = None,
                 resume: bool = False, mesh=None, frame_table=None,
                 allow_config_change: bool = False) -> TrainState:
    """Train FCrP on ``batches`` (host-local numpy policy batches); writes the normaliser
    next to the checkpoints in ``workdir`` (default ``policy_train.workdir``) once the run
    directory is known to be fresh or resumable (``train.run_dir.check_run_dir``).
    ``frame_table``: the ``data.frame_table.FrameTable`` of a loader built with its layout
    (batches of frame rows); it is put on the mesh once."""
    sharding.maybe_initialize_distributed()
    mesh = mesh if mesh is not None else sharding.make_mesh()
    sharding.check_batch_size(cfg.data.batch_size, mesh)
    workdir = Path(workdir or cfg.policy_train.workdir)
    check_run_dir(workdir, cfg, "policy_train", resume, allow_config_change,
                  "sfcrp train-policy")
    saved = workdir / NORMALIZER_FILE
    resuming = resume and bool(checkpoint_steps(workdir))
    if resuming and not saved.exists():
        raise FileNotFoundError(f"{saved}: missing, the checkpoints of {workdir} cannot be "
                                "resumed without the normaliser they were trained with")
    if jax.process_index() == 0 and not resuming:
        nz.save(norm, saved)
    frames = put_frames(frame_table, mesh) if frame_table is not None else None
    model, state, step = build_policy_training(cfg, mesh, example_batch, norm, frames)
    eval_fn = (make_policy_eval(cfg, model, eval_samples, norm)
               if eval_samples is not None else None)
    return run_training(cfg=cfg.policy_train, workdir=workdir, state=state, step_fn=step,
                        batches=batches, mesh=mesh, resume=resume, eval_fn=eval_fn, config=cfg,
                        desc="train-policy", section="policy_train",
                        allow_config_change=allow_config_change)


def require_checkpoint(workdir: str | Path) -> None:
    """Raise FileNotFoundError unless the policy run ``workdir`` holds a checkpoint (checked
    before anything else loads, so a missing one is named first)."""
    ckpts = Path(workdir) / "checkpoints"
    if not ckpts.is_dir() or not any(ckpts.iterdir()):
        raise FileNotFoundError(f"{ckpts}: no checkpoint (train the policy first)")


def load_policy(workdir: str | Path, step: Optional[int] = None):
    """(config, evaluation params, normaliser) of a policy run directory (params only:
    ``runs.load_params``)."""
    from sfcrp_jax.runs import load_params

    run = load_params(workdir, step, kind="policy")
    return run.config, run.params, run.norm


def policy_data(cfg):
    """(training batch iterator, normaliser-fitting iterator, held-out samples or None, reader,
    training episodes, device frame table or None) for ``cfg`` from the dataset store at
    ``cfg.data.path``. Only the training iterator uses the frame table (``data.device_frames``).
    """
    from sfcrp_jax.data.loader import policy_loader, training_frame_table
    from sfcrp_jax.data.selection import select_episodes
    from sfcrp_jax.data.store import DatasetReader

    reader = DatasetReader(cfg.data.path)
    key = flow_key(cfg)
    args = (reader, cfg.data, cfg.fcrp, cfg.query)
    layout, table = training_frame_table(reader, cfg.data, "policy", flow_key=key,
                                         command="sfcrp train-policy")
    train = iter(policy_loader(*args, flow_key=key, layout=layout))
    fit = iter(policy_loader(*args, flow_key=key, seed=cfg.data.seed + 1, num_epochs=1,
                             num_workers=0))
    split = select_episodes(reader, cfg.data)
    held = None
    robot_held = [e for e in split.heldout if e.embodiment == "robot"]
    if robot_held and cfg.policy_train.eval_samples > 0:
        it = iter(policy_loader(*args, flow_key=key, episodes=robot_held, seed=cfg.data.seed + 2,
                                num_epochs=1, num_workers=0, shard=(0, 1),
                                batch_size=cfg.policy_train.eval_samples))
        try:
            held = {k: np.asarray(v) for k, v in next(it).items()}
        except StopIteration:  # fewer held-out samples than one evaluation batch
            held = None
    return (train, fit, held, reader, [e for e in split.train if e.embodiment == "robot"],
            table)
