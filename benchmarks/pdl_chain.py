"""What a small kernel between two GEMMs costs, with and without programmatic dependent launch.

Why: at batch 1 the packed UNet is ~785 kernels per action chunk, and XLA's PDL (on by default
in jaxlib 0.11.2: a kernel may start while its predecessor drains and waits on it in-kernel)
was worth ~1.1 ms per chunk on an H100 (3.9 vs 5.0 ms, thirtieth session). XLA applies it to
its own GEMMs and fusions only; the Pallas-Triton epilogues between the GEMMs launch without
it. Pallas' Mosaic GPU backend can: a kernel calling ``griddepcontrol_wait`` is marked
``uses_pdl`` (jax >= 0.11) and launched so. This measures that on a chain of ``--links``
links, each
``x <- act(x @ W_i)`` at the UNet's shapes (x (M, N), M = 16 rows = horizon, N channels,
distinct weights so they stream from DRAM as the UNet's do), the act done by:

- ``gemm``: nothing (x @ W_i only): the floor;
- ``xla``: an XLA elementwise fusion kept out of the GEMM (``optimization_barrier``);
- ``triton``: a Pallas-Triton kernel (as the packed UNet's epilogues);
- ``mosaic``: a Pallas Mosaic GPU kernel (TMA in, compute, TMA out);
- ``mosaic_pdl``: the same kernel waiting on its predecessor (``griddepcontrol_wait``) only
  right before its first read and letting its successor launch after it.

Each row: ms per chain, us per link, us per link above ``gemm`` in the same process, the max
error against a float32 numpy chain relative to its largest value, with XLA's PDL on and off
(jit compiler option ``xla_gpu_enable_pdl``) and command buffers off (every kernel launched,
as ``--cmdbuf off``).

    python benchmarks/pdl_chain.py                          # H100/H200: every variant, PDL on/off
    python benchmarks/pdl_chain.py --small                  # CPU check: gemm, xla, triton
"""
from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import emit, time_fn, traced  # noqa: E402

from sfcrp_jax.nn.fused_norm import run_pallas  # noqa: E402

VARIANTS = ("gemm", "xla", "triton", "mosaic", "mosaic_pdl")
DTYPES = {"bf16": jnp.bfloat16, "fp32": jnp.float32}


def silu(y: jax.Array) -> jax.Array:
    """y * sigmoid(y) in float32 (written with exp and a divide: Mosaic GPU lowers both)."""
    y = y.astype(jnp.float32)
    return y / (1.0 + jnp.exp(-y))


def act_triton(x: jax.Array, block: int) -> jax.Array:
    """silu of x (M, N) by a Pallas-Triton kernel, one program per ``block`` columns."""
    from jax.experimental import pallas as pl

    def kernel(x_ref, o_ref):
        o_ref[...] = silu(x_ref[...]).astype(o_ref.dtype)

    m, n = x.shape
    spec = pl.BlockSpec((m, block), lambda j: (0, j))
    call = functools.partial(pl.pallas_call, kernel, out_shape=jax.ShapeDtypeStruct(x.shape,
                             x.dtype), grid=(n // block,), in_specs=[spec], out_specs=spec)
    return run_pallas(call, x)


def act_mosaic(x: jax.Array, block: int, pdl: bool) -> jax.Array:
    """silu of x (M, N) by a Pallas Mosaic GPU kernel (CUDA only), one block per ``block``
    columns: TMA copy in, compute in registers, TMA copy out. pdl: wait on the predecessor
    grid just before the copy in (everything before it overlaps the predecessor's tail), then
    let the successor launch (it waits for this grid's completion itself)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import mosaic_gpu as plgpu

    m, n = x.shape

    def body(x_gmem, o_gmem, x_smem, o_smem, barrier):
        cols = pl.ds(jax.lax.axis_index("x") * block, block)
        if pdl:
            plgpu.griddepcontrol_wait()
        plgpu.copy_gmem_to_smem(x_gmem.at[:, cols], x_smem, barrier)
        plgpu.barrier_wait(barrier)
        if pdl:
            plgpu.griddepcontrol_launch_dependents()
        o_smem[...] = silu(x_smem[...]).astype(o_smem.dtype)
        plgpu.commit_smem()
        plgpu.copy_smem_to_gmem(o_smem, o_gmem.at[:, cols])
        plgpu.wait_smem_to_gmem(0)

    return plgpu.kernel(
        body, out_type=jax.ShapeDtypeStruct(x.shape, x.dtype), grid=(n // block,),
        grid_names=("x",),
        scratch_types=[plgpu.SMEM((m, block), x.dtype), plgpu.SMEM((m, block), x.dtype),
                       plgpu.Barrier(num_arrivals=1)])(x)


def act(variant: str, y: jax.Array, block: int) -> jax.Array:
    """One link's act of the GEMM output y (M, N) in its dtype."""
    if variant == "gemm":
        return y
    if variant == "xla":
        return silu(jax.lax.optimization_barrier(y)).astype(y.dtype)
    if variant == "triton":
        return act_triton(y, block)
    if variant in ("mosaic", "mosaic_pdl"):
        return act_mosaic(y, block, pdl=variant == "mosaic_pdl")
    raise ValueError(f"pdl_chain: unknown variant {variant!r}; expected one of {VARIANTS}")


def chain(variant: str, x: jax.Array, ws: jax.Array, block: int) -> jax.Array:
    """x (M, N) through every weight of ws (links, N, N): x <- act(x @ w), unrolled so each
    link is its own kernels, as the UNet's convs are."""
    for i in range(ws.shape[0]):
        y = jnp.dot(x, ws[i], preferred_element_type=jnp.float32).astype(x.dtype)
        x = act(variant, y, block)
    return x


def reference(variant: str, x: np.ndarray, ws: np.ndarray) -> np.ndarray:
    """The chain in float32 numpy."""
    x = x.astype(np.float32)
    for w in ws.astype(np.float32):
        x = x @ w
        if variant != "gemm":
            x = x / (1.0 + np.exp(-x))
    return x


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--pdl", nargs="+", default=["on", "off"], choices=["on", "off"],
                   help="XLA's PDL for its own kernels (jit compiler option)")
    p.add_argument("--links", type=int, default=48)
    p.add_argument("--rows", type=int, default=16, help="M: the UNet's horizon at batch 1")
    p.add_argument("--channels", type=int, default=2048, help="N: weights are N x N")
    p.add_argument("--block", type=int, default=256, help="columns per act program")
    p.add_argument("--dtype", default="bf16", choices=list(DTYPES))
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--trace", metavar="DIR",
                   help="also profile one chain per row into DIR/<variant>_<pdl><i>: the device "
                        "span and busy time per link, free of host dispatch time")
    p.add_argument("--small", action="store_true",
                   help="CPU check: 4 links of 256 channels, variants gemm xla triton")
    args = p.parse_args(argv)
    if args.small:
        args.links, args.channels, args.block = 4, 256, 128
        args.variants = [v for v in args.variants if not v.startswith("mosaic")]
    if args.channels % args.block:
        p.error(f"--channels {args.channels} is not a multiple of --block {args.block}")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    dt = DTYPES[args.dtype]
    kx, kw = jax.random.split(jax.random.key(0))
    n = args.channels
    x = jax.random.normal(kx, (args.rows, n), jnp.float32).astype(dt)
    # N(0, 2 / N) keeps x at O(1) through silu links
    ws = (jax.random.normal(kw, (args.links, n, n), jnp.float32) * (2.0 / n) ** 0.5).astype(dt)
    x_np, ws_np = np.asarray(x, np.float32), np.asarray(ws, np.float32)
    on_gpu = jax.default_backend() == "gpu"
    # the float32 chain without (gemm) and with the act: the same for every PDL setting
    refs = {v: reference(v, x_np, ws_np) for v in ("gemm", "xla")}
    for rep, pdl in enumerate(args.pdl if on_gpu else ["n/a"]):  # the option is XLA:GPU's
        base_us = None
        for variant in args.variants:
            opts = {"xla_gpu_enable_command_buffer": ""}
            if on_gpu:
                opts["xla_gpu_enable_pdl"] = pdl == "on"
            fn = jax.jit(functools.partial(chain, variant, block=args.block),
                         compiler_options=opts)
            out = np.asarray(fn(x, ws), np.float32)
            ref = refs["gemm" if variant == "gemm" else "xla"]
            err = float(np.max(np.abs(out - ref)) / max(float(np.max(np.abs(ref))), 1e-9))
            ms = time_fn(fn, x, ws, warmup=args.warmup, iters=args.iters)
            us = ms * 1e3 / args.links
            base_us = us if variant == "gemm" else base_us
            trace = {}
            if args.trace:
                t = traced(lambda: fn(x, ws), 1, f"{args.trace}/{variant}_{pdl}{rep}", top=3)
                trace = dict(span_us_per_link=round(t["wall_ms"] * 1e3 / args.links, 2),
                             busy_us_per_link=round(t["busy_ms"] * 1e3 / args.links, 2),
                             kernels_per_link=round(t["events"] / args.links, 2))
            emit(variant=variant, pdl=pdl, links=args.links, rows=args.rows, channels=n,
                 block=args.block, dtype=args.dtype, ms=round(ms, 4), us_per_link=round(us, 2),
                 us_above_gemm=None if base_us is None or variant == "gemm"
                 else round(us - base_us, 2),
                 weight_gb_s=round(args.links * n * n * jnp.dtype(dt).itemsize / ms / 1e6, 1),
                 rel_err=round(err, 5), finite=bool(np.isfinite(out).all()), **trace)


if __name__ == "__main__":
    main()
