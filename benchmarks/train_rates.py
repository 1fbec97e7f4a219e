"""Where a training stage's time goes: steps/s of the loader alone, of the jitted step alone (one
batch reused) and of the two together (what ``train-flow`` / ``train-policy`` run), per stage.

Builds the stage exactly as its command does (``flow_train.dataset_inputs`` / ``policy_data``,
the device frame table, ``build_*_training``) on an existing store and times each part for
``--seconds`` after warm-up (compiles excluded, reported as ``compile_s``). A loop rate near the
step rate means the step is the bound; near the loader rate, the host is.

    python benchmarks/train_rates.py STORE --preset main [key=value ...]
    python benchmarks/train_rates.py STORE --preset main --kinds flow --workers 0,4

The policy stage trains on ground-truth flow here (``fcrp.use_predicted_flow=false``): the
stored predicted flows change which frames are flow states, not the cost of a step.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402

from common import emit  # noqa: E402


def _rate(fn, seconds: float) -> tuple[float, int]:
    """(calls/s, calls) of ``fn()`` (returning something to block on) over >= ``seconds``."""
    n, out, t0 = 0, None, time.perf_counter()
    while n < 3 or time.perf_counter() - t0 < seconds:
        out = fn()
        n += 1
    jax.block_until_ready(out)
    return n / (time.perf_counter() - t0), n


def _time_stage(kind: str, state, step, make_batches, workers, mesh, seconds: float) -> list:
    """Rows per worker count: loader alone, step alone (one batch reused), loader + step."""
    from sfcrp_jax.train.sharding import replicate, shard_batch

    state = replicate(state, mesh)
    batches = make_batches(workers[0])
    t0 = time.perf_counter()
    fixed = shard_batch(next(batches), mesh)
    first_batch_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, m = step(state, fixed)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    box = {"state": state}

    def step_only():
        box["state"], metrics = step(box["state"], fixed)
        return metrics

    step_rate, _ = _rate(step_only, seconds)
    rows = []
    for w in workers:
        if w != workers[0]:
            batches = make_batches(w)
            t0 = time.perf_counter()
            next(batches)
            first_batch_s = time.perf_counter() - t0

        def loop():
            box["state"], metrics = step(box["state"], shard_batch(next(batches), mesh))
            return metrics

        loader_rate, _ = _rate(lambda: next(batches), seconds)
        loop_rate, n = _rate(loop, seconds)
        rows.append({"kind": kind, "num_workers": w, "first_batch_s": round(first_batch_s, 2),
                     "compile_s": round(compile_s, 1),
                     "loader_batches_per_s": round(loader_rate, 1),
                     "step_only_per_s": round(step_rate, 1),
                     "loop_steps_per_s": round(loop_rate, 1), "loop_steps": n})
    return rows


def flow_rates(cfg, workers, seconds: float) -> list:
    from sfcrp_jax.config import replace
    from sfcrp_jax.data.loader import flow_loader, training_frame_table
    from sfcrp_jax.data.store import DatasetReader
    from sfcrp_jax.flow_train import build_flow_stage
    from sfcrp_jax.train import sharding

    mesh = sharding.make_mesh()
    reader = DatasetReader(cfg.data.path)
    layout, table = training_frame_table(reader, cfg.data, "flow", command="train_rates")
    state, step = build_flow_stage(cfg, mesh, table)
    make = lambda w: iter(flow_loader(reader, replace(cfg.data, num_workers=w),  # noqa: E731
                                      layout=layout))
    return _time_stage("flow", state, step, make, workers, mesh, seconds)


def policy_rates(cfg, workers, seconds: float) -> list:
    from sfcrp_jax.config import replace
    from sfcrp_jax.data.loader import policy_loader
    from sfcrp_jax.policy_train import build_policy_training, fit_normalizer, policy_data
    from sfcrp_jax.train import sharding
    from sfcrp_jax.train.device_frames import put_frames

    cfg = replace(cfg, **{"fcrp.use_predicted_flow": False, "fcrp.flow_id": ""})
    mesh = sharding.make_mesh()
    _, fit, _, reader, episodes, table = policy_data(cfg)
    example = next(fit)
    norm = fit_normalizer(iter([example]), len(example["offset"]), cfg, reader, episodes)
    frames = put_frames(table, mesh) if table is not None else None
    _, state, step = build_policy_training(cfg, mesh, example, norm, frames)
    layout = None
    if table is not None:
        from sfcrp_jax.data.loader import frame_layout
        layout = frame_layout(reader, cfg.data, "policy", flow_key="")
    make = lambda w: iter(policy_loader(reader, replace(cfg.data, num_workers=w),  # noqa: E731
                                        cfg.fcrp, cfg.query, flow_key="", layout=layout))
    return _time_stage("policy", state, step, make, workers, mesh, seconds)


def main() -> None:
    from sfcrp_jax.config import load_config

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("store", help="dataset store (e.g. a main job's RUN_DIR/demos)")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    p.add_argument("--preset", default="main")
    p.add_argument("--kinds", default="flow,policy")
    p.add_argument("--seconds", type=float, default=10.0, help="timed seconds per part")
    p.add_argument("--workers", default="0", help="grain worker processes to time, e.g. 0,4")
    a = p.parse_intermixed_args()
    cfg = load_config(a.preset, [*a.overrides, f"data.path={a.store}"])
    for kind in a.kinds.split(","):
        fn = {"flow": flow_rates, "policy": policy_rates}[kind]
        for row in fn(cfg, [int(w) for w in a.workers.split(",")], a.seconds):
            emit(bench="train_rates", preset=a.preset, overrides=a.overrides,
                 batch=cfg.data.batch_size, jax=jax.__version__, cpu_count=os.cpu_count(),
                 **row)


if __name__ == "__main__":
    main()
