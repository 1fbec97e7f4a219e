"""``sfcrp predict-flows FLOW_RUN DATASET [--step S] [--batch-size B] [--overwrite]``."""
from __future__ import annotations

import sys


def _run(args) -> int:
    from sfcrp_jax.predict_flows import predict_flows

    key = predict_flows(args.flow_run, args.dataset, batch_size=args.batch_size, step=args.step,
                        overwrite=args.overwrite)
    print(key)
    print(f"train the policy on these flows with: fcrp.flow_id={key}", file=sys.stderr)
    return 0


def register(sub) -> None:
    q = sub.add_parser("predict-flows",
                       help="store SFCr flows of every policy sample frame of a dataset (PF)")
    q.add_argument("flow_run",
                   help="run directory of `sfcrp train-flow` (config.yaml + checkpoints/)")
    q.add_argument("dataset", help="dataset store directory")
    q.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
    q.add_argument("--batch-size", type=int, default=256, help="frames per vmapped forward pass")
    q.add_argument("--overwrite", action="store_true", help="replace flows stored under the id")
    q.set_defaults(func=_run)
