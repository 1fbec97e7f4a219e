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

Variants, looped over in one process (each row names them): --conv xla matmul shift (the
UNet's convolutions: lax conv, im2col + matmul or shifted per-tap products,
InferConfig.conv_impl), --film pre inline (FiLM projections of all DDIM steps before the loop
or inside each step, InferConfig.film_precompute),
--norm xla pallas (GroupNorm-Mish-FiLM/residual by XLA or one Pallas kernel, .norm_impl),
--unet module packed (the sampler's UNet: the flax module or the packed inference path
with one GEMM + one fused epilogue per conv block; .unet; act only: packed rows run no
train),
--split-k 1 2 and --epilogue-warps 4 8 (the packed UNet's K split of its widest batch-1
convs, partials added by the epilogues, and the epilogues' Triton warps; .packed_split_k,
.epilogue_warps: packed rows repeat per combination), --unroll 1 10 (lax.scan unroll of the
sampler) and --cmdbuf xla off all (XLA command buffers, i.e. CUDA graphs, as jit compiler_options: XLA's default set,
none, or everything including the DDIM while loop); unroll and cmdbuf are act-only (train
rows carry null). bf16 act rows use params cast to bf16 once before timing (params_dtype
"bf16"; --no-precast: cast inside every call).
--trace DIR profiles the smallest-batch act of the first --trace-configs configs into
DIR/<config>/ and adds the kernel summary of benchmarks/trace_summary.py to that row (trace
with --cmdbuf off: under "all" the profiler misses the kernels of the DDIM loop's CUDA graph).

  python benchmarks/fcrp.py                       # everything (GPU)
  python benchmarks/fcrp.py --modes dp3 --dims dp3  # the like-for-like rows only
  python benchmarks/fcrp.py --small               # quick CPU check with tiny sizes
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import json
import os
import re
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import l2_pin
from common import traced

from sfcrp_jax import normalizer as nz
from sfcrp_jax.deploy import PARAMS_AS
from sfcrp_jax.config import DiffusionConfig, FCrPConfig, OptimConfig
from sfcrp_jax.diffusion import STEP_INPUTS
from sfcrp_jax.nn.conv1d import CONV_IMPLS
from sfcrp_jax.infer import (COMMAND_BUFFERS, GEMM_SEARCHES, MODULE, compiler_options,
                             prepared_params)
from sfcrp_jax.infer.options import UNETS
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.nn.fused_norm import NORM_IMPLS
from sfcrp_jax.policy import init_params, make_act_fn, make_loss_fn
from sfcrp_jax.train.optim import make_optimizer
from sfcrp_jax.train.state import create_train_state, make_train_step

DIMS = {"default": (256, 512, 1024), "dp3": (512, 1024, 2048)}
ANCHOR_MS = {("act", 1): 68.7, ("act", 256): 79.8, ("train", 256): 43.2}


class Embedded:
    """``act(params, norm, batch, key)`` with ``params`` compiled into the jitted function as
    constants (closed over: jax embeds them in the program), so a call passes norm, batch and
    key only; the params given per call are ignored (they are the embedded ones)."""

    def __init__(self, act, params, compiler_options):
        self.fn = jax.jit(lambda n, b, k: act(params, n, b, k),
                          compiler_options=compiler_options)

    def __call__(self, params, norm, batch, key):
        return self.fn(norm, batch, key)

    def lower(self, params, norm, batch, key):
        return self.fn.lower(norm, batch, key)


def mode_config(mode: str, dims: str, small: bool) -> tuple[FCrPConfig, dict]:
    """(policy config, input sizes) of a benchmark mode (fp32, the config's conv impl)."""
    if mode == "fcrp":
        cfg = FCrPConfig(down_dims=DIMS[dims])
        sizes = dict(n_points=4096, n_queries=128, flow_T=32)
    elif mode == "dp3":
        cfg = FCrPConfig(down_dims=DIMS[dims], local_frame=False, use_flow=False,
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


def timed_calls(one, iters: int, warmup: int) -> list[float]:
    """ms of each of ``iters`` calls of ``one()`` (which waits for its own result) after
    ``warmup`` untimed ones."""
    for _ in range(warmup):
        one()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        one()
        ts.append((time.perf_counter() - t0) * 1e3)
    return ts


def timed(fn, iters: int, warmup: int) -> dict:
    ts = timed_calls(lambda: jax.block_until_ready(fn()), iters, warmup)
    # dispatch_ms: until the call returns (host enqueue); pipelined_ms: per call of
    # back-to-back calls, synchronised once (the device's pace if the host keeps ahead)
    ds = []
    for _ in range(iters):
        t0 = time.perf_counter()
        out = fn()
        ds.append((time.perf_counter() - t0) * 1e3)
        jax.block_until_ready(out)
    t0 = time.perf_counter()
    outs = [fn() for _ in range(iters)]
    jax.block_until_ready(outs[-1])  # in stream order: the last done, all done
    pipelined = (time.perf_counter() - t0) * 1e3 / iters
    return {"ms": statistics.median(ts), "ms_min": min(ts),
            "dispatch_ms": statistics.median(ds), "pipelined_ms": pipelined}


def trace_act(fn, n_calls: int, log_dir: str, top: int = 10) -> dict:
    """``n_calls`` calls of a compiled ``fn`` under ``jax.profiler.trace(log_dir)``, then
    the summary of ``trace_summary``."""
    s = traced(fn, n_calls, log_dir, top)
    return dict(trace_dir=log_dir, trace_source=s["source"], trace_calls=n_calls,
                kernels_per_call=s["kernels_per_call"], busy_ms_per_call=s["busy_ms_per_call"],
                wall_ms_per_call=s["wall_ms"] / n_calls, busy_pct_of_wall=s["busy_pct_of_wall"],
                top=[dict(name=r["name"][:120], count=r["count"], total_ms=round(r["total_ms"], 3),
                          pct=round(r["pct"], 1)) for r in s["top"]])


def emit(row: dict, args) -> None:
    anchor = ANCHOR_MS.get((row["case"], row["batch"]))
    if (anchor is not None and row["mode"] == "dp3" and row["dims"] == list(DIMS["dp3"])
            and not args.small and "ms" in row):
        row["anchor_ms"] = anchor
        row["speedup_vs_anchor"] = round(anchor / row["ms"], 2)
    print(json.dumps(row), flush=True)


def bench_mode(mode: str, dims: str, args, traced: list) -> None:
    """Every (dtype, conv impl, unroll) row of one mode and UNet size; the params are
    initialised once (the same tree for every dtype and conv impl)."""
    cfg0, sizes = mode_config(mode, dims, args.small)
    norm = norm_for(cfg0)
    params = jax.jit(lambda b, k: init_params(FCrPNet(cfg0), b, k, norm))(
        raw_batch(1, cfg0, sizes), jax.random.PRNGKey(0))
    n_params = sum(x.size for x in jax.tree.leaves(params))
    act_batches = {b: raw_batch(b, cfg0, sizes, seed=b) for b in args.act_batches
                   if "act" in args.cases}
    first_out: dict = {}  # (dtype, unroll, batch) -> (variant, actions) of the first variant
    # the packed UNet once per (--split-k, --epilogue-warps), the module once
    unets = [(ui, pg) for ui in args.unet
             for pg in (itertools.product(args.split_k, args.epilogue_warps)
                        if ui == "packed" else [None])]
    for dt, conv, film, nimpl, (ui, pg) in itertools.product(
            args.dtypes, args.conv, args.film, args.norm, unets):
        cfg = dataclasses.replace(cfg0, bf16=dt == "bf16")
        icfg = dataclasses.replace(MODULE, conv_impl=conv, film_precompute=film == "pre",
                                   norm_impl=nimpl, unet=ui)
        if pg is not None:
            icfg = dataclasses.replace(icfg, packed_split_k=pg[0], epilogue_warps=pg[1])
        # --unet packed: k<split> w<warps> in the tag where not the defaults
        sp_packed = "" if pg is None else "".join(
            f"_{k}{v}" for k, v, d in zip("kw", pg, (MODULE.packed_split_k, MODULE.epilogue_warps))
            if v != d)
        model = FCrPNet(cfg, conv_impl=conv, norm_impl=nimpl)  # train rows: these impls
        base = dict(mode=mode, dims=list(cfg.down_dims), dtype=dt, conv=conv, film=film,
                    norm=nimpl, unet=ui, **dict(zip(("packed_split_k", "epilogue_warps"),
                                                      pg or (None, None))),
                    horizon=cfg.horizon,
                    obs_states=cfg.n_obs_states,
                    n_points=sizes["n_points"],
                    params_M=round(n_params / 1e6, 2), ddim_steps=args.ddim_steps,
                    device=jax.devices()[0].device_kind,
                    xla_flags=os.environ.get("XLA_FLAGS", ""))
        if "act" in args.cases:
            # bf16: cast the float32 params once here, as a deployed policy would; the act
            # function then reads 2-byte weights (with --no-precast it casts on every call)
            act_params = prepared_params(params, cfg, icfg) if args.precast else params
            p_dtype = "bf16" if cfg.bf16 and args.precast else "fp32"

            def act_row(b, batch, act, act_params, unroll, si, cb, gs, pa, sv) -> dict:
                key = jax.random.PRNGKey(1)
                t0 = time.perf_counter()
                out = jax.block_until_ready(act(act_params, norm, batch, key))
                compile_s = time.perf_counter() - t0
                call = functools.partial(act, act_params, norm, batch, key)
                res = timed(call, args.iters, args.warmup)
                row = dict(base, case="act", batch=b, unroll=unroll, step_inputs=si,
                           cmdbuf=cb, gemm_search=gs, params_as=pa, **solver_fields(sv),
                           params_dtype=p_dtype, compile_s=round(compile_s, 1), **res,
                           chunks_per_s=b / res["ms"] * 1e3)
                # same params, batch and key: every variant must give the same actions (a
                # picard solver with fewer sweeps than steps: close to them)
                variant = (f"{conv}_{film}_{nimpl}_{ui}{sp_packed}_{si}_{cb}_{gs}_{pa}"
                           f"_{sv}")
                ref = first_out.setdefault((dt, unroll, b), (variant, np.asarray(out)))
                if ref[0] != variant:
                    row[f"max_abs_diff_vs_{ref[0]}_m"] = float(
                        np.abs(np.asarray(out) - ref[1]).max())
                if args.trace and len(traced) < args.trace_configs and b == min(act_batches):
                    tag = (f"{mode}_{dims}_{dt}_{conv}_{film}_{nimpl}_{ui}{sp_packed}"
                           f"_{si}_{cb}_{gs}_{pa}_{sv.replace('@', 't')}_u{unroll}_b{b}")
                    traced.append(tag)
                    try:  # a profiler failure (no CUPTI, ...) must not lose the row
                        os.makedirs(args.trace, exist_ok=True)
                        hlo = os.path.join(args.trace, f"{tag}.hlo.txt")
                        with open(hlo, "w") as f:  # the optimised HLO: fusions per kernel
                            f.write(act.lower(act_params, norm, batch, key).compile()
                                    .as_text())
                        row["hlo"] = hlo
                        row.update(trace_act(call, args.trace_calls,
                                             os.path.join(args.trace, tag), args.trace_top))
                        if cb == "all":  # H100: 132 of 785 kernels per call seen under "all"
                            row["trace_note"] = ("the DDIM loop runs as a CUDA graph, whose "
                                                 "kernels the profiler misses: trace with "
                                                 "--cmdbuf off")
                    except Exception as e:  # noqa: BLE001
                        row["trace_error"] = f"{type(e).__name__}: {e}"[:300]
                return row

            for unroll, si, cb, gs, pa, sv in itertools.product(
                    args.unroll, args.step_inputs, args.cmdbuf, args.gemm_search,
                    args.params_as, args.solvers):
                f = solver_fields(sv)
                dcfg = DiffusionConfig(num_inference_steps=args.ddim_steps, scan_unroll=unroll,
                                       step_inputs=si, solver=f["solver"],
                                       picard_iters=f["picard_iters"],
                                       picard_tol=f["picard_tol"])
                opts = compiler_options(dataclasses.replace(icfg, command_buffers=cb,
                                                            gemm_search=gs))
                act_fn = make_act_fn(model, dcfg, icfg)
                act = (Embedded(act_fn, act_params, opts) if pa == "constants"
                       else jax.jit(act_fn, compiler_options=opts))
                for (b, batch), pin_mb in itertools.product(act_batches.items(),
                                                           args.l2_pin_mb or [None]):
                    try:  # a config that fails (Triton lowering, OOM) must not end the run
                        if pin_mb is not None and pa == "constants":
                            raise ValueError("--l2-pin-mb needs the params as arguments")
                        p, pin_row = (act_params, {}) if pin_mb is None else l2_pin.pin(
                            act_params, pin_mb)
                        row = dict(act_row(b, batch, act, p, unroll, si, cb, gs, pa, sv),
                                   **pin_row)
                        if pin_mb is not None:
                            row["l2_stream_after"] = l2_pin.stream()
                        del p
                    except Exception as e:  # noqa: BLE001
                        row = dict(base, case="act", batch=b, unroll=unroll, step_inputs=si,
                                   cmdbuf=cb, gemm_search=gs, params_as=pa, **f,
                                   error=f"{type(e).__name__}: {e}"[:500])
                    emit(row, args)
            del act_params
        if "train" in args.cases and ui == "module":  # training never runs packed
            ocfg = OptimConfig()
            tx = make_optimizer(ocfg, 10_000)
            dcfg = DiffusionConfig(num_inference_steps=args.ddim_steps)
            step = jax.jit(make_train_step(make_loss_fn(model, dcfg, norm), tx, ema=ocfg),
                           donate_argnums=0)

            def train_row(b) -> dict:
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
                return dict(compile_s=round(compile_s, 1), **res)

            for b in args.train_batches:
                # the sampler's unroll and command buffers play no part in a train step
                row = dict(base, case="train", batch=b, unroll=None, cmdbuf=None,
                           gemm_search=None, params_dtype="fp32")
                try:
                    row.update(train_row(b))
                except Exception as e:  # noqa: BLE001
                    row["error"] = f"{type(e).__name__}: {e}"[:500]
                emit(row, args)


def solver_fields(spec: str) -> dict:
    """A ``--solvers`` spec -> the DiffusionConfig solver fields: "sequential", "picard<K>"
    (K Picard sweeps) or "picard<K>@<tol>" (at most K, stopping once no step moves > tol)."""
    m = re.fullmatch(r"picard(\d+)(?:@([0-9.eE+-]+))?", spec)
    if spec == "sequential":
        return dict(solver="sequential", picard_iters=0, picard_tol=0.0)
    if m is None or int(m.group(1)) < 1:
        raise ValueError(f"--solvers: expected sequential, picard<K> or picard<K>@<tol>, "
                         f"got {spec!r}")
    return dict(solver="picard", picard_iters=int(m.group(1)),
                picard_tol=float(m.group(2) or 0.0))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (``sys.argv[1:]`` when ``argv`` is None); an unknown flag or value
    is an error."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", nargs="+", default=["fcrp", "dp3"], choices=["fcrp", "dp3"])
    p.add_argument("--dims", nargs="+", default=["default", "dp3"], choices=list(DIMS))
    p.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--cases", nargs="+", default=["act", "train"], choices=["act", "train"])
    p.add_argument("--act-batches", type=int, nargs="+", default=[1, 256, 1024])
    p.add_argument("--train-batches", type=int, nargs="+", default=[128, 256])
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--conv", nargs="+", default=[MODULE.conv_impl], choices=CONV_IMPLS,
                   help="UNet convolution impls to compare (InferConfig.conv_impl)")
    p.add_argument("--unroll", type=int, nargs="+", default=[DiffusionConfig().scan_unroll],
                   help="lax.scan unrolls of the sampler to compare (= --ddim-steps: no loop)")
    p.add_argument("--step-inputs", nargs="+", default=[DiffusionConfig().step_inputs],
                   choices=list(STEP_INPUTS), help="how a DDIM step reads its timestep and "
                   "FiLM row (DiffusionConfig.step_inputs; select: no dynamic slice in the loop)")
    p.add_argument("--film", nargs="+", default=["pre"], choices=["pre", "inline"],
                   help="FiLM projections before the DDIM loop (InferConfig.film_precompute) "
                        "or inside each step")
    p.add_argument("--norm", nargs="+", default=[MODULE.norm_impl], choices=NORM_IMPLS,
                   help="UNet GroupNorm-Mish epilogues (InferConfig.norm_impl)")
    p.add_argument("--unet", nargs="+", default=[MODULE.unet], choices=UNETS,
                   help="the sampler's UNet: flax module or packed path (act only)")
    p.add_argument("--split-k", type=int, nargs="+", default=[MODULE.packed_split_k],
                   help="--unet packed: K split of the widest batch-1 convs "
                        "(InferConfig.packed_split_k)")
    p.add_argument("--epilogue-warps", type=int, nargs="+",
                   default=[MODULE.epilogue_warps],
                   help="--unet packed: Triton warps of the conv epilogues "
                        "(InferConfig.epilogue_warps)")
    p.add_argument("--gemm-search", nargs="+", default=[MODULE.gemm_search],
                   choices=list(GEMM_SEARCHES),
                   help="XLA's Triton GEMM tiling search for the act function (InferConfig"
                        ".gemm_search; exhaustive: ~3 min more compile at DP3 dims)")
    p.add_argument("--cmdbuf", nargs="+", default=["xla"], choices=list(COMMAND_BUFFERS),
                   help="XLA command buffers (CUDA graphs) of the act function")
    p.add_argument("--params-as", nargs="+", default=["arguments"], choices=list(PARAMS_AS),
                   help="act rows with the params as call arguments, or compiled into the "
                        "function as constants (closed over, as SFCrPAgent's default)")
    p.add_argument("--solvers", nargs="+", default=["sequential"],
                   help="act rows per sampler solver (DiffusionConfig.solver): sequential, "
                        "picard<K> (K Picard sweeps of all steps at once) or picard<K>@<tol>")
    p.add_argument("--l2-pin-mb", type=float, nargs="+",
                   help="GPU experiment (benchmarks/l2_pin.py): act rows with the packed "
                        "UNet's smallest conv weights, up to this many MB, persisting in L2 "
                        "(0: none); repeat values to alternate")
    p.add_argument("--precast", action=argparse.BooleanOptionalAction, default=True,
                   help="bf16 act: cast params to bf16 once before timing (row: params_dtype)")
    p.add_argument("--trace", metavar="DIR",
                   help="profile the smallest-batch act of the first --trace-configs configs "
                        "into DIR/<config> (jax.profiler.trace) and add its kernel summary")
    p.add_argument("--trace-configs", type=int, default=1)
    p.add_argument("--trace-calls", type=int, default=5, help="act calls in each trace")
    p.add_argument("--trace-top", type=int, default=10, help="kernels listed per trace row")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--small", action="store_true", help="tiny sizes for a CPU check")
    args = p.parse_args(argv)
    for spec in args.solvers:
        try:
            solver_fields(spec)
        except ValueError as e:
            p.error(str(e))
    if args.small:
        args.act_batches = [min(b, 8) for b in args.act_batches][:2]
        args.train_batches = [min(b, 8) for b in args.train_batches][:1]
        args.iters, args.warmup = min(args.iters, 3), 1
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    traced: list = []
    for mode in args.modes:
        # the default UNet dims are only ours; DP3's mode is compared at DP3's dims
        for dims in (args.dims if mode == "fcrp" else ["dp3"]):
            bench_mode(mode, dims, args, traced)


if __name__ == "__main__":
    main()
