"""The weight-streaming conv path (``nn/stream_conv.py``, ``nn/unet1d_stream.py``): numpy
references for the taps kernel and its epilogue, the flax UNet, the CUDA lowering (the sampler:
``test_unet_packed.py``).
Off the GPU the Pallas kernels run in Pallas' interpreter."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lowering import TRITON, lowered_text, triton_kernels

from sfcrp_jax.nn.stream_conv import (STAGE_BYTES, RowLayout, Tiles, counters_for,
                                      default_tiles, down_spec, resample_epilogue, resample_spec,
                                      resampled, stream_conv, stream_epilogue, stream_resample,
                                      stream_taps, tile_cols, tile_weights)
from sfcrp_jax.nn.unet1d_packed import _taps, down_conv, up_conv
from sfcrp_jax.nn.unet1d_stream import apply_stream, pack_stream
from test_fcrp import random_params
from test_unet_packed import _unet, flax_reference, lowered_unet, numpy_epilogue


def test_row_layout_reads_every_shift_in_bounds():
    for b, length, pad in [(1, 16, 2), (1, 4, 2), (2, 12, 2), (3, 48, 1)]:
        lay = RowLayout(b, length, pad)
        rows = lay.out_rows
        assert rows >= 16 and rows & (rows - 1) == 0
        assert rows >= b * lay.seq - 2 * pad and lay.rows >= rows + 2 * pad
        x = np.random.default_rng(b).normal(size=(b, length, 3)).astype(np.float32)
        flat = np.asarray(lay.to_flat(jnp.asarray(x)))
        assert flat.shape == (lay.rows, 3) and not flat[b * lay.seq:].any()
        np.testing.assert_array_equal(np.asarray(lay.to_padded(flat))[:, pad:pad + length], x)


def test_default_tiles_fill_the_gpu_within_the_stage_budget():
    for cin, cout, taps in [(512, 512, 5), (1024, 2048, 6), (2048, 2048, 5), (4096, 1024, 6)]:
        bn = tile_cols(cout)
        for itemsize in (2, 4):
            tl = default_tiles(cin, cout, taps, itemsize)
            assert 128 <= tl.split * cout // bn <= 512  # ~2 programs per H100 SM
            assert cin % (tl.split * tl.bk) == 0 and tl.bk >= 16
            assert tl.bk * taps * bn * itemsize <= STAGE_BYTES and tl.split <= 8
    assert default_tiles(16, 512, 6).split == 1  # the first block's few input channels
    for programs in (512, 1024):  # FCrPConfig.stream_programs: more K splits, more partials
        tl = default_tiles(2048, 2048, 5, 2, programs)
        assert tl.split * 2048 // 32 == programs and tl.split <= programs // 32
        assert 2048 % (tl.split * tl.bk) == 0
    assert default_tiles(2048, 2048, 5, 2, 1).split == 1
    with pytest.raises(ValueError, match="programs=0, expected >= 1"):
        default_tiles(512, 512, 5, 2, 0)
    # FCrPConfig.stream_cols / stream_stages: wider tiles, fewer of them, same stage budget
    tl = default_tiles(2048, 2048, 5, 2, 256, bn=64, stages=3)
    assert tl.stages == 3 and tl.split * 2048 // 64 == 256 and tl.bk * 5 * 64 * 2 <= STAGE_BYTES
    assert tile_cols(2048, 64) == 64 and tile_cols(32, 64) == 32
    with pytest.raises(ValueError, match="stages=0, expected >= 1"):
        default_tiles(512, 512, 5, 2, 256, stages=0)
    with pytest.raises(ValueError, match="cols=48, expected a power of two >= 16"):
        tile_cols(512, 48)


@pytest.mark.parametrize("b,length,res_tap,tiles", [
    (1, 4, True, None), (2, 6, False, Tiles(split=2, bk=16)), (1, 16, True, Tiles(1, 32))])
def test_stream_taps_is_the_shifted_tap_sum(b, length, res_tap, tiles):
    r = np.random.default_rng(length)
    cin, cout, k = 32, 64, 5
    lay = RowLayout(b, length, k // 2)
    x = r.normal(size=(b, length, cin)).astype(np.float32)
    kernels = r.normal(size=(k + res_tap, cin, cout)).astype(np.float32)
    a = lay.to_flat(jnp.asarray(x))
    w = tile_weights([jnp.asarray(kernels)], jnp.float32, bn=16)
    assert w.shape == (cout // 16, k + res_tap, cin, 16)
    parts = np.asarray(jax.jit(lambda a_, w_: stream_taps(a_, w_, lay, res_tap, tiles))(a, w))
    split = (tiles or default_tiles(cin, cout, k + res_tap, 4)).split
    assert parts.shape == (split, lay.out_rows, 1 + res_tap, cout)
    total = parts.sum(0)
    xp = np.pad(x, ((0, 0), (2, 2), (0, 0)))
    for i in range(b):  # sequence i's outputs are rows i * seq + l
        rows = total[i * lay.seq:i * lay.seq + length]
        want = sum(xp[i, j:j + length] @ kernels[j] for j in range(k))
        np.testing.assert_allclose(rows[:, 0], want, rtol=1e-4, atol=1e-4)
        if res_tap:
            np.testing.assert_allclose(rows[:, 1], x[i] @ kernels[k], rtol=1e-4, atol=1e-4)
    if split > 1:  # each partial holds only its own K slice's products
        np.testing.assert_allclose(parts[0, :length, 0], sum(
            xp[0, j:j + length, :cin // split] @ kernels[j, :cin // split] for j in range(k)),
            rtol=1e-4, atol=1e-4)


def _epilogue_case(res, b=2, length=6, c=32, groups=4, split=2, seed=3):
    """Random partials, vectors, FiLM and residual of one conv block, and the numpy result
    (through the packed path's reference: the conv as one tap at rows l)."""
    r = np.random.default_rng(seed)
    pad = 2
    lay = RowLayout(b, length, pad)
    parts = r.normal(0.5, 2.0, (split, lay.out_rows, 2, c)).astype(np.float32)
    vecs = [r.normal(m, sd, c).astype(np.float32) for m, sd in [(0, 1), (1, .3), (0, .3)]]
    mul, add = r.normal(1, .5, (b, c)), r.normal(0, 1, (b, c))
    film = np.concatenate([r.normal(size=(b, 8)), mul, add], 1).astype(np.float32)
    act = np.asarray(lay.to_flat(jnp.asarray(r.normal(size=(b, length, c)), jnp.float32)))
    res_arr = {"parts": parts, "act": act, None: None}[res]
    res_bias = r.normal(size=c).astype(np.float32) if res == "parts" else None
    total = parts.sum(0)  # out_rows (16) < b * seq (20): the last border rows are not computed
    total = np.pad(total, ((0, b * lay.seq - len(total)), (0, 0), (0, 0)))
    total = total.reshape(b, lay.seq, 2, c)
    ref_res = {"parts": np.pad(total[:, :, 1:], ((0, 0), (pad, 0), (0, 0), (0, 0)))[:, :lay.seq],
               "act": lay.to_padded(act)[:, :, None], None: None}[res]
    want = numpy_epilogue(total[:, :, :1], 1, *vecs, groups, pad, mul, add, ref_res, 0,
                          0.0 if res_bias is None else res_bias)
    return lay, parts, vecs, film, res_arr, res_bias, want


@pytest.mark.parametrize("res", ["parts", "act", None])
def test_stream_epilogue_matches_numpy(res):
    lay, parts, vecs, film, res_arr, res_bias, want = _epilogue_case(res)
    got = np.asarray(jax.jit(lambda *a: stream_epilogue(
        *a[:4], 4, lay, film=a[4], film_offset=8, res=a[5], res_bias=a[6]))(
        parts, *vecs, film, res_arr, res_bias))
    assert got.shape == (lay.rows, 32)
    np.testing.assert_allclose(np.asarray(lay.to_padded(got)), want, rtol=3e-5, atol=3e-5)
    assert not got[2 * lay.seq:].any()  # the slack rows stay zero


@pytest.mark.parametrize("res,groups,bn", [("act", 4, 16), ("parts", 8, 16), (None, 1, 16)])
def test_stream_conv_is_taps_then_epilogue(res, groups, bn):
    """One kernel: the taps, then the epilogue run by whichever program completes a unit
    (groups of 8 channels < the 16-channel tiles; 4 groups of 8 = one unit per group; one
    group over 2 tiles). Same result as stream_taps + stream_epilogue; counters re-zeroed."""
    r = np.random.default_rng(groups)
    b, length, cin, c = 1, 8, 32, 32
    lay = RowLayout(b, length, 2)
    a = lay.to_flat(jnp.asarray(r.normal(size=(b, length, cin)), jnp.float32))
    w = tile_weights([jnp.asarray(r.normal(size=(6, cin, c)), jnp.float32)], jnp.float32, bn)
    vecs = [jnp.asarray(r.normal(m, .3, c), jnp.float32) for m in (0, 1, 0)]
    film = jnp.asarray(r.normal(size=(b, 2 * c + 4)), jnp.float32)
    tiles = Tiles(split=2, bk=16)
    res_p = stream_taps(a, w, lay, True, tiles)
    res_arr = {"parts": res_p, "act": a, None: None}[res]
    res_bias = vecs[0] if res == "parts" else None
    kw = dict(film=film, film_offset=4, res=res_arr, res_bias=res_bias)
    want = stream_epilogue(res_p, *vecs, groups, lay, **kw)
    out, parts, cnt = jax.jit(lambda a_, w_, cn: stream_conv(
        a_, w_, *vecs, groups, lay, cn, res_tap=True, tiles=tiles, **kw))(
        a, w, counters_for(c))
    np.testing.assert_allclose(np.asarray(out), np.asarray(want), rtol=3e-5, atol=3e-5)
    np.testing.assert_allclose(np.asarray(parts), np.asarray(res_p), rtol=1e-6, atol=1e-5)
    assert cnt.shape == (2,) and not np.asarray(cnt).any()


def test_stream_conv_reads_a_skip_connection_next_to_its_input():
    r = np.random.default_rng(9)
    lay = RowLayout(1, 4, 2)
    a, skip = (lay.to_flat(jnp.asarray(r.normal(size=(1, 4, 32)), jnp.float32))
               for _ in range(2))
    w = tile_weights([jnp.asarray(r.normal(size=(6, 64, 16)), jnp.float32)], jnp.float32)
    vecs = [jnp.asarray(r.normal(m, .3, 16), jnp.float32) for m in (0, 1, 0)]
    tiles = Tiles(split=4, bk=16)  # splits 0-1 read a, 2-3 read skip
    run = jax.jit(lambda *x, **kw: stream_conv(*x, *vecs, 2, lay, counters_for(16),
                                               res_tap=True, tiles=tiles, **kw))
    want = run(jnp.concatenate([a, skip], -1), w)
    got = run(a, w, skip=skip)
    for g, wnt in zip(got[:2], want[:2]):
        np.testing.assert_allclose(np.asarray(g), np.asarray(wnt), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind,taps", [("down", 3), ("up", 4)])
def test_resampling_convs_are_the_packed_paths(kind, taps):
    """Down (stride-2 reads) and up (phases stored interleaved) against the packed path's
    XLA versions, in the taps + jnp and the one-kernel forms, two sequences."""
    r = np.random.default_rng(taps)
    b, length, pad, cin, c = 2, 8, 2, 32, 32
    lay = RowLayout(b, length, pad)
    x = jnp.asarray(r.normal(size=(b, length, cin)), jnp.float32)
    kernel = jnp.asarray(r.normal(size=(taps, cin, c)), jnp.float32)
    bias = jnp.asarray(r.normal(size=c), jnp.float32)
    xp = jnp.pad(x, ((0, 0), (pad, pad), (0, 0)))
    conv = down_conv if kind == "down" else up_conv
    want = conv(dict(w=_taps(kernel, dtype=jnp.float32), b=bias), xp, pad, jnp.float32)
    dst = resampled(lay, kind)
    w = tile_weights([kernel], jnp.float32, bn=16)
    spec = resample_spec(kind, taps, pad)
    tiles = Tiles(split=2, bk=16)
    two = resample_epilogue(stream_taps(lay.to_flat(x), w, lay, tiles=tiles, spec=spec), bias,
                            lay, kind)
    one, cnt = jax.jit(lambda a_, w_, cn: stream_resample(a_, w_, bias, lay, kind, cn,
                                                          tiles=tiles))(
        lay.to_flat(x), w, counters_for(c))
    for got in (two, one):
        assert got.shape == (dst.rows, c)
        np.testing.assert_allclose(np.asarray(dst.to_padded(got)), np.asarray(want),
                                   rtol=1e-4, atol=1e-4)
        assert not np.asarray(got)[b * dst.seq:].any()
    assert not np.asarray(cnt).any()


@pytest.mark.parametrize("norm_impl,dims,horizon,b", [
    ("pallas", (16, 32), 12, 2), ("xla", (16, 32, 64), 16, 1)])
def test_stream_unet_is_the_flax_unet(norm_impl, dims, horizon, b):
    u = _unet(dims, norm_impl)
    r = np.random.default_rng(horizon)
    x = jnp.asarray(r.normal(size=(b, horizon, 5)), jnp.float32)
    t, g = jnp.array([3, 50][:b]), jnp.asarray(r.normal(size=(b, 12)), jnp.float32)
    params = random_params(u, x, t, g, seed=len(dims))
    films, want = flax_reference(u, params, x, t, g)
    packed = pack_stream(params, u)
    # the first block's 5 input channels padded to 16 zero rows; 5 taps + the residual conv
    assert packed["blocks"][0]["c1"]["w"].shape == (1, 6, 16, 16)
    got = jax.jit(lambda pk, x_, f: apply_stream(pk, u, x_, f))(packed, x, films)
    assert got.shape == (b, horizon, 4)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5, atol=2e-5)
    if norm_impl == "pallas":  # another tiling, all in one run (each run interprets every
        # kernel: ~20 s): no K split (one program per output tile), 32-channel tiles (two
        # groups each at dims (16, 32)), 3 pipeline stages
        wide = pack_stream(params, u, cols=32)
        assert wide["blocks"][2]["c2"]["w"].shape == (1, 5, 32, 32)  # 32 -> 32: one tile
        got = jax.jit(lambda pk, x_, f: apply_stream(pk, u, x_, f, programs=1, stages=3))(
            wide, x, films)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5, atol=2e-5)


def test_lowered_for_cuda_one_triton_kernel_per_conv_block():
    u, cuda, cpu = lowered_unet(pack_stream, apply_stream)
    conv_blocks = 2 * len(u.block_features()) + 1
    # one kernel per conv block (taps + epilogue) and per down- and up-sampling conv
    assert cuda.count(f"custom_call @{TRITON}") == conv_blocks + 2 * (len(u.down_dims) - 1)
    assert cuda.count("stablehlo.dot_general") == 1  # the output projection
    assert TRITON not in cpu


def test_counter_bump_is_a_barrier_then_one_scalar_atomic_on_triton():
    """The release of a program's counter bump must cover all its threads' partial stores:
    a CTA barrier right before one scalar acq_rel atomic (Triton shares its result)."""
    lay = RowLayout(1, 16, 2)
    a = jax.ShapeDtypeStruct((lay.rows, 32), jnp.bfloat16)
    w = jax.ShapeDtypeStruct((2, 5, 32, 32), jnp.bfloat16)
    v = jax.ShapeDtypeStruct((64,), jnp.float32)
    conv = lambda a_, w_, b, s, g: stream_conv(a_, w_, b, s, g, 8, lay,  # noqa: E731
                                               counters_for(64))
    down = lambda a_, w_, b: stream_resample(a_, w_, b, lay, "down",  # noqa: E731
                                             counters_for(64))[0]
    wd = jax.ShapeDtypeStruct((2, 3, 32, 32), jnp.bfloat16)
    kernels = (triton_kernels(lowered_text(conv, a, w, v, v, v, platform="cuda"))
               + triton_kernels(lowered_text(down, a, wd, v, platform="cuda")))
    assert len(kernels) == 2
    for text in kernels:
        ops = [line.strip() for line in text.splitlines()]
        atomics = [i for i, op in enumerate(ops) if "tt.atomic_rmw" in op]
        assert len(atomics) == 1
        assert "add, acq_rel, gpu," in ops[atomics[0]]
        assert ops[atomics[0]].endswith("(!tt.ptr<i32>, i32) -> i32")  # scalar, not tensor
        barrier = max(i for i, op in enumerate(ops[:atomics[0]]) if op == "gpu.barrier")
        between = ops[barrier + 1:atomics[0]]  # only the counter's address
        assert all("arith." in op or "tt.addptr" in op for op in between), between


def test_bad_inputs_are_clear_errors():
    lay = RowLayout(1, 8, 2)
    n = lay.rows  # 36: the down conv's 16 rows read 2 r + 3
    w = jnp.zeros((2, 5, 32, 16))
    with pytest.raises(ValueError, match=r"activations \(36, 16\), expected \(36, 32\)"):
        stream_taps(jnp.zeros((n, 16)), w, lay)
    with pytest.raises(ValueError, match="5 weight taps for ConvSpec"):
        stream_taps(jnp.zeros((RowLayout(1, 8, 1).rows, 32)), w, RowLayout(1, 8, 1))
    with pytest.raises(ValueError, match="does not tile 32 input channels"):
        stream_taps(jnp.zeros((n, 32)), w, lay, tiles=Tiles(split=4, bk=16))
    with pytest.raises(ValueError, match="reads beyond padding 2"):
        stream_taps(jnp.zeros((n, 32)), jnp.zeros((2, 3, 32, 16)), lay,
                    spec=down_spec(4))
    with pytest.raises(ValueError, match="resample kind 'left'"):
        resampled(lay, "left")
    with pytest.raises(ValueError, match="48 output channels in tiles of 32"):
        tile_weights([jnp.zeros((5, 16, 48))], jnp.float32, bn=32)
    with pytest.raises(ValueError, match="32 channels not divisible by 5 groups"):
        stream_epilogue(jnp.zeros((1, 16, 1, 32)), *[jnp.zeros(32)] * 3, 5, lay)
    a, v = jnp.zeros((n, 32)), jnp.zeros(32)
    with pytest.raises(ValueError, match="group size 6 is not a power of two"):
        stream_conv(a, jnp.zeros((3, 5, 32, 16)), *[jnp.zeros(48)] * 3, 8, lay,
                    counters_for(48))
    with pytest.raises(ValueError, match="1 counters < 2 units"):
        stream_conv(a, w, v, v, v, 4, lay, jnp.zeros((1,), jnp.int32))
    with pytest.raises(ValueError, match="FiLM width 40 < offset 0 \\+ 2 x 32"):
        stream_conv(a, w, v, v, v, 4, lay, counters_for(32), film=jnp.zeros((1, 40)))
