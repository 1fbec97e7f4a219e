"""Flow targets, trajectory width, moving/static query split, in-box queries, ADE/FDE."""
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax import flow
from sfcrp_jax.config import QueryConfig


def np_width(track, valid):
    p = track[valid]
    if len(p) < 2:
        return 0.0
    return max(np.linalg.norm(a - b) for a in p for b in p)


def test_offsets_and_width_match_numpy():
    rng = np.random.default_rng(0)
    tracks = rng.normal(0, 0.1, (5, 7, 3)).astype(np.float32)
    vis = rng.uniform(size=(5, 7)) > 0.3
    np.testing.assert_allclose(flow.flow_offsets(tracks), tracks[:, 1:] - tracks[:, :1], atol=1e-7)
    w = jax.vmap(flow.trajectory_width)(tracks, vis)
    np.testing.assert_allclose(w, [np_width(t, v) for t, v in zip(tracks, vis)], atol=1e-5)


def moving_static_tracks(n_moving, n_static, n_pad, T=4, seed=0):
    rng = np.random.default_rng(seed)
    m = n_moving + n_static + n_pad
    start = rng.uniform(-0.2, 0.2, (m, 1, 3))
    step = np.zeros((m, 1, 3))
    step[:n_moving, 0, 2] = 0.01  # 4 cm over the horizon
    step[n_moving:n_moving + n_static, 0, 0] = 0.001  # 4 mm: static under a 1 cm threshold
    tracks = (start + np.arange(T + 1)[None, :, None] * step).astype(np.float32)
    mask = np.arange(m) < n_moving + n_static
    return tracks, np.ones((m, T + 1), bool), mask


def test_select_queries_moving_static_split():
    tracks, vis, mask = moving_static_tracks(40, 60, 20)
    sel = jax.jit(jax.vmap(partial(flow.select_queries, n_queries=16, threshold=0.01),
                           in_axes=(0, None, None, None)))
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    idx, qmask, moving = map(np.asarray, sel(keys, tracks, vis, mask))
    assert qmask.all()  # 100 usable tracks >= 16
    assert np.all(idx < 100)  # padded tracks never chosen
    for row in idx:
        assert len(set(row)) == 16
    np.testing.assert_array_equal(moving, idx < 40)
    frac = moving.mean(1)
    # round(p_m * Nq) with p_m ~ U(0, 1): the moving share is spread over [0, 1], mean 1/2
    assert abs(frac.mean() - 0.5) < 0.06 and frac.min() <= 0.07 and frac.max() >= 0.93


def test_select_queries_fills_from_other_category_and_pads():
    tracks, vis, mask = moving_static_tracks(3, 5, 12)
    sel = jax.jit(flow.select_queries, static_argnums=(4, 5))
    idx, qmask, moving = sel(jax.random.PRNGKey(1), tracks, vis, mask, 16, 0.01)
    assert qmask.sum() == 8  # every usable track, then padding
    assert set(np.asarray(idx)[np.asarray(qmask)]) == set(range(8))
    assert moving.sum() == 3


def test_random_and_box_queries():
    rng = np.random.default_rng(2)
    starts = rng.uniform(-0.5, 0.5, (300, 3)).astype(np.float32)
    usable = rng.uniform(size=300) > 0.2
    idx, qm = jax.jit(flow.random_queries, static_argnums=2)(jax.random.PRNGKey(0), usable, 32)
    assert qm.all() and usable[np.asarray(idx)].all() and len(set(np.asarray(idx))) == 32
    grip = np.array([0.1, -0.1, 0.0], np.float32)
    qcfg = QueryConfig(box_half_extent=0.15, grid_voxel=0.06, max_queries=64)
    idx, qm = jax.jit(flow.box_track_queries, static_argnums=3)(starts, usable, grip, qcfg)
    idx, qm = np.asarray(idx), np.asarray(qm)
    inside = usable & np.all(np.abs(starts - grip) <= 0.15, -1)
    voxels = {tuple(v) for v in np.floor(starts[inside] / 0.06).astype(int)}
    assert qm.sum() == min(len(voxels), 64) and inside[idx[qm]].all()
    assert len({tuple(v) for v in np.floor(starts[idx[qm]] / 0.06).astype(int)}) == qm.sum()
    cloud = np.c_[starts, np.zeros((300, 4))].astype(np.float32)
    qcfg = QueryConfig(box_half_extent=0.15, grid_voxel=0.05, max_queries=32)
    q, qmask = jax.jit(flow.box_queries, static_argnums=(3, 4))(cloud, usable, grip, qcfg, 128)
    q, qmask = np.asarray(q), np.asarray(qmask)
    assert 0 < qmask.sum() <= 32 and np.all(np.abs(q[qmask] - grip) <= 0.15 + 1e-6)


def test_displacement_sums_match_numpy():
    rng = np.random.default_rng(3)
    pred, target = rng.normal(size=(2, 4, 6, 5, 3)).astype(np.float32)
    valid = rng.uniform(size=(4, 6, 5)) > 0.3
    out = flow.ade_fde(flow.displacement_sums(pred, target, valid))
    err = np.linalg.norm(pred - target, axis=-1)
    np.testing.assert_allclose(out["ade_m"], err[valid].mean(), rtol=1e-5)
    np.testing.assert_allclose(out["fde_m"], err[..., -1][valid[..., -1]].mean(), rtol=1e-5)
    np.testing.assert_allclose(out["ade_cm"], 100 * err[valid].mean(), rtol=1e-5)
    none = flow.ade_fde(flow.displacement_sums(pred, target, np.zeros_like(valid)))
    assert float(none["ade_m"]) == 0.0 and float(none["fde_m"]) == 0.0


def test_moving_static_split_agrees_at_the_threshold():
    """jax (synthetic path) and numpy (store loaders) classify the same tracks the same way,
    including a width exactly at the threshold (moving) and just below it (static)."""
    from sfcrp_jax.data.track_motion import (MOVING, STATIC, static_tracks, trajectory_width,
                                             window_motion)

    thr = 0.5  # exactly representable: widths 0.5 and 0.25 are exact in float32
    tracks = np.zeros((3, 4, 3), np.float32)
    tracks[0, 2, 0] = 0.5    # width == threshold
    tracks[1, 3, 1] = 0.25   # below
    tracks[2, 1, 2] = 0.75   # above
    vis = np.ones((3, 4), bool)
    np.testing.assert_array_equal(trajectory_width(tracks, vis), [0.5, 0.25, 0.75])
    moving_jax = np.asarray(flow.moving_tracks(jnp.asarray(tracks), jnp.asarray(vis), thr))
    np.testing.assert_array_equal(moving_jax, [True, False, True])
    np.testing.assert_array_equal(~static_tracks(tracks, thr), moving_jax)
    assert window_motion(tracks, 3, 1, thr)[:, 0].tolist() == [MOVING, STATIC, MOVING]
