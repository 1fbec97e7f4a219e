"""``sfcrp train-policy PRESET [key=value ...] [--resume] [--workdir DIR]``."""
from __future__ import annotations

import sys
from pathlib import Path


def policy_data(cfg):
    """(training batch iterator, normaliser-fitting iterator, held-out samples or None, reader,
    training episodes, device frame table or None) for ``cfg`` from the dataset store at
    ``cfg.data.path``. Only the training iterator uses the frame table (``data.device_frames``).
    """
    import numpy as np

    from sfcrp_jax.data.loader import policy_loader, training_frame_table
    from sfcrp_jax.data.selection import select_episodes
    from sfcrp_jax.data.store import DatasetReader
    from sfcrp_jax.policy_train import flow_key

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


def _train(args) -> int:
    import numpy as np

    from sfcrp_jax import normalizer as nz
    from sfcrp_jax.config import ConfigError, load_config, replace
    from sfcrp_jax.policy_train import (NORMALIZER_FILE, check_policy_config, fit_normalizer,
                                        train_policy)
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
    from sfcrp_jax.config_cli import add_config_args
    from sfcrp_jax.train.cli_args import add_run_args

    p = sub.add_parser("train-policy", help="train the FCrP diffusion policy")
    add_config_args(p)
    add_run_args(p, "policy_train")
    p.set_defaults(func=_train)
