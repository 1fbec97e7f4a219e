"""The kNN methods of geometry.knn agree exactly; the fused ones carry no (Q, N) loop state."""
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax import geometry as geo

K = 8


def knn_lex_ref(q, p, mask, k):
    """Reference order: valid points by (distance, index), then masked points by index."""
    d = ((q[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    d = np.where(mask[None], d, np.inf)
    return np.argsort(d, axis=1, kind="stable")[:, :k]


def clouds():
    """(name, queries, points, mask): masks, duplicate points (exact ties), few valid points."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(96, 3)).astype(np.float32)
    m = rng.random(96) < 0.7
    dup = p.copy()
    dup[40:60] = dup[3]  # 21 copies of one point: ties across a whole k-window
    dup[70:80] = dup[5]
    few = np.zeros(96, bool)
    few[[2, 50, 90]] = True
    grid = np.stack(np.meshgrid(*[np.arange(4.0)] * 3), -1).reshape(-1, 3)[:96]
    grid = np.concatenate([grid, grid])[:96].astype(np.float32)  # many equal distances
    dup_mask = m | (np.arange(96) >= 40)
    dup_mask[3] = True
    q = p[:12]
    return [("random", q, p, m), ("duplicates", dup[:12], dup, dup_mask),
            ("few_valid", q, p, few), ("grid_ties", grid[::8] + 0.5, grid, np.ones(96, bool))]


@pytest.fixture(scope="module")
def batched():
    return {m: jax.jit(jax.vmap(lambda q, p, mk, m=m: geo.knn(q, p, mk, K, method=m)))
            for m in geo.KNN_METHODS}


@pytest.fixture(scope="module")
def results(batched):
    cases = clouds()
    q, p, m = (np.stack([c[i] for c in cases]) for i in (1, 2, 3))
    return cases, {meth: [np.asarray(a) for a in f(q, p, m)] for meth, f in batched.items()}


def test_all_methods_identical(results):
    _, out = results
    first = out[geo.KNN_METHODS[0]]
    for meth in geo.KNN_METHODS[1:]:
        for a, b in zip(first, out[meth]):
            np.testing.assert_array_equal(a, b, err_msg=meth)


def test_order_and_ties_match_reference(results):
    cases, out = results
    idx, sq, valid = out[geo.default_knn_method()]
    for c, (name, q, p, m) in enumerate(cases):
        n_valid = int(m.sum())
        ref = knn_lex_ref(q, p, m, K)
        take = min(K, n_valid)
        np.testing.assert_array_equal(idx[c][:, :take], ref[:, :take], err_msg=name)
        assert valid[c].sum(1).tolist() == [take] * len(q), name
        # surplus slots: invalid, nearest index repeated, sqdist 0
        np.testing.assert_array_equal(idx[c][:, take:], np.repeat(ref[:, :1], K - take, 1))
        np.testing.assert_array_equal(sq[c][:, take:], 0.0)
        true = ((q[:, None] - p[idx[c][:, :take]]) ** 2).sum(-1)
        np.testing.assert_allclose(sq[c][:, :take], true, rtol=1e-6, atol=1e-7, err_msg=name)


def test_duplicates_give_distinct_lowest_indices(results):
    cases, out = results
    names = [c[0] for c in cases]
    idx = out[geo.default_knn_method()][0][names.index("duplicates")]
    assert idx[3].tolist() == [3] + list(range(40, 47))  # the copies of point 3, lowest first


@pytest.mark.parametrize("method", geo.KNN_METHODS)
def test_sqdist_gradient_flows_to_coordinates(method):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(40, 3)).astype(np.float32)
    q = rng.normal(size=(5, 3)).astype(np.float32)
    m = np.ones(40, bool)
    gq, gp = jax.grad(lambda q, p: geo.knn(q, p, m, 4, method=method)[1].sum(), (0, 1))(q, p)
    idx = knn_lex_ref(q, p, m, 4)
    diff = q[:, None] - p[idx]  # (Q, k, 3)
    np.testing.assert_allclose(gq, 2 * diff.sum(1), rtol=1e-5, atol=1e-6)
    ref_p = np.zeros_like(p)
    np.add.at(ref_p, idx.ravel(), -2 * diff.reshape(-1, 3))
    np.testing.assert_allclose(gp, ref_p, rtol=1e-5, atol=1e-6)


def _carried_shapes(hlo: str) -> list[tuple[int, ...]]:
    """Array shapes in the loop state of every while loop in a compiled HLO module."""
    shapes = []
    for line in hlo.splitlines():
        if " while(" in line:
            state = line.split(" while(")[0]
            shapes += [tuple(map(int, d.split(","))) for d in re.findall(r"\[([\d,]+)\]", state)]
    return shapes


def test_fused_methods_carry_no_distance_matrix():
    b, nq, n = 2, 16, 128
    args = (jnp.zeros((b, nq, 3)), jnp.zeros((b, n, 3)), jnp.ones((b, n), bool))
    carried = {}
    for meth in geo.KNN_METHODS:
        f = jax.jit(jax.vmap(lambda q, p, mk, meth=meth: geo.knn(q, p, mk, K, method=meth)))
        carried[meth] = (b, nq, n) in _carried_shapes(f.lower(*args).compile().as_text())
    assert carried["rounds"]  # the check sees the materialised matrix where there is one
    assert not carried["fused_min"] and not carried["fused_lex"]


def test_unknown_method_is_an_error():
    with pytest.raises(ValueError, match="unknown method"):
        geo.knn(np.zeros((2, 3)), np.zeros((10, 3)), np.ones(10, bool), 3, method="sort")
