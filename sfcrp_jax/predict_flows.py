"""Predicted flows for PF training: a trained SFCr run over every (episode, f) a policy can train
on, with in-box grid queries exactly as at execution (``agent.make_flow_fn``), written into the
dataset as derived arrays under the flow model's id (``store.PREDICTED_FLOW_LAYOUT``).

Frames are processed in fixed-size, vmapped batches (the last one padded) so the forward pass
compiles once.
"""
from __future__ import annotations

import hashlib
import re
import sys
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from sfcrp_jax.config import Config

ID_CHARS = re.compile(r"[^A-Za-z0-9_.-]")


def flow_model_id(run_dir: str | Path, step: int) -> str:
    """Derived-array key of a flow checkpoint: ``RUNDIR.stepSTEP`` (store-safe characters)."""
    return ID_CHARS.sub("_", f"{Path(run_dir).absolute().name}.step{int(step)}")


DIGEST = "model_digest"  # derived array beside the flows: which params computed them


def params_digest(params) -> np.ndarray:
    """(8,) uint8 fingerprint of a params pytree (sha1 of its leaves' bytes in tree order).
    Two runs in directories of the same name, at the same step, share a ``flow_model_id``; the
    digest tells their flows apart."""
    h = hashlib.sha1()
    for leaf in jax.tree_util.tree_leaves(jax.device_get(params)):
        h.update(np.ascontiguousarray(leaf).tobytes())
    return np.frombuffer(h.digest()[:8], np.uint8).copy()


def _stored_digest(reader, info, key: str) -> Optional[np.ndarray]:
    from sfcrp_jax.data.store import StoreError

    try:
        return reader.read_derived(info, key, DIGEST)
    except StoreError:  # written before digests were stored
        return None


def stale_episodes(reader, episodes, key: str, digest: np.ndarray) -> list:
    """The ``episodes`` without flows under ``key`` computed by the params of ``digest``."""
    def fresh(info) -> bool:
        if key not in reader.derived_keys(info):
            return False
        stored = _stored_digest(reader, info, key)
        return stored is not None and np.array_equal(stored, digest)

    return [e for e in episodes if not fresh(e)]


def load_flow_model(run_dir: str | Path, step: Optional[int] = None):
    """(config, evaluation params, step) of an SFCr run directory (config.yaml + checkpoints/;
    params only: ``runs.load_params``)."""
    from sfcrp_jax.runs import load_params

    run = load_params(run_dir, step, kind="flow")
    return run.config, run.params, run.step


def make_batched_flow_fn(params, cfg: Config):
    """Jitted ``(points (B,N,7), mask (B,N), proprio (B,3,3), task_id (B,)) ->
    (flow_start (B,Q,3), flow (B,Q,T,3), flow_mask (B,Q))``."""
    from sfcrp_jax.agent import make_flow_fn

    one = make_flow_fn(params, cfg)
    key = jax.random.PRNGKey(0)
    return jax.jit(jax.vmap(lambda c, m, p, t: one(c, m, p, t, key)))


def episode_flows(reader, info, predict, batch_size: int, n_points: int,
                  rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Predicted flows for every frame of one robot episode, in PREDICTED_FLOW_LAYOUT."""
    from sfcrp_jax.data.samples import fit_points

    n = info.n_frames
    frames = np.arange(n, dtype=np.int32)
    out: dict[str, list] = {"flow_start": [], "flow": [], "flow_mask": []}
    for lo in range(0, n, batch_size):
        idx = frames[lo:lo + batch_size]
        pad = np.r_[idx, np.full(batch_size - len(idx), idx[-1])]
        pts, pmask = fit_points(reader.read_frames(info, "points", pad),
                                reader.read_frames(info, "points_mask", pad), n_points, rng)
        proprio = reader.read_frames(info, "proprio", pad)
        task = np.full(batch_size, info.task_id, np.int32)
        res = jax.device_get(predict(jnp.asarray(pts), jnp.asarray(pmask), jnp.asarray(proprio),
                                     jnp.asarray(task)))
        for k, v in zip(("flow_start", "flow", "flow_mask"), res):
            out[k].append(np.asarray(v)[:len(idx)])
    arrays = {k: np.concatenate(v) for k, v in out.items()}
    arrays["frames"] = frames
    arrays["flow_start"] = arrays["flow_start"].astype(np.float32)
    arrays["flow"] = arrays["flow"].astype(np.float32)
    arrays["flow_mask"] = arrays["flow_mask"].astype(bool)
    return arrays


def predict_flows(flow_run: str | Path, dataset: str | Path, batch_size: int = 256,
                  step: Optional[int] = None, overwrite: bool = False,
                  progress: bool = True) -> str:
    """Write predicted flows of every policy-usable robot episode of ``dataset``; returns the id
    (pass it as ``fcrp.flow_id``). An episode that already has flows under the id keeps them
    when they came from these params (an interrupted call resumes) and is recomputed when they
    did not (another run of the same directory name and step)."""
    from sfcrp_jax.data.samples import policy_frames
    from sfcrp_jax.data.store import DatasetReader, StoreError

    reader = DatasetReader(dataset)  # a missing or foreign store is named before any compile
    episodes = [e for e in reader.episodes if len(policy_frames(reader, e))]
    if not episodes:
        raise StoreError(f"{dataset}: no robot episodes with actions and proprio to predict for")
    cfg, params, step = load_flow_model(flow_run, step)
    key = flow_model_id(flow_run, step)
    predict = make_batched_flow_fn(params, cfg)
    digest = params_digest(params)
    rng = np.random.default_rng(cfg.data.seed)
    # fresh ones were written by an earlier, interrupted call: resume after them
    todo = episodes if overwrite else stale_episodes(reader, episodes, key, digest)
    if not todo:
        print(f"predict-flows: {key} already stored by this SFCr, skipping", file=sys.stderr)
        return key
    stale = sum(key in reader.derived_keys(e) for e in todo) if not overwrite else 0
    for info in tqdm(todo, desc=f"predict-flows {key}", disable=not progress):
        have = key in reader.derived_keys(info)
        arrays = episode_flows(reader, info, predict, batch_size, cfg.data.n_points, rng)
        arrays[DIGEST] = digest
        reader.write_derived(info, key, arrays, overwrite=have)
    if stale:
        print(f"predict-flows: {stale} episode(s) had flows under {key!r} from other params "
              "(another run of that name and step): recomputed", file=sys.stderr)
    return key
