"""Held-out SFCr evaluation: ADE/FDE of random and in-box queries, split into query subsets
(``SUBSETS``) and per (task, setting), and a plot of the first predictions (``make_flow_eval``).

Evaluation samples (``samples.window_samples`` of held-out robot episodes) carry every track:
  points (S,N,7) f32, points_mask (S,N), tracks (S,M,T+1,3) f32 positions from the flow-state
  frame (m), track_visible (S,M,T+1), track_mask (S,M) usable at f, task_id (S,), gripper (S,3)
  gripper centre at the flow-state frame (m), has_gripper (S,).
"""
from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax import flow
from sfcrp_jax.config import Config, SFCrConfig
from sfcrp_jax.flow_loss import batched_offsets
from sfcrp_jax.train.state import TrainState


# Query subsets the held-out metrics are split into: every query, those whose true trajectory
# moves (width >= data.static_threshold), those that do not, and those starting on the robot /
# hand. Static points dominate random queries, so only the moving ones say whether SFCr
# predicts motion; "still" is the yardstick of predicting no motion at all for moving queries.
SUBSETS = ("all", "moving", "static", "effector")


# subsets also reported per (task, setting)
PER_SETTING = ("all", "moving", "effector")


def subset_sums(out: dict) -> dict:
    """{subset: ``flow.displacement_sums`` per sample, each (S,)} of one kind's predictions
    (``eval_predictions``: query (S,Q,3), pred / target (S,Q,T,3), valid (S,Q,T), moving /
    effector (S,Q)) for ``SUBSETS``, plus "still": predicting no motion for the moving
    queries."""
    valid, moving = out["valid"], out["moving"][..., None]
    masks = {"all": valid, "moving": valid & moving, "static": valid & ~moving,
             "effector": valid & out["effector"][..., None]}
    per_sample = jax.vmap(flow.displacement_sums)
    sums = {k: per_sample(out["pred"], out["target"], m) for k, m in masks.items()}
    still = jnp.broadcast_to(out["query"][:, :, None], out["target"].shape)
    sums["still"] = per_sample(still, out["target"], masks["moving"])
    return sums


@partial(jax.jit, static_argnames=("config", "qcfg", "n_random", "threshold"))
def eval_predictions(params, samples, key, *, config: SFCrConfig, qcfg, n_random: int,
                     threshold: float = 0.01):
    """Random and in-box query predictions for a chunk of evaluation samples.

    Returns {"random"|"box": {"query" (S,Q,3), "qmask" (S,Q), "pred" (S,Q,T,3) abs, "target"
    (S,Q,T,3) abs, "valid" (S,Q,T), "moving" (S,Q), "effector" (S,Q), "sums" (``subset_sums``)}}:
    moving = the true trajectory's width over the horizon is at least ``threshold`` m;
    effector = the query starts on the robot / hand (``samples["track_effector"]``, all False
    when absent).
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
        out = {"query": batch["query_points"], "qmask": qmask, "pred": tracks[:, :, :1] + off,
               "target": tracks[:, :, 1:], "valid": valid[:, :, 1:],
               "moving": moving & qmask, "effector": take(effector, idx) & qmask}
        return {**out, "sums": subset_sums(out)}

    return {"random": run(idx_r, qm_r), "box": run(idx_b, qm_b)}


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
    label = np.array([f"{names.get(int(t), int(t))}#{int(s)}"
                      for t, s in zip(samples["task_id"], settings)])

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
            groups = label[lo:lo + chunk]
            for kind, o in out.items():
                for sub, sums in o["sums"].items():
                    for group in (None, *np.unique(groups)):
                        pick = slice(None) if group is None else groups == group
                        acc = totals.setdefault((group, kind, sub), {})
                        for k, v in sums.items():
                            acc[k] = acc.get(k, 0.0) + float(np.sum(v[pick]))
        metrics = {}
        for (group, kind, sub), sums in totals.items():
            if group is not None and sub not in PER_SETTING:
                continue
            if sub != "all" and sums["ade_count"] == 0:  # no such query: no number, not 0
                continue
            name = kind if sub == "all" else f"{kind}_{sub}"
            units = ("_m", "_cm") if group is None and sub == "all" else ("_cm",)
            for k, v in flow.ade_fde({k: jnp.asarray(v) for k, v in sums.items()}).items():
                if k.endswith(units):
                    metrics[f"{name}_{k}" if group is None else f"{group}/{name}_{k}"] = float(v)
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
