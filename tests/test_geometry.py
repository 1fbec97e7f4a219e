"""Geometry functions against small numpy references, plus masking and edge cases."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax import geometry as geo


# ----------------------------------------------------------------------------- references
def fps_ref(xyz, mask, n, start=None):
    """Plain-loop FPS with the same tie rules: chosen points are never re-chosen."""
    valid_idx = np.flatnonzero(mask)
    start = valid_idx[0] if start is None else start
    dist = np.where(mask, np.inf, -np.inf)
    idx = [start]
    for _ in range(1, min(n, len(valid_idx))):
        d = ((xyz - xyz[idx[-1]]) ** 2).sum(-1)
        dist = np.minimum(dist, d)
        dist[idx] = -1.0
        idx.append(int(np.argmax(dist)))
    return np.array(idx)


def knn_ref(q, p, mask, k):
    d = ((q[:, None] - p[None]) ** 2).sum(-1)
    d[:, ~mask] = np.inf
    return np.argsort(d, axis=1, kind="stable")[:, :k]


def random_cloud(rng, n, c=3, p_valid=0.7):
    pts = rng.normal(size=(n, c)).astype(np.float32)
    mask = rng.random(n) < p_valid
    return pts, mask


# ----------------------------------------------------------------------------- FPS
@pytest.mark.parametrize("seed", range(4))
def test_fps_matches_reference(seed):
    rng = np.random.default_rng(seed)
    pts, mask = random_cloud(rng, 200, c=7)
    idx, valid = geo.farthest_point_sample(pts, mask, 32)
    np.testing.assert_array_equal(np.asarray(idx), fps_ref(pts[:, :3], mask, 32))
    assert np.all(valid)
    assert np.all(mask[np.asarray(idx)])


def test_fps_fewer_valid_than_n_marks_surplus_invalid():
    rng = np.random.default_rng(0)
    pts, _ = random_cloud(rng, 50)
    mask = np.zeros(50, bool)
    mask[[3, 17, 40]] = True
    idx, valid = geo.farthest_point_sample(pts, mask, 8)
    idx, valid = np.asarray(idx), np.asarray(valid)
    assert valid.tolist() == [True] * 3 + [False] * 5
    assert sorted(idx[valid]) == [3, 17, 40]


def test_fps_all_masked_and_single_point():
    pts = np.ones((10, 3), np.float32)
    _, valid = geo.farthest_point_sample(pts, np.zeros(10, bool), 4)
    assert not np.asarray(valid).any()
    m = np.zeros(10, bool)
    m[6] = True
    idx, valid = geo.farthest_point_sample(pts, m, 4)
    assert int(idx[0]) == 6 and np.asarray(valid).tolist() == [True, False, False, False]


def test_fps_duplicate_points_are_distinct_indices():
    pts = np.repeat(np.eye(3, dtype=np.float32), 4, axis=0)  # 3 positions, 4 copies each
    idx, valid = geo.farthest_point_sample(pts, np.ones(12, bool), 6)
    idx = np.asarray(idx)
    assert np.all(valid) and len(set(idx.tolist())) == 6
    # the first three picks cover the three distinct positions
    assert len({tuple(p) for p in pts[idx[:3]]}) == 3


def test_fps_random_start_is_valid_and_keyed():
    rng = np.random.default_rng(1)
    pts, mask = random_cloud(rng, 100)
    starts = set()
    for s in range(8):
        idx, _ = geo.farthest_point_sample(pts, mask, 5, key=jax.random.PRNGKey(s))
        idx = np.asarray(idx)
        assert mask[idx].all()
        np.testing.assert_array_equal(idx, fps_ref(pts, mask, 5, start=idx[0]))
        starts.add(int(idx[0]))
    assert len(starts) > 1
    a, _ = geo.farthest_point_sample(pts, mask, 5, key=jax.random.PRNGKey(3))
    b, _ = geo.farthest_point_sample(pts, mask, 5, key=jax.random.PRNGKey(3))
    np.testing.assert_array_equal(a, b)


def test_fps_vmap_equals_loop():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(3, 64, 3)).astype(np.float32)
    mask = rng.random((3, 64)) < 0.6
    idx, _ = jax.vmap(geo.farthest_point_sample, in_axes=(0, 0, None))(pts, mask, 10)
    for b in range(3):
        np.testing.assert_array_equal(idx[b], fps_ref(pts[b], mask[b], 10))


# ----------------------------------------------------------------------------- kNN / ball query
@pytest.mark.parametrize("seed", range(3))
def test_knn_sets_equal_argsort(seed):
    rng = np.random.default_rng(seed)
    pts, mask = random_cloud(rng, 120)
    q = rng.normal(size=(15, 3)).astype(np.float32)
    idx, d2, valid = geo.knn(q, pts, mask, 8)
    ref = knn_ref(q, pts, mask, 8)
    for a, b in zip(np.asarray(idx), ref):
        assert set(a.tolist()) == set(b.tolist())
    assert np.asarray(valid).all()
    true_d2 = ((q[:, None] - pts[np.asarray(idx)]) ** 2).sum(-1)
    np.testing.assert_allclose(np.asarray(d2), true_d2, rtol=1e-5, atol=1e-6)
    assert np.all(np.diff(np.asarray(d2), axis=1) >= 0)


def test_knn_never_returns_masked_points_and_pads_when_few_valid():
    rng = np.random.default_rng(5)
    pts, _ = random_cloud(rng, 40)
    mask = np.zeros(40, bool)
    mask[[1, 9, 30]] = True
    q = rng.normal(size=(4, 3)).astype(np.float32)
    idx, d2, valid = geo.knn(q, pts, mask, 5)
    idx, valid = np.asarray(idx), np.asarray(valid)
    assert valid[:, :3].all() and not valid[:, 3:].any()
    assert mask[idx].all()  # padding repeats a real neighbour
    assert np.isfinite(np.asarray(d2)).all()


def test_ball_query_radius_and_padding():
    rng = np.random.default_rng(3)
    pts, mask = random_cloud(rng, 300)
    q = rng.normal(size=(20, 3)).astype(np.float32)
    r, k = 0.6, 6
    idx, valid = geo.ball_query(q, pts, mask, r, k)
    idx, valid = np.asarray(idx), np.asarray(valid)
    d = np.sqrt(((q[:, None] - pts[None]) ** 2).sum(-1))
    for i in range(len(q)):
        inside = np.flatnonzero(mask & (d[i] < r))
        expect = inside[:k]
        np.testing.assert_array_equal(idx[i, : len(expect)], expect)
        assert valid[i].sum() == len(expect)
        if len(expect):
            assert np.all(idx[i, len(expect):] == expect[0])
    assert (d[np.arange(len(q))[:, None], idx][valid] < r).all()


def test_ball_query_no_neighbour():
    pts = np.zeros((5, 3), np.float32)
    idx, valid = geo.ball_query(np.full((1, 3), 9.0, np.float32), pts, np.ones(5, bool), 0.1, 3)
    assert not np.asarray(valid).any() and np.asarray(idx).tolist() == [[0, 0, 0]]


def test_group_relative_coordinates_all_channels():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(30, 7)).astype(np.float32)
    centres = pts[[0, 5]][:, :3]
    idx = rng.integers(0, 30, size=(2, 4))
    g = np.asarray(geo.group(pts, centres, idx))
    np.testing.assert_allclose(g[..., :3], pts[idx][..., :3] - centres[:, None], atol=1e-6)
    np.testing.assert_array_equal(g[..., 3:], pts[idx][..., 3:])


# ----------------------------------------------------------------------------- crop / grid
@pytest.mark.parametrize("method", ["random", "fps", "first"])
def test_crop_box_inside_and_complete(method):
    rng = np.random.default_rng(6)
    pts, mask = random_cloud(rng, 400, c=7)
    centre = np.array([0.2, -0.1, 0.0], np.float32)
    half = np.array([0.5, 0.7, 0.6], np.float32)
    inside = mask & np.all(np.abs(pts[:, :3] - centre) <= half, axis=1)
    key = jax.random.PRNGKey(0) if method == "random" else None
    for n_out in (8, int(inside.sum()) + 5):
        crop, cmask, idx = geo.crop_box(pts, mask, centre, half, n_out, key=key, method=method)
        crop, cmask, idx = map(np.asarray, (crop, cmask, idx))
        assert cmask.sum() == min(n_out, inside.sum())
        assert inside[idx[cmask]].all()
        assert len(set(idx[cmask].tolist())) == cmask.sum()
        np.testing.assert_array_equal(crop[cmask], pts[idx[cmask]])
        assert (crop[~cmask] == 0).all()
        if n_out > inside.sum():
            assert set(idx[cmask].tolist()) == set(np.flatnonzero(inside).tolist())


def test_crop_box_empty_returns_false_mask_no_nan():
    pts = np.zeros((20, 7), np.float32)
    crop, cmask, _ = geo.crop_box(pts, np.ones(20, bool), np.full(3, 5.0), 0.1, 6)
    assert not np.asarray(cmask).any() and np.isfinite(np.asarray(crop)).all()


def test_crop_box_random_is_keyed():
    rng = np.random.default_rng(7)
    pts, mask = random_cloud(rng, 300)
    a = geo.crop_box(pts, mask, np.zeros(3), 1.0, 16, key=jax.random.PRNGKey(1))[2]
    b = geo.crop_box(pts, mask, np.zeros(3), 1.0, 16, key=jax.random.PRNGKey(1))[2]
    c = geo.crop_box(pts, mask, np.zeros(3), 1.0, 16, key=jax.random.PRNGKey(2))[2]
    np.testing.assert_array_equal(a, b)
    assert set(np.asarray(a).tolist()) != set(np.asarray(c).tolist())


def test_grid_queries_one_per_voxel():
    rng = np.random.default_rng(8)
    pts = rng.uniform(0, 0.1, size=(500, 3)).astype(np.float32)
    mask = rng.random(500) < 0.8
    voxel = 0.03
    q, qm = geo.grid_queries(pts, mask, voxel, 128)
    q, qm = np.asarray(q), np.asarray(qm)
    cells_all = {tuple(c) for c in np.floor(pts[mask] / voxel).astype(int)}
    cells_q = [tuple(c) for c in np.floor(q[qm] / voxel).astype(int)]
    assert len(cells_q) == len(set(cells_q)) == len(cells_all)  # every voxel exactly once
    # each query is a valid point, the one nearest its voxel centre
    valid_pts = pts[mask]
    for qq in q[qm]:
        assert np.min(np.abs(valid_pts - qq).sum(1)) == 0
        cell = np.floor(qq / voxel)
        members = valid_pts[np.all(np.floor(valid_pts / voxel) == cell, axis=1)]
        dc = ((members - (cell + 0.5) * voxel) ** 2).sum(1)
        assert np.isclose(((qq - (cell + 0.5) * voxel) ** 2).sum(), dc.min())


def test_grid_queries_caps_at_max_q_and_handles_empty():
    rng = np.random.default_rng(9)
    pts = rng.uniform(0, 1, size=(400, 3)).astype(np.float32)
    q, qm = geo.grid_queries(pts, np.ones(400, bool), 0.05, 16)
    q, qm = np.asarray(q), np.asarray(qm)
    assert qm.all()
    cells = [tuple(c) for c in np.floor(q / 0.05).astype(int)]
    assert len(set(cells)) == 16
    _, qm = geo.grid_queries(pts, np.zeros(400, bool), 0.05, 16)
    assert not np.asarray(qm).any()


def test_masked_values_never_matter():
    """Changing the coordinates of masked points changes no output."""
    rng = np.random.default_rng(10)
    pts, mask = random_cloud(rng, 150)
    pts2 = pts.copy()
    pts2[~mask] = rng.normal(size=((~mask).sum(), 3)) * 0.01
    q = rng.normal(size=(6, 3)).astype(np.float32)
    for f in (
        lambda p: geo.farthest_point_sample(p, mask, 20),
        lambda p: geo.knn(q, p, mask, 5)[:2],
        lambda p: geo.ball_query(q, p, mask, 0.8, 5),
        lambda p: geo.crop_box(p, mask, np.zeros(3), 0.8, 12)[:2],
        lambda p: geo.grid_queries(p, mask, 0.3, 32),
    ):
        for a, b in zip(f(pts), f(pts2)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_batched_crop_is_vmap():
    rng = np.random.default_rng(11)
    pts = rng.normal(size=(4, 100, 7)).astype(np.float32)
    mask = rng.random((4, 100)) < 0.7
    centres = rng.normal(size=(4, 3)).astype(np.float32) * 0.3
    crop, cm, _ = jax.jit(jax.vmap(lambda p, m, c: geo.crop_box(p, m, c, 0.8, 10)))(pts, mask, centres)
    for b in range(4):
        c1, m1, _ = geo.crop_box(pts[b], mask[b], centres[b], 0.8, 10)
        np.testing.assert_array_equal(crop[b], c1)
        np.testing.assert_array_equal(cm[b], m1)
