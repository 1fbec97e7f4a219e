"""Limits normaliser: [-1, 1] mapping, constant dimensions, masked fitting, file round trip."""
import numpy as np
import pytest

from sfcrp_jax import normalizer as nz


def test_limits_map_onto_minus_one_one_and_invert():
    lo, hi = np.array([-0.2, 0.0, 1.0]), np.array([0.3, 1.0, 1.0 + 1e-6])
    n = {"action": nz.fit_limits(lo, hi)}
    np.testing.assert_allclose(nz.normalize(n, "action", lo)[:2], [-1, -1], atol=1e-6)
    np.testing.assert_allclose(nz.normalize(n, "action", hi)[:2], [1, 1], atol=1e-6)
    # a constant dimension is not stretched (scale 1), its value maps to -1
    assert n["action"]["scale"][2] == 1.0
    assert nz.normalize(n, "action", lo)[2] == pytest.approx(-1.0)
    x = np.random.default_rng(0).uniform(-1, 2, (5, 3))
    np.testing.assert_allclose(nz.unnormalize(n, "action", nz.normalize(n, "action", x)), x,
                               atol=1e-5)


def test_accumulator_ignores_masked_entries():
    acc = nz.LimitsAccumulator()
    x = np.array([[[0.0, 1.0], [5.0, 5.0]], [[-1.0, 2.0], [-9.0, 9.0]]])  # (B=2, Q=2, D=2)
    acc.update("flow", x, np.array([[True, False], [True, False]]))
    acc.update("flow", np.array([[0.5, 3.0]]))
    np.testing.assert_array_equal(acc.lo["flow"], [-1.0, 1.0])
    np.testing.assert_array_equal(acc.hi["flow"], [0.5, 3.0])
    n = acc.fit()
    np.testing.assert_allclose(nz.normalize(n, "flow", np.array([-1.0, 3.0])), [-1, 1], atol=1e-6)


def test_save_load_round_trip_and_errors(tmp_path):
    n = {"action": nz.fit_limits(np.zeros(4), np.ones(4)),
         "points": nz.fit_limits(-np.ones(3), np.ones(3))}
    path = nz.save(n, tmp_path / "run" / "normalizer.npz")
    back = nz.load(path)
    assert set(back) == {"action", "points"}
    for k in n:
        for part in ("scale", "offset"):
            np.testing.assert_array_equal(back[k][part], n[k][part])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **{"action.scale": np.zeros(4), "action.offset": np.zeros(4)})
    with pytest.raises(ValueError, match="bad.npz.*zero or non-finite scale"):
        nz.load(bad)
    np.savez(bad, **{"action.scale": np.ones(4)})
    with pytest.raises(ValueError, match="needs scale and offset"):
        nz.load(bad)
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        nz.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="not finite"):
        nz.fit_limits(np.array([np.inf]), np.array([1.0]))
