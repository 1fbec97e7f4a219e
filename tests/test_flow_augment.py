"""Rigid scene augmentation of SFCr batches against a numpy reference and its properties."""
import jax
import numpy as np
import pytest

from sfcrp_jax.config import ConfigError, SFCrConfig, load_config
from sfcrp_jax.flow_augment import augments, rigid_augment
from sfcrp_jax.nn.sfcr import group_indices

CFG = SFCrConfig(aug_shift=0.1, aug_yaw=20.0)


def _batch(seed=0, b=3, n=64, nq=10, t=4):
    rng = np.random.default_rng(seed)
    return {"points": rng.normal(size=(b, n, 7)).astype(np.float32),
            "points_mask": np.ones((b, n), bool),
            "query_points": rng.normal(size=(b, nq, 3)).astype(np.float32),
            "targets": rng.normal(scale=0.05, size=(b, nq, t, 3)).astype(np.float32),
            "task_id": np.zeros((b,), np.int32)}


def _recover(before, after):
    """Per sample: (R, shift) with after_xyz = before_xyz @ R.T + shift, by least squares."""
    out = []
    for x, y in zip(before, after):
        xh = np.concatenate([x, np.ones((len(x), 1))], 1)
        sol, *_ = np.linalg.lstsq(xh, y, rcond=None)
        out.append((sol[:3].T, sol[3]))
    return out


def test_rigid_augment_is_one_yaw_and_xy_shift_per_sample_within_bounds():
    batch = _batch()
    out = jax.device_get(rigid_augment(jax.random.PRNGKey(0), batch, CFG))
    mats = _recover(batch["points"][..., :3], out["points"][..., :3])
    yaws = []
    for i, (rot, shift) in enumerate(mats):
        yaw = np.arctan2(rot[1, 0], rot[0, 0])
        yaws.append(yaw)
        ref = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        np.testing.assert_allclose(rot, ref, atol=1e-5)
        assert abs(np.rad2deg(yaw)) <= 20.0 + 1e-4
        assert np.all(np.abs(shift[:2]) <= 0.1 + 1e-5) and abs(shift[2]) < 1e-5
        # the same motion moves the query starts; offsets only turn
        np.testing.assert_allclose(out["query_points"][i], batch["query_points"][i] @ ref.T + shift,
                                   atol=1e-5)
        np.testing.assert_allclose(out["targets"][i], batch["targets"][i] @ ref.T, atol=1e-6)
    assert len(set(np.round(yaws, 6))) == len(yaws)  # each sample its own draw
    np.testing.assert_array_equal(out["points"][..., 3:], batch["points"][..., 3:])
    np.testing.assert_array_equal(out["points_mask"], batch["points_mask"])


def test_rigid_augment_keeps_distances_so_precomputed_groups_stay_valid():
    batch = _batch(1)
    out = jax.device_get(rigid_augment(jax.random.PRNGKey(1), batch, CFG))
    mask = np.ones((64,), bool)
    for x, y in zip(batch["points"], out["points"]):
        d0 = np.linalg.norm(x[:, None, :3] - x[None, :, :3], axis=-1)
        d1 = np.linalg.norm(y[:, None, :3] - y[None, :, :3], axis=-1)
        np.testing.assert_allclose(d1, d0, atol=1e-5)
    small = SFCrConfig(n_groups=8, group_size=4)
    for x, y in zip(batch["points"], out["points"]):
        for a, b in zip(group_indices(x, mask, small), group_indices(y, mask, small)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_augments_off_by_default_and_ranges_checked():
    assert not augments(SFCrConfig())
    assert augments(SFCrConfig(aug_yaw=5.0)) and augments(SFCrConfig(aug_shift=0.01))
    with pytest.raises(ConfigError, match="sfcr.aug_shift"):
        load_config("quickstart", ["sfcr.aug_shift=-0.1"])
    with pytest.raises(ConfigError, match="sfcr.aug_yaw"):
        load_config("quickstart", ["sfcr.aug_yaw=200"])


def test_flow_loss_trains_on_the_augmented_batch():
    from dataclasses import replace

    from sfcrp_jax.flow_loss import flow_loss
    from sfcrp_jax.nn.sfcr import init_sfcr

    base = SFCrConfig(n_groups=8, group_size=4, pointnet_dims=(8, 16), d_model=16, n_heads=2,
                      n_layers=1, horizon=4, n_tasks=2, group_drop_p=0.0)
    aug = replace(base, aug_shift=0.1, aug_yaw=20.0)
    batch = _batch(2)
    batch["query_mask"] = np.ones((3, 10), bool)
    batch["target_mask"] = np.ones((3, 10, 4), bool)
    params = init_sfcr(jax.random.PRNGKey(0), base, 64, 10)
    key = jax.random.PRNGKey(5)
    plain, _ = flow_loss(params, batch, key, config=base)
    got, _ = flow_loss(params, batch, key, config=aug)
    k_drop, k_aug = jax.random.split(key)
    ref, _ = flow_loss(params, rigid_augment(k_aug, batch, aug), k_drop, config=base)
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    assert abs(float(got) - float(plain)) > 1e-6
