"""``sfcrp train-policy PRESET [key=value ...] [--resume] [--workdir DIR]``."""
from __future__ import annotations

import sys
from pathlib import Path

from sfcrp_jax.commands.args import add_config_args, add_run_args


def _train(args) -> int:
    import numpy as np

    from sfcrp_jax import normalizer as nz
    from sfcrp_jax.config import ConfigError, load_config, replace
    from sfcrp_jax.policy_train import (NORMALIZER_FILE, check_policy_config, fit_normalizer,
                                        policy_data, train_policy)
    from sfcrp_jax.train.run_dir import check_run_dir, checkpoint_steps

    cfg = load_config(args.preset, args.overrides)
    if args.workdir:
        cfg = replace(cfg, **{"policy_train.workdir": args.workdir})
    check_policy_config(cfg)  # before any data is read
    workdir = Path(cfg.policy_train.workdir)
    # before reading any data or writing anything: a taken run directory or a breaking config
    # change on --resume is refused here (errors: one line from sfcrp_jax.cli)
    check_run_dir(workdir, cfg, "policy_train", args.resume, args.allow_config_change,
                  "sfcrp train-policy")
    train, fit, held, reader, episodes, table = policy_data(cfg)
    example = next(fit)
    fixed = cfg.fcrp.fixed_offset
    if fixed >= 0 and np.any(np.asarray(example["offset"]) != fixed):
        raise ConfigError(f"fcrp.fixed_offset={fixed} but the policy loader sampled offsets "
                          f"{sorted(set(np.asarray(example['offset']).tolist()))}: the data "
                          "samples must draw t = f + fcrp.fixed_offset for this preset")
    saved = workdir / NORMALIZER_FILE
    if args.resume and checkpoint_steps(workdir):
        norm = nz.load(saved)  # the checkpoints' own normaliser (missing: FileNotFoundError)
    else:
        n = cfg.fcrp.normalizer_samples if cfg.fcrp.normalizer_samples > 0 else sys.maxsize
        norm = fit_normalizer(iter([example]) if n <= len(example["offset"]) else
                              _chain(example, fit), n, cfg, reader, episodes)
    train_policy(cfg, train, norm, example, held, resume=args.resume, frame_table=table,
                 allow_config_change=args.allow_config_change)
    return 0


def _chain(first, rest):
    yield first
    yield from rest


def register(sub) -> None:
    p = sub.add_parser("train-policy", help="train the FCrP diffusion policy")
    add_config_args(p)
    add_run_args(p, "policy_train")
    p.set_defaults(func=_train)
