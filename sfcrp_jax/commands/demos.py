"""``sfcrp gen-demos OUT [key=value ...] [--preset P] [--task T] [--settings S]
[--embodiment E] [--episodes N] [--quiet]``: scripted demonstrations -> dataset store
(``sfcrp_jax.sim.demos``)."""
from __future__ import annotations

import json
from typing import TYPE_CHECKING, List

from sfcrp_jax.config import Config

if TYPE_CHECKING:
    from sfcrp_jax.sim.demos import DemoJob


def jobs_from_args(cfg: Config, args) -> List[DemoJob]:
    """One job from --task/--embodiment/--settings/--episodes when any is given (the others
    from ``cfg.sim``), else the preset's ``sim.demo_jobs`` (or its single job)."""
    from sfcrp_jax.sim.demos import jobs_from_config, make_job

    if args.task or args.embodiment or args.settings or args.episodes:
        sim = cfg.sim
        return [make_job(args.task or sim.task, args.embodiment or sim.embodiment,
                         args.settings or sim.settings, args.episodes or sim.episodes)]
    return jobs_from_config(cfg)


def _main(args) -> int:
    from sfcrp_jax.config import load_config
    from sfcrp_jax.sim.demos import generate

    cfg = load_config(args.preset, args.overrides)
    stats = generate(cfg, jobs_from_args(cfg, args), args.out, progress=not args.quiet)
    for s in stats:
        print(json.dumps(s))
    return 0 if all(s["complete"] for s in stats) else 1


def register(sub) -> None:
    from sfcrp_jax.sim.embodiments import EMBODIMENTS

    p = sub.add_parser("gen-demos", help="scripted MJX demonstrations -> dataset store")
    p.add_argument("out", help="dataset store directory (created if missing, else appended to)")
    p.add_argument("overrides", nargs="*", metavar="key.sub=value", help="config overrides")
    p.add_argument("--preset", default=None, help="preset name in configs/ or a YAML path")
    p.add_argument("--task", default=None, help="task name (default: sim.task / sim.demo_jobs)")
    p.add_argument("--settings", default=None, help="'0-3', '0,2', 'all' or 'robot'")
    p.add_argument("--embodiment", default=None, choices=EMBODIMENTS)
    p.add_argument("--episodes", default=None,
                   help="kept episodes per setting ('10') or in total ('10t')")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_main)
