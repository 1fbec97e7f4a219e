"""SFCr forward pass: shapes, masking, permutation equivariance, grad and vmap, group drop."""
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax.config import ConfigError, SFCrConfig
from sfcrp_jax.nn.sfcr import (ROBOT_COLOUR, drop_robot_groups, group_cloud, group_indices,
                               init_sfcr, segment_cloud, sfcr_apply, sfcr_offsets)

CFG = SFCrConfig(n_groups=16, group_size=8, pointnet_dims=(16, 32), d_model=32, n_heads=4,
                 n_layers=2, mlp_ratio=2, horizon=4, n_tasks=3)
N, Q = 256, 12


def make_scene(seed, n_valid=200, q_valid=9):
    rng = np.random.default_rng(seed)
    cloud = np.zeros((N, 7), np.float32)
    cloud[:, :3] = rng.uniform(-0.3, 0.3, (N, 3))
    cloud[:, 3:6] = rng.uniform(0, 1, (N, 3))
    cloud[:, 6] = (cloud[:, 0] > 0.15).astype(np.float32)
    mask = np.arange(N) < n_valid
    queries = rng.uniform(-0.3, 0.3, (Q, 3)).astype(np.float32)
    qmask = np.arange(Q) < q_valid
    return cloud, mask, queries, qmask


@pytest.fixture(scope="module")
def params():
    return init_sfcr(jax.random.PRNGKey(0), CFG, N, Q)


@pytest.fixture(scope="module")
def apply():
    return jax.jit(partial(sfcr_apply, config=CFG))


def test_shapes_and_padding_rows(params, apply):
    cloud, mask, q, qm = make_scene(0)
    out = apply(params, cloud, mask, q, qm, 1)
    assert out.shape == (Q, CFG.horizon, 3) and out.dtype == jnp.float32
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[~qm], 0.0)


def test_padded_points_and_queries_never_matter(params, apply):
    cloud, mask, q, qm = make_scene(1)
    base = apply(params, cloud, mask, q, qm, 2)
    rng = np.random.default_rng(5)
    cloud2, q2 = cloud.copy(), q.copy()
    cloud2[~mask] = rng.normal(0, 50, cloud2[~mask].shape)
    q2[~qm] = rng.normal(0, 50, q2[~qm].shape)
    np.testing.assert_array_equal(apply(params, cloud2, mask, q2, qm, 2), base)


def test_permutation_equivariance_over_queries(params, apply):
    cloud, mask, q, qm = make_scene(2)
    base = np.asarray(apply(params, cloud, mask, q, qm, 0))
    perm = np.random.default_rng(0).permutation(Q)
    out = np.asarray(apply(params, cloud, mask, q[perm], qm[perm], 0))
    np.testing.assert_allclose(out, base[perm], atol=1e-5)


def test_task_token_changes_prediction(params, apply):
    cloud, mask, q, qm = make_scene(3)
    assert not np.allclose(apply(params, cloud, mask, q, qm, 0), apply(params, cloud, mask, q, qm, 1))


def test_grad_wrt_query_positions(params):
    cloud, mask, q, qm = make_scene(4)

    def f(queries):
        return jnp.sum(sfcr_apply(params, cloud, mask, queries, qm, 1, config=CFG)[..., 2])

    g, f = jax.jit(jax.grad(f))(jnp.asarray(q)), jax.jit(f)
    assert g.shape == q.shape and np.all(np.isfinite(g))
    assert np.abs(g[qm]).sum() > 0
    np.testing.assert_array_equal(g[~qm], 0.0)
    # central finite difference along one coordinate of one valid query
    eps = 1e-3
    dq = np.zeros_like(q)
    dq[0, 1] = eps
    fd = (f(q + dq) - f(q - dq)) / (2 * eps)
    np.testing.assert_allclose(g[0, 1], fd, rtol=5e-2, atol=1e-3)


def test_vmap_over_clouds_matches_loop(params, apply):
    scenes = [make_scene(10 + i, n_valid=150 + 30 * i, q_valid=5 + i) for i in range(3)]
    stacked = [np.stack(x) for x in zip(*scenes)]
    tasks = np.array([0, 1, 2])
    vm = jax.vmap(partial(sfcr_apply, config=CFG), in_axes=(None, 0, 0, 0, 0, 0))
    out = jax.jit(vm)(params, *stacked, tasks)
    for i, s in enumerate(scenes):
        np.testing.assert_allclose(out[i], apply(params, *s, tasks[i]), atol=1e-5)


def test_segmentation_recolour_and_wo_sg():
    cloud, _, _, _ = make_scene(5)
    seg = np.asarray(segment_cloud(jnp.asarray(cloud), CFG))
    robot = cloud[:, 6] > 0.5
    np.testing.assert_array_equal(seg[robot, 3:6], np.broadcast_to(ROBOT_COLOUR, (robot.sum(), 3)))
    np.testing.assert_array_equal(seg[~robot], cloud[~robot])
    raw = np.asarray(segment_cloud(jnp.asarray(cloud), SFCrConfig(seg_recolour=False)))
    np.testing.assert_array_equal(raw[:, :6], cloud[:, :6])
    np.testing.assert_array_equal(raw[:, 6], 0.0)


def test_group_drop_only_mostly_robot_groups_and_only_in_training(params):
    cloud, mask, q, qm = make_scene(6)
    _, _, nbr_valid, valid, frac = group_cloud(jnp.asarray(cloud), jnp.asarray(mask), CFG)
    assert np.all(nbr_valid[valid].sum(-1) == CFG.group_size)
    robot = np.asarray(frac) > CFG.robot_group_fraction
    assert robot.any() and (~robot).any()
    keeps = np.stack([np.asarray(drop_robot_groups(jax.random.PRNGKey(i), valid, frac, CFG))
                      for i in range(64)])
    assert keeps[:, ~robot & np.asarray(valid)].all()
    rate = 1 - keeps[:, robot].mean()
    assert 0.35 < rate < 0.65  # p = 0.5
    f = jax.jit(partial(sfcr_apply, config=CFG, train=True))
    a = f(params, cloud, mask, q, qm, 0, key=jax.random.PRNGKey(1))
    b = f(params, cloud, mask, q, qm, 0, key=jax.random.PRNGKey(2))
    assert not np.allclose(a, b)
    with pytest.raises(ValueError, match="PRNG key"):
        sfcr_apply(params, cloud, mask, q, qm, 0, config=CFG, train=True)


def test_bf16_compute_close_to_fp32(params):
    cloud, mask, q, qm = make_scene(7)
    cfg16 = SFCrConfig(**{**CFG.__dict__, "bf16": True})
    a = jax.jit(partial(sfcr_apply, config=CFG))(params, cloud, mask, q, qm, 1)
    b = jax.jit(partial(sfcr_apply, config=cfg16))(params, cloud, mask, q, qm, 1)
    assert b.dtype == jnp.float32
    assert jax.tree.leaves(params)[0].dtype == jnp.float32
    np.testing.assert_allclose(b, a, atol=0.05 * float(jnp.abs(a).max()) + 1e-3)


def test_precomputed_group_indices_give_the_same_output(params, apply):
    """FPS + kNN computed outside (vmapped, once per cloud) and passed in: the same offsets,
    in training mode with the group drop, as the model computing them itself."""
    scenes = [make_scene(20 + i) for i in range(2)]
    cloud, mask, q, qm = (np.stack(x) for x in zip(*scenes))
    tasks, keys = np.array([0, 2]), jax.random.split(jax.random.PRNGKey(3), 2)

    @jax.jit
    def both(p):
        f = partial(sfcr_offsets, p, config=CFG, train=True)
        idx = jax.vmap(partial(group_indices, config=CFG))(cloud, mask)
        own = jax.vmap(lambda *a: f(*a[:-1], key=a[-1]))(cloud, mask, q, qm, tasks, keys)
        given = jax.vmap(lambda *a: f(*a[:-2], key=a[-2], indices=a[-1]))(
            cloud, mask, q, qm, tasks, keys, idx)
        return own, given

    own, given = both(params)
    np.testing.assert_allclose(given, own, rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(own)).max() > 0


def test_knn_method_config_gives_the_same_groups_and_is_checked():
    cloud, mask, _, _ = make_scene(8)
    base = group_indices(jnp.asarray(cloud), jnp.asarray(mask), CFG)
    for method in ("rounds", "fused_lex"):
        other = group_indices(jnp.asarray(cloud), jnp.asarray(mask),
                              SFCrConfig(**{**CFG.__dict__, "knn_method": method}))
        jax.tree.map(np.testing.assert_array_equal, base, other)
    with pytest.raises(ConfigError, match="sfcr.knn_method"):
        group_indices(jnp.asarray(cloud), jnp.asarray(mask),
                      SFCrConfig(**{**CFG.__dict__, "knn_method": "sorted"}))


def test_attention_impls_agree_and_are_checked(params, apply):
    """jax.nn.dot_product_attention (the form the fused cuDNN kernel takes on a GPU) gives the
    flax attention's offsets with padded queries and dropped memory tokens; bad names and cuDNN
    without bf16 are config errors."""
    scenes = [make_scene(30 + i, n_valid=150 + 40 * i, q_valid=5 + 3 * i) for i in range(2)]
    cloud, mask, q, qm = (np.stack(x) for x in zip(*scenes))
    cfg_xla = SFCrConfig(**{**CFG.__dict__, "attention_impl": "xla"})
    keys = jax.random.split(jax.random.PRNGKey(4), 2)

    def run(cfg):
        f = partial(sfcr_offsets, params, config=cfg, train=True)
        return jax.jit(jax.vmap(lambda *a: f(*a[:-1], key=a[-1])))(cloud, mask, q, qm,
                                                                   np.array([0, 2]), keys)

    np.testing.assert_allclose(run(cfg_xla), run(CFG), rtol=1e-5, atol=1e-6)
    for bad, match in (({"attention_impl": "flash"}, "attention_impl"),
                       ({"attention_impl": "cudnn"}, "bf16")):
        with pytest.raises(ConfigError, match=match):
            sfcr_apply(params, cloud[0], mask[0], q[0], qm[0], 0,
                       config=SFCrConfig(**{**CFG.__dict__, **bad}))


def test_offset_scale_scales_the_output_linearly(params):
    import dataclasses

    cloud, mask, queries, qmask = make_scene(3)
    scaled = dataclasses.replace(CFG, offset_scale=0.1)
    a = sfcr_offsets(params, cloud, mask, queries, qmask, 1, config=CFG)
    b = sfcr_offsets(params, cloud, mask, queries, qmask, 1, config=scaled)
    np.testing.assert_allclose(np.asarray(b), 0.1 * np.asarray(a), rtol=1e-5, atol=1e-7)


def test_fourier_features_match_numpy_and_feed_the_spatial_encoder():
    import dataclasses

    from sfcrp_jax.nn.sfcr import fourier_features

    xyz = np.random.default_rng(0).uniform(-0.5, 0.5, (5, 3)).astype(np.float32)
    out = np.asarray(fourier_features(jnp.asarray(xyz), 3, 2.0))
    w = 2 * np.pi * 2.0 ** np.arange(3) / 2.0
    ang = (xyz[:, :, None] * w).reshape(5, -1)  # per coordinate, all frequencies
    np.testing.assert_allclose(out, np.c_[xyz, np.sin(ang), np.cos(ang)], rtol=1e-5, atol=1e-6)
    assert fourier_features(jnp.asarray(xyz), 0, 2.0).shape == (5, 3)
    cfg = dataclasses.replace(CFG, pos_freqs=4)
    p = init_sfcr(jax.random.PRNGKey(0), cfg, N, Q)
    assert p["spatial_encoder"]["mlp"]["fc1"]["kernel"].shape[0] == 3 + 6 * 4
    cloud, mask, queries, qmask = make_scene(4)
    out = sfcr_offsets(p, cloud, mask, queries, qmask, 0, config=cfg)
    assert out.shape == (Q, CFG.horizon, 3) and np.isfinite(np.asarray(out)).all()
