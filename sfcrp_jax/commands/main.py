"""``sfcrp main PRESET [key=value ...] [--workdir DIR]``: the whole pipeline on simulated data
(``sfcrp_jax.main_job``)."""
from __future__ import annotations

import json

from sfcrp_jax.commands.args import add_config_args


def _run(args) -> int:
    from sfcrp_jax.config import load_config, replace
    from sfcrp_jax.main_job import run_main

    cfg = load_config(args.preset, args.overrides)
    if args.workdir:
        cfg = replace(cfg, **{"main.workdir": args.workdir})
    summary = run_main(cfg)
    print(json.dumps(summary, indent=1))
    return 0


def register(sub) -> None:
    p = sub.add_parser("main", help="demos -> SFCr -> predicted flows -> FCrP -> closed-loop "
                                   "evaluation, on simulated data",
                       description="The whole pipeline on simulated data. Stages 4-5 run once "
                                   "per method of main.methods (ours, dp3, wo_pc, wo_pf_mp; "
                                   "preset 'reproduce': all four, 20 trials a setting); "
                                   "RUN_DIR/report.md holds Table II / III and Figure 3.")
    add_config_args(p)
    p.add_argument("--workdir", default=None, help="run directory (default main.workdir)")
    p.set_defaults(func=_run)
