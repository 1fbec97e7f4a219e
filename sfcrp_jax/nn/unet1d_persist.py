"""``ConditionalUnet1D`` at batch 1 as ONE persistent Pallas kernel per evaluation
(``FCrPConfig.unet_infer = "persist"``): the weight-streaming convs of ``nn/unet1d_stream.py``
run one after another inside a kernel whose programs stay resident, with a grid-wide barrier
between convs instead of a kernel launch.

Why: at batch 1 the stream path's ~29 kernels per evaluation each pay a launch and a ramp-up
behind the previous kernel's completion tail (benchmarks/README.md, "FCrP": ~7 us per conv
beyond its weight reads). Here each of the P programs (one per SM, all resident) walks the
convs in order; in each conv it takes the (output tile, K split) units p, p + P, ... of the
stream path's tiling (``stream_conv.conv_unit`` / ``resample_unit``: the same taps, partials,
counters and completion epilogues), then waits at the barrier (``_grid_barrier``) until every
program has finished that conv. Same weights as ``unet1d_stream`` (``pack_stream``), same
function.

The barrier needs all P programs resident at once: on the GPU P is ``per_sm`` x the SM count
(default 2 per SM, 264 on an H100 / H200: on an H200 two of these 4-warp programs fit per SM,
its barriers held).
Pallas' interpreter runs programs one after another, so there (tests on CPU) P = 1: one
program does every unit and each barrier passes at once. Under ``vmap`` (the sampler maps over
observations, the agent over environments) the kernel runs once per element, in turn
(``lax.map``): a batched grid would need them all resident together.

Measured (twenty-sixth session, H200, DP3 dims, act at batch 1; benchmarks/README.md, "FCrP"):
it runs, its barriers hold and its actions agree with packed's (6.2 mm bf16, 0.8 mm fp32, as
packed with the module), but it is slower: bf16 4.80 ms at 2 programs per SM (6.83 at 1)
against packed's 4.22, fp32 7.15 against 5.37. Its Triton kernel takes ~2 min to compile
(a JAX compilation cache, ``JAX_COMPILATION_CACHE_DIR``, makes that once per machine).

Two options aimed at the per-conv cost (``apply_persist(poll=, prefetch=)``; benchmarks/
persist_timeline.py ``--poll load --prefetch``): the barrier's spin on volatile loads instead
of an atomic per poll, and each program's first weight blocks of the next conv loaded before
the barrier (a small conv's unit is one block of 64 input channels: its weight read then
overlaps the wait).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from sfcrp_jax.nn.fused_norm import is_pow2, run_pallas, sm_count
from sfcrp_jax.nn.stream_conv import (MIN_DOT, TARGET_PROGRAMS, ConvUnit, ResampleUnit,
                                      RowLayout, _bump, _parts_shape, conv_unit,
                                      conv_unit_plan, first_weights, resample_unit,
                                      resample_unit_plan, resampled)
from sfcrp_jax.nn.unet1d import ConditionalUnet1D
from sfcrp_jax.nn.unet1d_packed import repacked_inputs
from sfcrp_jax.nn.unet1d_stream import flat_input, project_out, walk_blocks


def resident_programs() -> int:
    """Programs that are resident at once when there is one per SM: the first GPU's SM count,
    else 1."""
    return sm_count(1)


@dataclasses.dataclass(frozen=True)
class _Op:
    """One conv of the evaluation: its unit plan, its units (tiles x splits) and the slots of
    its refs (name -> slot, see ``_Recorder``)."""

    unit: ConvUnit | ResampleUnit
    n_tiles: int
    split: int
    slots: tuple


class _Recorder:
    """Walks the UNet once at trace time: inputs (arrays) and buffers (shapes the kernel
    writes and reads) get slots; every conv becomes an ``_Op``."""

    def __init__(self, counters):
        self.ins: list = []
        self.bufs: list = []
        self.ops: list[_Op] = []
        self.counters = counters

    def input(self, x) -> tuple:
        self.ins.append(x)
        return ("in", len(self.ins) - 1), x

    def buf(self, shape, dtype) -> tuple:
        sds = jax.ShapeDtypeStruct(shape, dtype)
        self.bufs.append(sds)
        return ("buf", len(self.bufs) - 1), sds

    def conv(self, p, a, lay: RowLayout, groups, programs, stages, dt, res_tap=False,
             film=None, film_offset=0, res=None, res_bias=None, skip=None):
        """A conv block. a, film, res, skip: (slot, array or ShapeDtypeStruct) pairs or None;
        res_bias (C,) or None. Returns the (slot, shape) pairs of its output and partials."""
        plan, unit = conv_unit_plan(_value(a), p["w"], lay, groups, self.counters,
                                    _value(film), film_offset, _value(res), res_tap, None,
                                    _value(skip), programs, stages, who="apply_persist")
        c = p["w"].shape[0] * p["w"].shape[-1]
        out = self.buf((lay.rows, c), dt)
        parts = self.buf(_parts_shape(plan, p["w"], unit.spec).shape, jnp.float32)
        vec = lambda v: None if v is None else self.input(v.reshape(1, c))[0]  # noqa: E731
        slots = dict(a=a[0], skip=_slot(skip), w=self.input(p["w"])[0], b=vec(p["b"]),
                     s=vec(p["scale"]), g=vec(p["gbias"]), f=_slot(film), r=_slot(res),
                     rb=vec(res_bias), o=out[0], p=parts[0])
        self.ops.append(_Op(unit, p["w"].shape[0], plan.tiles.split, tuple(slots.items())))
        return out, parts

    def resample(self, p, a, lay: RowLayout, kind, programs, stages, dt):
        """A down- or up-sampling conv of the (slot, shape) pair a: (its output's pair, the
        new layout)."""
        plan, unit = resample_unit_plan(_value(a), p["w"], lay, kind, self.counters, None,
                                        programs, stages, who="apply_persist")
        c = p["w"].shape[0] * p["w"].shape[-1]
        out = self.buf((unit.dst.rows, c), dt)
        parts = self.buf(_parts_shape(plan, p["w"], unit.spec).shape, jnp.float32)
        slots = dict(a=a[0], w=self.input(p["w"])[0], b=self.input(p["b"].reshape(1, c))[0],
                     o=out[0], p=parts[0])
        self.ops.append(_Op(unit, p["w"].shape[0], plan.tiles.split, tuple(slots.items())))
        return out, unit.dst


def _value(pair):
    return None if pair is None else pair[1]


def _slot(pair):
    return None if pair is None else pair[0]


POLLS = ("atomic", "load")  # how a grid barrier's spin reads its counter (_grid_barrier)
SPIN_LIMIT = 1 << 14  # polls of a barrier (~0.5-1 us each on a GPU; a wait is ~10-100)


def _now(dep):
    """The GPU's global nanosecond timer (low 32 bits: wraps every 4.3 s; differences are
    taken mod 2^32) as an int32 scalar, read after the int32 scalar ``dep`` is computed (the
    read depends on it, so it is neither merged with other reads nor moved above it)."""
    from jax.experimental.pallas import triton as pltriton

    (t,) = pltriton.elementwise_inline_asm(
        "mov.u32 $0, %globaltimer_lo;", args=[jnp.full((1,), dep, jnp.int32)],
        constraints="=r,r", pack=1, result_shape_dtypes=[jax.ShapeDtypeStruct((1,), jnp.int32)])
    return jnp.sum(t)  # a scalar: Triton's scalar atomics take no (1,) block


def _stamp(t_ref, i: int, dep, op: str = "set"):
    """t_ref[i] = the time after ``dep`` ("set"), or the max of both ("max"); atomics, as
    scalar stores to a ref do not lower."""
    from jax.experimental.pallas import triton as pltriton

    rmw = pltriton.atomic_max if op == "max" else pltriton.atomic_xchg
    rmw(t_ref, (jnp.int32(i),), _now(dep))


def _grid_barrier(c_ref, i: int, target: int, sync: bool, t_ref=None, t_slot: int = 0,
                  poll: str = "atomic"):
    """Wait until the int32 counter c_ref[i] reaches ``target``, after adding 1 to it: with
    ``sync`` (Triton) a CTA barrier before the bump (``_bump``: the program's stores reach
    whoever sees the count) and after the wait (no thread reads before its program has
    seen every other program's bump). ``poll``: how the spin reads the counter: "atomic"
    (a scalar acq_rel atomic add of 0 per poll: each one an L2 round trip that the programs'
    polls of the one address take in turn) or "load" (volatile loads, which L2 serves side
    by side, then one acq_rel atomic: the acquire that makes the other programs' stores
    visible). After
    SPIN_LIMIT polls it gives up and bumps the timeout counter c_ref[i + 1] (the programs
    were not all resident: ``apply_persist`` then returns NaNs instead of hanging). With
    ``t_ref``: t_ref[t_slot] = max(itself, the time of this program's arrival). Returns the
    count it saw last."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    i = jnp.int32(i)  # an array index (the atomic's discharge rule takes no Python int)
    arrived = _bump(c_ref, i, sync)
    if t_ref is not None:  # the read depends on the bump, which follows this program's work
        _stamp(t_ref, t_slot, arrived, "max")
    if poll == "atomic":
        read = lambda j, zero: pltriton.atomic_add(c_ref, (j,), zero)  # noqa: E731
    else:
        read = lambda j, zero: jnp.sum(  # noqa: E731
            pltriton.load(c_ref.at[pl.ds(j, 1)], volatile=True))
    # the index rides in the carry: the interpreter's discharge of a while loop takes no
    # closed-over constants
    count, _, zero, polls = jax.lax.while_loop(
        lambda c: (c[0] < target) & (c[3] < SPIN_LIMIT),
        lambda c: (read(c[1], c[2]), c[1], c[2], c[3] + 1),
        (jnp.int32(0), i, jnp.int32(0), jnp.int32(0)))
    if poll == "load":  # the acquire (using the spin's count keeps the spin from DCE)
        count = jnp.maximum(count, pltriton.atomic_add(c_ref, (i,), zero))

    @pl.when(count < target)
    def _():
        pltriton.atomic_add(c_ref, (i + 1,), zero + 1)

    if sync:
        pltriton.debug_barrier()
    return count


def _kernel(*refs, ops, n_in, n_bufs, programs, sync, timeline, poll, prefetch):
    """Every op in order: this program's units of it, then the grid barrier (with
    ``prefetch``: the first weight blocks of its first unit of the next op are loaded before
    the barrier, ``first_weights``). With
    ``timeline`` (Triton only) t_ref (1 + 2 n_ops,) gets program 0's start time, then per op
    the last program's arrival at its barrier (an atomic max) and program 0's exit from it."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    ins, outs = refs[:n_in], refs[n_in + 1 + timeline:]  # inputs: + counters (+ times)
    bufs, c_ref = outs[:n_bufs], outs[n_bufs]
    t_ref = outs[n_bufs + 1] if timeline and sync else None  # the interpreter has no timer

    def ref(slot):
        return None if slot is None else (ins if slot[0] == "in" else bufs)[slot[1]]

    pid, bar = pl.program_id(0), c_ref.shape[0] - 2  # then the timeouts
    if t_ref is not None:
        @pl.when(pid == 0)
        def _():
            _stamp(t_ref, 0, pid)

    refs_of = [{name: ref(slot) for name, slot in op.slots} for op in ops]

    def first_unit(op, r):
        """The first weight blocks of this program's first unit of ``op`` (clamped to a
        real unit: a program without one loads and drops them)."""
        v = jnp.minimum(pid, op.n_tiles * op.split - 1)
        j, s = v // op.split, v % op.split
        return first_weights(r["w"], j, s * op.unit.per_split, len(op.unit.spec.shifts),
                             op.unit.bk)

    ahead = None  # the first weights of this program's first unit of the next conv
    for k, op in enumerate(ops):
        r = refs_of[k]
        n_units = op.n_tiles * op.split

        def unit(i, w_first=None, op=op, r=r, n_units=n_units):
            v = pid + i * programs

            @pl.when(v < n_units)
            def _():
                j, s = v // op.split, v % op.split
                if isinstance(op.unit, ConvUnit):
                    conv_unit(j, s, op.unit, r["a"], r["skip"], r["w"], r["b"], r["s"],
                              r["g"], r["f"], r["r"], r["rb"], r["o"], r["p"], c_ref, sync,
                              w_block=j, w_first=w_first)
                else:
                    resample_unit(j, s, op.unit, r["a"], r["w"], r["b"], r["o"], r["p"],
                                  c_ref, sync, w_block=j, w_first=w_first)

        def body(i, carry, unit=unit):
            unit(i)
            return carry

        if ahead is not None:  # peeled (on the GPU most convs have one unit per program:
            unit(0, ahead)     # the loop below is then empty and their code not doubled)
        start, n_iter = int(ahead is not None), -(-n_units // programs)
        if n_iter > start:
            jax.lax.fori_loop(start, n_iter, body, 0)
        # weights do not depend on the previous conv: their first read overlaps the barrier
        last = k + 1 == len(ops)
        ahead = first_unit(ops[k + 1], refs_of[k + 1]) if prefetch and not last else None
        count = _grid_barrier(c_ref, bar, (k + 1) * programs, sync, t_ref, 1 + 2 * k, poll)
        if t_ref is not None:
            @pl.when(pid == 0)
            def _(count=count, k=k):
                _stamp(t_ref, 2 + 2 * k, count)


def _record(packed: dict, unet: ConditionalUnet1D, x: jax.Array, films, programs: int,
            stages: int):
    """Walk the UNet once: (the recorder, the output's (slot, shape) pair, its row layout)."""
    k, dt, groups, widths = unet.kernel_size, unet.dtype, unet.n_groups, unet.block_features()
    film_all, offsets = repacked_inputs(unet, x, films, "apply_persist")
    pad, n, (b, h, _) = k // 2, len(unet.down_dims), x.shape
    step = iter(zip(packed["blocks"], offsets))
    # the units' counters, the barrier's, the barrier timeouts
    counters = jnp.zeros((max(widths) // MIN_DOT + 2,), jnp.int32)
    rec = _Recorder(counters)
    conv = functools.partial(rec.conv, groups=groups, programs=programs, stages=stages, dt=dt)
    film = rec.input(film_all)

    def res_block(a, lay, skip=None):
        blk, film_offset = next(step)
        c1, c2 = blk["c1"], blk["c2"]
        if skip is not None and "res_b" not in c1:
            raise ValueError("apply_persist: a skip connection into an identity-residual block")
        has_res = "res_b" in c1
        hid, p1 = conv(c1, a, lay, res_tap=has_res, film=film, film_offset=film_offset,
                       skip=skip)
        return conv(c2, hid, lay, res=p1 if has_res else a,
                    res_bias=c1["res_b"] if has_res else None)[0]

    def resample(kind, p, a, lay):
        return rec.resample(p, a, lay, kind, programs, stages, dt)

    lay = RowLayout(b, h, pad)
    a, lay = walk_blocks(packed, n, rec.input(flat_input(packed, lay, x, dt)), lay, res_block,
                         resample)
    a, _ = conv(packed["final"], a, lay)
    return rec, a, lay


def persist_ops(packed: dict, unet: ConditionalUnet1D, x: jax.Array, films,
                programs: int = TARGET_PROGRAMS, stages: int = 2) -> list[dict]:
    """The kernel's convs in order (the rows of ``apply_persist(..., timeline=True)``'s
    times): kind ("conv" / "resample"), weight shape (tiles, taps, Cin, cols) and bytes,
    tiles and K splits (units = tiles x splits)."""
    rec = _record(packed, unet, x, films, programs, stages)[0]
    rows = []
    for op in rec.ops:
        w = rec.ins[dict(op.slots)["w"][1]]
        rows.append(dict(kind="conv" if isinstance(op.unit, ConvUnit) else "resample",
                         w_shape=tuple(w.shape), w_bytes=int(w.size * w.dtype.itemsize),
                         tiles=op.n_tiles, splits=op.split))
    return rows


def apply_persist(packed: dict, unet: ConditionalUnet1D, x: jax.Array, films,
                  programs: int = TARGET_PROGRAMS, stages: int = 2,
                  resident: int | None = None, per_sm: int = 2, warps: int = 4,
                  interpret_programs: int = 1, timeline: bool = False,
                  poll: str = "atomic", prefetch: bool = False):
    """x (B, H, Cin) -> (B, H, out_channels) float32, as ``unet.apply(..., films=films)``, on
    ``pack_stream``'s weights. programs, stages: each conv's tiling (as ``apply_stream``);
    resident: programs of the kernel on the GPU (default ``per_sm`` x ``resident_programs()``,
    the SM count; more than can be resident and the barriers time out: NaN outputs) of
    ``warps`` warps each;
    interpret_programs: the programs the kernel assumes in Pallas' interpreter, which runs
    one (tests: 2 makes every barrier time out). Needs ``unet.norm_impl = "pallas"`` and
    power-of-two group sizes. poll: how a barrier's spin reads its counter, "atomic" or
    "load" (``_grid_barrier``). prefetch: each program loads its first unit's first weight
    blocks of the next conv before the barrier (a small conv's unit is often one block: its
    weight read then leaves the critical path).

    timeline: also return int32 (n_convs, 2) nanoseconds since the kernel's start, per conv
    (``persist_ops`` names them): when the last program arrived at its barrier and when
    program 0 left it (GPU only: zeros in the interpreter). A diagnostic: the timer reads and
    an atomic max per program per conv add to the kernel's time."""
    from jax.experimental import pallas as pl

    groups, widths = unet.n_groups, unet.block_features()
    if poll not in POLLS:
        raise ValueError(f"apply_persist: poll={poll!r}: expected one of {POLLS}")
    if unet.norm_impl != "pallas" or not all(is_pow2(c // groups) for c in widths):
        raise ValueError("apply_persist: needs norm_impl='pallas' and power-of-two group "
                         f"sizes (norm_impl={unet.norm_impl!r}, widths {widths}, "
                         f"{groups} groups)")
    resident = resident or per_sm * resident_programs()
    rec, a, lay = _record(packed, unet, x, films, programs, stages)
    counters = rec.counters
    # max() of the arrivals needs a start below every timer value
    times = jnp.full((1 + 2 * len(rec.ops),), jnp.iinfo(jnp.int32).min, jnp.int32)
    extra = (counters, times) if timeline else (counters,)

    n_in, n_bufs = len(rec.ins), len(rec.bufs)
    whole = lambda s: pl.BlockSpec(s.shape, lambda p: (0,) * len(s.shape))  # noqa: E731
    out_shape = (*rec.bufs, *(jax.ShapeDtypeStruct(e.shape, jnp.int32) for e in extra))

    def call(grid, programs_, sync):
        return functools.partial(
            pl.pallas_call, functools.partial(_kernel, ops=tuple(rec.ops), n_in=n_in,
                                              n_bufs=n_bufs, programs=programs_, sync=sync,
                                              timeline=timeline, poll=poll,
                                              prefetch=prefetch),
            grid=(grid,), in_specs=[whole(x_) for x_ in (*rec.ins, *extra)],
            out_specs=[whole(s) for s in out_shape], out_shape=out_shape,
            input_output_aliases={n_in + i: n_bufs + i for i in range(len(extra))})

    @jax.custom_batching.custom_vmap
    def persistent(*arrays):
        return run_pallas(call(resident, resident, True), *arrays, warps=warps, stages=stages,
                          interpret_call=call(1, interpret_programs, False))

    @persistent.def_vmap
    def _(axis_size, in_batched, *arrays):
        # vmapped (the sampler maps over observations): one kernel per element, in turn, as
        # a batched grid would need axis_size x resident programs resident at once
        where = [i for i, batched in enumerate(in_batched) if batched]

        def one(values):
            args = list(arrays)
            for i, v in zip(where, values):
                args[i] = v
            return persistent(*args)

        outs = jax.lax.map(one, [arrays[i] for i in where])
        return outs, tuple(True for _ in outs)

    outs = persistent(*rec.ins, *extra)
    y = project_out(packed, lay, outs[a[0][1]], x.shape[1])
    y = jnp.where(outs[n_bufs][-1] > 0, jnp.nan, y)  # a barrier timed out
    if not timeline:
        return y
    t = outs[-1]  # differences mod 2^32: the timer's low word may wrap during the kernel
    rel = (t[1:].astype(jnp.uint32) - t[0].astype(jnp.uint32)).astype(jnp.int32)
    return y, rel.reshape(-1, 2)
