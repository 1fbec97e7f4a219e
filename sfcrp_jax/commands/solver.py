"""``sfcrp check-solver POLICY_RUN [--sweeps K ...] [--samples N] [--tol-mm MM] [--out FILE]
[key=value ...]``: how many Picard sweeps a trained policy needs (``sfcrp_jax.solver_check``)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from sfcrp_jax.atomic import write_text
from sfcrp_jax.config import ConfigError


def _check(args) -> int:
    import jax

    from sfcrp_jax.data.store import StoreError
    from sfcrp_jax.eval_cli import run_config
    from sfcrp_jax.policy_train import load_policy, require_checkpoint
    from sfcrp_jax.solver_check import (check_batch, check_sweeps, compare_solvers,
                                        recommended_sweeps)

    if args.samples < 1:
        raise ConfigError(f"--samples {args.samples}: must be at least 1")
    try:
        cfg = run_config(args.policy_run, args.overrides)
        require_checkpoint(args.policy_run)
        n = cfg.diffusion.num_inference_steps
        sweeps = args.sweeps or list(range(1, n + 1))
        check_sweeps(sweeps, cfg)
        batch, source = check_batch(cfg, args.samples, args.seed)
        _, params, norm = load_policy(args.policy_run)
    except (FileNotFoundError, StoreError) as e:
        print(f"sfcrp check-solver: {e}", file=sys.stderr)
        return 2
    rows = compare_solvers(cfg, params, norm, batch, sweeps, jax.random.PRNGKey(args.seed))
    best = recommended_sweeps(rows, args.tol_mm)
    print(f"{args.samples} observations of {source} robot episodes, {n} DDIM steps; gap of "
          "picard K sweeps to the sequential sampler (same key):")
    base = rows[0]  # the sequential and reseed columns are the same in every row
    print(" sweeps  max mm   mean mm  max grip  pos err cm (sequential "
          f"{base['sequential_pos_err_cm']:.3f})")
    print(f"reseed {base['reseed_max_pos_gap_mm']:8.4f} {base['reseed_mean_pos_gap_mm']:9.4f} "
          f"{base['reseed_max_grip_gap']:9.2e}  (the sequential sampler from other noise)")
    for r in rows:
        print(f"{r['sweeps']:7d} {r['max_pos_gap_mm']:8.4f} {r['mean_pos_gap_mm']:9.4f} "
              f"{r['max_grip_gap']:9.2e}  {r['pos_err_cm']:.3f}")
    print(f"recommended: diffusion.picard_iters={best} (largest gap <= {args.tol_mm} mm)"
          if best is not None else
          f"no sweep count tried keeps the largest gap within {args.tol_mm} mm: "
          "keep diffusion.solver=sequential")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_text(out, json.dumps({"policy_run": str(args.policy_run), "source": source,
                                    "samples": args.samples, "tol_mm": args.tol_mm,
                                    "recommended_sweeps": best, "rows": rows}, indent=1))
    return 0


def register(sub) -> None:
    p = sub.add_parser("check-solver", help="how many Picard sweeps a trained policy needs")
    p.add_argument("--sweeps", type=int, nargs="+", default=None,
                   help="sweep counts to try (default: 1..diffusion.num_inference_steps)")
    p.add_argument("--samples", type=int, default=64, help="observations to sample for")
    p.add_argument("--tol-mm", type=float, default=1.0,
                   help="largest gripper-target gap (mm) the recommendation allows")
    p.add_argument("--seed", type=int, default=0, help="sampler key and observation draw")
    p.add_argument("--out", default=None, help="also write the rows as JSON here")
    p.add_argument("policy_run", help="workdir of `sfcrp train-policy`")
    p.add_argument("overrides", nargs="*", metavar="key.sub=value", help="config overrides")
    p.set_defaults(func=_check)
