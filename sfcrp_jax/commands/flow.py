"""``sfcrp train-flow PRESET [key=value ...] [--resume] [--workdir DIR] [--synthetic N]``."""
from __future__ import annotations

from sfcrp_jax.commands.args import add_config_args, add_run_args


def _run(args) -> int:
    import jax

    from sfcrp_jax.config import load_config, replace
    from sfcrp_jax.data.synthetic_flow import (grain_batches, synthetic_flow_scenes,
                                               training_samples)
    from sfcrp_jax.flow_train import dataset_inputs, train_flow
    from sfcrp_jax.train.run_dir import check_run_dir

    cfg = load_config(args.preset, args.overrides)
    if args.workdir:
        cfg = replace(cfg, **{"flow_train.workdir": args.workdir})
    # before reading any data: refuse a taken run directory or a breaking config change
    check_run_dir(cfg.flow_train.workdir, cfg, "flow_train", args.resume,
                  args.allow_config_change, "sfcrp train-flow")
    local_batch = cfg.data.batch_size // jax.process_count()
    if args.synthetic:
        scenes = synthetic_flow_scenes(args.synthetic, cfg.data.n_points, cfg.data.horizon,
                                       cfg.sfcr.n_tasks, seed=cfg.data.seed)
        batches = grain_batches(training_samples(scenes, cfg.data.n_queries,
                                                 cfg.data.static_threshold, cfg.data.seed),
                                local_batch, cfg.data.seed)
        held = synthetic_flow_scenes(max(cfg.flow_train.eval_samples, 1), cfg.data.n_points,
                                     cfg.data.horizon, cfg.sfcr.n_tasks, seed=cfg.data.seed + 1)
        table, names = None, None
    else:
        from sfcrp_jax.data.store import DatasetReader

        batches, held, table = dataset_inputs(cfg)
        names = {e.task_id: e.task_name for e in DatasetReader(cfg.data.path).episodes}
    # NonFiniteLossError (exit 3), FileExistsError, StoreError, ... : one line from sfcrp_jax.cli
    train_flow(cfg, batches, held, resume=args.resume, frame_table=table, task_names=names,
               allow_config_change=args.allow_config_change)
    return 0


def register(sub) -> None:
    p = sub.add_parser("train-flow", help="train the SFCr scene-flow model")
    add_config_args(p)
    add_run_args(p, "flow_train")
    p.add_argument("--synthetic", type=int, default=0, metavar="N",
                   help="train on N synthetic rigid-motion scenes instead of the dataset")
    p.set_defaults(func=_run)
