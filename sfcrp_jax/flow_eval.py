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
