"""``sfcrp eval-policy POLICY_RUN [key=value ...] [--flow-run FLOW_RUN] [--out DIR]``:
closed-loop success rates of a trained agent in MJX (``sfcrp_jax.eval_cli.evaluate_runs``)."""
from __future__ import annotations

import sys


def _run(args) -> int:
    from sfcrp_jax.eval_cli import evaluate_runs
    from sfcrp_jax.evaluate import format_table

    try:
        result = evaluate_runs(args.policy_run, args.flow_run, args.out, args.overrides,
                               progress=not args.quiet)
    except FileNotFoundError as e:
        print(f"sfcrp eval-policy: {e}", file=sys.stderr)
        return 2
    print(format_table(result["table"]))
    print(f"wrote {result['path']}", file=sys.stderr)
    return 0


def register(sub) -> None:
    p = sub.add_parser("eval-policy", help="closed-loop success rates of a trained agent in MJX")
    p.add_argument("policy_run", help="workdir of `sfcrp train-policy`")
    p.add_argument("overrides", nargs="*", metavar="key.sub=value",
                   help="config overrides on the policy run's config (e.g. eval.trials=5)")
    p.add_argument("--flow-run", default=None, help="workdir of `sfcrp train-flow` (policies "
                   "with flow)")
    p.add_argument("--out", default=None, help="output directory (default eval.workdir)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
