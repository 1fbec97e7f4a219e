"""SFCr speed: train step, inference latency/throughput, FLOPs and the fraction of matmul peak.

One JSON line per case:
  matmul_peak   measured bf16 (and fp32) dense matmul TFLOP/s of the card (the anchor)
  tokens        FPS + kNN + grouping alone (the non-matmul front end) at the train batch
  train         jitted train step (loss, grads, AdamW, data-parallel code path) at batch
                64 / 256 in fp32 and bf16: steps/s, samples/s, model FLOP/sample (analytic and
                XLA's cost analysis), achieved TFLOP/s and fraction of the measured bf16 peak
  infer         1 cloud x 128 queries latency; 1024 clouds x 128 queries throughput

    python benchmarks/sfcr.py                   # GPU, DESIGN.md model size
    python benchmarks/sfcr.py --small           # quick CPU check (tiny model)
    python benchmarks/sfcr.py --profile DIR     # + a jax.profiler trace of bf16 batch-256 steps
"""
from __future__ import annotations

import argparse
import os
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import emit, time_fn  # noqa: E402

from sfcrp_jax import flow_train as ft  # noqa: E402
from sfcrp_jax.config import load_config  # noqa: E402
from sfcrp_jax.nn.sfcr import group_cloud, init_sfcr, sfcr_apply  # noqa: E402
from sfcrp_jax.train import sharding  # noqa: E402

SMALL = ["sfcr.n_groups=32", "sfcr.group_size=16", "sfcr.pointnet_dims=[32,64]",
         "sfcr.d_model=64", "sfcr.n_heads=4", "sfcr.n_layers=2", "sfcr.horizon=8",
         "data.horizon=8", "data.n_points=512", "data.n_queries=32"]


def model_flops(cfg, n_queries: int) -> dict:
    """Analytic matmul FLOPs (2 per multiply-add) of one forward pass for one cloud."""
    s = cfg.sfcr
    g, k, d, q, m = s.n_groups, s.group_size, s.d_model, n_queries, s.n_groups + 1
    dims = (s.in_channels,) + tuple(s.pointnet_dims)
    pointnet = 2 * g * k * sum(a * b for a, b in zip(dims[:-1], dims[1:]))
    tokens = 2 * g * dims[-1] * d + 2 * (g + q) * (3 * d + d * d)  # group proj + spatial MLP
    self_attn = 2 * q * 4 * d * d + 2 * 2 * q * q * d
    cross_attn = 2 * q * 2 * d * d + 2 * m * 2 * d * d + 2 * 2 * q * m * d
    mlp = 2 * q * 2 * s.mlp_ratio * d * d
    decoder = s.n_layers * (self_attn + cross_attn + mlp)
    head = 2 * q * (d * d + d * 3 * s.horizon)
    total = pointnet + tokens + decoder + head
    return {"pointnet": pointnet, "tokens": tokens, "decoder": decoder, "head": head,
            "forward": total, "train": 3 * total}


def random_batch(cfg, b: int, n_queries: int, seed: int = 0) -> dict:
    """Flow-sample batch with random scenes (speed does not depend on the values)."""
    rng = np.random.default_rng(seed)
    n, t = cfg.data.n_points, cfg.data.horizon
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (b, n, 3)), rng.uniform(0, 1, (b, n, 3)),
                          (rng.uniform(size=(b, n, 1)) < 0.1)], -1).astype(np.float32)
    q = pts[:, :n_queries, :3].copy()
    return {"points": pts, "points_mask": rng.uniform(size=(b, n)) < 0.95,
            "query_points": q, "query_mask": np.ones((b, n_queries), bool),
            "targets": rng.normal(0, 0.02, (b, n_queries, t, 3)).astype(np.float32),
            "target_mask": np.ones((b, n_queries, t), bool),
            "task_id": rng.integers(0, cfg.sfcr.n_tasks, b).astype(np.int32)}


def xla_flops(compiled) -> float | None:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else None
    return float(ca["flops"]) if ca and "flops" in ca else None


def bench_matmul(n: int, dtype, iters: int) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), dtype)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), dtype)
    f = jax.jit(lambda x, y: x @ y)
    ms = time_fn(f, a, b, warmup=3, iters=iters)
    return 2 * n ** 3 / (ms * 1e-3) / 1e12


def bench_train(cfg, batch_size: int, bf16: bool, iters: int, peak: float, profile: str | None):
    from sfcrp_jax.config import replace

    cfg = replace(cfg, **{"sfcr.bf16": bf16, "data.batch_size": batch_size})
    mesh = sharding.make_mesh()
    state, step = ft.build_flow_training(cfg, mesh)
    state = sharding.replicate(state, mesh)
    batch = sharding.shard_batch(random_batch(cfg, batch_size, cfg.data.n_queries), mesh)
    compiled = step.lower(state, batch).compile()
    cost = xla_flops(compiled)

    def run(state, n):
        for _ in range(n):
            state, m = step(state, batch)
        jax.block_until_ready(m["loss"])
        return state

    import time

    state = run(state, 3)
    t0 = time.perf_counter()
    state = run(state, iters)
    dt = (time.perf_counter() - t0) / iters
    if profile:
        with jax.profiler.trace(profile):
            state = run(state, 5)
    flops = model_flops(cfg, cfg.data.n_queries)
    achieved = flops["train"] * batch_size / dt / 1e12
    emit(bench="sfcr_train", batch=batch_size, bf16=bf16, n_points=cfg.data.n_points,
         n_queries=cfg.data.n_queries, n_devices=jax.device_count(), ms_per_step=dt * 1e3,
         steps_per_s=1 / dt, samples_per_s=batch_size / dt,
         model_gflop_per_sample=flops["train"] / 1e9,
         xla_gflop_per_sample=None if cost is None else cost / batch_size / 1e9,
         achieved_tflops=achieved, bf16_peak_tflops=peak, fraction_of_peak=achieved / peak)


def bench_tokens(cfg, batch_size: int, iters: int):
    batch = random_batch(cfg, batch_size, cfg.data.n_queries)
    f = jax.jit(jax.vmap(lambda p, m: group_cloud(p, m, cfg.sfcr)[1]))
    ms = time_fn(f, batch["points"], batch["points_mask"], iters=iters)
    emit(bench="sfcr_tokens", batch=batch_size, n_points=cfg.data.n_points,
         n_groups=cfg.sfcr.n_groups, group_size=cfg.sfcr.group_size, ms=ms)


def bench_infer(cfg, bf16: bool, n_clouds: int, n_queries: int, iters: int):
    from sfcrp_jax.config import replace

    cfg = replace(cfg, **{"sfcr.bf16": bf16})
    params = init_sfcr(jax.random.PRNGKey(0), cfg.sfcr, cfg.data.n_points, n_queries)
    b = random_batch(cfg, n_clouds, n_queries)
    args = [jnp.asarray(b[k]) for k in ("points", "points_mask", "query_points", "query_mask",
                                        "task_id")]
    fn = partial(sfcr_apply, config=cfg.sfcr)
    if n_clouds == 1:
        f = jax.jit(fn)
        ms = time_fn(f, params, *[a[0] for a in args], warmup=3, iters=iters)
    else:
        f = jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, 0, 0, 0)))
        ms = time_fn(f, params, *args, warmup=2, iters=max(iters // 4, 3))
    flops = model_flops(cfg, n_queries)["forward"] * n_clouds
    emit(bench="sfcr_infer", clouds=n_clouds, n_queries=n_queries, bf16=bf16,
         n_points=cfg.data.n_points, ms=ms, clouds_per_s=n_clouds / (ms * 1e-3),
         achieved_tflops=flops / (ms * 1e-3) / 1e12)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="tiny model and sizes for a CPU check")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--profile", default=None, help="write a jax.profiler trace here")
    ap.add_argument("--only", choices=("tokens", "train", "infer"), default=None,
                    help="run only these cases (after the matmul anchor)")
    ap.add_argument("--batches", type=int, nargs="*", default=None, help="train batch sizes")
    args = ap.parse_args()
    cfg = load_config(None, SMALL if args.small else [])
    batches = args.batches or ((4, 8) if args.small else (64, 256))
    n_mat = 1024 if args.small else 8192
    iters = 3 if args.small else args.iters
    peak = bench_matmul(n_mat, jnp.bfloat16, iters)
    emit(bench="matmul_peak", n=n_mat, bf16_tflops=peak,
         fp32_tflops=bench_matmul(n_mat, jnp.float32, iters))
    run = lambda case: args.only in (None, case)  # noqa: E731
    for b in batches if run("tokens") else ():
        bench_tokens(cfg, b, iters)
    for bf16 in (False, True) if run("train") else ():
        for b in batches:
            prof = args.profile if (bf16 and b == batches[-1]) else None
            bench_train(cfg, b, bf16, iters, peak, prof)
    for bf16 in (False, True) if run("infer") else ():
        bench_infer(cfg, bf16, 1, 128, iters * 5)
        bench_infer(cfg, bf16, 32 if args.small else 1024, 128, iters)


if __name__ == "__main__":
    main()
