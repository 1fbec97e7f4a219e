"""benchmarks/flow_floor.py: the flow-error floor of the scripted experts' randomness, checked on
synthetic tracks whose answer is known."""
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
from flow_floor import floors  # noqa: E402


def _tracks(speeds, T=40):
    """(1, K, T, 3) effector tracks moving along x at ``speeds`` m/frame, and their body poses."""
    t = np.arange(T)[None, :, None]
    eff = np.zeros((len(speeds), T, 3))
    eff[..., 0] = np.asarray(speeds)[:, None] * t[..., 0]
    return eff[None], eff[None].copy(), np.full((1, len(speeds)), T)


def test_identical_rollouts_have_no_floor():
    eff, body, lengths = _tracks([0.01, 0.01, 0.01])
    out = floors(eff, body, lengths, horizon=8, per_episode=5)
    assert out["start_floor_ade_cm"] == 0 and out["matched_floor_ade_cm"] == 0
    # predicting no motion: the mean of 1..8 frames of 1 cm (those inside the episode)
    assert 3.0 < out["still_ade_cm"] <= 4.5


def test_two_speeds_give_the_pairwise_gap_over_sqrt2():
    eff, body, lengths = _tracks([0.01, 0.02])
    out = floors(eff, body, lengths, horizon=4, per_episode=2)
    # at the start the displacements differ by t cm at frame t: mean over t = 1..4 is 2.5 cm
    np.testing.assert_allclose(out["start_floor_ade_cm"], 2.5 / np.sqrt(2), atol=0.01)
    assert out["start_pairs"] == 2 and out["matched_pairs"] == 4
