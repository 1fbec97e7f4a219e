"""FCrP network: condition layout, masking, permutation invariance, switches, sizes, bf16."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax.config import FCrPConfig, InferConfig
from sfcrp_jax.infer import MODULE
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.nn.unet1d import ConditionalUnet1D
from sfcrp_jax.policy_obs import PolicyObs

B, S, P, Q, T, H = 2, 3, 32, 6, 8, 16
TINY = FCrPConfig(down_dims=(16, 32), n_groups=4, point_dims=(8, 16), point_out_dim=8,
                  proprio_dim=8, flow_dim=8, step_embed_dim=8, horizon=H, n_crop_points=P)


def random_params(model, *args, seed=0, scale=0.3):
    """Parameters of ``model`` drawn in numpy (shapes from eval_shape: nothing is compiled)."""
    shapes = jax.eval_shape(model.init, jax.random.key(0), *args)["params"]
    r = np.random.default_rng(seed)
    return jax.tree.map(lambda s: jnp.asarray(r.normal(0, scale, s.shape), s.dtype), shapes)


def _obs(seed=0):
    r = np.random.default_rng(seed)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return PolicyObs(points=f32(r.normal(size=(B, S, P, 3))),
                     points_mask=jnp.asarray(np.arange(P) < 20).at[None, None].get()
                     .repeat(B, 0).repeat(S, 1),
                     proprio=f32(r.normal(size=(B, S, 9))), flow=f32(r.normal(size=(B, Q, T, 3))),
                     flow_mask=jnp.asarray(np.arange(Q) < 4)[None].repeat(B, 0),
                     exec_mask=jnp.asarray(np.arange(H) < 5, jnp.float32)[None].repeat(B, 0))


@pytest.fixture(scope="module")
def net():
    model = FCrPNet(TINY)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(B, H, 4)), jnp.float32)
    t = jnp.array([3, 70])
    params = random_params(model, x, t, _obs())
    apply = jax.jit(lambda p, o, cfg=None: model.apply({"params": p}, x, t, o))
    return model, params, apply, x, t


def test_shapes_and_condition_size(net):
    model, params, apply, x, t = net
    assert apply(params, _obs()).shape == (B, H, 4)
    cond = jax.eval_shape(lambda p, o: model.apply({"params": p}, o, method=FCrPNet.encode),
                          params, _obs())
    assert cond.shape == (B, S * (8 + 8) + 8)


def test_padded_points_and_queries_do_not_matter(net):
    _, params, apply, _, _ = net
    base = _obs()
    ref = apply(params, base)
    junk = base._replace(points=base.points.at[:, :, 20:].set(1e3),
                         flow=base.flow.at[:, 4:].set(-1e3))
    np.testing.assert_allclose(apply(params, junk), ref, atol=1e-5)


def test_point_and_query_order_does_not_matter(net):
    _, params, apply, _, _ = net
    base = _obs()
    perm_p = np.r_[np.random.default_rng(0).permutation(20), np.arange(20, P)]
    perm_q = np.r_[np.random.default_rng(1).permutation(4), np.arange(4, Q)]
    shuffled = base._replace(points=base.points[:, :, perm_p], flow=base.flow[:, perm_q])
    np.testing.assert_allclose(apply(params, shuffled), apply(params, base), atol=1e-5)


def test_inputs_reach_the_output(net):
    _, params, apply, _, _ = net
    base = _obs()
    ref = np.asarray(apply(params, base))
    other = _obs(5)
    for field in ("points", "proprio", "flow", "exec_mask"):
        changed = base._replace(**{field: getattr(other, field) if field != "exec_mask"
                                   else 1.0 - base.exec_mask})
        assert np.abs(np.asarray(apply(params, changed)) - ref).max() > 1e-4, field


@pytest.mark.parametrize("switch,field", [("use_point_cloud", "points"), ("use_flow", "flow")])
def test_ablation_switches_remove_an_input(switch, field):
    cfg = dataclasses.replace(TINY, down_dims=(16,), **{switch: False})
    model = FCrPNet(cfg)
    x = jnp.zeros((B, H, 4))
    t = jnp.zeros((B,), jnp.int32)
    params = random_params(model, x, t, _obs())
    apply = jax.jit(lambda o: model.apply({"params": params}, x, t, o))
    a = apply(_obs())
    b = apply(_obs()._replace(**{field: getattr(_obs(9), field)}))
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_dp3_sized_unet_has_dp3s_parameter_count():
    # DP3: down dims (512, 1024, 2048), horizon 16, condition 2 obs x (64 + 64), 4-d actions.
    model = ConditionalUnet1D(4, (512, 1024, 2048))
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 16, 4)),
                                               jnp.zeros((1,), jnp.int32), jnp.zeros((1, 256))))
    n = sum(x.size for x in jax.tree.leaves(shapes))
    assert 250e6 < n < 260e6


def test_horizon_must_fit_the_downsampling():
    model = ConditionalUnet1D(4, (8, 16, 32), n_groups=4)
    with pytest.raises(ValueError, match="divisible by 4"):
        model.init(jax.random.key(0), jnp.zeros((1, 18, 4)), jnp.zeros((1,), jnp.int32),
                   jnp.zeros((1, 8)))


def test_bf16_matches_fp32_with_the_same_params(net):
    _, params, apply, x, t = net
    bf = FCrPNet(dataclasses.replace(TINY, bf16=True))
    out = jax.jit(lambda p, o: bf.apply({"params": p}, x, t, o))(params, _obs())
    ref = apply(params, _obs())
    assert out.dtype == jnp.float32
    assert np.abs(np.asarray(out) - np.asarray(ref)).max() < 0.1 * np.abs(np.asarray(ref)).max()


def test_precomputed_films_give_the_same_output_and_sampled_actions(net):
    from sfcrp_jax import diffusion
    from sfcrp_jax.config import DiffusionConfig
    from sfcrp_jax.policy import sample_actions

    model, params, apply, x, t = net
    obs = _obs()
    # jitted: eagerly each of the UNet's many small ops compiles on its own (slow on 2 cores)
    cond = jax.jit(lambda p, o: model.apply({"params": p}, o, method=FCrPNet.encode))(
        params, obs)
    films_at = jax.jit(lambda p, t_: model.apply({"params": p}, t_, cond, method=FCrPNet.films))
    denoise = jax.jit(lambda p, f: model.apply({"params": p}, x, None, None, obs.exec_mask, f,
                                               method=FCrPNet.denoise))
    films = films_at(params, t)
    features = ConditionalUnet1D(4, TINY.down_dims).block_features()
    assert [f.shape for f in films] == [(B, 2 * c) for c in features]
    inline = apply(params, obs)
    pre = denoise(params, films)
    np.testing.assert_allclose(np.asarray(pre), np.asarray(inline), rtol=1e-5, atol=1e-5)
    # the films really are used: other timesteps' films change the output
    moved = denoise(params, films_at(params, t[::-1]))
    assert np.abs(np.asarray(moved) - np.asarray(inline)).max() > 1e-3
    dcfg = DiffusionConfig(num_inference_steps=4)
    sched = diffusion.schedule_from_config(dcfg)
    key = jax.random.key(3)
    acts = {}
    for flag in (True, False):
        icfg = dataclasses.replace(MODULE, film_precompute=flag)
        acts[flag] = np.asarray(jax.jit(lambda p, o: sample_actions(
            p, model, o, key, sched, dcfg, icfg))(params, obs))
    np.testing.assert_allclose(acts[True], acts[False], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="FiLM projections"):
        model.apply({"params": params}, x, None, None, obs.exec_mask, films[:-1],
                    method=FCrPNet.denoise)


def test_command_buffer_setting_reaches_the_jit_and_bad_values_name_the_key():
    from sfcrp_jax.infer import COMMAND_BUFFERS, compiler_options

    assert compiler_options(InferConfig()) is None  # XLA's defaults: no options passed
    cfg = InferConfig(command_buffers="all")
    assert compiler_options(cfg) == COMMAND_BUFFERS["all"]
    assert "WHILE" in COMMAND_BUFFERS["all"]["xla_gpu_enable_command_buffer"]
    # XLA accepts every set (a bad enum name would fail here, on any backend)
    for opts in COMMAND_BUFFERS.values():
        assert float(jax.jit(lambda x: x * 2, compiler_options=opts or None)(1.0)) == 2.0
    with pytest.raises(ValueError, match=r"command_buffers='graphs'"):
        compiler_options(InferConfig(command_buffers="graphs"))


def test_gemm_search_setting_merges_with_command_buffers_and_bad_values_name_the_key():
    from sfcrp_jax.infer import compiler_options

    cfg = InferConfig(gemm_search="exhaustive", command_buffers="off")
    opts = compiler_options(cfg)
    assert opts == {"xla_gpu_enable_command_buffer": "", "xla_gpu_exhaustive_tiling_search": True}
    # XLA knows both options (a misspelt one fails to compile)
    assert float(jax.jit(lambda x: x * 2, compiler_options=opts)(1.0)) == 2.0
    with pytest.raises(ValueError, match=r"gemm_search='full'"):
        compiler_options(InferConfig(gemm_search="full"))


def _loop_dots(icfg):
    """dot_generals inside the sampler's scan body of ``sample_actions`` (traced, not compiled)."""
    from sfcrp_jax import diffusion
    from sfcrp_jax.config import DiffusionConfig
    from sfcrp_jax.policy import sample_actions

    model, dcfg = FCrPNet(TINY), DiffusionConfig(num_inference_steps=4)
    x, t = jnp.zeros((B, H, 4)), jnp.zeros((B,), jnp.int32)
    params = jax.eval_shape(model.init, jax.random.key(0), x, t, _obs())["params"]
    jaxpr = jax.make_jaxpr(lambda p: sample_actions(
        p, model, _obs(), jax.random.key(0), diffusion.schedule_from_config(dcfg), dcfg,
        icfg))(params)

    def subjaxprs(v):
        if hasattr(v, "eqns"):
            yield v
        elif hasattr(v, "jaxpr"):
            yield v.jaxpr
        elif isinstance(v, (tuple, list)):
            for x in v:
                yield from subjaxprs(x)

    def count(jp, inside):
        n = 0
        for eqn in jp.eqns:
            n += inside and eqn.primitive.name == "dot_general"
            for v in eqn.params.values():
                for sub in subjaxprs(v):
                    n += count(sub, inside or eqn.primitive.name == "scan")
        return n

    return count(jaxpr.jaxpr, False)


def test_precomputed_films_leave_only_the_convolutions_in_the_sampling_loop():
    n_blocks = len(ConditionalUnet1D(4, TINY.down_dims).block_features())
    inline = _loop_dots(dataclasses.replace(MODULE, film_precompute=False))
    pre = _loop_dots(MODULE)
    # per step: 12 FiLM projections (one per residual block) + the 2-layer step-embedding MLP
    assert inline - pre == n_blocks + 2
    assert pre > 0
