"""Where a batch-1 act call's latency goes beyond its GPU work. One JSON line per case and
``--cmdbuf`` (XLA command buffers, infer.COMMAND_BUFFERS), each with ``fcrp.timed``'s
fields: ``ms`` (one call, synchronised), ``dispatch_ms`` (until the call returns: the host's
enqueue), ``pipelined_ms`` (per call of back-to-back calls: the GPU's pace when the host
keeps ahead).

Cases:
  gemm_chain         a jitted chain of 96 dependent (16 x 4096) @ (4096 x 4096) bf16 GEMMs
                     (~the act's length on an H100): the single-call overhead of any jax call
  act                the act (DP3 mode and dims, packed UNet, --dtype), as benchmarks/fcrp.py
  act_out_donated    the same, writing into the previous call's (donated) output, so the
                     output's address and the CUDA graphs recorded over it stay put
  trivial_same_args  a jitted function of the act's param leaves returning one element: the
                     per-argument cost of a call
  act_packed_args    the act with every param / normaliser leaf under 64 k elements packed
                     into one flat array per dtype (``packed_leaves.pack_leaves``, as
                     SFCrPAgent with params_as="arguments"), unpacked inside the call:
                     159 -> 44 arguments at DP3 dims
  act_const_params   (--const-params) params and normaliser closed over, as SFCrPAgent holds
                     them by default (params_as="constants"): jax embeds closed-over arrays in
                     the program as constants, so a call takes the 10 observation / key arrays
  act_packed_all     (--pack-all) every leaf so packed: 12-13 arguments, if XLA reads the
                     weights in place (pipelined_ms says whether it copies them)
  *_wait             (--waits) the chain / the act timed with another wait for the result:
                     block_until_ready, a spin on is_ready(), or np.asarray (host copy)

  python benchmarks/call_overhead.py --cmdbuf off all xla
  python benchmarks/call_overhead.py --small     # CPU check with tiny sizes
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys

import jax
import jax.numpy as jnp
import numpy as np

import fcrp
from sfcrp_jax.config import DiffusionConfig
from sfcrp_jax.diffusion import STEP_INPUTS
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.infer import (COMMAND_BUFFERS, GEMM_SEARCHES, MODULE, compiler_options,
                             prepared_params)
from sfcrp_jax.infer.packed_leaves import SMALL, pack_leaves
from sfcrp_jax.policy import init_params, make_act_fn


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    p.add_argument("--cmdbuf", nargs="+", default=["off", "all"], choices=list(COMMAND_BUFFERS))
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--only-act", action="store_true",
                   help="the act cases only (no GEMM chain, donated act, trivial call)")
    p.add_argument("--waits", nargs="+", default=[], choices=WAITS,
                   help="also time the GEMM chain and the act with these ways of waiting for "
                        "the result (rows case=*_wait)")
    p.add_argument("--step-inputs", default="slice", choices=list(STEP_INPUTS),
                   help="DiffusionConfig.step_inputs of the act (select + --cmdbuf all: the "
                        "whole act one CUDA graph)")
    p.add_argument("--gemm-search", default="default", choices=list(GEMM_SEARCHES),
                   help="InferConfig.gemm_search of the act (exhaustive: ~3-5 min to compile on "
                        "a GPU; the packed-argument act then reuses XLA's autotune cache)")
    p.add_argument("--pack-all", action="store_true",
                   help="also time act_packed_all (every leaf in one flat array per dtype)")
    p.add_argument("--const-params", action="store_true",
                   help="also time act_const_params (params and normaliser closed over)")
    p.add_argument("--small", action="store_true", help="tiny sizes for a CPU check")
    args = p.parse_args(argv)
    if args.small:
        args.iters = min(args.iters, 2)
    return args


def row(case: str, cb: str, fn, opts: argparse.Namespace, **extra) -> None:
    print(json.dumps(dict(case=case, cmdbuf=cb, **extra, **fcrp.timed(fn, opts.iters, 2))),
          flush=True)
    # a marker in XLA's log stream (stderr): which case the log lines above it belong to
    print(f"== call_overhead: {case} {cb} done", file=sys.stderr, flush=True)


WAITS = ("block", "spin", "host")


def waited_ms(fn, wait: str, iters: int, warmup: int = 2) -> dict:
    """Median / min ms of one call of ``fn`` and its wait for the result: ``block``
    (``jax.block_until_ready``), ``spin`` (a busy loop on ``Array.is_ready()``) or ``host``
    (``np.asarray``: the copy to the host a deployed robot needs anyway)."""
    def one():
        out = fn()
        if wait == "block":
            out.block_until_ready()
        elif wait == "spin":
            while not out.is_ready():
                pass
        else:
            np.asarray(out)

    ts = fcrp.timed_calls(one, iters, warmup)
    return {"ms": statistics.median(ts), "ms_min": min(ts)}


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    cfg0, sizes = fcrp.mode_config("dp3", "dp3", args.small)
    n = 64 if args.small else 4096
    x = jnp.ones((16, n), jnp.bfloat16)
    ws = [jnp.full((n, n), 1e-4, jnp.bfloat16) for _ in range(8)]

    def chain(x, ws):
        for _ in range(12):
            for w in ws:
                x = jnp.tanh(x @ w)
        return x

    for cb in [] if args.only_act else args.cmdbuf:
        opts = compiler_options(dataclasses.replace(MODULE, command_buffers=cb))
        f = jax.jit(chain, compiler_options=opts)
        f(x, ws).block_until_ready()
        row("gemm_chain", cb, lambda: f(x, ws), args, links=96)
        for w in args.waits:
            print(json.dumps(dict(case="gemm_chain_wait", cmdbuf=cb, wait=w,
                                  **waited_ms(lambda: f(x, ws), w, args.iters))), flush=True)
    cfg = dataclasses.replace(cfg0, bf16=args.dtype == "bf16")
    icfg = dataclasses.replace(MODULE, norm_impl="pallas", unet="packed",
                               gemm_search=args.gemm_search)
    norm = fcrp.norm_for(cfg0)
    batch = fcrp.raw_batch(1, cfg0, sizes)
    params = jax.jit(lambda b, k: init_params(FCrPNet(cfg0), b, k, norm))(
        batch, jax.random.PRNGKey(0))
    params = prepared_params(params, cfg, icfg)
    key = jax.random.PRNGKey(1)
    leaves = jax.tree.leaves(params)
    n_args = len(jax.tree.leaves((params, norm, batch, key)))
    act = make_act_fn(FCrPNet(cfg), DiffusionConfig(num_inference_steps=10,
                                                     step_inputs=args.step_inputs), icfg)
    for cb in args.cmdbuf:
        opts = compiler_options(dataclasses.replace(icfg, command_buffers=cb))
        f = jax.jit(act, compiler_options=opts)
        f(params, norm, batch, key).block_until_ready()
        row("act", cb, lambda: f(params, norm, batch, key), args, args=n_args,
            step_inputs=args.step_inputs, gemm_search=args.gemm_search)
        for w in args.waits:
            print(json.dumps(dict(case="act_wait", cmdbuf=cb, wait=w, **waited_ms(
                lambda: f(params, norm, batch, key), w, args.iters))), flush=True)
        # (case, the call, the arrays it is handed): the act with the weights passed otherwise
        variants = []
        for case, small in (("act_packed_args", SMALL), ("act_packed_all", 1 << 62))[
                :2 if args.pack_all else 1]:
            pp, pn = pack_leaves(params, small), pack_leaves(norm, small)
            variants.append((case, lambda pp=pp, pn=pn: f(pp, pn, batch, key),
                             (pp, pn, batch, key)))
        if args.const_params:
            # closed over, as SFCrPAgent's default does: jax embeds them in the program
            fc = jax.jit(lambda b, k: act(params, norm, b, k), compiler_options=opts)
            variants.append(("act_const_params", lambda: fc(batch, key), (batch, key)))
        for case, call, handed in variants:
            same = np.abs(np.asarray(call()) - np.asarray(f(params, norm, batch, key))).max()
            row(case, cb, call, args, args=len(jax.tree.leaves(handed)),
                max_abs_diff_vs_act=float(same), step_inputs=args.step_inputs,
                gemm_search=args.gemm_search)
        del variants
        if args.only_act:
            continue
        fd = jax.jit(lambda p, n, b, k, out: act(p, n, b, k), donate_argnums=4,
                     compiler_options=opts)
        held = [f(params, norm, batch, key)]

        def donated():
            held[0] = fd(params, norm, batch, key, held[0])
            return held[0]

        donated().block_until_ready()
        row("act_out_donated", cb, donated, args, args=n_args + 1)
        g = jax.jit(lambda ls: ls[0].ravel()[:1], compiler_options=opts)
        g(leaves).block_until_ready()
        row("trivial_same_args", cb, lambda: g(leaves), args, args=len(leaves))


if __name__ == "__main__":
    main()
