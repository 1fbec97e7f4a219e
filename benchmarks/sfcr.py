"""SFCr speed: train step, where its time goes, inference, FLOPs and the fraction of matmul peak.

One JSON line per case (each with ``device_kind``, ``knn_method`` and ``compile_s``):
  matmul_peak    measured bf16 (and fp32) dense matmul TFLOP/s of the card (the anchor)
  sfcr_tokens    FPS + kNN + grouping alone (the non-matmul front end) at the train batch
  sfcr_train     the jitted train step (``flow_loss.build_flow_training``: loss, grads, clip,
                 AdamW, EMA, data-parallel mesh, donated state): steps/s, samples/s,
                 FLOP/sample (analytic and XLA's), achieved TFLOP/s, fraction of bf16 peak
  sfcr_ablation  the train step taken apart at one batch and dtype, each part its own jitted
                 program, ms and % of the full step (``pct_of_step``):
                   train_step   the real step (= its sfcr_train row; measured first)
                   fps          FPS alone (vmapped over the batch)
                   tokens       FPS + kNN + grouping
                   forward      the loss forward pass, tokens included, as in the step
                   fwd_bwd_pre  value_and_grad of that loss with the group indices (FPS +
                                kNN) computed outside; the gather and the network inside
                 so: network forward ~ forward - tokens; backward ~ fwd_bwd_pre - (forward -
                 tokens); optimiser update and the rest ~ train_step - tokens - fwd_bwd_pre.
  sfcr_infer     ``sfcr_apply``: 1 cloud x 128 queries (latency), 1024 clouds x 128 queries
                 in one vmapped call (throughput)

Every case compiles once (``lower().compile()``, timed as ``compile_s``) and runs that
executable. ``--profile DIR`` keeps a perfetto trace of 5 bf16 train steps at the largest
batch as ``DIR/perfetto_trace.json.gz`` (``benchmarks/trace_summary.py DIR`` summarises it).
Each mode fits one GPU call (benchmarks/RESULTS.md has the timings):

    python benchmarks/sfcr.py --only ablation --batches 256 --dtypes bf16 fp32 --profile DIR
    python benchmarks/sfcr.py --only train --batches 64 256 --dtypes bf16
    python benchmarks/sfcr.py --only train --pregrouped --batches 256 --dtypes bf16 --profile DIR
    python benchmarks/sfcr.py --only infer --dtypes bf16 fp32
    python benchmarks/sfcr.py --only tokens --batches 64 256
    python benchmarks/sfcr.py --small --only tokens ablation train infer    # CPU check
"""
from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import sys
import tempfile
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import emit, time_fn  # noqa: E402

from sfcrp_jax import flow, geometry  # noqa: E402
from sfcrp_jax import flow_loss as fl  # noqa: E402
from sfcrp_jax.config import load_config, replace  # noqa: E402
from sfcrp_jax.nn.sfcr import (group_cloud, group_indices, init_sfcr, knn_method,  # noqa: E402
                               sfcr_apply, sfcr_offsets)
from sfcrp_jax.train import sharding  # noqa: E402
from sfcrp_jax.train.device_frames import ROWS_KEY, DeviceFrames  # noqa: E402

SMALL = ["sfcr.n_groups=32", "sfcr.group_size=16", "sfcr.pointnet_dims=[32,64]",
         "sfcr.d_model=64", "sfcr.n_heads=4", "sfcr.n_layers=2", "sfcr.horizon=8",
         "data.horizon=8", "data.n_points=512", "data.n_queries=32"]
MODES = ("tokens", "ablation", "train", "infer")
DTYPES = {"fp32": False, "bf16": True}
PERFETTO = "perfetto_trace.json.gz"


def device_kind() -> str:
    return jax.devices()[0].device_kind


def knn_used(cfg) -> str:
    """The geometry.knn method the model's grouping runs with under ``cfg``."""
    return knn_method(cfg.sfcr) or geometry.default_knn_method()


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


def compile_once(fn, *args):
    """(executable, seconds to lower and compile) of ``jax.jit(fn)`` (or a jitted ``fn``)."""
    t0 = time.perf_counter()
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def bench_matmul(n: int, dtype, iters: int) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), dtype)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), dtype)
    f, _ = compile_once(lambda x, y: x @ y, a, b)
    ms = time_fn(f, a, b, warmup=3, iters=iters)
    return 2 * n ** 3 / (ms * 1e-3) / 1e12


def bench_train(cfg, batch_size: int, bf16: bool, iters: int, peak: float,
                profile: str | None, pregrouped: bool = False) -> dict:
    """Emit the sfcr_train row; returns {"ms": per step, "compile_s"}. ``pregrouped``: the
    batch comes as frame rows of a device frame table whose group indices were computed once
    (``sfcr.precompute_groups``, what ``train-flow`` does on a table that fits)."""
    cfg = replace(cfg, **{"sfcr.bf16": bf16, "data.batch_size": batch_size})
    mesh = sharding.make_mesh()
    host = random_batch(cfg, batch_size, cfg.data.n_queries)
    frames = None
    if pregrouped:
        frames = DeviceFrames(jnp.asarray(host.pop("points")), jnp.asarray(host.pop("points_mask")))
        frames = frames._replace(groups=fl.frame_groups(frames, cfg.sfcr))
        host[ROWS_KEY] = np.arange(batch_size, dtype=np.int32)
    state, step = fl.build_flow_training(cfg, mesh, frames)
    state = sharding.replicate(state, mesh)
    batch = sharding.shard_batch(host, mesh)
    compiled, compile_s = compile_once(step, state, batch)
    cost = xla_flops(compiled)

    def run(state, n):
        for _ in range(n):
            state, m = compiled(state, batch)
        jax.block_until_ready(m["loss"])
        return state

    state = run(state, 3)
    t0 = time.perf_counter()
    state = run(state, iters)
    dt = (time.perf_counter() - t0) / iters
    if profile:
        state = profile_steps(run, state, profile)
    flops = model_flops(cfg, cfg.data.n_queries)
    achieved = flops["train"] * batch_size / dt / 1e12
    emit(bench="sfcr_train", batch=batch_size, bf16=bf16, n_points=cfg.data.n_points,
         n_queries=cfg.data.n_queries, n_devices=jax.device_count(), ms_per_step=dt * 1e3,
         steps_per_s=1 / dt, samples_per_s=batch_size / dt,
         model_gflop_per_sample=flops["train"] / 1e9,
         xla_gflop_per_sample=None if cost is None else cost / batch_size / 1e9,
         achieved_tflops=achieved, bf16_peak_tflops=peak, fraction_of_peak=achieved / peak,
         knn_method=knn_used(cfg), attention_impl=cfg.sfcr.attention_impl,
         compile_s=compile_s, pregrouped=pregrouped,
         profile=None if profile is None else os.path.join(profile, PERFETTO),
         device_kind=device_kind())
    return {"ms": dt * 1e3, "compile_s": compile_s}


def profile_steps(run, state, out_dir: str, n_steps: int = 5):
    """Run ``n_steps`` under ``jax.profiler.trace`` and keep its perfetto trace as
    ``out_dir/perfetto_trace.json.gz`` (flat: the capture's own nested run directory would
    not come back from the GPU machine). Returns the state."""
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            state = run(state, n_steps)
        found = sorted(pathlib.Path(tmp).rglob(PERFETTO))
        if not found:
            raise RuntimeError(f"jax.profiler.trace wrote no {PERFETTO} under {tmp}")
        os.makedirs(out_dir, exist_ok=True)
        shutil.copyfile(found[-1], os.path.join(out_dir, PERFETTO))
    return state


def front_end_fns(cfg) -> dict:
    """Vmapped FPS alone and FPS + kNN + grouping: (points, mask) -> arrays."""
    s = cfg.sfcr
    fps = jax.vmap(lambda p, m: geometry.farthest_point_sample(p, m, s.n_groups))
    tokens = jax.vmap(lambda p, m: group_cloud(p, m, s)[1:])
    return {"fps": fps, "tokens": tokens}


def bench_tokens(cfg, batch_size: int, iters: int):
    batch = random_batch(cfg, batch_size, cfg.data.n_queries)
    args = (jnp.asarray(batch["points"]), jnp.asarray(batch["points_mask"]))
    f, compile_s = compile_once(front_end_fns(cfg)["tokens"], *args)
    emit(bench="sfcr_tokens", batch=batch_size, n_points=cfg.data.n_points,
         n_groups=cfg.sfcr.n_groups, group_size=cfg.sfcr.group_size,
         ms=time_fn(f, *args, iters=iters), knn_method=knn_used(cfg),
         compile_s=compile_s, device_kind=device_kind())


def loss_with_indices(params, batch, key, indices, *, config):
    """``flow_loss.flow_loss`` with the group indices given (FPS + kNN done outside)."""
    keys = jax.random.split(key, batch["points"].shape[0])
    fn = partial(sfcr_offsets, config=config, train=True)
    pred = jax.vmap(lambda c, m, q, qm, t, k, ix: fn(params, c, m, q, qm, t, key=k, indices=ix))(
        batch["points"], batch["points_mask"], batch["query_points"], batch["query_mask"],
        batch["task_id"], keys, indices)
    valid = batch["target_mask"] & batch["query_mask"][:, :, None]
    l1 = jnp.sum(jnp.where(valid[..., None], jnp.abs(pred - batch["targets"]), 0.0))
    loss = l1 / jnp.maximum(3 * jnp.sum(valid), 1)
    return loss, {"ade_cm": flow.ade_fde(flow.displacement_sums(pred, batch["targets"],
                                                                valid))["ade_cm"]}


def bench_ablation(cfg, batch_size: int, dtypes: list[str], iters: int, peak: float,
                   profile: str | None):
    """The train step taken apart (module doc), one row per part as soon as it is measured.

    Per dtype the full step runs first (its row gives the 100 %, and it autotunes every
    matmul the other parts reuse); the dtype-independent front end (FPS, tokens) is measured
    once and reported against each dtype's step.
    """
    batch = {k: jnp.asarray(v) for k, v in random_batch(cfg, batch_size,
                                                        cfg.data.n_queries).items()}
    pm = (batch["points"], batch["points_mask"])
    key = jax.random.PRNGKey(0)
    front: dict = {}
    indices = None

    def measure(fn, *args):
        f, compile_s = compile_once(fn, *args)
        return {"ms": time_fn(f, *args, iters=iters), "compile_s": compile_s}

    for dt in dtypes:
        c = replace(cfg, **{"sfcr.bf16": DTYPES[dt]})
        fwd = model_flops(c, c.data.n_queries)["forward"] * batch_size
        step = bench_train(c, batch_size, DTYPES[dt], iters, peak,
                           profile if dt == "bf16" else None)

        def emit_part(name, r, flops=None):
            emit(bench="sfcr_ablation", batch=batch_size, dtype=dt, part=name, **r,
                 pct_of_step=100 * r["ms"] / step["ms"],
                 achieved_tflops=None if flops is None else flops / (r["ms"] * 1e-3) / 1e12,
                 knn_method=knn_used(cfg), device_kind=device_kind())

        emit_part("train_step", step, 3 * fwd)
        emit_part("train_step_pregrouped",
                  bench_train(c, batch_size, DTYPES[dt], iters, peak, None, pregrouped=True),
                  3 * fwd)
        for name, fn in front_end_fns(cfg).items():
            front[name] = front.get(name) or measure(fn, *pm)
            emit_part(name, front[name])
        if indices is None:
            indices = jax.jit(jax.vmap(partial(group_indices, config=cfg.sfcr)))(*pm)
        params = init_sfcr(jax.random.PRNGKey(0), c.sfcr, c.data.n_points, c.data.n_queries)
        emit_part("forward", measure(partial(fl.flow_loss, config=c.sfcr), params, batch, key),
                  fwd)
        grad_fn = jax.value_and_grad(partial(loss_with_indices, config=c.sfcr), has_aux=True)
        emit_part("fwd_bwd_pre", measure(grad_fn, params, batch, key, indices), 3 * fwd)


def bench_infer(cfg, bf16: bool, n_clouds: int, n_queries: int, iters: int):
    cfg = replace(cfg, **{"sfcr.bf16": bf16})
    params = init_sfcr(jax.random.PRNGKey(0), cfg.sfcr, cfg.data.n_points, n_queries)
    b = random_batch(cfg, n_clouds, n_queries)
    args = [jnp.asarray(b[k]) for k in ("points", "points_mask", "query_points", "query_mask",
                                        "task_id")]
    fn = partial(sfcr_apply, config=cfg.sfcr)
    if n_clouds == 1:
        args = [params] + [a[0] for a in args]
        f, compile_s = compile_once(fn, *args)
        ms = time_fn(f, *args, warmup=3, iters=iters)
    else:
        args = [params] + args
        f, compile_s = compile_once(jax.vmap(fn, in_axes=(None, 0, 0, 0, 0, 0)), *args)
        ms = time_fn(f, *args, warmup=2, iters=max(iters // 4, 3))
    flops = model_flops(cfg, n_queries)["forward"] * n_clouds
    emit(bench="sfcr_infer", clouds=n_clouds, n_queries=n_queries, bf16=bf16,
         n_points=cfg.data.n_points, ms=ms, clouds_per_s=n_clouds / (ms * 1e-3),
         achieved_tflops=flops / (ms * 1e-3) / 1e12, knn_method=knn_used(cfg),
         compile_s=compile_s, device_kind=device_kind())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="tiny model and sizes for a CPU check")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--profile", default=None,
                    help="write a jax.profiler trace (with perfetto_trace.json.gz) of 5 bf16 "
                         "train steps at the largest batch here")
    ap.add_argument("--only", nargs="*", choices=MODES, default=None,
                    help="run only these modes (after the matmul anchor); default: all")
    ap.add_argument("--batches", type=int, nargs="*", default=None,
                    help="train / tokens / ablation batch sizes (default 64 256; small: 4 8)")
    ap.add_argument("--dtypes", nargs="*", choices=tuple(DTYPES), default=list(DTYPES))
    ap.add_argument("--infer-clouds", type=int, nargs="*", default=None,
                    help="inference batch sizes (default 1 1024; small: 1 32)")
    ap.add_argument("--pregrouped", action="store_true",
                    help="train mode times (and profiles) the step on precomputed group "
                         "indices, as train-flow runs it on the frame table")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides, e.g. sfcr.knn_method=fused_lex")
    args = ap.parse_args()
    cfg = load_config(None, (SMALL if args.small else []) + args.set)
    batches = args.batches or ((4, 8) if args.small else (64, 256))
    n_mat = 1024 if args.small else 8192
    iters = 3 if args.small else args.iters
    modes = args.only or MODES
    t0 = time.perf_counter()
    peak = bench_matmul(n_mat, jnp.bfloat16, iters)
    emit(bench="matmul_peak", n=n_mat, bf16_tflops=peak,
         fp32_tflops=bench_matmul(n_mat, jnp.float32, iters), jax_version=jax.__version__,
         xla_flags=os.environ.get("XLA_FLAGS"),
         device_kind=device_kind(), seconds=time.perf_counter() - t0)
    for b in batches if "tokens" in modes else ():
        bench_tokens(cfg, b, iters)
    for b in batches if "ablation" in modes else ():
        bench_ablation(cfg, b, args.dtypes, iters, peak,
                       args.profile if b == batches[-1] else None)
    for dt in args.dtypes if "train" in modes else ():
        for b in batches:
            prof = args.profile if (dt == "bf16" and b == batches[-1]
                                    and "ablation" not in modes) else None
            bench_train(cfg, b, DTYPES[dt], iters, peak, prof, pregrouped=args.pregrouped)
    for dt in args.dtypes if "infer" in modes else ():
        for n in args.infer_clouds or ((1, 32) if args.small else (1, 1024)):
            bench_infer(cfg, DTYPES[dt], n, 128, iters * 5 if n == 1 else iters)
    emit(bench="sfcr_done", modes=list(modes), seconds=time.perf_counter() - t0,
         device_kind=device_kind())


if __name__ == "__main__":
    main()
