"""The packed inference UNet (``nn/unet1d_packed.py``) and its conv-block epilogue
(``nn/conv_epilogue.py``): numpy references, the flax UNet, the sampler, the CUDA lowering."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lowering import TRITON, lowered_text

from sfcrp_jax import diffusion
from sfcrp_jax.config import DiffusionConfig, FCrPConfig
from sfcrp_jax.nn.conv_epilogue import conv_block_epilogue, pow2_chunks
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.nn.unet1d import ConditionalUnet1D
from sfcrp_jax.nn.unet1d_packed import apply_packed, pack_unet
from sfcrp_jax.policy import inference_params, sample_actions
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
def test_epilogue_reads_only_its_rows_of_a_taller_tile(impl):
    """rows=Lp: taps (and a residual GEMM's taps) of 64 rows, a Mosaic GEMM tile, give the
    result of their first Lp rows; what lies below is never read."""
    r = np.random.default_rng(5)
    b, lp, c, groups, pad = 1, 12, 32, 4, 2
    taps = r.normal(size=(b, 64, 6, c)).astype(np.float32)
    res = r.normal(size=(b, 64, 6, c)).astype(np.float32)
    vecs = [r.normal(size=c).astype(np.float32) for _ in range(4)]

    def run(tp, rs, rows):
        return np.asarray(jax.jit(lambda tp, rs, *v: conv_block_epilogue(
            impl, tp, 5, *v[:3], groups, pad, res=rs, res_tap=5, res_bias=v[3], rows=rows))(
            tp, rs, *vecs))

    want = run(taps[:, :lp], res[:, :lp], None)
    got = run(taps, res, lp)
    assert got.shape == (b, lp, c)
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="rows=70 but taps hold 64 and res 12"):
        conv_block_epilogue(impl, taps, 5, *vecs[:3], groups, pad, res=res[:, :lp], rows=70)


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


@pytest.mark.parametrize("norm_impl", ["xla", "pallas"])
def test_bf16_packed_is_as_accurate_as_the_bf16_module(norm_impl):
    """bf16: the GEMMs store their taps in bf16 (half the bytes; the module's convs store
    bf16 outputs too) and the epilogues sum them in float32, so against the float32 UNet the
    packed path is no less accurate than the bf16 module."""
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
    fn = lambda pk, x_, f: apply_packed(pk, ub, x_, f)  # noqa: E731
    packed_err = np.abs(np.asarray(jax.jit(fn)(packed, x, films)) - want).max()
    assert 0 < packed_err <= 1.25 * module_err < 0.05 * np.abs(want).max()
    dots = [e for e in jax.make_jaxpr(fn)(packed, x, films).jaxpr.eqns
            if e.primitive.name == "dot_general"]
    out_dtypes = [e.outvars[0].aval.dtype for e in dots]
    # every conv's taps in bf16; only the output projection (4 channels) in float32
    assert out_dtypes[:-1] == [jnp.bfloat16] * (len(dots) - 1)
    assert out_dtypes[-1] == jnp.float32


def test_repacked_samplers_give_the_module_actions_and_pack_once():
    """packed (FiLMs precomputed or not), stream (``nn/unet1d_stream``: the sampler vmaps its
    fused kernels over the observations) and persist (``nn/unet1d_persist``: one kernel per
    observation in turn) against the module."""
    model = FCrPNet(TINY)
    x, t = jnp.zeros((2, TINY.horizon, 4)), jnp.array([3, 70])
    params = random_params(model, x, t, _obs())
    dcfg = DiffusionConfig(num_inference_steps=3)
    sched, key = diffusion.schedule_from_config(dcfg), jax.random.key(4)
    acts = {}
    runs = [("module", True), ("packed", True), ("packed", False), ("stream", True),
            ("persist", True)]
    for infer, pre in runs:
        cfg = dataclasses.replace(TINY, unet_infer=infer, film_precompute=pre,
                                  norm_impl="pallas" if infer in ("stream", "persist") else "xla")
        p = inference_params(params, cfg)
        if infer != "module":
            assert f"unet_{infer}" in p and inference_params(p, cfg) is p  # packed once
            kept = {jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_leaves_with_path(
                p["unet"])}
            assert kept and all("Dense_" in k for k in kept)  # only what the FiLMs read
        m = FCrPNet(cfg)
        acts[infer, pre] = np.asarray(jax.jit(
            lambda p, o: sample_actions(p, m, o, key, sched, dcfg))(p, _obs()))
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


def test_mosaic_gemms_take_the_small_bf16_convs(monkeypatch):
    """packed_gemm=mosaic: each conv whose GEMM fits (``hopper_gemm.mosaic_fits``) lowers for
    CUDA to one Mosaic GPU kernel instead of XLA's dot, the rest (the 5-channel input conv,
    the output projection) stay XLA's; on the CPU the same function computes as gemm=xla."""
    from sfcrp_jax.nn import hopper_gemm

    fits = []
    real = hopper_gemm.mosaic_fits
    monkeypatch.setattr(hopper_gemm, "mosaic_fits",
                        lambda *a: fits.append(real(*a)) or fits[-1])
    u = _unet((64, 128), "pallas", jnp.bfloat16)
    x, t, g = jnp.ones((1, 16, 5)), jnp.array([3]), jnp.ones((1, 12))
    params = jax.eval_shape(u.init, jax.random.key(0), x, t, g)["params"]
    cuda = lowered_text(lambda pk, f: apply_packed(pk, u, x, f, gemm="mosaic"),
                        jax.eval_shape(lambda p: pack_unet(p, u), params),
                        jax.eval_shape(lambda p: u.apply({"params": p}, None, t, g), params),
                        platform="cuda")
    n_fit = sum(fits)
    assert 0 < n_fit < len(fits)
    assert cuda.count("@mosaic_gpu_v2") == n_fit
    conv_blocks = 2 * len(u.block_features()) + 1
    assert cuda.count("stablehlo.dot_general") == conv_blocks + 2 + 1 - n_fit
    # rows, K, N, dtype and size decide it
    assert real(20, 2048, 3072, jnp.bfloat16)  # the 2048 -> 512 conv, 12.6 MB
    assert not real(8, 2048, 10240, jnp.bfloat16)  # a 2048 -> 2048 conv, 42 MB: XLA's
    assert not real(20, 512, 2560, jnp.float32)  # wgmma on float32 would be TF32
    assert not real(65, 512, 2560, jnp.bfloat16) and not real(20, 32, 2560, jnp.bfloat16)
    assert not real(20, 512, 2500, jnp.bfloat16)
    with pytest.raises(ValueError, match="gemm impl must be one of"):
        hopper_gemm.gemm(jnp.zeros((4, 64)), jnp.zeros((64, 128)), jnp.float32, "cublas")
    # on the CPU: the same numbers as XLA's GEMMs
    params = random_params(u, x, t, g, seed=1)
    films, _ = flax_reference(u, params, x, t, g)
    packed = pack_unet(params, u)
    got = {impl: np.asarray(jax.jit(lambda pk, f, impl=impl: apply_packed(
        pk, u, x, f, gemm=impl))(packed, films)) for impl in ("xla", "mosaic")}
    np.testing.assert_array_equal(got["mosaic"], got["xla"])


def test_bad_settings_are_clear_errors():
    with pytest.raises(ValueError, match=r"packed_gemm='fast'.*'xla', 'mosaic'"):
        inference_params({}, dataclasses.replace(FCrPConfig(), packed_gemm="fast"))
    with pytest.raises(ValueError, match=r"unet_infer='fast'.*'module', 'packed'"):
        inference_params({}, dataclasses.replace(FCrPConfig(), unet_infer="fast"))
    with pytest.raises(ValueError, match=r"stream_programs=0: expected >= 1"):
        inference_params({}, dataclasses.replace(FCrPConfig(), stream_programs=0))
    with pytest.raises(ValueError, match=r"stream_stages=0: expected >= 1"):
        inference_params({}, dataclasses.replace(FCrPConfig(), stream_stages=0))
    with pytest.raises(ValueError, match=r"persist_per_sm=0: expected >= 1"):
        inference_params({}, dataclasses.replace(FCrPConfig(), persist_per_sm=0))
    with pytest.raises(ValueError, match=r"persist_warps=3: expected 1, 2, 4, 8 or 16"):
        inference_params({}, dataclasses.replace(FCrPConfig(), persist_warps=3))
    with pytest.raises(ValueError, match=r"stream_cols=24: expected a power of two >= 16"):
        inference_params({}, dataclasses.replace(FCrPConfig(), stream_cols=24))
    u = ConditionalUnet1D(4, (16, 32), n_groups=4, step_embed_dim=8, kernel_size=4)
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        apply_packed({"blocks": []}, u, jnp.zeros((1, 8, 5)), ())
    deep = _unet((16, 32, 64), "xla")
    n_films = len(deep.block_features())
    with pytest.raises(ValueError, match="horizon 6 must be divisible by 4"):
        apply_packed({"blocks": []}, deep, jnp.zeros((1, 6, 5)), (None,) * n_films)
    with pytest.raises(ValueError, match=f"11 FiLM projections for {n_films} blocks"):
        apply_packed({"blocks": []}, deep, jnp.zeros((1, 8, 5)), (None,) * 11)
