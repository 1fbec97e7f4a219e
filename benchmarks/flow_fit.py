"""Is SFCr's flow error a fit problem or a data problem? In-box moving-point ADE of a trained
SFCr on its own training robot episodes and on the held-out ones, per range of flow-state frames
(approach, grasp, carry, release), beside two yardsticks computed from the same store:

- still: predicting no motion;
- knn: a 3-nearest-neighbour regressor of the gripper's future (T steps of the gripper centre
  and both fingertips) from the true low-dimensional state (those 9 coordinates + the centroid
  of the non-robot points above the table), fitted on the other training episodes. It is what
  the demonstrations determine without learning anything from point clouds: SFCr well below
  still but near knn on its training episodes means more data, not a bigger model, is what helps.

    python benchmarks/flow_fit.py FLOW_RUN [--store STORE] [--samples-every 2]

One JSON row per (split, frame range): sfcr_cm, still_cm, knn_cm, n (moving in-box queries).
"""
from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from common import emit  # noqa: E402

RANGES = ((0, 8), (8, 24), (24, 48), (48, 10_000))  # flow-state frames


def _range_of(f: int) -> int:
    return next(i for i, (lo, hi) in enumerate(RANGES) if lo <= f < hi)


def sfcr_errors(params, cfg, reader, episodes, every: int) -> np.ndarray:
    """(R, 3) sums of [sfcr error, still error, count] of in-box moving queries per range."""
    from sfcrp_jax.data.episode_cache import EpisodeTables
    from sfcrp_jax.data.samples import window_sample
    from sfcrp_jax.flow_eval import eval_predictions

    tables, rng = EpisodeTables(reader, 0), np.random.default_rng(0)
    acc = np.zeros((len(RANGES), 3))
    items = [(e, f) for e in episodes for f in range(0, e.n_frames, every)]
    chunk = cfg.data.batch_size
    for lo in range(0, len(items), chunk):
        part = items[lo:lo + chunk]
        rows = [window_sample(reader, e, f, rng, cfg.data, cfg.flow_train.eval_tracks, tables)
                for e, f in part]
        batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        out = jax.device_get(eval_predictions(
            params, batch, jax.random.PRNGKey(lo), config=cfg.sfcr, qcfg=cfg.query,
            n_random=cfg.data.n_queries, threshold=cfg.data.static_threshold))["box"]
        m = out["valid"] & out["moving"][..., None]
        err = np.linalg.norm(out["pred"] - out["target"], axis=-1)
        still = np.linalg.norm(out["query"][:, :, None] - out["target"], axis=-1)
        for i, (_, f) in enumerate(part):
            acc[_range_of(f)] += [(err[i] * m[i]).sum(), (still[i] * m[i]).sum(), m[i].sum()]
    return acc


def state_table(reader, episodes, horizon: int, every: int):
    """Per sampled frame: state (9 + 3,), gripper future (T, 3, 3) relative to now (m),
    episode, frame."""
    xs, ys, eps, frames = [], [], [], []
    for e in episodes:
        ep = reader.load(e)
        p, n = ep.proprio, e.n_frames
        for f in range(0, n, every):
            pts = ep.points[f][ep.points_mask[f]]
            obj = pts[(pts[:, 6] < 0.5) & (pts[:, 2] > 0.01), :3]
            centroid = obj.mean(0) if len(obj) else np.zeros(3, np.float32)
            future = p[np.minimum(np.arange(f + 1, f + horizon + 1), n - 1)] - p[f][None]
            xs.append(np.concatenate([p[f].ravel(), centroid]))
            ys.append(future)
            eps.append(e.index)
            frames.append(f)
    return np.array(xs), np.array(ys), np.array(eps), np.array(frames)


def knn_errors(train, test, k: int = 3, moving: float = 0.01) -> np.ndarray:
    """(R, 3) sums of [knn error, still error, count] of the gripper future per range; a test
    frame whose gripper moves less than ``moving`` m is skipped (as SFCr's static queries)."""
    xs, ys, eps, _ = train
    acc = np.zeros((len(RANGES), 3))
    for x, y, ep, f in zip(*test):
        dist = np.linalg.norm(y, axis=-1)
        if dist.max() < moving:
            continue
        cand = np.flatnonzero(eps != ep)
        near = cand[np.argsort(np.linalg.norm(xs[cand] - x, axis=1))[:k]]
        err = np.linalg.norm(ys[near].mean(0) - y, axis=-1).mean()
        acc[_range_of(int(f))] += [err, dist.mean(), 1]
    return acc


def main() -> None:
    from sfcrp_jax.data.selection import select_episodes
    from sfcrp_jax.data.store import DatasetReader
    from sfcrp_jax.runs import load_params

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("flow_run")
    ap.add_argument("--store", help="dataset store (default: the run's data.path)")
    ap.add_argument("--samples-every", type=int, default=2, help="every n-th flow-state frame")
    args = ap.parse_args()
    run = load_params(args.flow_run, kind="flow")
    cfg = run.config
    if args.store:
        cfg = replace(cfg, data=replace(cfg.data, path=args.store))
    reader = DatasetReader(cfg.data.path)
    split = select_episodes(reader, cfg.data)
    splits = {"train": [e for e in split.train if e.embodiment == "robot" and e.has_proprio],
              "heldout": [e for e in split.heldout if e.has_proprio]}
    states = {k: state_table(reader, v, cfg.sfcr.horizon, args.samples_every)
              for k, v in splits.items()}
    for name, eps in splits.items():
        model = sfcr_errors(run.params, cfg, reader, eps, args.samples_every)
        knn = knn_errors(states["train"], states[name])
        for r, (lo, hi) in enumerate(RANGES):
            if model[r, 2] == 0:
                continue
            emit(split=name, frames=f"{lo}-{hi if hi < 10_000 else 'end'}",
                 sfcr_cm=round(100 * model[r, 0] / model[r, 2], 2),
                 still_cm=round(100 * model[r, 1] / model[r, 2], 2),
                 knn_cm=round(100 * knn[r, 0] / max(knn[r, 2], 1), 2),
                 knn_still_cm=round(100 * knn[r, 1] / max(knn[r, 2], 1), 2),
                 n=int(model[r, 2]), horizon=cfg.sfcr.horizon, step=run.step)


if __name__ == "__main__":
    main()
