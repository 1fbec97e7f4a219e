"""The packed inference UNet (``infer/unet_packed.py``) and its conv-block epilogue
(``infer/conv_epilogue.py``): numpy references, the flax UNet, the sampler, the CUDA lowering."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lowering import TRITON, lowered_text

from sfcrp_jax import diffusion
from sfcrp_jax.config import DiffusionConfig, FCrPConfig, InferConfig
from sfcrp_jax.infer import MODULE, inference_params
from sfcrp_jax.infer.conv_epilogue import conv_block_epilogue, pow2_chunks
from sfcrp_jax.infer.unet_packed import apply_packed, pack_films, pack_unet, packed_films
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.nn.unet1d import ConditionalUnet1D
from sfcrp_jax.policy import sample_actions
from test_fcrp import TINY, _obs, random_params


def numpy_epilogue(taps, n_taps, bias, scale, gbias, groups, pad, mul, add, res, res_tap,
                   res_bias):
    b, lp, _, c = taps.shape
    length = lp - 2 * pad
    y = sum(taps[:, k:k + length, k].astype(np.float64) for k in range(n_taps)) + bias
    g = y.reshape(b, length, groups, c // groups)
    g = (g - g.mean(axis=(1, 3), keepdims=True)) / np.sqrt(g.var(axis=(1, 3), keepdims=True)
                                                          + 1e-6)
    h = g.reshape(b, length, c) * scale + gbias
    h = h * np.tanh(np.log1p(np.exp(h))) * mul[:, None] + add[:, None]
    if res is not None:
        h = h + res[:, pad:pad + length, res_tap] + res_bias
    out = np.zeros((b, lp, c))
    out[:, pad:pad + length] = h
    return out


@pytest.mark.parametrize("impl", ["xla", "pallas"])
@pytest.mark.parametrize("length,pad,with_res,film_offset", [
    (8, 2, True, 16), (8, 1, False, None), (6, 2, True, 0), (4, 2, False, 48)])
def test_epilogue_matches_numpy(impl, length, pad, with_res, film_offset):
    r = np.random.default_rng(length + pad)
    b, c, groups, n_taps = 2, 32, 4, 2 * pad + 1
    lp = length + 2 * pad
    taps = r.normal(0.5, 2.0, (b, lp, n_taps + 1, c)).astype(np.float32)
    bias, scale, gbias = (r.normal(m, sd, c).astype(np.float32) for m, sd in
                          [(0, 1), (1, .3), (0, .3)])
    mul, add = r.normal(1, .5, (b, c)), r.normal(0, 1, (b, c))
    film = None
    if film_offset is not None:  # other blocks' projections around this block's
        film = np.concatenate([r.normal(size=(b, film_offset)), mul, add,
                               r.normal(size=(b, 8))], 1).astype(np.float32)
    else:
        mul, add = np.ones((b, c)), np.zeros((b, c))
    res = r.normal(size=(b, lp, 2, c)).astype(np.float32) if with_res else None
    res_bias = r.normal(size=c).astype(np.float32) if with_res else None
    got = jax.jit(lambda tp, b_, s_, g_, f_, r_, rb: conv_block_epilogue(
        impl, tp, n_taps, b_, s_, g_, groups, pad, film=f_, film_offset=film_offset or 0,
        res=r_, res_tap=1, res_bias=rb))(taps, bias, scale, gbias, film, res, res_bias)
    want = numpy_epilogue(taps, n_taps, bias, scale, gbias, groups, pad, mul, add, res, 1,
                          0.0 if res_bias is None else res_bias)
    assert got.shape == (b, lp, c) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), want, rtol=3e-5, atol=3e-5)
    assert not np.asarray(got)[:, :pad].any() and not np.asarray(got)[:, lp - pad:].any()


@pytest.mark.parametrize("impl", ["xla", "pallas"])
def test_epilogue_adds_split_k_partials(impl):
    """taps and res as S = 2 split-K partials (S, B, Lp, T, C): the result of their sums."""
    r = np.random.default_rng(11)
    b, lp, c, groups, pad = 2, 12, 32, 4, 2
    taps = r.normal(size=(2, b, lp, 6, c)).astype(np.float32)
    res = r.normal(size=(2, b, lp, 6, c)).astype(np.float32)
    bias, scale, gbias, res_bias = (r.normal(size=c).astype(np.float32) for _ in range(4))
    got = jax.jit(lambda tp, rs: conv_block_epilogue(
        impl, tp, 5, bias, scale, gbias, groups, pad, res=rs, res_tap=5, res_bias=res_bias))(
        taps, res)
    want = numpy_epilogue(taps.sum(0), 5, bias, scale, gbias, groups, pad, np.ones((b, c)),
                          np.zeros((b, c)), res.sum(0), 5, res_bias)
    np.testing.assert_allclose(np.asarray(got), want, rtol=3e-5, atol=3e-5)
    with pytest.raises(ValueError, match=r"taps \(2, 12, 32\)"):
        conv_block_epilogue(impl, taps[:, 0, :, 0], 5, bias, scale, gbias, groups, pad)


def test_epilogue_errors_name_the_shapes():
    taps = jnp.zeros((1, 8, 5, 32))
    v = jnp.zeros(32)
    with pytest.raises(ValueError, match="32 channels not divisible by 5 groups"):
        conv_block_epilogue("xla", taps, 5, v, v, v, 5, 2)
    with pytest.raises(ValueError, match="FiLM width 70 < offset 8 \\+ 2 x 32"):
        conv_block_epilogue("xla", taps, 5, v, v, v, 4, 2, film=jnp.zeros((1, 70)),
                            film_offset=8)


def test_pow2_chunks_cover_the_rows():
    assert pow2_chunks(48) == [(0, 32), (32, 16)]
    assert pow2_chunks(7) == [(0, 4), (4, 2), (6, 1)] and pow2_chunks(16) == [(0, 16)]


def _unet(dims, norm_impl, dtype=jnp.float32):
    return ConditionalUnet1D(4, dims, n_groups=4, step_embed_dim=8, dtype=dtype,
                             conv_impl="matmul", norm_impl=norm_impl)


def flax_reference(u, params, x, t, g):
    """(FiLMs, output) of the flax UNet, jitted: eagerly, the interpreted Pallas norms and
    ~100 small ops each compile on their own, ~5x slower on 2 CPU cores."""
    films = jax.jit(lambda p, t_, g_: u.apply({"params": p}, None, t_, g_))(params, t, g)
    return films, jax.jit(lambda p, x_, t_, g_, f: u.apply({"params": p}, x_, t_, g_, f))(
        params, x, t, g, films)


@pytest.mark.parametrize("norm_impl", ["xla", "pallas"])
@pytest.mark.parametrize("dims,horizon", [((16, 32, 64), 16), ((16, 32), 12)])
def test_packed_unet_is_the_flax_unet(norm_impl, dims, horizon):
    """Same function as ConditionalUnet1D on the same params (H = 12: the kernel reads rows
    12 = 8 + 4, then 6 = 4 + 2)."""
    u = _unet(dims, norm_impl)
    r = np.random.default_rng(horizon)
    x = jnp.asarray(r.normal(size=(2, horizon, 5)), jnp.float32)
    t, g = jnp.array([3, 50]), jnp.asarray(r.normal(size=(2, 12)), jnp.float32)
    params = random_params(u, x, t, g, seed=len(dims))
    films, want = flax_reference(u, params, x, t, g)
    packed = pack_unet(params, u)
    got = jax.jit(lambda pk, x, f: apply_packed(pk, u, x, f))(packed, x, films)
    assert got.shape == (2, horizon, 4)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5, atol=2e-5)
    # the packed weights are the conv kernels' taps side by side: one GEMM per conv
    first = params["ConditionalResidualBlock1D_0"]
    w1 = packed["blocks"][0]["c1"]["w"]
    assert w1.shape == (5, 6 * dims[0])  # 5 taps + the residual 1x1 conv
    np.testing.assert_array_equal(np.asarray(w1[:, 2 * dims[0]:3 * dims[0]]),
                                  np.asarray(first["Conv1dBlock_0"]["Conv_0"]["kernel"][2]))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_packed_films_are_the_blocks_films_side_by_side(dtype):
    """One GEMM on the blocks' FiLM kernels laid side by side at pack time = the module's
    per-block projections concatenated; apply_packed takes either form."""
    u = _unet((16, 32), "xla", dtype)
    r = np.random.default_rng(4)
    x = jnp.asarray(r.normal(size=(3, 8, 5)), jnp.float32)
    t, g = jnp.array([0, 7, 99]), jnp.asarray(r.normal(size=(3, 12)), jnp.float32)
    params = random_params(u, x, t, g, seed=9)
    films, _ = flax_reference(u, params, x, t, g)
    pf = pack_films(params, u)
    assert pf["films"]["kernel"].shape == (8 + 12, 2 * sum(u.block_features()))
    got = jax.jit(lambda p, t_, g_: packed_films(p, u, t_, g_))(pf, t, g)
    np.testing.assert_allclose(np.asarray(got, np.float32),
                               np.asarray(jnp.concatenate(films, -1), np.float32),
                               rtol=1e-6 if dtype == jnp.float32 else 1e-2, atol=1e-6)
    packed = pack_unet(params, u)
    both = [np.asarray(jax.jit(lambda pk, x_, f: apply_packed(pk, u, x_, f))(packed, x, f))
            for f in (films, jnp.concatenate(films, -1))]
    np.testing.assert_array_equal(both[0], both[1])
    with pytest.raises(ValueError, match="FiLM projections of width 10, expected 384"):
        apply_packed(packed, u, x, jnp.zeros((3, 10)))


@pytest.mark.parametrize("norm_impl,split_k", [("xla", 1), ("pallas", 1), ("pallas", 2)])
def test_bf16_packed_is_as_accurate_as_the_bf16_module(norm_impl, split_k, monkeypatch):
    """bf16: the GEMMs store their taps (split_k 2: their partials, the 64-channel convs
    here) in bf16 (half the bytes; the module's convs store bf16 outputs too) and the
    epilogues sum them in float32, so against the float32 UNet the packed path is no less
    accurate than the bf16 module."""
    from sfcrp_jax.infer import unet_packed as unet1d_packed

    monkeypatch.setattr(unet1d_packed, "SPLIT_MIN_CIN", 64)
    dims, horizon = (16, 32, 64), 16
    u32, ub = _unet(dims, "xla"), _unet(dims, norm_impl, jnp.bfloat16)
    r = np.random.default_rng(7)
    x = jnp.asarray(r.normal(size=(2, horizon, 5)), jnp.float32)
    t, g = jnp.array([3, 50]), jnp.asarray(r.normal(size=(2, 12)), jnp.float32)
    params = random_params(u32, x, t, g, seed=3)
    want = np.asarray(jax.jit(u32.apply)({"params": params}, x, t, g))
    pb = jax.tree.map(lambda a: a.astype(jnp.bfloat16), params)
    films, module = flax_reference(ub, pb, x, t, g)
    module_err = np.abs(np.asarray(module) - want).max()
    packed = pack_unet(pb, ub)
    fn = lambda pk, x_, f: apply_packed(pk, ub, x_, f, split_k=split_k)  # noqa: E731
    packed_err = np.abs(np.asarray(jax.jit(fn)(packed, x, films)) - want).max()
    assert 0 < packed_err <= 1.25 * module_err < 0.05 * np.abs(want).max()
    dots = [e for e in jax.make_jaxpr(fn)(packed, x, films).jaxpr.eqns
            if e.primitive.name == "dot_general"]
    assert any(e.params["dimension_numbers"][1][0] for e in dots) == (split_k > 1)
    out_dtypes = [e.outvars[0].aval.dtype for e in dots]
    # every conv's taps in bf16; only the output projection (4 channels) in float32
    assert out_dtypes[:-1] == [jnp.bfloat16] * (len(dots) - 1)
    assert out_dtypes[-1] == jnp.float32


def test_repacked_samplers_give_the_module_actions_and_pack_once():
    """packed (FiLMs precomputed or not) against the module."""
    model = FCrPNet(TINY)
    x, t = jnp.zeros((2, TINY.horizon, 4)), jnp.array([3, 70])
    params = random_params(model, x, t, _obs())
    dcfg = DiffusionConfig(num_inference_steps=3)
    sched, key = diffusion.schedule_from_config(dcfg), jax.random.key(4)
    acts = {}
    runs = [("module", True), ("packed", True), ("packed", False)]
    for infer, pre in runs:
        icfg = dataclasses.replace(MODULE, unet=infer, film_precompute=pre)
        p = inference_params(params, TINY, icfg)
        if infer != "module":
            assert f"unet_{infer}" in p and inference_params(p, TINY, icfg) is p  # packed once
            assert "unet" not in p and set(p["unet_film"]) == {"Dense_0", "Dense_1", "films"}
        m = FCrPNet(TINY)
        acts[infer, pre] = np.asarray(jax.jit(
            lambda p, o: sample_actions(p, m, o, key, sched, dcfg, icfg))(p, _obs()))
    for k in runs[1:]:
        np.testing.assert_allclose(acts[k], acts["module", True], rtol=1e-5, atol=1e-5)


def lowered_unet(pack, apply, dims=(16, 32, 64)):
    """(the bf16 Pallas UNet of ``dims``, its batch-1 evaluation on weights repacked by
    ``pack`` and run by ``apply`` lowered for CUDA, and for CPU), as StableHLO texts."""
    u = _unet(dims, "pallas", jnp.bfloat16)
    x, t, g = jnp.zeros((1, 16, 5)), jnp.array([3]), jnp.zeros((1, 12))
    params = jax.eval_shape(u.init, jax.random.key(0), x, t, g)["params"]
    packed = jax.eval_shape(lambda p: pack(p, u), params)
    films = jax.eval_shape(lambda p: u.apply({"params": p}, None, t, g), params)
    fn = lambda pk, f: apply(pk, u, x, f)  # noqa: E731
    return (u, lowered_text(fn, packed, films, platform="cuda"),
            lowered_text(fn, packed, films, platform="cpu"))


def test_lowered_for_cuda_one_gemm_and_one_triton_epilogue_per_conv_block():
    u, cuda, cpu = lowered_unet(pack_unet, apply_packed)
    dims = u.down_dims
    conv_blocks = 2 * len(u.block_features()) + 1
    assert cuda.count(f"custom_call @{TRITON}") == conv_blocks
    # GEMMs: conv blocks + down- and up-sampling + the output projection; no im2col concat
    n = len(dims)
    assert cuda.count("stablehlo.dot_general") == conv_blocks + 2 * (n - 1) + 1
    # the skip connections, the up-samplings' phase interleave and the FiLMs side by side
    assert cuda.count("stablehlo.concatenate") == 2 * (n - 1) + 1
    assert TRITON not in cpu


def test_split_k_takes_the_widest_batch1_convs(monkeypatch):
    """packed_split_k: the GEMMs of convs with Cin >= SPLIT_MIN_CIN (lowered here to the tiny
    UNet's 64) at <= 64 rows become batched GEMMs over Cin's slices whose partials the
    epilogues add: the same function, and still one Triton epilogue per conv block."""
    from sfcrp_jax.infer import unet_packed as unet1d_packed

    assert unet1d_packed.conv_split(8, 2048, 2) == 2 and unet1d_packed.conv_split(8, 2048, 1) == 1
    assert unet1d_packed.conv_split(65, 2048, 2) == 1  # batch > 1: XLA's tiling has the rows
    assert unet1d_packed.conv_split(8, 1024, 2) == 1 and unet1d_packed.conv_split(8, 2050, 4) == 1
    monkeypatch.setattr(unet1d_packed, "SPLIT_MIN_CIN", 64)
    u = _unet((16, 32, 64), "pallas")
    r = np.random.default_rng(2)
    x = jnp.asarray(r.normal(size=(1, 16, 5)), jnp.float32)
    t, g = jnp.array([30]), jnp.asarray(r.normal(size=(1, 12)), jnp.float32)
    params = random_params(u, x, t, g, seed=5)
    films, want = flax_reference(u, params, x, t, g)
    packed = pack_unet(params, u)
    fn = lambda pk, x_, f: apply_packed(pk, u, x_, f, split_k=2)  # noqa: E731
    np.testing.assert_allclose(np.asarray(jax.jit(fn)(packed, x, films)), np.asarray(want),
                               rtol=2e-5, atol=2e-5)
    batched = [e for e in jax.make_jaxpr(fn)(packed, x, films).jaxpr.eqns
               if e.primitive.name == "dot_general" and e.params["dimension_numbers"][1][0]]
    # Cin >= 64: three convs of the 64-channel level, the middle blocks' four, the first conv
    # of each up level (64 + 64 and 32 + 32 skip channels)
    assert len(batched) == 9
    assert all(e.outvars[0].aval.shape[0] == 2 for e in batched)
    _, cuda, _ = lowered_unet(pack_unet, functools.partial(apply_packed, split_k=2, warps=2))
    assert cuda.count(f"custom_call @{TRITON}") == 2 * len(u.block_features()) + 1
    assert "num_warps = 2" in cuda and "num_warps = 8" not in cuda  # not the default


def test_bad_settings_are_clear_errors():
    with pytest.raises(ValueError, match=r"packed_split_k=3: expected one of \(1, 2, 4, 8\)"):
        inference_params({}, FCrPConfig(), InferConfig(packed_split_k=3))
    with pytest.raises(ValueError, match=r"epilogue_warps=5: expected one of \(1, 2, 4, 8,"):
        inference_params({}, FCrPConfig(), InferConfig(epilogue_warps=5))
    with pytest.raises(ValueError, match=r"infer.unet='fast'.*'module', 'packed'"):
        inference_params({}, FCrPConfig(), InferConfig(unet="fast"))
    u = ConditionalUnet1D(4, (16, 32), n_groups=4, step_embed_dim=8, kernel_size=4)
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        apply_packed({"blocks": []}, u, jnp.zeros((1, 8, 5)), ())
    deep = _unet((16, 32, 64), "xla")
    n_films = len(deep.block_features())
    with pytest.raises(ValueError, match="horizon 6 must be divisible by 4"):
        apply_packed({"blocks": []}, deep, jnp.zeros((1, 6, 5)), (None,) * n_films)
    with pytest.raises(ValueError, match=f"11 FiLM projections for {n_films} blocks"):
        apply_packed({"blocks": []}, deep, jnp.zeros((1, 8, 5)), (None,) * 11)
