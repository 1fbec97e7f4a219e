"""Where the persistent UNet's time goes, conv by conv (``nn/unet1d_persist.py``).

One UNet evaluation at batch 1 is one kernel, so a profiler trace shows a single 400-500 us
block. With ``apply_persist(..., timeline=True)`` the kernel itself reads the GPU's
nanosecond timer: per conv, when the last program reached its barrier and when program 0 left
it. Each row here is one conv (median over ``--evals`` evaluations): ``work_us`` (previous
barrier's exit to this conv's last arrival: the weight stream, the units one after another
and the completion epilogues), ``barrier_us`` (last arrival to exit), the conv's weight MB and
the bandwidth of its work. A last row sums them and gives the kernel's wall time with and
without the timeline (the timer reads and one atomic max per program per conv cost a little).

    python benchmarks/persist_timeline.py                       # DP3 dims, bf16, the defaults
    python benchmarks/persist_timeline.py --per-sm 1 --stages 3 --dtype fp32
    python benchmarks/persist_timeline.py --small               # CPU check (times are 0)

Prints one JSON line per conv and a summary line.
"""
from __future__ import annotations

import argparse
import functools
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import emit, time_fn  # noqa: E402

from sfcrp_jax.config import FCrPConfig  # noqa: E402
from sfcrp_jax.nn.fcrp import unet_from_config  # noqa: E402
from sfcrp_jax.nn.unet1d_persist import POLLS, persist_ops  # noqa: E402
from sfcrp_jax.policy import repacked  # noqa: E402

DP3_DIMS = (512, 1024, 2048)


def parse_args(argv=None, d: FCrPConfig = FCrPConfig()) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    p.add_argument("--per-sm", type=int, default=d.persist_per_sm)
    p.add_argument("--warps", type=int, default=d.persist_warps)
    p.add_argument("--stages", type=int, default=d.stream_stages)
    p.add_argument("--programs", type=int, default=d.stream_programs)
    p.add_argument("--cols", type=int, default=d.stream_cols)
    p.add_argument("--poll", default="atomic", choices=POLLS,
                   help="how a barrier's spin reads its counter (apply_persist's poll)")
    p.add_argument("--prefetch", action="store_true",
                   help="load the next conv's first weights before each barrier")
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--evals", type=int, default=20)
    p.add_argument("--small", action="store_true", help="dims (32, 64): a CPU check")
    return p.parse_args(argv)


def main(argv=None) -> None:
    d = FCrPConfig()
    args = parse_args(argv, d)
    cfg = FCrPConfig(down_dims=(32, 64) if args.small else DP3_DIMS, norm_impl="pallas",
                     bf16=args.dtype == "bf16", n_groups=4 if args.small else d.n_groups,
                     unet_infer="persist", persist_per_sm=args.per_sm,
                     persist_warps=args.warps, stream_stages=args.stages,
                     stream_programs=args.programs, stream_cols=args.cols)
    u = unet_from_config(cfg)
    r = np.random.default_rng(0)
    x = jnp.asarray(r.normal(size=(1, args.horizon, cfg.action_dim)), jnp.float32)
    t, g = jnp.array([7]), jnp.asarray(r.normal(size=(1, 64)), jnp.float32)
    params = jax.jit(u.init)(jax.random.key(0), x, t, g)["params"]
    if cfg.bf16:
        params = jax.tree.map(lambda a: a.astype(jnp.bfloat16), params)
    films = jax.jit(lambda p: u.apply({"params": p}, None, t, g))(params)
    pack, apply = repacked(cfg)  # what the sampler runs with this config
    packed = jax.jit(functools.partial(pack, unet=u))(params)
    ops = persist_ops(packed, u, x, films, programs=args.programs, stages=args.stages)
    apply = functools.partial(apply, poll=args.poll, prefetch=args.prefetch)
    timed = jax.jit(lambda pk, x_, f: apply(pk, u, x_, f, timeline=True))
    plain = jax.jit(lambda pk, x_, f: apply(pk, u, x_, f))
    t0 = time.perf_counter()
    with ThreadPoolExecutor(2) as pool:  # the two ~2 min Triton compiles side by side
        timed, plain = pool.map(lambda f: f.lower(packed, x, films).compile(), (timed, plain))
    compile_s = time.perf_counter() - t0
    y, _ = jax.block_until_ready(timed(packed, x, films))
    runs = np.stack([np.asarray(jax.block_until_ready(timed(packed, x, films))[1])
                     for _ in range(args.evals)])  # (evals, convs, 2) ns since the start
    arrive, leave = np.median(runs[..., 0], 0) / 1e3, np.median(runs[..., 1], 0) / 1e3
    prev = np.concatenate([[0.0], leave[:-1]])
    setting = dict(dims=list(cfg.down_dims), dtype=args.dtype, per_sm=args.per_sm,
                   warps=args.warps, stages=args.stages, programs=args.programs,
                   cols=args.cols, poll=args.poll,
                   prefetch=args.prefetch, horizon=args.horizon)
    for i, op in enumerate(ops):
        work = arrive[i] - prev[i]
        emit(conv=i, **op, w_mb=round(op["w_bytes"] / 1e6, 3), work_us=round(work, 2),
             barrier_us=round(leave[i] - arrive[i], 2),
             gb_s=round(op["w_bytes"] / work / 1e3, 1) if work > 0 else None, **setting)
    plain(packed, x, films)
    wall_plain = time_fn(plain, packed, x, films, iters=args.evals)
    wall_timed = time_fn(lambda *a: timed(*a)[0], packed, x, films, iters=args.evals)
    total_w = sum(op["w_bytes"] for op in ops)
    emit(summary=True, convs=len(ops), kernel_us=round(float(leave[-1]), 1),
         work_us=round(float((arrive - prev).sum()), 1),
         barrier_us=round(float((leave - arrive).sum()), 1), w_mb=round(total_w / 1e6, 1),
         tb_s=round(total_w / float(leave[-1]) / 1e6, 2) if leave[-1] > 0 else None,
         call_ms_timeline=round(wall_timed, 3), call_ms=round(wall_plain, 3),
         compile_s=round(compile_s, 1), finite=bool(np.isfinite(np.asarray(y)).all()),
         **setting)


if __name__ == "__main__":
    main()
