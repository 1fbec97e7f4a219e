"""Dataset store: round trip, windows, validation, foreign/corrupt stores, filters, derived arrays,
atomicity under kill -9."""
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import zarr

from sfcrp_jax.data.store import (DatasetReader, DatasetWriter, EpisodeValidationError,
                                  StoreError)
from sfcrp_jax.data.synthetic import synthetic_episode

FIELDS = ("points", "points_mask", "tracks", "track_visible", "track_query_frame", "proprio",
          "action")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("store") / "ds"
    eps = [
        synthetic_episode(rng, 21, 96, 40, "robot", 0, "pick_bowl", 0),
        synthetic_episode(rng, 17, 96, 40, "human", 0, "pick_bowl", 4),
        synthetic_episode(rng, 19, 80, 30, "robot", 1, "open_drawer", 1, split="test"),
    ]
    eps[0].extras["depth"] = rng.random((21, 6, 8)).astype(np.float32)
    with DatasetWriter(path) as w:
        names = [w.append(e) for e in eps]
    return path, eps, names


def test_round_trip_is_bit_exact(store):
    path, eps, names = store
    assert names == ["ep_000000", "ep_000001", "ep_000002"]
    r = DatasetReader(path)
    for ep, name in zip(eps, names):
        back = r.load(name)
        for f in FIELDS:
            a, b = getattr(ep, f), getattr(back, f)
            if a is None:
                assert b is None
                continue
            assert b.dtype == (np.int32 if f == "track_query_frame" else a.dtype)
            np.testing.assert_array_equal(a, b, err_msg=f)
        np.testing.assert_array_equal(back.intrinsics, ep.intrinsics)
        np.testing.assert_array_equal(back.extrinsics, ep.extrinsics)
        for f in ("embodiment", "task_id", "task_name", "setting", "fps", "split", "success"):
            assert getattr(back, f) == getattr(ep, f), f
        assert back.extras.keys() == ep.extras.keys()
        for k in ep.extras:
            np.testing.assert_array_equal(back.extras[k], ep.extras[k])


def test_windows_and_metadata(store):
    path, eps, _ = store
    r = DatasetReader(path)
    info = r.info(0)
    assert (info.n_frames, info.n_points, info.n_tracks, info.action_dim) == (21, 96, 40, 4)
    assert r.info("ep_000001").embodiment == "human" and r.info(1).action_dim == 0
    np.testing.assert_array_equal(r.read(0, "points", 3, 9), eps[0].points[3:9])
    np.testing.assert_array_equal(r.read(0, "tracks", 5, 20), eps[0].tracks[:, 5:20])
    np.testing.assert_array_equal(r.read(0, "track_visible", 15), eps[0].track_visible[:, 15:])
    np.testing.assert_array_equal(r.read(0, "depth", 2, 4), eps[0].extras["depth"][2:4])
    frames = [20, 0, 7, 7, 16]
    np.testing.assert_array_equal(r.read_frames(0, "tracks", frames), eps[0].tracks[:, frames])
    np.testing.assert_array_equal(r.read_frames(2, "proprio", [18, 0, 7]),
                                  eps[2].proprio[[18, 0, 7]])
    with pytest.raises(StoreError, match="frames"):
        r.read_frames(0, "points", [21])
    with pytest.raises(StoreError, match="unknown field 'nope'"):
        r.read(0, "nope")
    with pytest.raises(StoreError, match="no episode named"):
        r.info("ep_000009")


def test_select_filters(store):
    r = DatasetReader(store[0])
    names = lambda infos: [e.name for e in infos]  # noqa: E731
    assert names(r.select(tasks=["pick_bowl"])) == ["ep_000000", "ep_000001"]
    assert names(r.select(tasks=[1])) == ["ep_000002"]
    assert names(r.select(embodiments=["robot"])) == ["ep_000000", "ep_000002"]
    assert names(r.select(splits=["test"])) == ["ep_000002"]
    assert names(r.select(settings=[4], embodiments=["human"])) == ["ep_000001"]
    assert names(r.select(tasks=["pick_bowl"], embodiments=["robot"], settings=[1])) == []
    assert len(r.select()) == 3


@pytest.mark.parametrize("field,change,message", [
    ("points", lambda e: e.points[:, :, :6], r"expected shape \(\?, \?, 7\)"),
    ("points", lambda e: np.where(np.arange(7) == 0, np.nan, e.points).astype(np.float32),
     "non-finite"),
    ("tracks", lambda e: e.tracks[:, :-1], "expected shape"),
    ("tracks", lambda e: e.tracks.astype(np.float64), "expected dtype float32"),
    ("proprio", lambda e: None, "required for robot"),
    ("action", lambda e: None, "required for robot"),
    ("points_mask", lambda e: e.points_mask.astype(np.uint8), "expected dtype bool"),
    ("embodiment", lambda e: "cat", "expected one of"),
    ("extrinsics", lambda e: np.zeros((4, 4)), "last row"),
])
def test_validation_names_episode_and_field(tmp_path, field, change, message):
    ep = synthetic_episode(np.random.default_rng(1), 6, 16, 8)
    setattr(ep, field, change(ep))
    with DatasetWriter(tmp_path / "ds") as w:
        with pytest.raises(EpisodeValidationError, match=message) as err:
            w.append(ep)
        assert err.value.field == field and f"'{field}'" in str(err.value)
        assert "ep_000000" in str(err.value)
        assert len(w) == 0
    assert [p.name for p in (tmp_path / "ds" / "episodes").iterdir()] == ["zarr.json"]
    assert not list((tmp_path / "ds" / ".staging").glob("*/*"))


def test_foreign_and_corrupt_directories(tmp_path, store):
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "notes.txt").write_text("hello")
    zarr.open_group(str(tmp_path / "other"), mode="w", zarr_format=3).attrs["x"] = 1
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "zarr.json").write_text("{not json")
    for opener, name, message in [
            (DatasetReader, "missing", "does not exist"),
            (DatasetReader, "plain", "no zarr.json"),
            (DatasetWriter, "plain", "not a dataset store"),
            (DatasetReader, "other", "not an sfcrp dataset store"),
            (DatasetReader, "garbage", "zarr.json unreadable"),
            (lambda p: DatasetWriter(p, create=False), "new", "create=False")]:
        with pytest.raises(StoreError, match=message):
            opener(tmp_path / name)
    # a copy of the real store with a broken index, then with a missing chunk
    broken = tmp_path / "broken"
    shutil.copytree(store[0], broken)
    good_index = (broken / "index.json").read_text()
    (broken / "index.json").write_text('{"format": "sfcrp-episodes", "episodes": [{"index": 5}]}')
    with pytest.raises(StoreError, match="index.json"):
        DatasetReader(broken)
    doc = json.loads(good_index)
    del doc["episodes"][1]["n_frames"]
    (broken / "index.json").write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="malformed index.json entry"):
        DatasetReader(broken)
    (broken / "index.json").write_text(good_index)
    os.remove(broken / "episodes" / "ep_000000" / "points" / "c" / "3" / "0" / "0")
    r = DatasetReader(broken)
    np.testing.assert_array_equal(r.read(0, "points", 0, 3), store[1][0].points[:3])
    with pytest.raises(StoreError, match="ep_000000.*points.*missing"):
        r.read(0, "points", 2, 5)


def test_derived_arrays(tmp_path):
    rng = np.random.default_rng(2)
    with DatasetWriter(tmp_path / "ds") as w:
        w.append(synthetic_episode(rng, 8, 16, 8))
    r = DatasetReader(tmp_path / "ds")
    flow = rng.random((3, 5, 4, 3)).astype(np.float32)
    r.write_derived(0, "sfcr-a", {"flow": flow, "frames": np.array([0, 2, 4], np.int32)})
    assert DatasetReader(tmp_path / "ds").derived_keys(0) == ("sfcr-a",)
    np.testing.assert_array_equal(r.read_derived(0, "sfcr-a", "flow", 1, 3), flow[1:3])
    with pytest.raises(StoreError, match="already has derived"):
        r.write_derived(0, "sfcr-a", {"flow": flow})
    with pytest.raises(EpisodeValidationError, match=r"derived\['flow'\].*non-finite"):
        r.write_derived(0, "sfcr-b", {"flow": np.full((2, 3), np.nan, np.float32)})
    r.write_derived(0, "sfcr-a", {"flow": flow + 1}, overwrite=True)
    back = DatasetReader(tmp_path / "ds").load_derived(0, "sfcr-a")
    assert list(back) == ["flow"]
    np.testing.assert_array_equal(back["flow"], flow + 1)
    derived_dirs = [p.name for p in (tmp_path / "ds/episodes/ep_000000/derived").iterdir()]
    assert len([d for d in derived_dirs if d.startswith("sfcr-a.")]) == 1
    with pytest.raises(StoreError, match="no derived arrays 'sfcr-b'"):
        r.read_derived(0, "sfcr-b", "flow")


def test_derived_write_failing_at_commit_keeps_the_old_set(tmp_path, monkeypatch):
    from sfcrp_jax.data import store as store_mod

    with DatasetWriter(tmp_path / "ds") as w:
        w.append(synthetic_episode(np.random.default_rng(4), 5, 16, 8))
    r = DatasetReader(tmp_path / "ds")
    r.write_derived(0, "m", {"flow": np.zeros((2, 3), np.float32)})

    def crash(self, entries):
        raise KeyboardInterrupt  # Ctrl-C after the rename, before the index update

    monkeypatch.setattr(store_mod._Files, "write_index", crash)
    with pytest.raises(KeyboardInterrupt):
        r.write_derived(0, "m", {"flow": np.ones((2, 3), np.float32)}, overwrite=True)
    monkeypatch.undo()
    derived = tmp_path / "ds/episodes/ep_000000/derived"
    assert len([d for d in derived.iterdir() if d.name.startswith("m.")]) == 2  # orphan left
    np.testing.assert_array_equal(DatasetReader(tmp_path / "ds").load_derived(0, "m")["flow"],
                                  np.zeros((2, 3)))
    DatasetWriter(tmp_path / "ds").close()  # a writer cleans the orphan
    assert len([d for d in derived.iterdir() if d.name.startswith("m.")]) == 1


_CHILD = textwrap.dedent("""
    import sys, time, numpy as np
    from sfcrp_jax.data import store
    from sfcrp_jax.data.synthetic import synthetic_episode
    point = sys.argv[2]
    calls = {"n": 0}
    real_write, real_index = store.write_array, store._Files.write_index

    def slow_write(group, name, *a, **k):
        real_write(group, name, *a, **k)
        calls["n"] += 1
        if point == "array" and calls["n"] == 9 * 2 + 1:  # first array of the 3rd episode (9 each)
            print("paused", flush=True); time.sleep(60)

    def slow_index(self, entries):
        if point == "index" and len(entries) == 3:  # 3rd episode renamed, index not yet written
            print("paused", flush=True); time.sleep(60)
        real_index(self, entries)

    store.write_array, store._Files.write_index = slow_write, slow_index
    rng = np.random.default_rng(0)
    with store.DatasetWriter(sys.argv[1]) as w:
        for i in range(4):
            w.append(synthetic_episode(rng, 6, 16, 8))
""")


@pytest.mark.parametrize("point", ["array", "index"])
def test_kill_mid_episode_leaves_complete_episodes(tmp_path, point):
    path = tmp_path / "ds"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), point],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "paused"
        staging = list((path / ".staging").glob("*/*"))
        orphan = (path / "episodes" / "ep_000002").exists()
        assert staging if point == "array" else orphan  # really killed mid-write
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    r = DatasetReader(path)
    assert [e.name for e in r.episodes] == ["ep_000000", "ep_000001"]
    for e in r.episodes:
        assert r.load(e).points.shape == (6, 16, 7)
    with DatasetWriter(path) as w:  # the next writer cleans up and continues the numbering
        assert not list((path / ".staging").glob("*/*"))
        assert not (path / "episodes" / "ep_000002").exists()
        assert w.append(synthetic_episode(np.random.default_rng(3), 5, 16, 8)) == "ep_000002"
    assert json.loads((path / "index.json").read_text())["episodes"][2]["n_frames"] == 5


@pytest.mark.parametrize("shape, frame_axis, per, dtype", [
    ((7, 50, 7), 0, 1, np.float32),     # clouds: one frame per chunk
    ((30, 13, 3), 1, 4, np.float32),    # tracks: frame blocks, the last one partial
    ((30, 13), 1, 4, bool),             # track visibility (no shuffle)
    ((5,), 0, 5, np.int32), ((3, 3), 0, 3, np.float64), ((0, 3), 0, 1, np.float32)])
def test_chunks_written_directly_read_back_through_zarr(tmp_path, shape, frame_axis, per, dtype):
    """The store writes chunk files itself (chunks.write_array): zarr must read them as its own,
    the last partial block included, and a store zarr writes itself gives the same arrays."""
    from sfcrp_jax.data.chunks import ChunkedArray, write_array

    rng = np.random.default_rng(0)
    data = (rng.normal(size=shape) > 0 if dtype is bool else
            (rng.normal(size=shape) * 100).astype(dtype))
    group = zarr.open_group(str(tmp_path / "g"), mode="w")
    write_array(group, "a", data, frame_axis, per, cname="zstd", clevel=3)
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "g" / "a"), mode="r")[...], data)
    if data.size:
        arr = ChunkedArray(tmp_path / "g" / "a", frame_axis)
        assert arr._layout is not None  # the direct read path, not zarr's
        np.testing.assert_array_equal(arr.window(), data)
    mem = zarr.open_group(zarr.storage.MemoryStore(), mode="w")  # not local: zarr writes
    write_array(mem, "a", data, frame_axis, per, cname="zstd", clevel=3)
    np.testing.assert_array_equal(mem["a"][...], data)
