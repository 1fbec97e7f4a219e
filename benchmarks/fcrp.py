"""FCrP benchmark: action-chunk latency/throughput and train-step time. One JSON line per case.

Cases (each in fp32 and bf16):
  act    raw world clouds -> absolute actions in one jitted call (crop + centre, encoders,
         10 DDIM steps of the UNet, unnormalise) at batch 1, 256 and 1024;
  train  one optimiser step (observation build with MP, loss, AdamW, EMA) at batch 128 and 256.
Modes:
  fcrp   ours: 3 states (s_f, s_t-1, s_t) cropped from 4096-point scene clouds to 512 points,
         flow of 128 queries x 32 steps, H = 48 with execution mask;
  dp3    DP3's anchor setting: 2 observation steps, 512-point world-frame clouds, no flow,
         horizon 16 (like-for-like with the torch anchor).
UNet dims: "default" (256, 512, 1024) and "dp3" (512, 1024, 2048, ~255M params with mode dp3).

Anchor (H100, torch eager, DP3, horizon 16, 2 obs steps, 512 points, 10 DDIM steps):
68.7 ms/chunk at batch 1, 79.8 ms at batch 256, train step at batch 256 43.2 ms.

  python benchmarks/fcrp.py                       # everything (GPU)
  python benchmarks/fcrp.py --modes dp3 --dims dp3  # the like-for-like rows only
  python benchmarks/fcrp.py --small               # quick CPU check with tiny sizes
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax import normalizer as nz
from sfcrp_jax.config import DiffusionConfig, FCrPConfig, OptimConfig
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.policy import init_params, make_act_fn, make_loss_fn
from sfcrp_jax.train.optim import make_optimizer
from sfcrp_jax.train.state import create_train_state, make_train_step

DIMS = {"default": (256, 512, 1024), "dp3": (512, 1024, 2048)}
ANCHOR_MS = {("act", 1): 68.7, ("act", 256): 79.8, ("train", 256): 43.2}


def mode_config(mode: str, dims: str, bf16: bool, small: bool) -> tuple[FCrPConfig, dict]:
    """(policy config, input sizes) of a benchmark mode."""
    if mode == "fcrp":
        cfg = FCrPConfig(down_dims=DIMS[dims], bf16=bf16)
        sizes = dict(n_points=4096, n_queries=128, flow_T=32)
    elif mode == "dp3":
        cfg = FCrPConfig(down_dims=DIMS[dims], bf16=bf16, local_frame=False, use_flow=False,
                         n_obs_states=2, use_exec_mask=False, fixed_offset=1, horizon=16,
                         mask_point_cloud_p=0.0)
        sizes = dict(n_points=512, n_queries=1, flow_T=1)
    else:
        raise ValueError(f"unknown mode {mode!r}")
    if small:
        cfg = dataclasses.replace(cfg, down_dims=(32, 64), n_groups=4, n_crop_points=64,
                                  point_dims=(16, 32), point_out_dim=16, proprio_dim=16,
                                  flow_dim=16, step_embed_dim=16)
        sizes = {k: min(v, {"n_points": 512, "n_queries": 16, "flow_T": 8}[k])
                 for k, v in sizes.items()}
    return cfg, sizes


def raw_batch(b: int, cfg: FCrPConfig, sizes: dict, seed: int = 0) -> dict:
    """Random raw policy batch in the store's layout (world frame), on the device."""
    r = np.random.default_rng(seed)
    n, q, t = sizes["n_points"], sizes["n_queries"], sizes["flow_T"]
    grip = r.uniform(-0.2, 0.2, (b, 3, 1, 3)) + [0.45, 0.0, 0.15]
    pts = np.concatenate([r.uniform(-0.4, 0.4, (b, 3, n, 3)) + [0.45, 0, 0.1],
                          r.random((b, 3, n, 4))], -1)
    batch = dict(points=pts, points_mask=np.ones((b, 3, n), bool),
                 proprio=grip + r.normal(0, 0.02, (b, 3, 3, 3)),
                 flow_start=grip[:, 0] + r.uniform(-0.1, 0.1, (b, q, 3)),
                 flow=np.cumsum(r.normal(0, 0.01, (b, q, t, 3)), 2),
                 flow_mask=np.ones((b, q), bool),
                 offset=r.integers(0, cfg.max_offset, b).astype(np.int32),
                 action=np.concatenate([grip[:, 0] + r.normal(0, 0.05, (b, cfg.horizon, 3)),
                                        r.random((b, cfg.horizon, 1)) > 0.5], -1),
                 action_mask=np.ones((b, cfg.horizon), bool))
    return {k: jnp.asarray(v, jnp.float32 if v.dtype == np.float64 else v.dtype)
            for k, v in batch.items()}


def norm_for(cfg: FCrPConfig) -> nz.Normalizer:
    n = {k: nz.fit_limits(np.full(3, -0.3), np.full(3, 0.3)) for k in ("points", "proprio", "flow")}
    n["action"] = nz.fit_limits(np.array([-0.3, -0.3, -0.3, 0.0]), np.array([0.3, 0.3, 0.3, 1.0]))
    return nz.to_jax(n)


def timed(fn, iters: int, warmup: int) -> dict:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append((time.perf_counter() - t0) * 1e3)
    return {"ms": statistics.median(ts), "ms_min": min(ts)}


def bench_config(mode, dims, bf16, args):
    cfg, sizes = mode_config(mode, dims, bf16, args.small)
    dcfg = DiffusionConfig(num_inference_steps=args.ddim_steps, scan_unroll=args.unroll)
    model = FCrPNet(cfg)
    norm = norm_for(cfg)
    params = jax.jit(lambda b, k: init_params(model, b, k, norm))(
        raw_batch(1, cfg, sizes), jax.random.PRNGKey(0))
    n_params = sum(x.size for x in jax.tree.leaves(params))
    base = dict(mode=mode, dims=list(cfg.down_dims), dtype="bf16" if bf16 else "fp32",
                horizon=cfg.horizon, obs_states=cfg.n_obs_states, n_points=sizes["n_points"],
                params_M=round(n_params / 1e6, 2), ddim_steps=args.ddim_steps,
                unroll=args.unroll,
                device=jax.devices()[0].device_kind)
    rows = []
    if "act" in args.cases:
        act = jax.jit(make_act_fn(model, dcfg))
        for b in args.act_batches:
            batch = raw_batch(b, cfg, sizes, seed=b)
            key = jax.random.PRNGKey(1)
            t0 = time.perf_counter()
            jax.block_until_ready(act(params, norm, batch, key))
            compile_s = time.perf_counter() - t0
            res = timed(lambda: act(params, norm, batch, key), args.iters, args.warmup)
            rows.append(dict(base, case="act", batch=b, compile_s=round(compile_s, 1), **res,
                             chunks_per_s=b / res["ms"] * 1e3))
    if "train" in args.cases:
        ocfg = OptimConfig()
        tx = make_optimizer(ocfg, 10_000)
        step = jax.jit(make_train_step(make_loss_fn(model, dcfg, norm), tx, ema=ocfg),
                       donate_argnums=0)
        for b in args.train_batches:
            batch = raw_batch(b, cfg, sizes, seed=b)
            state = create_train_state(jax.tree.map(jnp.copy, params), tx, 0, use_ema=True)
            t0 = time.perf_counter()
            state, m = step(state, batch)
            jax.block_until_ready(m["loss"])
            compile_s = time.perf_counter() - t0
            holder = [state]

            def one():
                holder[0], m = step(holder[0], batch)
                return m["loss"]

            res = timed(one, args.iters, args.warmup)
            rows.append(dict(base, case="train", batch=b, compile_s=round(compile_s, 1), **res))
            del holder, state
    for row in rows:
        anchor = ANCHOR_MS.get((row["case"], row["batch"]))
        if anchor is not None and mode == "dp3" and dims == "dp3" and not args.small:
            row["anchor_ms"] = anchor
            row["speedup_vs_anchor"] = round(anchor / row["ms"], 2)
        print(json.dumps(row), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", nargs="+", default=["fcrp", "dp3"], choices=["fcrp", "dp3"])
    p.add_argument("--dims", nargs="+", default=["default", "dp3"], choices=list(DIMS))
    p.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--cases", nargs="+", default=["act", "train"], choices=["act", "train"])
    p.add_argument("--act-batches", type=int, nargs="+", default=[1, 256, 1024])
    p.add_argument("--train-batches", type=int, nargs="+", default=[128, 256])
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--unroll", type=int, default=1,
                   help="lax.scan unroll of the sampler (= --ddim-steps: no device loop)")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--small", action="store_true", help="tiny sizes for a CPU check")
    args = p.parse_args()
    if args.small:
        args.act_batches = [min(b, 8) for b in args.act_batches][:2]
        args.train_batches = [min(b, 8) for b in args.train_batches][:1]
        args.iters, args.warmup = min(args.iters, 3), 1
    for mode in args.modes:
        # the default UNet dims are only ours; DP3's mode is compared at DP3's dims
        dims_list = args.dims if mode == "fcrp" else ["dp3"]
        for dims in dims_list:
            for dt in args.dtypes:
                bench_config(mode, dims, dt == "bf16", args)


if __name__ == "__main__":
    main()
