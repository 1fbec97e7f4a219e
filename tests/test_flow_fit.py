"""benchmarks/flow_fit.py: the nearest-neighbour yardstick against a numpy reference (exact on a
duplicated episode, the no-motion error on a still one, never its own episode) and the frame
ranges it reports."""
import importlib.util
import pathlib
import sys

import numpy as np

_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(_ROOT / "benchmarks"))
_spec = importlib.util.spec_from_file_location("bench_flow_fit",
                                               _ROOT / "benchmarks" / "flow_fit.py")
fit = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fit)


def _table(futures, episodes, frames):
    """states = the future's last step (so equal states have equal futures)."""
    futures = np.asarray(futures, np.float64)
    xs = futures[:, -1].reshape(len(futures), -1)
    return xs, futures, np.asarray(episodes), np.asarray(frames)


def test_frame_ranges_cover_every_frame_once():
    assert [fit._range_of(f) for f in (0, 7, 8, 23, 24, 47, 48, 500)] == [0, 0, 1, 1, 2, 2, 3, 3]


def test_knn_is_exact_on_a_duplicate_episode_and_skips_its_own():
    rng = np.random.default_rng(0)
    fut = rng.normal(0, 0.05, (4, 5, 3, 3))
    # episodes 0 and 1 are copies; episode 2 differs; frames 0, 10, 30, 60
    train = _table(np.concatenate([fut, fut, fut + 0.3]), [0] * 4 + [1] * 4 + [2] * 4,
                   [0, 10, 30, 60] * 3)
    test = _table(fut, [0] * 4, [0, 10, 30, 60])
    acc = fit.knn_errors(train, test, k=1)
    assert np.allclose(acc[:, 0], 0.0)  # the copy, not itself (it is excluded) nor episode 2
    assert np.allclose(acc[:, 2], 1.0)
    still = np.linalg.norm(fut, axis=-1).mean((1, 2))
    assert np.allclose(acc[:, 1], still)


def test_knn_skips_still_frames_and_averages_k_neighbours():
    moving = np.zeros((1, 4, 3, 3))
    moving[0, :, :, 0] = np.arange(1, 5)[:, None] * 0.02
    still = np.zeros((1, 4, 3, 3))
    train = _table(np.concatenate([moving, moving * 2, still]), [1, 2, 3], [0, 0, 0])
    test = _table(np.concatenate([moving * 1.5, still]), [0, 0], [0, 30])
    acc = fit.knn_errors(train, test, k=2)
    assert acc[2].tolist() == [0.0, 0.0, 0.0]  # the still test frame is skipped
    # the two nearest are moving (x1) and moving (x2): mean x1.5 = the test future
    assert np.isclose(acc[0, 0], 0.0) and acc[0, 2] == 1
