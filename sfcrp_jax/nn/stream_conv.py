"""Weight-streaming convolutions for the UNet at small batch (``nn/unet1d_stream.py``): one
Pallas kernel per conv computes its shifted taps (and a residual 1x1 conv) straight from the
padded activations and ends with the conv block's epilogue.

Why: at batch 1 a conv is a read of its weights (a 2048 -> 2048, K = 5 conv: 42 MB in bf16
against 16 rows of activations). XLA runs the packed path's GEMM (``nn/unet1d_packed.py``) as
a split-K Triton GEMM, a reduction kernel and a separate epilogue, with a tap tensor T times
the output in between; here each program streams one contiguous slab of pre-tiled weights
(``tile_weights``), sums its taps' products in registers and stores one float32 partial of the
conv output per K split. ``stream_conv``: each program then bumps an atomic counter of its
epilogue unit (a GroupNorm group, or the groups of one output tile; a CTA barrier first, see
``_bump``) and the program that completes the unit adds the unit's partials in a fixed order
(deterministic), applies bias, GroupNorm, Mish, FiLM and the residual and writes the next
conv's input; ``stream_resample`` does the same for the down- / up-sampling convs (bias,
then the resampled rows).
``stream_taps`` + ``stream_epilogue`` (jnp) are the two-step form. ``conv_unit`` /
``resample_unit`` (one (output tile, K split) unit of work) are the kernels' bodies, shared
with the persistent UNet (``nn/unet1d_persist.py``), which runs all of them in one kernel.

Layout ("flat", ``RowLayout``): the activations of B sequences of length L, zero-padded by
p = K // 2 each side, are rows b * (L + 2p) + r of one (R, C) array, with zero slack rows after
the last sequence so that every program reads its rows (a power of two >= 16: Triton's dot) at
each shift, and at stride 2, in bounds. Output row r of a stride-1 conv is sum_k a[r + k] @
W[k]; rows r = b * (L + 2p) + l, l < L, are sequence b's outputs, the others are never read.

The kernels lower for CUDA to Triton (``fused_norm.run_pallas``) and run in Pallas'
interpreter elsewhere (tests). Their float32 dots take jax's matmul precision like XLA's GEMMs:
TF32 by default (``jax_default_matmul_precision=highest`` makes both IEEE).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from sfcrp_jax.nn.conv1d import conv_transpose_padding
from sfcrp_jax.nn.conv_epilogue import film_mul_add, pow2_chunks
from sfcrp_jax.nn.fused_norm import EPS, group_norm_mish_jnp, is_pow2, mish, run_pallas

MIN_DOT = 16  # Triton's smallest dot operand side


def next_pow2(n: int) -> int:
    return 1 << max(n - 1, 0).bit_length()


@dataclasses.dataclass(frozen=True)
class RowLayout:
    """Rows of B padded sequences of length L in the flat layout (see the module doc)."""

    batch: int
    length: int
    pad: int

    @property
    def seq(self) -> int:  # rows per padded sequence
        return self.length + 2 * self.pad

    @property
    def out_rows(self) -> int:  # rows a conv computes (a power of two, >= 16)
        return next_pow2(max(MIN_DOT, self.batch * self.seq - 2 * self.pad))

    @property
    def half_rows(self) -> int:  # rows a stride-2 conv computes (a power of two, >= 16)
        return next_pow2(max(MIN_DOT, self.batch * self.seq // 2 - self.pad))

    @property
    def rows(self) -> int:  # rows of the flat array: every shifted (strided) read in bounds
        return max(self.batch * self.seq, self.out_rows + 2 * self.pad,
                   2 * self.half_rows + 2 * self.pad)

    def to_flat(self, x: jax.Array) -> jax.Array:
        """(B, L, C) -> (rows, C): zero-padded sequences, then zero slack rows."""
        xp = jnp.pad(x, ((0, 0), (self.pad, self.pad), (0, 0))).reshape(-1, x.shape[-1])
        return jnp.pad(xp, ((0, self.rows - xp.shape[0]), (0, 0)))

    def to_padded(self, a: jax.Array) -> jax.Array:
        """(rows, C) -> (B, L + 2p, C)."""
        return a[:self.batch * self.seq].reshape(self.batch, self.seq, a.shape[-1])


@dataclasses.dataclass(frozen=True)
class Tiles:
    """How ``stream_taps`` splits one conv: ``split`` K slices of Cin / split input channels,
    read ``bk`` at a time (a software-pipelined loop of ``stages``), times Cout / bn output
    tiles, one program each; ``warps`` per program."""

    split: int
    bk: int
    warps: int = 4
    stages: int = 2


TARGET_PROGRAMS = 256  # ~2 per SM of an H100 (132 SMs); FCrPConfig.stream_programs


TILE_COLS = 32  # output channels per program unless FCrPConfig.stream_cols says otherwise


def tile_cols(cout: int, cols: int = TILE_COLS) -> int:
    """Output channels per program (the weights' tiling, fixed when they are packed)."""
    if cols < MIN_DOT or not is_pow2(cols):
        raise ValueError(f"tile_cols: cols={cols}, expected a power of two >= {MIN_DOT}")
    return min(cout, cols)


STAGE_BYTES = 32 * 1024  # weights per pipeline stage: 2 stages leave room for 2+ programs/SM


def default_tiles(cin: int, cout: int, taps: int = 5, itemsize: int = 2,
                  programs: int = TARGET_PROGRAMS, bn: int | None = None,
                  stages: int = 2) -> Tiles:
    """A split of Cin giving ~``programs`` programs of ``bn`` output channels (default
    ``tile_cols``; more programs: more weight bytes in flight, more partials for the epilogue
    to add: at most max(8, programs / 32)), >= 16 channels per read, <= STAGE_BYTES of
    weights per stage of a ``stages``-deep software pipeline."""
    if programs < 1:
        raise ValueError(f"default_tiles: programs={programs}, expected >= 1")
    if stages < 1:
        raise ValueError(f"default_tiles: stages={stages}, expected >= 1")
    bn = bn or tile_cols(cout)
    split = min(max(8, programs // 32), max(1, cin // MIN_DOT),
                next_pow2(-(-programs // (cout // bn))))
    fit = 1 << (STAGE_BYTES // (taps * bn * itemsize)).bit_length() - 1
    return Tiles(split=split, bk=max(MIN_DOT, min(64, cin // split, fit)), stages=stages)


def tile_weights(kernels, dtype, bn: int | None = None, cols: int = TILE_COLS) -> jax.Array:
    """Kernels (K_i, Cin, Cout) (a conv's taps, then a residual 1x1 conv) -> (Cout / bn, T,
    Cin', bn) in ``dtype`` (bn: ``tile_cols(Cout, cols)`` unless given): each program's slab
    of weights is contiguous per tap, and so is every (bk, bn) block it reads (tap-major;
    channel-major, each read would be bk runs of bn elements T * bn apart). Cin' = Cin when
    it is a power of two >= 16, else the next one (zero rows: the first block's few input
    channels, which ``unet1d_stream`` pads with zeros too)."""
    w = jnp.concatenate(kernels, axis=0)  # (T, Cin, Cout)
    t, cin, cout = w.shape
    w = jnp.pad(w, ((0, 0), (0, max(MIN_DOT, next_pow2(cin)) - cin), (0, 0)))
    cin = w.shape[1]
    bn = bn or tile_cols(cout, cols)
    if cout % bn:
        raise ValueError(f"tile_weights: {cout} output channels in tiles of {bn}")
    return jnp.transpose(w.reshape(t, cin, cout // bn, bn), (2, 0, 1, 3)).astype(dtype)


@dataclasses.dataclass(frozen=True)
class ConvSpec:
    """Which rows each weight tap reads and which output (slot) it adds to: output row r of
    slot ``slots[t]`` sums a[stride * r + shifts[t]] @ W[t] over the taps t."""

    shifts: tuple
    slots: tuple
    stride: int = 1

    @property
    def n_slots(self) -> int:
        return max(self.slots) + 1

    def rows(self, layout: RowLayout) -> int:
        return layout.out_rows if self.stride == 1 else layout.half_rows


def conv_spec(k: int, res_tap: bool = False) -> ConvSpec:
    """A stride-1 conv of K taps (padding K // 2) in slot 0, then optionally a residual 1x1
    conv of the same input in slot 1."""
    pad = k // 2
    return ConvSpec(tuple(range(k)) + ((pad,) if res_tap else ()),
                    (0,) * k + ((1,) if res_tap else ()))


def down_spec(pad: int) -> ConvSpec:
    """The UNet's down-sampling Conv(3, stride 2, padding 1): out[i] = sum_j x[2i + j - 1]
    W[j], i.e. padded rows 2r + pad - 1 + j (virtual row r = b * seq / 2 + i)."""
    return ConvSpec(tuple(pad - 1 + j for j in range(3)), (0, 0, 0), stride=2)


def up_spec(kt: int, pad: int) -> ConvSpec:
    """The up-sampling ConvTranspose(kt, stride 2, 'SAME'): phase r (slot r) of output
    2i + r sums x[i + d] W[kk] over the taps kk of that phase."""
    lo = conv_transpose_padding(kt, 2, "SAME")[0]
    shifts, slots = [], []
    for kk in range(kt):
        r = (kk - lo) % 2
        shifts.append(pad + (r + kk - lo) // 2)
        slots.append(r)
    return ConvSpec(tuple(shifts), tuple(slots))


def first_weights(w_ref, w_block, s0, taps: int, bk: int) -> tuple:
    """The weight blocks of ``_tap_sums``'s first step (channels [s0, s0 + bk) of each of the
    ``taps`` taps of tile ``w_block``): loaded ahead (``w_first``), their read overlaps
    whatever runs before the step."""
    from jax.experimental import pallas as pl

    return tuple(w_ref[w_block, t, pl.ds(s0, bk), :] for t in range(taps))


def _tap_sums(a_ref, w_ref, s0, spec: ConvSpec, rows, per_split, bk, bn, skip_ref=None,
              w_block=0, w_first=None):
    """Per slot (rows, bn) float32: sum over the taps and input channels [s0, s0 +
    per_split) of a[stride * r + shift] @ W[tap], read bk channels at a time from the
    weights' tile ``w_block`` (w_ref (tiles, T, Cin, bn); 0 for a BlockSpec'd tile;
    ``w_first``: the first step's blocks, ``first_weights``, already loaded). With
    ``skip_ref`` the input is [a, skip] along channels (the UNet's skip connections, never
    concatenated in memory): both are read in bounds and the right one kept."""
    from jax.experimental import pallas as pl

    c1 = a_ref.shape[1]

    def read(r, c0):
        if skip_ref is None:
            return a_ref[r, pl.ds(c0, bk)]
        x = a_ref[r, pl.ds(jnp.minimum(c0, c1 - bk), bk)]
        return jnp.where(c0 < c1, x, skip_ref[r, pl.ds(jnp.maximum(c0 - c1, 0), bk)])

    def body(i, accs, w=None):
        c0 = s0 + i * bk
        accs = list(accs)
        for t, (shift, slot) in enumerate(zip(spec.shifts, spec.slots)):
            r = pl.ds(shift, rows) if spec.stride == 1 else pl.ds(shift, rows, spec.stride)
            wt = w_ref[w_block, t, pl.ds(c0, bk), :] if w is None else w[t]
            accs[slot] += jnp.dot(read(r, c0), wt, preferred_element_type=jnp.float32)
        return tuple(accs)

    accs = tuple(jnp.zeros((rows, bn), jnp.float32) for _ in range(spec.n_slots))
    if w_first is not None:
        accs = body(0, accs, w_first)
    return jax.lax.fori_loop(0 if w_first is None else 1, per_split // bk, body, accs)


def _taps_kernel(a_ref, w_ref, o_ref, *, spec, rows, per_split, bk):
    from jax.experimental import pallas as pl

    accs = _tap_sums(a_ref, w_ref, pl.program_id(1) * per_split, spec, rows, per_split, bk,
                     o_ref.shape[-1])
    for slot, acc in enumerate(accs):
        o_ref[0, :, slot, :] = acc


@dataclasses.dataclass(frozen=True)
class _Plan:
    tiles: Tiles
    per_split: int
    rows: int


def _plan(a, w, layout: RowLayout, spec: ConvSpec, tiles: Tiles | None, who: str,
          programs: int = TARGET_PROGRAMS, read_width: int | None = None,
          stages: int = 2) -> _Plan:
    """Checks, and the tiling: ``tiles``, else ``default_tiles`` for ~``programs`` programs
    (of the weights' tile width) and ``stages`` with reads of at most ``read_width``
    channels (an input next to a skip: no read may straddle the two)."""
    n_tiles, t, cin, bn = w.shape
    if a.shape != (layout.rows, cin):
        raise ValueError(f"{who}: activations {a.shape}, expected {(layout.rows, cin)} "
                         f"for {layout} and the weights' {cin} input channels")
    if t != len(spec.shifts):
        raise ValueError(f"{who}: {t} weight taps for {spec}")
    if max(spec.shifts) > 2 * layout.pad:
        raise ValueError(f"{who}: {spec} reads beyond padding {layout.pad}")
    if tiles is None:
        tiles = default_tiles(cin, n_tiles * bn, t, jnp.dtype(w.dtype).itemsize, programs, bn,
                              stages)
        if read_width is not None:
            tiles = dataclasses.replace(tiles, bk=max(MIN_DOT, min(tiles.bk, read_width)))
    per_split = cin // tiles.split
    if cin % tiles.split or per_split % tiles.bk or not is_pow2(tiles.bk) or tiles.bk < MIN_DOT:
        raise ValueError(f"{who}: {tiles} does not tile {cin} input channels")
    return _Plan(tiles, per_split, spec.rows(layout))


def _parts_shape(plan: _Plan, w, spec: ConvSpec) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct((plan.tiles.split, plan.rows, spec.n_slots,
                                 w.shape[0] * w.shape[-1]), jnp.float32)


def stream_taps(a, w, layout: RowLayout, res_tap: bool = False, tiles: Tiles | None = None,
                spec: ConvSpec | None = None, programs: int = TARGET_PROGRAMS,
                stages: int = 2) -> jax.Array:
    """Partial conv outputs (split, rows, slots, Cout) float32: summed over the first axis,
    [:, :, 0] is sum_k a[r + k] @ W[k] (the conv, no bias) and [:, :, 1] (with ``res_tap``)
    a[r + p] @ W[K], the residual 1x1 conv of the same input; with ``spec`` (a resampling
    conv) its taps and slots instead.

    a (layout.rows, Cin) in the compute dtype; w (Cout / bn, T, Cin, bn) from
    ``tile_weights``; tiles None: ``default_tiles`` for ~``programs`` programs and ``stages``.
    """
    from jax.experimental import pallas as pl

    spec = spec or conv_spec(2 * layout.pad + 1, res_tap)
    plan = _plan(a, w, layout, spec, tiles, "stream_taps", programs, stages=stages)
    _, t, cin, bn = w.shape
    kernel = functools.partial(_taps_kernel, spec=spec, rows=plan.rows,
                               per_split=plan.per_split, bk=plan.tiles.bk)
    call = functools.partial(
        pl.pallas_call, kernel, grid=(w.shape[0], plan.tiles.split),
        out_shape=_parts_shape(plan, w, spec),
        in_specs=[pl.BlockSpec(a.shape, lambda j, s: (0, 0)),
                  pl.BlockSpec((1, t, cin, bn), lambda j, s: (j, 0, 0, 0))],
        out_specs=pl.BlockSpec((1, plan.rows, spec.n_slots, bn), lambda j, s: (s, 0, 0, j)))
    return run_pallas(call, a, w, warps=plan.tiles.warps, stages=plan.tiles.stages)


def _epilogue_jnp(parts, bias, scale, gbias, groups, layout, film, film_offset, res,
                  res_bias, out_dtype):
    b, length, pad, c = layout.batch, layout.length, layout.pad, parts.shape[-1]

    def seqs(p_sum, row0):  # (B, L, C) rows b * seq + row0 + l of a flat (., C) array
        rows = jnp.pad(p_sum, ((0, max(0, b * layout.seq - p_sum.shape[0])), (0, 0)))
        return rows[:b * layout.seq].reshape(b, layout.seq, c)[:, row0:row0 + length]

    total = parts.sum(0)
    y = seqs(total[:, 0], 0) + bias
    mul, add = film_mul_add(film, film_offset, c)
    h = group_norm_mish_jnp(y, scale.reshape(1, c), gbias.reshape(1, c), groups, mul, add)
    if res is not None:
        h = h + (seqs(res.sum(0)[:, 1], 0) if res.ndim == 4
                 else seqs(res, pad).astype(jnp.float32))
    if res_bias is not None:
        h = h + res_bias
    return layout.to_flat(h.astype(out_dtype))


def _epilogue_group(p_ref, b_ref, s_ref, g_ref, f_ref, r_ref, rb_ref, o_ref, *, col0, cg,
                    layout: RowLayout, channels: int, film_offset, res_kind):
    """One group's epilogue, channels [col0, col0 + cg) of every sequence: p_ref holds the
    conv's partials (S, out_rows, slots, C), read past L1 (other programs wrote them); the
    others are whole-array refs (vectors (1, C), film (B, F), res, out (rows, C))."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    pad, length, seq = layout.pad, layout.length, layout.seq
    cols = pl.ds(col0, cg)
    chunks = pow2_chunks(length)
    vec = lambda ref: ref[:, cols]  # noqa: E731  (1, cg)
    for i in range(layout.batch):
        row0 = i * seq
        ys = [jnp.sum(pltriton.load(p_ref.at[:, pl.ds(row0 + st, sz), pl.ds(0, 1), cols],
                                    volatile=True), axis=(0, 2)) + vec(b_ref)
              for st, sz in chunks]
        mean = sum(jnp.sum(y) for y in ys) / (length * cg)
        var = jnp.maximum(sum(jnp.sum(y * y) for y in ys) / (length * cg) - mean * mean, 0.0)
        rstd = jax.lax.rsqrt(var + EPS)
        if f_ref is not None:
            mul = f_ref[pl.ds(i, 1), pl.ds(film_offset + col0, cg)].astype(jnp.float32)
            add = f_ref[pl.ds(i, 1), pl.ds(film_offset + channels + col0, cg)].astype(
                jnp.float32)
        for (st, sz), y in zip(chunks, ys):
            h = mish((y - mean) * rstd * vec(s_ref) + vec(g_ref))
            if f_ref is not None:
                h = h * mul + add
            if res_kind == "act":  # the block input: same rows, shifted by the padding
                h = h + r_ref[pl.ds(row0 + pad + st, sz), cols].astype(jnp.float32)
            elif res_kind == "parts":  # a residual 1x1 conv's partials
                h = h + jnp.sum(r_ref[:, pl.ds(row0 + st, sz), 1, cols], axis=0)
            if rb_ref is not None:
                h = h + vec(rb_ref)
            o_ref[pl.ds(row0 + pad + st, sz), cols] = h.astype(o_ref.dtype)
    _zero_borders(o_ref, layout, cols, cg)


def _zero_borders(o_ref, layout: RowLayout, cols, width: int):
    """Zero every sequence's border rows, then the slack rows, of columns ``cols``."""
    from jax.experimental import pallas as pl

    seq, pad = layout.seq, layout.pad
    zero_rows = [(i * seq + off, pad) for i in range(layout.batch)
                 for off in (0, pad + layout.length)]
    zero_rows.append((layout.batch * seq, layout.rows - layout.batch * seq))
    for start, count in zero_rows:
        for st, sz in pow2_chunks(count):
            o_ref[pl.ds(start + st, sz), cols] = jnp.zeros((sz, width), o_ref.dtype)


def _bump(c_ref, i, sync: bool):
    """Add 1 to the int32 counter c_ref[i] and return its old value: one scalar atomic
    (acq_rel, GPU scope; Triton runs it on one thread and shares the result). Its release
    orders only that thread's writes, so with ``sync`` (Triton) a CTA barrier first brings
    every thread's partial stores under it; the interpreter has no barrier and needs none."""
    from jax.experimental.pallas import triton as pltriton

    if sync:
        pltriton.debug_barrier()
    return pltriton.atomic_add(c_ref, (i,), jnp.int32(1))


def _run_counting(kernel, *args, tiles: Tiles, **call_kw):
    """``pl.pallas_call(kernel, **call_kw)(*args)`` for a kernel that bumps counters
    (``_bump``): with the CTA barrier for Triton, without it in the interpreter."""
    from jax.experimental import pallas as pl

    call = lambda sync: functools.partial(  # noqa: E731
        pl.pallas_call, functools.partial(kernel, sync=sync), **call_kw)
    return run_pallas(call(True), *args, warps=tiles.warps, stages=tiles.stages,
                      interpret_call=call(False))


@dataclasses.dataclass(frozen=True)
class ConvUnit:
    """The static side of one conv block's (output tile, K split) unit of work: its taps
    (``spec``, ``rows``, ``per_split`` input channels read ``bk`` at a time) and its
    epilogue (``groups_per_unit`` GroupNorm groups of ``cg`` channels per counter, completed
    by ``target`` bumps; film_offset None: no FiLM; res_kind None | "act" | "parts")."""

    spec: ConvSpec
    rows: int
    per_split: int
    bk: int
    groups_per_unit: int
    cg: int
    target: int
    layout: RowLayout
    channels: int
    film_offset: int | None
    res_kind: str | None


def conv_unit(j, s, u: ConvUnit, a_ref, skip_ref, w_ref, b_ref, s_ref, g_ref, f_ref, r_ref,
              rb_ref, o_ref, p_ref, c_ref, sync: bool, w_block=0, w_first=None):
    """Output tile j, K split s of a conv block: its taps, stored as a partial (p_ref); the
    program that completes an epilogue unit (a group, or the groups of one tile) then runs
    its epilogue into o_ref and re-zeroes the unit's counter. w_ref: weights (tiles, T, Cin,
    bn), tile j at ``w_block`` (0: a BlockSpec'd tile; j: all of them); w_first: the first
    step's weights, loaded ahead (``first_weights``), or None; refs that a block lacks are
    None."""
    from jax.experimental import pallas as pl

    bn = w_ref.shape[-1]
    accs = _tap_sums(a_ref, w_ref, s * u.per_split, u.spec, u.rows, u.per_split, u.bk, bn,
                     skip_ref, w_block, w_first)
    for slot, acc in enumerate(accs):
        p_ref[s, :, slot, pl.ds(j * bn, bn)] = acc
    unit = j * bn // (u.groups_per_unit * u.cg)
    done = _bump(c_ref, unit, sync)  # this program's partials reach whoever counts last

    @pl.when(done == u.target - 1)
    def _():
        for gi in range(u.groups_per_unit):
            _epilogue_group(p_ref, b_ref, s_ref, g_ref, f_ref, r_ref, rb_ref, o_ref,
                            col0=(unit * u.groups_per_unit + gi) * u.cg, cg=u.cg,
                            layout=u.layout, channels=u.channels, film_offset=u.film_offset,
                            res_kind=u.res_kind)
        c_ref[pl.ds(unit, 1)] = jnp.zeros((1,), jnp.int32)  # ready for the next conv


def _conv_kernel(*refs, unit: ConvUnit, res_bias, skip, sync):
    """``conv_unit`` of this program's (tile, split)."""
    from jax.experimental import pallas as pl

    refs = list(refs)
    skip_ref = refs.pop(1) if skip else None
    a_ref, w_ref, b_ref, s_ref, g_ref = refs[:5]
    f_ref = refs.pop(5) if unit.film_offset is not None else None
    r_ref = refs.pop(5) if unit.res_kind is not None else None
    rb_ref = refs.pop(5) if res_bias else None
    _, o_ref, p_ref, c_ref = refs[5:]  # counters in (aliased to c_ref), out, partials
    conv_unit(pl.program_id(0), pl.program_id(1), unit, a_ref, skip_ref, w_ref, b_ref, s_ref,
              g_ref, f_ref, r_ref, rb_ref, o_ref, p_ref, c_ref, sync)


def conv_unit_plan(a, w, layout: RowLayout, groups: int, counters, film=None,
                   film_offset: int = 0, res=None, res_tap: bool = False,
                   tiles: Tiles | None = None, skip=None, programs: int = TARGET_PROGRAMS,
                   stages: int = 2, who: str = "stream_conv") -> tuple[_Plan, ConvUnit]:
    """Checks and the static plan of a conv block (``stream_conv``'s arguments)."""
    spec = conv_spec(2 * layout.pad + 1, res_tap)
    whole_in = a if skip is None else jax.ShapeDtypeStruct(
        (a.shape[0], a.shape[1] + skip.shape[1]), a.dtype)
    plan = _plan(whole_in, w, layout, spec, tiles, who, programs,
                 None if skip is None else a.shape[1], stages)
    if skip is not None and (skip.shape[0] != a.shape[0] or a.shape[1] % plan.tiles.bk):
        raise ValueError(f"{who}: skip {skip.shape} next to activations {a.shape} "
                         f"read {plan.tiles.bk} channels at a time")
    n_tiles, t, cin, bn = w.shape
    c = n_tiles * bn
    _check_epilogue(who, c, groups, film, film_offset)
    cg = c // groups
    if not is_pow2(cg):
        raise ValueError(f"{who}: group size {cg} is not a power of two")
    unit = max(bn, cg)
    if counters.shape[0] < c // unit:
        raise ValueError(f"{who}: {counters.shape[0]} counters < {c // unit} units")
    return plan, ConvUnit(
        spec=spec, rows=plan.rows, per_split=plan.per_split, bk=plan.tiles.bk,
        groups_per_unit=unit // cg, cg=cg, target=plan.tiles.split * (unit // bn),
        layout=layout, channels=c, film_offset=None if film is None else film_offset,
        res_kind=None if res is None else ("parts" if res.ndim == 4 else "act"))


def _whole(x):
    """The BlockSpec giving every program the whole array (the kernels index it themselves)."""
    from jax.experimental import pallas as pl

    return pl.BlockSpec(x.shape, lambda j, s: (0,) * x.ndim)


def _check_epilogue(who, c, groups, film, film_offset):
    if c % groups:
        raise ValueError(f"{who}: {c} channels not divisible by {groups} groups")
    if film is not None and film.shape[1] < film_offset + 2 * c:
        raise ValueError(f"{who}: FiLM width {film.shape[1]} < offset {film_offset} + 2 x "
                         f"{c} channels")


def stream_epilogue(parts, bias, scale, gbias, groups: int, layout: RowLayout, film=None,
                    film_offset: int = 0, res=None, res_bias=None,
                    out_dtype=jnp.float32) -> jax.Array:
    """The next conv's input (layout.rows, C) in ``out_dtype`` from ``stream_taps``'
    partials, in jnp (XLA fuses it): sequence rows mish(GroupNorm(conv + bias)) * mul + add
    + residual, zero border and slack rows. ``stream_conv`` does the same inside its kernel.

    parts (S, out_rows, slots, C) float32 (the conv is slot 0); bias, scale, gbias (C,)
    float32; film (B, F) or None: several blocks' FiLM projections side by side, this
    block's mul = film[:, film_offset:+C], add the next C columns; res None, the block input
    (layout.rows, C) (identity residual) or another conv's partials (slot 1: its residual 1x1
    conv); res_bias (C,) or None.
    """
    _check_epilogue("stream_epilogue", parts.shape[-1], groups, film, film_offset)
    return _epilogue_jnp(parts, bias, scale, gbias, groups, layout, film, film_offset, res,
                         res_bias, out_dtype)


def counters_for(channels: int) -> jax.Array:
    """The zeroed int32 counters ``stream_conv`` needs for convs of up to ``channels``
    outputs (thread the ones it returns through the next convs: it leaves them zeroed)."""
    return jnp.zeros((channels // MIN_DOT,), jnp.int32)


def stream_conv(a, w, bias, scale, gbias, groups: int, layout: RowLayout, counters,
                film=None, film_offset: int = 0, res=None, res_bias=None,
                res_tap: bool = False, out_dtype=jnp.float32, tiles: Tiles | None = None,
                skip=None, programs: int = TARGET_PROGRAMS, stages: int = 2):
    """One conv block in one kernel: ``stream_taps`` then ``stream_epilogue``. Every program
    stores its partial and bumps the counter of its epilogue unit (a GroupNorm group, or the
    groups of one output tile); the program that completes a unit runs its epilogue from all
    the unit's partials and re-zeroes the counter. Needs a power-of-two C / groups.

    Returns (out (layout.rows, C) in ``out_dtype``, the partials (S, out_rows, 1 + res_tap,
    C) float32 (slot 1: the residual 1x1 conv, for the block's second conv), counters).
    Arguments as ``stream_taps`` and ``stream_epilogue``; counters from ``counters_for``;
    skip (layout.rows, C2) or None: the input is [a, skip] along channels.
    """
    from jax.experimental import pallas as pl

    plan, unit = conv_unit_plan(a, w, layout, groups, counters, film, film_offset, res,
                                res_tap, tiles, skip, programs, stages)
    n_tiles, t, cin, bn = w.shape
    c = n_tiles * bn
    vecs = [v.reshape(1, c) for v in (bias, scale, gbias)]
    args = [a] + ([skip] if skip is not None else []) + [w, *vecs]
    args += [x for x in (film, res) if x is not None]
    args += [res_bias.reshape(1, c)] if res_bias is not None else []
    w_spec = pl.BlockSpec((1, t, cin, bn), lambda j, s: (j, 0, 0, 0))
    specs = [w_spec if x is w else _whole(x) for x in args] + [_whole(counters)]
    parts = _parts_shape(plan, w, unit.spec)
    out = jax.ShapeDtypeStruct((layout.rows, c), out_dtype)
    kernel = functools.partial(_conv_kernel, unit=unit, res_bias=res_bias is not None,
                               skip=skip is not None)
    return _run_counting(
        kernel, *args, counters, tiles=plan.tiles, grid=(n_tiles, plan.tiles.split),
        in_specs=specs, out_shape=(out, parts, jax.ShapeDtypeStruct(counters.shape, jnp.int32)),
        out_specs=[_whole(out), _whole(parts), _whole(counters)],
        input_output_aliases={len(args): 2})


RESAMPLE = ("down", "up")


def resampled(layout: RowLayout, kind: str) -> RowLayout:
    """The layout after the down- (L / 2) or up-sampling (2 L) conv."""
    if kind not in RESAMPLE:
        raise ValueError(f"resample kind {kind!r}: expected one of {RESAMPLE}")
    length = layout.length // 2 if kind == "down" else 2 * layout.length
    return RowLayout(layout.batch, length, layout.pad)


def _moves(kind: str, src: RowLayout, dst: RowLayout):
    """(slot, first virtual row, rows, first output row, output row stride) of every
    sequence's outputs: the down conv's virtual row b * seq / 2 + i is output i; the up
    conv's phase r of virtual row b * seq + i is output 2 i + r."""
    out = []
    for b in range(src.batch):
        d0 = b * dst.seq + dst.pad
        if kind == "down":
            out += [(0, b * src.seq // 2 + st, sz, d0 + st, 1)
                    for st, sz in pow2_chunks(src.length // 2)]
        else:
            out += [(r, b * src.seq + st, sz, d0 + 2 * st + r, 2)
                    for r in range(2) for st, sz in pow2_chunks(src.length)]
    return out


@dataclasses.dataclass(frozen=True)
class ResampleUnit:
    """The static side of one down- / up-sampling conv's (output tile, K split) unit:
    taps as ``ConvUnit``; ``target`` = K splits per tile; ``moves`` (``_moves``) and the
    destination layout ``dst``."""

    spec: ConvSpec
    rows: int
    per_split: int
    bk: int
    target: int
    moves: tuple
    dst: RowLayout


def resample_unit(j, s, u: ResampleUnit, a_ref, w_ref, b_ref, o_ref, p_ref, c_ref,
                  sync: bool, w_block=0, w_first=None):
    """Output tile j, K split s of a resampling conv: its taps as a partial; the tile's last
    split adds the tile's partials and the bias and writes the new layout (w_ref, w_block,
    w_first as ``conv_unit``)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    bn = w_ref.shape[-1]
    accs = _tap_sums(a_ref, w_ref, s * u.per_split, u.spec, u.rows, u.per_split, u.bk, bn,
                     w_block=w_block, w_first=w_first)
    for slot, acc in enumerate(accs):
        p_ref[s, :, slot, pl.ds(j * bn, bn)] = acc
    done = _bump(c_ref, j, sync)

    @pl.when(done == u.target - 1)  # this tile's last K split: bias, then the new layout
    def _():
        cols = pl.ds(j * bn, bn)
        for slot, v0, sz, d0, stride in u.moves:
            y = jnp.sum(pltriton.load(p_ref.at[:, pl.ds(v0, sz), pl.ds(slot, 1), cols],
                                      volatile=True), axis=(0, 2)) + b_ref[:, cols]
            r = pl.ds(d0, sz) if stride == 1 else pl.ds(d0, sz, stride)
            o_ref[r, cols] = y.astype(o_ref.dtype)
        _zero_borders(o_ref, u.dst, cols, bn)
        c_ref[pl.ds(j, 1)] = jnp.zeros((1,), jnp.int32)


def _resample_kernel(a_ref, w_ref, b_ref, _, o_ref, p_ref, c_ref, *, unit: ResampleUnit,
                     sync):
    from jax.experimental import pallas as pl

    resample_unit(pl.program_id(0), pl.program_id(1), unit, a_ref, w_ref, b_ref, o_ref, p_ref,
                  c_ref, sync)


def resample_unit_plan(a, w, layout: RowLayout, kind: str, counters,
                       tiles: Tiles | None = None, programs: int = TARGET_PROGRAMS,
                       stages: int = 2, who: str = "stream_resample"
                       ) -> tuple[_Plan, ResampleUnit]:
    """Checks and the static plan of a resampling conv (``stream_resample``'s arguments)."""
    dst = resampled(layout, kind)
    n_tiles = w.shape[0]
    spec = resample_spec(kind, w.shape[1], layout.pad)
    plan = _plan(a, w, layout, spec, tiles, who, programs, stages=stages)
    if counters.shape[0] < n_tiles:
        raise ValueError(f"{who}: {counters.shape[0]} counters < {n_tiles} tiles")
    return plan, ResampleUnit(spec=spec, rows=plan.rows, per_split=plan.per_split,
                              bk=plan.tiles.bk, target=plan.tiles.split,
                              moves=tuple(_moves(kind, layout, dst)), dst=dst)


def resample_spec(kind: str, taps: int, pad: int) -> ConvSpec:
    """The ConvSpec of the down- (``down_spec``) or up-sampling (``up_spec``) conv."""
    return down_spec(pad) if kind == "down" else up_spec(taps, pad)


def resample_epilogue(parts, bias, layout: RowLayout, kind: str,
                      out_dtype=jnp.float32) -> jax.Array:
    """jnp: the resampled sequences (resampled(layout, kind).rows, C) from ``stream_taps``'
    partials of a down (``down_spec``) or up (``up_spec``) conv, + bias."""
    dst = resampled(layout, kind)
    b, c, total = layout.batch, parts.shape[-1], parts.sum(0)
    rows = jnp.pad(total, ((0, max(0, b * layout.seq - total.shape[0])), (0, 0), (0, 0)))
    if kind == "down":
        y = rows[:b * layout.seq // 2, 0].reshape(b, layout.seq // 2, c)[:, :dst.length]
    else:
        y = rows[:b * layout.seq].reshape(b, layout.seq, -1, c)[:, :layout.length, :2]
        y = y.reshape(b, dst.length, c)
    return dst.to_flat((y + bias).astype(out_dtype))


def stream_resample(a, w, bias, layout: RowLayout, kind: str, counters,
                    out_dtype=jnp.float32, tiles: Tiles | None = None,
                    programs: int = TARGET_PROGRAMS, stages: int = 2):
    """The UNet's down- (Conv(3, stride 2)) or up-sampling (ConvTranspose(kt, stride 2))
    conv in one kernel: taps as ``stream_taps`` with ``down_spec`` / ``up_spec``, then the
    program completing an output tile adds the bias and writes the resampled layout.
    a (layout.rows, Cin), w from ``tile_weights`` of the (taps, Cin, Cout) kernel, bias (C,)
    float32. Returns (out (resampled(layout, kind).rows, C) in ``out_dtype``, counters)."""
    from jax.experimental import pallas as pl

    plan, unit = resample_unit_plan(a, w, layout, kind, counters, tiles, programs, stages)
    n_tiles, t, cin, bn = w.shape
    c = n_tiles * bn
    bias = bias.reshape(1, c)
    out = jax.ShapeDtypeStruct((unit.dst.rows, c), out_dtype)
    parts = _parts_shape(plan, w, unit.spec)
    kernel = functools.partial(_resample_kernel, unit=unit)
    out, _, counters = _run_counting(
        kernel, a, w, bias, counters, tiles=plan.tiles, grid=(n_tiles, plan.tiles.split),
        in_specs=[_whole(a), pl.BlockSpec((1, t, cin, bn), lambda j, s: (j, 0, 0, 0)),
                  _whole(bias), _whole(counters)],
        out_shape=(out, parts, jax.ShapeDtypeStruct(counters.shape, jnp.int32)),
        out_specs=[_whole(out), _whole(parts), _whole(counters)], input_output_aliases={3: 2})
    return out, counters
