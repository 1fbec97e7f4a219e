"""SFCr's held-out in-box flow error split by the task phase of the flow-state frame.

    python benchmarks/flow_by_phase.py --flow-run RUN/flow [--step N] [--data RUN/demos] [--out F.jsonl]

For every held-out robot episode of the run's store (its test split), every flow-state frame f
is one window (``samples.window_samples``); its phase comes from the stored gripper command
(action channel 3 above ``fcrp.gripper_closed_above`` = closed): "approach" before the first
close, "holding" from the close to the next open, "after" past that. Prints, per setting and
phase, the in-box ADE / FDE (cm) of the moving and the effector queries (the ones the policy's
anchor follows) and the no-motion yardstick, and writes one JSON row per (setting, phase).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from sfcrp_jax import flow
from sfcrp_jax.data.samples import flow_frames, window_samples
from sfcrp_jax.data.selection import select_episodes
from sfcrp_jax.data.store import DatasetReader
from sfcrp_jax.flow_eval import eval_predictions
from sfcrp_jax.predict_flows import load_flow_model

PHASES = ("approach", "holding", "after")


def frame_phases(action: np.ndarray, frames: np.ndarray, closed_above: float) -> np.ndarray:
    """(F,) phase index (``PHASES``) of each frame in ``frames`` from actions (T, A)."""
    closed = action[:, 3] > closed_above
    t = np.arange(len(closed))
    close = np.flatnonzero(closed)
    if not close.size:
        return np.zeros(len(frames), int)
    g = close[0]
    opened = np.flatnonzero(~closed & (t > g))
    r = opened[0] if opened.size else len(closed)
    phase = np.where(t < g, 0, np.where(t < r, 1, 2))
    return phase[frames]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flow-run", required=True)
    ap.add_argument("--data", help="store (default: the run's data.path)")
    ap.add_argument("--out", help="append the rows to this JSONL file")
    ap.add_argument("--step", type=int, help="checkpoint step (default: the latest)")
    ap.add_argument("--tracks", type=int, default=1024, help="tracks kept per window")
    args = ap.parse_args(argv)

    cfg, params, step = load_flow_model(args.flow_run, args.step)
    data = args.data or cfg.data.path
    reader = DatasetReader(data)
    dcfg = cfg.data
    heldout = list(select_episodes(reader, dcfg).heldout)
    if not heldout:
        print(f"flow_by_phase: no held-out robot episodes in {data}", file=sys.stderr)
        return 2
    totals: dict = {}
    key = jax.random.PRNGKey(0)
    for e in heldout:
        frames = flow_frames(e, dcfg)
        if not len(frames):
            continue
        ep = reader.load(e)
        phases = frame_phases(ep.action, frames, cfg.fcrp.gripper_closed_above)
        # the sampler spaces per_episode windows evenly: with len(frames) it takes every frame
        s = window_samples(reader, [e], dcfg, len(frames), args.tracks, seed=dcfg.seed)
        assert np.array_equal(s["frame"], frames)
        for lo in range(0, len(frames), dcfg.batch_size):
            part = {k: v[lo:lo + dcfg.batch_size] for k, v in s.items()}
            out = jax.device_get(eval_predictions(
                params, part, jax.random.fold_in(key, lo), config=cfg.sfcr, qcfg=cfg.query,
                n_random=dcfg.n_queries, threshold=dcfg.static_threshold))["box"]["sums"]
            for i, ph in enumerate(phases[lo:lo + dcfg.batch_size]):
                acc = totals.setdefault((e.task_name, int(e.setting), PHASES[ph]), {})
                acc["windows"] = acc.get("windows", 0) + 1
                for sub in ("moving", "effector", "still"):
                    for k, v in out[sub].items():
                        acc[(sub, k)] = acc.get((sub, k), 0.0) + float(v[i])
    rows = []
    for (task, setting, phase), acc in sorted(totals.items()):
        row = {"flow_run": str(args.flow_run), "step": int(step), "task": task,
               "setting": setting, "phase": phase, "windows": acc["windows"]}
        for sub in ("moving", "effector", "still"):
            sums = {k: np.asarray(acc[(sub, k)]) for k in ("ade_sum", "ade_count", "fde_sum",
                                                          "fde_count")}
            if sums["ade_count"] == 0:
                continue
            m = flow.ade_fde(sums)
            row[f"box_{sub}_ade_cm"] = round(float(m["ade_cm"]), 3)
            row[f"box_{sub}_fde_cm"] = round(float(m["fde_cm"]), 3)
        rows.append(row)
    cols = ("box_moving_ade_cm", "box_effector_ade_cm", "box_effector_fde_cm",
            "box_still_ade_cm")
    print("task       setting  phase     windows  " + "  ".join(c[4:] for c in cols))
    for r in rows:
        vals = "  ".join(f"{r.get(c, float('nan')):>{len(c) - 4}.2f}" for c in cols)
        print(f"{r['task']:<10} {r['setting']:>7}  {r['phase']:<9} {r['windows']:>7}  {vals}")
    if args.out:
        with Path(args.out).open("a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
