"""im2col + matmul and shifted-product 1-D convolutions equal flax's/lax's, and swap into the
UNet and FCrP with the same params (sfcrp_jax/nn/conv1d.py, FCrPConfig.conv_impl)."""
import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax import diffusion
from sfcrp_jax.config import DiffusionConfig, FCrPConfig
from sfcrp_jax.nn.conv1d import (MatmulConvTranspose1d, conv1d_shift, conv_transpose_padding,
                                 matmul_conv_general_dilated)
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.nn.unet1d import ConditionalUnet1D
from sfcrp_jax.infer import inference_params
from sfcrp_jax.policy import sample_actions

TOL = dict(rtol=1e-5, atol=1e-5)


def _x(b, length, c, seed=0):
    return jnp.asarray(np.random.default_rng(seed).normal(size=(b, length, c)), jnp.float32)


def _random_params(module, *args, seed=1):
    shapes = jax.eval_shape(module.init, jax.random.key(0), *args)["params"]
    r = np.random.default_rng(seed)
    return jax.tree.map(lambda s: jnp.asarray(r.normal(0, 0.5, s.shape), s.dtype), shapes)


@pytest.mark.parametrize("kernel,stride,padding,length", [
    (5, 1, "SAME", 12), (1, 1, "SAME", 12), (4, 1, "SAME", 9),  # UNet blocks, 1x1, even kernel
    (3, 2, ((1, 1),), 16), (3, 2, ((1, 1),), 15),  # UNet down conv, even and odd length
    (5, 3, "SAME", 11), (3, 1, "VALID", 7), (3, 1, ((2, -1),), 8), (3, 1, ((0, 3),), 4)])
@pytest.mark.parametrize("shift", [False, True], ids=["im2col", "shift"])
def test_matmul_conv_equals_lax_conv(kernel, stride, padding, length, shift):
    ref = nn.Conv(5, (kernel,), strides=(stride,), padding=padding)
    fn = functools.partial(matmul_conv_general_dilated, shift=shift)
    ours = ref.clone(conv_general_dilated=fn)
    x = _x(2, length, 6)
    params = _random_params(ref, x)
    want = ref.apply({"params": params}, x)
    got = ours.apply({"params": params}, x)
    assert got.shape == want.shape
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), **TOL)


@pytest.mark.parametrize("kernel,stride,padding,length", [
    (4, 2, "SAME", 8), (4, 2, "SAME", 1),  # the UNet's up conv (and its shortest input)
    (3, 2, "SAME", 5), (5, 3, "SAME", 4), (1, 2, "SAME", 4),  # odd kernels, a phase w/o taps
    (4, 2, "VALID", 6), (3, 2, ((1, 2),), 5)])
def test_matmul_conv_transpose_equals_flax(kernel, stride, padding, length):
    ref = nn.ConvTranspose(5, (kernel,), strides=(stride,), padding=padding)
    ours = MatmulConvTranspose1d(5, (kernel,), strides=(stride,), padding=padding)
    x = _x(2, length, 6)
    params = _random_params(ref, x)
    assert (jax.tree.map(jnp.shape, _random_params(ours, x))
            == jax.tree.map(jnp.shape, params))
    want = ref.apply({"params": params}, x)
    got = ours.apply({"params": params}, x)
    assert got.shape == want.shape
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), **TOL)


def test_shift_conv_multiplies_the_unshifted_input_once_per_tap():
    # one dot_general batched over the 5 taps, on the input itself (no pad / concat before it)
    x, w = _x(2, 8, 4), jnp.ones((5, 4, 3))
    jaxpr = jax.make_jaxpr(lambda x, w: conv1d_shift(x, w, (2, 2)))(x, w)
    dots = [e for e in jaxpr.eqns if e.primitive.name == "dot_general"]
    assert len(dots) == 1 and dots[0].params["dimension_numbers"][1] == ((0,), (0,))
    assert all(e.primitive.name not in ("pad", "concatenate")
               for e in jaxpr.eqns[:jaxpr.eqns.index(dots[0])])
    with pytest.raises(ValueError, match="padding must be >= 0"):
        conv1d_shift(x, w, (2, -1))


def test_shift_conv_in_bf16_accumulates_in_fp32():
    x, w = _x(2, 16, 64), _x(5, 64, 32, seed=4)
    want = np.asarray(conv1d_shift(x, w, (2, 2)))
    bf = lambda a: a.astype(jnp.bfloat16)  # noqa: E731
    got = conv1d_shift(bf(x), bf(w), (2, 2))
    jaxpr = jax.make_jaxpr(lambda x, w: conv1d_shift(x, w, (2, 2)))(bf(x), bf(w))
    dot = [e for e in jaxpr.eqns if e.primitive.name == "dot_general"][0]
    assert got.dtype == jnp.bfloat16 and dot.params["preferred_element_type"] == jnp.float32
    # inputs rounded to bf16 (rel. 2^-9) over 320 terms, one output rounding
    np.testing.assert_allclose(np.asarray(got, np.float32), want, rtol=2e-2,
                               atol=2e-2 * np.abs(want).max())


def test_conv_transpose_padding_is_laxs_rule():
    # lax.conv_transpose == lhs-dilated conv with these pads, checked on a delta input
    x = jnp.zeros((1, 5, 1)).at[0, 2, 0].set(1.0)
    w = jnp.arange(1.0, 5.0).reshape(4, 1, 1)
    for pad in ("SAME", "VALID"):
        lo, hi = conv_transpose_padding(4, 2, pad)
        want = jax.lax.conv_transpose(x, w, (2,), pad, dimension_numbers=("NWC", "WIO", "NWC"))
        got = jax.lax.conv_general_dilated(x, w, (1,), [(lo, hi)], lhs_dilation=(2,),
                                           dimension_numbers=("NWC", "WIO", "NWC"))
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert conv_transpose_padding(4, 2, "SAME") == (2, 2)


def test_unsupported_convolutions_are_refused():
    x, w = _x(1, 8, 4), jnp.ones((3, 4, 2))
    with pytest.raises(ValueError, match="kernel dilation"):
        matmul_conv_general_dilated(x, w, (1,), "SAME", rhs_dilation=(2,),
                                    dimension_numbers=("NWC", "WIO", "NWC"))
    with pytest.raises(ValueError, match="channel-last"):
        matmul_conv_general_dilated(x, w, (1,), "SAME", dimension_numbers=("NCW", "OIW", "NCW"))


UNET_ARGS = (jnp.asarray(np.random.default_rng(2).normal(size=(2, 16, 5)), jnp.float32),
             jnp.array([3, 70]), jnp.asarray(np.random.default_rng(3).normal(size=(2, 12)),
                                             jnp.float32))


@pytest.fixture(scope="module")
def unets():
    xla = ConditionalUnet1D(4, (16, 32, 64), n_groups=4, step_embed_dim=8)
    mm = xla.clone(conv_impl="matmul")
    return xla, mm, _random_params(xla, *UNET_ARGS)


def test_all_impls_have_the_same_parameter_tree(unets):
    xla, mm, params = unets
    shapes = lambda m: jax.tree.map(jnp.shape, jax.eval_shape(  # noqa: E731
        m.init, jax.random.key(0), *UNET_ARGS)["params"])
    assert (shapes(mm) == shapes(xla.clone(conv_impl="shift")) == shapes(xla)
            == jax.tree.map(jnp.shape, params))
    # flax's auto-names, as checkpoints written before conv_impl existed have them
    assert {"Conv_0", "Conv_1", "Conv_2", "ConvTranspose_0", "ConvTranspose_1"} <= set(params)


@pytest.mark.parametrize("impl", ["matmul", "shift"])
def test_unet_output_is_the_same_with_every_impl(unets, impl):
    xla, _, params = unets
    want = jax.jit(lambda p: xla.apply({"params": p}, *UNET_ARGS))(params)
    ours = xla.clone(conv_impl=impl)
    got = jax.jit(lambda p: ours.apply({"params": p}, *UNET_ARGS))(params)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-4)


def test_unknown_conv_impl_is_a_clear_error():
    model = FCrPNet(FCrPConfig(), conv_impl="cudnn")
    with pytest.raises(ValueError, match=r"conv_impl='cudnn'.*'xla', 'matmul', 'shift'"):
        jax.eval_shape(model.init, jax.random.key(0), *UNET_ARGS)


def test_inference_params_casts_once_and_passes_bf16_through(unets):
    _, _, params = unets
    cfg = FCrPConfig(bf16=True)
    cast = inference_params(params, cfg)
    assert all(p.dtype == jnp.bfloat16 for p in jax.tree.leaves(cast))
    again = inference_params(cast, cfg)
    assert all(a is b for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(cast)))
    assert inference_params(params, FCrPConfig()) is params
    # inside a trace the pre-cast params reach the denoiser with no convert ops on them
    jaxpr = jax.make_jaxpr(lambda p: inference_params(p, cfg))(cast)
    assert not jaxpr.eqns


def test_sampler_casts_no_weights_when_given_bf16_params():
    from tests.test_fcrp import TINY, _obs, random_params
    obs = _obs()
    dcfg = DiffusionConfig(num_inference_steps=2)
    schedule = diffusion.schedule_from_config(dcfg)
    cfg = dataclasses.replace(TINY, bf16=True)
    x = jnp.zeros((obs.proprio.shape[0], cfg.horizon, cfg.action_dim))
    params = random_params(FCrPNet(cfg), x, jnp.zeros((2,), jnp.int32), obs)

    def casts_of_params(p):
        """convert-to-bf16 ops applied directly to the params in the traced sampler."""
        closed = jax.make_jaxpr(lambda p_: sample_actions(
            p_, FCrPNet(cfg), obs, jax.random.key(4), schedule, dcfg))(p)
        inputs = {id(v) for v in closed.jaxpr.invars}
        return sum(e.primitive.name == "convert_element_type"
                   and e.params["new_dtype"] == jnp.bfloat16
                   and any(id(v) in inputs for v in e.invars) for e in closed.jaxpr.eqns)

    assert casts_of_params(params) == len(jax.tree.leaves(params))
    assert casts_of_params(inference_params(params, cfg)) == 0
