"""evaluate.demo_tables (the ground-truth-flow agent's tables) for every method's config: the DP3
baseline draws t = f + 1 only, so the tables must not ask its sampler for another t."""
import numpy as np
import pytest

from sfcrp_jax import evaluate as ev
from sfcrp_jax.config import load_config
from sfcrp_jax.data.store import DatasetReader, DatasetWriter
from sfcrp_jax.data.synthetic import synthetic_episode
from sfcrp_jax.methods import method_overrides

N_FRAMES = (12, 9)


@pytest.fixture(scope="module")
def reader(tmp_path_factory):
    path = tmp_path_factory.mktemp("tables") / "store"
    rng = np.random.default_rng(0)
    with DatasetWriter(path) as w:
        for n in N_FRAMES:
            w.append(synthetic_episode(rng, n_frames=n, n_points=64, n_tracks=32))
    return DatasetReader(path)


@pytest.mark.parametrize("method", ["ours", "dp3"])
def test_tables_cover_every_frame_of_every_demo(reader, method):
    base = load_config("policy_tiny")
    cfg = load_config("policy_tiny", method_overrides(base, method))
    tabs = ev.demo_tables(reader, cfg)
    n, q, T = max(N_FRAMES), cfg.query.max_queries, cfg.data.horizon
    assert tabs["actions"].shape == (len(N_FRAMES), n, 4)
    assert tabs["flows"]["flow"].shape == (len(N_FRAMES), n, q, T, 3)
    # the shorter demo is padded with its last frame
    np.testing.assert_array_equal(tabs["actions"][1, N_FRAMES[1]:],
                                  np.repeat(tabs["actions"][1, N_FRAMES[1] - 1:N_FRAMES[1]],
                                            n - N_FRAMES[1], axis=0))
