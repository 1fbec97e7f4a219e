"""DP3-style zarr import and the ``sfcrp data`` commands."""
import numpy as np
import pytest
import zarr

from sfcrp_jax.cli import main
from sfcrp_jax.data.dp3_import import import_dp3
from sfcrp_jax.data.store import DatasetReader, DatasetWriter, StoreError
from sfcrp_jax.data.synthetic import synthetic_episode

ENDS = np.array([10, 22, 30])


def _dp3(path, channels, rng):
    g = zarr.open_group(str(path), mode="w", zarr_format=2)  # DP3 files are zarr v2
    pc = rng.random((30, 64, channels)).astype(np.float32)
    if channels == 6:
        pc[..., 3:] *= 255.0
    state = rng.random((30, 9)).astype(np.float32)
    action = rng.random((30, 4)).astype(np.float32)
    g.create_array("data/point_cloud", data=pc, chunks=(8, 64, channels))
    g.create_array("data/state", data=state, chunks=(8, 9))
    g.create_array("data/action", data=action, chunks=(8, 4))
    g.create_array("meta/episode_ends", data=ENDS)
    return pc, state, action


@pytest.mark.parametrize("channels", [6, 3])
def test_import_dp3(tmp_path, channels):
    pc, state, action = _dp3(tmp_path / "dp3.zarr", channels, np.random.default_rng(0))
    cols = [3, 4, 5] if channels == 6 else None
    names = import_dp3(tmp_path / "dp3.zarr", tmp_path / "out", "stack", task_id=2,
                       gripper_columns=cols)
    assert names == ["ep_000000", "ep_000001", "ep_000002"]
    r = DatasetReader(tmp_path / "out")
    for i, (lo, hi) in enumerate(zip(np.r_[0, ENDS[:-1]], ENDS)):
        ep = r.load(i)
        assert ep.embodiment == "robot" and ep.task_id == 2 and ep.tracks.shape == (0, hi - lo, 3)
        assert ep.points.shape == (hi - lo, 64, 7) and ep.points_mask.all()
        np.testing.assert_array_equal(ep.points[..., :3], pc[lo:hi, :, :3])
        if channels == 6:
            np.testing.assert_allclose(ep.points[..., 3:6], pc[lo:hi, :, 3:6] / 255.0, rtol=1e-6)
            np.testing.assert_array_equal(ep.proprio, np.repeat(state[lo:hi, None, 3:6], 3, 1))
        else:
            assert not ep.points[..., 3:6].any() and not ep.proprio.any()
        assert not ep.points[..., 6].any()
        np.testing.assert_array_equal(ep.action, action[lo:hi])
        np.testing.assert_array_equal(ep.extras["state"], state[lo:hi])
        assert bool(ep.extras["proprio_known"][0]) == (cols is not None)


def test_import_dp3_rejects_bad_input(tmp_path):
    g = zarr.open_group(str(tmp_path / "bad.zarr"), mode="w", zarr_format=2)
    g.create_array("data/point_cloud", data=np.zeros((5, 8, 3), np.float32))
    with pytest.raises(StoreError, match="'data/state' is missing"):
        import_dp3(tmp_path / "bad.zarr", tmp_path / "out", "t")
    g.create_array("data/state", data=np.zeros((5, 2), np.float32))
    g.create_array("data/action", data=np.zeros((5, 2), np.float32))
    g.create_array("meta/episode_ends", data=np.array([3, 4]))
    with pytest.raises(StoreError, match="episode_ends"):
        import_dp3(tmp_path / "bad.zarr", tmp_path / "out", "t")
    assert main(["data", "import-dp3", str(tmp_path / "nowhere"), str(tmp_path / "o"),
                 "--task", "t"]) == 1


def test_data_info_and_import_commands(tmp_path, capsys):
    rng = np.random.default_rng(1)
    with DatasetWriter(tmp_path / "ds") as w:
        for emb, n in (("robot", 2), ("human", 3)):
            for _ in range(n):
                w.append(synthetic_episode(rng, 12, 32, 10, emb, setting=n))
    _dp3(tmp_path / "dp3.zarr", 6, rng)
    assert main(["data", "import-dp3", str(tmp_path / "dp3.zarr"), str(tmp_path / "ds"),
                 "--task", "stack", "--task-id", "3", "--gripper-columns", "0,1,2"]) == 0
    assert "imported 3 episodes" in capsys.readouterr().out
    assert main(["data", "info", str(tmp_path / "ds")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "8 episodes" in lines[0] and "on disk" in lines[0]
    rows = {tuple(line.split()[:2]): line.split() for line in lines[3:]}
    assert rows[("pick_bowl", "human")][2:6] == ["3", "36", "32", "10"]
    assert rows[("pick_bowl", "robot")][2:6] == ["2", "24", "32", "10"]
    assert rows[("stack", "robot")][2:6] == ["3", "30", "64", "0"]
    assert rows[("total", "8")][1:3] == ["8", "90"]
    assert main(["data", "info", str(tmp_path / "dp3.zarr")]) == 1
    assert "not an sfcrp dataset store (for a DP3" in capsys.readouterr().err


def _damaged_store(path):
    """Four good episodes (one with derived arrays), then three of them damaged: a deleted
    episode directory, a chunk overwritten with garbage, a chunk of valid blosc holding NaN."""
    import shutil

    import numcodecs

    rng = np.random.default_rng(2)
    with DatasetWriter(path) as w:
        for _ in range(4):
            w.append(synthetic_episode(rng, 6, 16, 8))
    DatasetReader(path).write_derived(3, "m", {"flow": np.zeros((2, 3), np.float32)})
    shutil.rmtree(path / "episodes" / "ep_000001")
    (path / "episodes/ep_000002/action/c/0/0").write_bytes(b"garbage")
    nan = numcodecs.Blosc(cname="zstd").encode(np.full((1, 16, 7), np.nan, np.float32))
    (path / "episodes/ep_000003/points/c/2/0/0").write_bytes(nan)


def test_data_info_notices_missing_episodes_and_verify_names_each_bad_one(tmp_path, capsys):
    good = tmp_path / "good"
    with DatasetWriter(good) as w:
        w.append(synthetic_episode(np.random.default_rng(0), 6, 16, 8))
    assert main(["data", "verify", str(good), "--quiet"]) == 0
    assert "all 1 episodes read back whole" in capsys.readouterr().out
    bad = tmp_path / "bad"
    _damaged_store(bad)
    assert main(["data", "info", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "1 of 4 episodes listed in the index are missing on disk (ep_000001)" in err
    assert main(["data", "verify", str(bad), "--quiet"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[-1].endswith("3 of 4 episodes damaged")
    found = {line.split(":")[0]: line for line in out[:-1]}
    assert sorted(found) == ["ep_000001", "ep_000002", "ep_000003"]
    assert "directory is missing" in found["ep_000001"]
    assert "'action'" in found["ep_000002"] and "corrupt" in found["ep_000002"]
    assert "'points'" in found["ep_000003"] and "non-finite" in found["ep_000003"]


def test_import_dp3_is_all_or_nothing(tmp_path, capsys, monkeypatch):
    from sfcrp_jax.data import store as store_mod

    _dp3(tmp_path / "dp3.zarr", 6, np.random.default_rng(0))
    g = zarr.open_group(str(tmp_path / "dp3.zarr"), mode="r+")
    good_action = g["data/action"][:]
    bad = good_action.copy()
    bad[25, 1] = np.nan  # in the last episode
    g["data/action"][:] = bad
    argv = ["data", "import-dp3", str(tmp_path / "dp3.zarr"), str(tmp_path / "new"),
            "--task", "stack"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    assert err.startswith("sfcrp data import-dp3: episode ep_000002") and "'action'" in err
    assert not (tmp_path / "new").exists()  # the store it would have created is not left
    with DatasetWriter(tmp_path / "old") as w:
        w.append(synthetic_episode(np.random.default_rng(1), 6, 16, 8))
    assert main(argv[:3] + [str(tmp_path / "old"), "--task", "stack"]) == 1
    assert len(DatasetReader(tmp_path / "old")) == 1
    # killed while staging the third episode: nothing committed, the next import is whole
    g["data/action"][:] = good_action
    real, calls = store_mod.DatasetWriter._write_episode, []

    def dies(self, work, ep):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        real(self, work, ep)

    monkeypatch.setattr(store_mod.DatasetWriter, "_write_episode", dies)
    with pytest.raises(KeyboardInterrupt):
        import_dp3(tmp_path / "dp3.zarr", tmp_path / "old", "stack")
    monkeypatch.undo()
    assert len(DatasetReader(tmp_path / "old")) == 1
    assert import_dp3(tmp_path / "dp3.zarr", tmp_path / "old", "stack") == [
        "ep_000001", "ep_000002", "ep_000003"]
    assert [e.task_name for e in DatasetReader(tmp_path / "old").episodes] == ["pick_bowl"] + \
        ["stack"] * 3
