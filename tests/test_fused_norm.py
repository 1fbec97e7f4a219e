"""GroupNorm -> Mish -> FiLM/residual epilogue: the Pallas kernel (interpreted on CPU) and the
jnp path against a numpy reference and flax's GroupNorm; the UNet gives the same output and
parameter tree with either impl."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lowering import TRITON, lowered_text

from sfcrp_jax.config import FCrPConfig
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.nn.fused_norm import group_norm_mish
from sfcrp_jax.nn.unet1d import ConditionalUnet1D


def numpy_ref(y, scale, bias, groups, mul, add):
    b, length, c = y.shape
    g = y.astype(np.float64).reshape(b, length, groups, c // groups)
    mean = g.mean(axis=(1, 3), keepdims=True)
    var = g.var(axis=(1, 3), keepdims=True)
    h = ((g - mean) / np.sqrt(var + 1e-6)).reshape(b, length, c) * scale + bias
    h = h * np.tanh(np.log1p(np.exp(h)))
    return h * mul + add


@pytest.mark.parametrize("impl", ["xla", "pallas"])
@pytest.mark.parametrize("length,add_kind", [(8, "film"), (8, "residual"), (6, "residual"),
                                             (4, None)])
def test_matches_numpy(impl, length, add_kind):
    r = np.random.default_rng(length)
    b, c, groups = 2, 32, 4
    y = r.normal(1.0, 3.0, (b, length, c)).astype(np.float32)
    scale, bias = r.normal(1, 0.3, c), r.normal(0, 0.3, c)
    mul = r.normal(1, 0.5, (b, c)) if add_kind == "film" else None
    add = {"film": r.normal(0, 1, (b, c)), "residual": r.normal(0, 1, (b, length, c)),
           None: None}[add_kind]
    got = jax.jit(lambda *a: group_norm_mish(impl, *a[:3], groups, *a[3:]))(
        y, scale, bias, mul, add)
    want = numpy_ref(y, scale, bias, groups,
                     1.0 if mul is None else mul[:, None], 0.0 if add is None else
                     (add[:, None] if add.ndim == 2 else add))
    assert got.dtype == jnp.float32 and got.shape == y.shape
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-5, atol=2e-5)


def test_matches_flax_group_norm_and_bf16_input():
    y = jax.random.normal(jax.random.key(0), (3, 16, 64)) * 2 + 1
    ref = nn.GroupNorm(num_groups=8).apply({"params": {"scale": jnp.ones(64),
                                                       "bias": jnp.zeros(64)}}, y)
    ref = ref * jnp.tanh(jax.nn.softplus(ref))
    for impl in ("xla", "pallas"):
        got = group_norm_mish(impl, y, jnp.ones(64), jnp.zeros(64), 8)
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=2e-6)
        low = group_norm_mish(impl, y.astype(jnp.bfloat16), jnp.ones(64), jnp.zeros(64), 8)
        assert low.dtype == jnp.float32
        assert np.abs(np.asarray(low) - np.asarray(ref)).max() < 0.05


def test_bad_groups_and_impl_are_clear_errors():
    with pytest.raises(ValueError, match="not divisible by 5 groups"):
        group_norm_mish("xla", jnp.ones((1, 4, 8)), jnp.ones(8), jnp.zeros(8), 5)
    model = FCrPNet(FCrPConfig(), norm_impl="triton")
    with pytest.raises(ValueError, match=r"norm_impl='triton'.*'xla', 'pallas'"):
        jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 16, 4)),
                       jnp.zeros((1,), jnp.int32), None)


def test_unet_is_the_same_function_with_the_pallas_epilogue():
    x = jnp.asarray(np.random.default_rng(2).normal(size=(2, 16, 5)), jnp.float32)
    t, g = jnp.array([3, 70]), jnp.asarray(np.random.default_rng(3).normal(size=(2, 12)),
                                            jnp.float32)
    ref = ConditionalUnet1D(4, (16,), n_groups=4, step_embed_dim=8, conv_impl="matmul")
    fused = ref.clone(norm_impl="pallas")
    params = ref.init(jax.random.key(1), x, t, g)["params"]
    params = jax.tree.map(lambda p: p + 0.1 * jax.random.normal(jax.random.key(2), p.shape),
                          params)  # GroupNorm affine away from (1, 0)
    assert (jax.tree.map(jnp.shape, jax.eval_shape(fused.init, jax.random.key(1), x, t, g)
                         ["params"]) == jax.tree.map(jnp.shape, params))
    want = jax.jit(lambda p: ref.apply({"params": p}, x, t, g))(params)
    got = jax.jit(lambda p: fused.apply({"params": p}, x, t, g))(params)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-4)


def test_pallas_path_has_the_jnp_gradients():
    r = np.random.default_rng(0)
    y = jnp.asarray(r.normal(size=(2, 8, 32)), jnp.float32)
    scale, bias = jnp.asarray(r.normal(1, .3, 32)), jnp.asarray(r.normal(0, .3, 32))
    mul, add = jnp.asarray(r.normal(1, .3, (2, 32))), jnp.asarray(r.normal(size=(2, 8, 32)))
    w = jnp.asarray(r.normal(size=(2, 8, 32)), jnp.float32)

    def loss(impl):
        return jax.jit(jax.grad(lambda *a: jnp.sum(w * group_norm_mish(impl, *a[:3], 4, *a[3:])),
                                argnums=(0, 1, 2, 3, 4)))
    want = loss("xla")(y, scale, bias, mul, add)
    got = loss("pallas")(y, scale, bias, mul, add)
    for g, h in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(h), rtol=1e-4, atol=1e-5)
    assert np.abs(np.asarray(want[0])).max() > 1e-2  # a real gradient, not zeros


def test_lowered_for_cuda_the_epilogue_is_a_triton_kernel():
    """Pallas' default GPU backend (Mosaic GPU) rejects these blocks; the kernel must ask for
    Triton, and lowering the UNet for CUDA must give one Triton call per GroupNorm."""
    x = jnp.zeros((1, 16, 5))
    t, g = jnp.array([3]), jnp.zeros((1, 12))
    unet = ConditionalUnet1D(4, (16, 32), n_groups=4, step_embed_dim=8, conv_impl="matmul",
                             norm_impl="pallas")
    # shapes only: lowering needs no values (an eager init runs the interpreted norms)
    params = jax.eval_shape(unet.init, jax.random.key(1), x, t, g)["params"]
    fn = lambda p: unet.apply({"params": p}, x, t, g)  # noqa: E731
    cuda = lowered_text(fn, params, platform="cuda")
    keys = [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_leaves_with_path(params)]
    n_norms = sum("GroupNorm" in k and k.endswith("['scale']") for k in keys)
    assert n_norms >= 8 and cuda.count(f"custom_call @{TRITON}") == n_norms
    assert "num_warps = 4" in cuda and "mosaic" not in cuda.lower()
    assert TRITON not in lowered_text(fn, params, platform="cpu")
