"""``sfcrp check-solver POLICY_RUN [--sweeps K ...] [--samples N] [--tol-mm MM] [--out FILE]
[key=value ...]``: how many Picard sweeps a trained policy needs.

``diffusion.solver=picard diffusion.picard_iters=K`` solves the sampler's DDIM steps by K sweeps
instead of stepping through them; how close K sweeps get to the sequential sampler depends on the
trained denoiser, so check it on the policy you deploy. The command samples one action chunk for
each of ``--samples`` observations of the policy's dataset (held-out robot episodes when the
split has them, else training ones; their stored flows, as in training) with the sequential
sampler and with each K, from the same key, and reports per K the gap to the sequential actions:
the largest and the mean gripper-target distance (mm) and the largest gripper-command gap, over
every action of the chunk; plus each solver's error against the demonstrations
(``policy_train.action_errors``) and, as the yardstick, the same gaps between two sequential
samples from different initial noise (the policy's own spread). It recommends the smallest K
whose largest distance is at most ``--tol-mm``. The config is the run's ``config.yaml`` plus
the overrides (e.g. a sampler setting such as ``diffusion.num_inference_steps=...``, or
``data.path=...`` for a moved store). Options go after POLICY_RUN (``--sweeps`` takes a list).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

from sfcrp_jax.config import Config, ConfigError


def compare_solvers(cfg: Config, params, norm, batch: dict, sweeps: Sequence[int],
                    key) -> list[dict]:
    """One row per sweep count in ``sweeps`` (each 1..num_inference_steps) comparing
    ``solver=picard, picard_iters=K`` with the sequential sampler on ``batch`` (a policy batch of
    B observations), both sampled with ``key``: ``max_pos_gap_mm`` / ``mean_pos_gap_mm`` (gripper
    target distance over all B x H actions), ``max_grip_gap`` (gripper command, its own units),
    ``pos_err_cm`` / ``exec_pos_err_cm`` / ``grip_acc`` of the Picard actions against the
    demonstrations, the same three of the sequential actions prefixed ``sequential_``, and the
    three gaps between the sequential actions and those from another initial noise (the policy's
    own sampling spread, the yardstick for a gap) prefixed ``reseed_``."""
    import jax

    from sfcrp_jax.policy import jitted_act_fn
    from sfcrp_jax.policy_train import action_errors

    check_sweeps(sweeps, cfg)
    dcfg = dataclasses.replace(cfg.diffusion, solver="sequential")
    sequential = jitted_act_fn(cfg.fcrp, dcfg)
    seq = sequential(params, norm, batch, key)
    # the policy's own sampling spread: the sequential sampler from another initial noise
    reseed = gaps(sequential(params, norm, batch, jax.random.fold_in(key, 1)), seq)
    base = {f"sequential_{k}": float(v) for k, v in action_errors(seq, batch, cfg).items()}
    base.update({f"reseed_{k}": v for k, v in reseed.items()})
    rows = []
    for k in sweeps:
        picard = dataclasses.replace(dcfg, solver="picard", picard_iters=int(k), picard_tol=0.0)
        out = jitted_act_fn(cfg.fcrp, picard)(params, norm, batch, key)
        rows.append({"sweeps": int(k), **gaps(out, seq),
                     **{k2: float(v) for k2, v in action_errors(out, batch, cfg).items()},
                     **base})
    return rows


def gaps(actions, reference) -> dict:
    """Largest / mean gripper-target distance (mm) and largest gripper-command gap between two
    (B, H, 4) absolute action chunks, over all B x H actions."""
    import jax.numpy as jnp

    dist = 1000.0 * jnp.linalg.norm(actions[..., :3] - reference[..., :3], axis=-1)
    return {"max_pos_gap_mm": float(dist.max()), "mean_pos_gap_mm": float(dist.mean()),
            "max_grip_gap": float(jnp.abs(actions[..., 3] - reference[..., 3]).max())}


def check_sweeps(sweeps: Sequence[int], cfg: Config) -> None:
    """Raise ConfigError unless ``sweeps`` is a non-empty list of counts in
    1..``diffusion.num_inference_steps``."""
    n = cfg.diffusion.num_inference_steps
    if not sweeps or any(not 1 <= int(k) <= n for k in sweeps):
        raise ConfigError(f"--sweeps {list(sweeps)}: each must be 1..{n} "
                          "(diffusion.num_inference_steps)")


def recommended_sweeps(rows: list[dict], tol_mm: float) -> Optional[int]:
    """The smallest sweep count of ``rows`` whose ``max_pos_gap_mm`` is at most ``tol_mm``."""
    ok = [r["sweeps"] for r in rows if r["max_pos_gap_mm"] <= tol_mm]
    return min(ok) if ok else None


def check_batch(cfg: Config, samples: int, seed: int) -> tuple[dict, str]:
    """(``samples`` policy observations as jax arrays, which episodes they come from) from the
    store at ``data.path``: held-out robot episodes if the split has enough, else training ones."""
    import jax.numpy as jnp

    from sfcrp_jax.data.loader import policy_loader
    from sfcrp_jax.data.selection import select_episodes
    from sfcrp_jax.data.store import DatasetReader
    from sfcrp_jax.policy_train import flow_key

    reader = DatasetReader(cfg.data.path)
    split = select_episodes(reader, cfg.data)
    for name, episodes in (("held-out", split.heldout), ("training", split.train)):
        robot = [e for e in episodes if e.embodiment == "robot"]
        if not robot:
            continue
        it = iter(policy_loader(reader, cfg.data, cfg.fcrp, cfg.query, flow_key=flow_key(cfg),
                                episodes=robot, seed=seed, num_epochs=1, num_workers=0,
                                shard=(0, 1), batch_size=samples))
        batch = next(it, None)
        if batch is not None:
            return {k: jnp.asarray(v) for k, v in batch.items()}, name
    raise ConfigError(f"data.path={cfg.data.path}: fewer than --samples {samples} policy "
                      "samples in its robot episodes")
