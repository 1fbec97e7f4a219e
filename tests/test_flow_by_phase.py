"""benchmarks/flow_by_phase.py: the phase of each flow-state frame read off the gripper command."""
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
from flow_by_phase import PHASES, frame_phases  # noqa: E402


def _action(closed):
    a = np.zeros((len(closed), 4), np.float32)
    a[:, 3] = closed
    return a


def test_phases_follow_close_and_release():
    # open for 3 frames, closed for 4, open again for 3
    act = _action([0, 0, 0, 1, 1, 1, 1, 0, 0, 0])
    got = frame_phases(act, np.arange(10), 0.5)
    assert [PHASES[p] for p in got] == ["approach"] * 3 + ["holding"] * 4 + ["after"] * 3
    np.testing.assert_array_equal(frame_phases(act, np.array([9, 0, 3]), 0.5), [2, 0, 1])


def test_never_closed_is_approach_and_never_released_is_holding():
    assert not frame_phases(_action([0.2] * 5), np.arange(5), 0.5).any()
    np.testing.assert_array_equal(frame_phases(_action([0, 1, 1]), np.arange(3), 0.5), [0, 1, 1])
