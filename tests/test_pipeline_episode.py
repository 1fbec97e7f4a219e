"""Whole recordings through ``preprocess_episode`` / ``preprocess_directory`` into the store.

The main fixture renders its own RGBD video in numpy: a textured box moving with a known rigid
motion over a textured table, seen by a pinhole camera, each pixel taking the nearest hit (a
z-buffer over the two analytic surfaces). Ground-truth 3D tracks follow from the motion.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from data_pipeline.preprocess import episode_tracks, preprocess_directory, preprocess_episode, stored_recordings
from data_pipeline.recording import RecordingError, load_recording
from sfcrp_jax.data.track_motion import trajectory_width
from sfcrp_jax import cli
from sfcrp_jax.config import DataConfig, PipelineConfig
from sfcrp_jax.data.store import DatasetReader, DatasetWriter

H, W, F = 240, 320, 280.0
T = 10
BOX_HALF = np.array([0.07, 0.06, 0.05])


# ----------------------------------------------------------------------------- rendering
def _look_at(pos, target) -> np.ndarray:
    """(4, 4) camera -> world in OpenCV axes (x right, y down, z forward), world z up."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    z = (target - pos) / np.linalg.norm(target - pos)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    e = np.eye(4)
    e[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    e[:3, 3] = pos
    return e


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _texture(rng, size: int, cells: int) -> np.ndarray:
    lo = rng.random((cells, cells, 3)).astype(np.float32)
    return cv2.resize(lo, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _sample(tex, a, b, extent):
    """Bilinear texture lookup at surface coordinates (a, b) metres, tiling every ``extent`` m."""
    s = tex.shape[0] - 1
    return cv2.remap(tex, (((a / extent) % 1.0) * s).astype(np.float32),
                     (((b / extent) % 1.0) * s).astype(np.float32), cv2.INTER_LINEAR)


def render(k, cam, poses, rng):
    """RGB (T,H,W,3) uint8, depth (T,H,W) m, on_box (T,H,W), surface point (T,H,W,3) (box-local or world)."""
    table_tex, box_tex = _texture(rng, 1024, 40), _texture(rng, 512, 32)
    v, u = np.mgrid[0:H, 0:W]
    d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones((H, W))], -1) @ cam[:3, :3].T
    o = cam[:3, 3]
    out = []
    for rot, trans in poses:
        # Ray parameter = camera depth because the ray directions have camera z = 1.
        t_table = np.where(d[..., 2] < 0, -o[2] / np.minimum(d[..., 2], -1e-12), np.inf)
        ol, dl = rot.T @ (o - trans), d @ rot
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-BOX_HALF - ol) / dl, (BOX_HALF - ol) / dl
        near, far = np.nanmax(np.minimum(t1, t2), -1), np.nanmin(np.maximum(t1, t2), -1)
        t_box = np.where((near <= far) & (near > 0), near, np.inf)
        on_box = t_box < t_table  # the z-buffer test
        depth = np.where(on_box, t_box, t_table)
        world = o + depth[..., None] * d
        local = ol + np.where(on_box, t_box, 0)[..., None] * dl
        img = _sample(table_tex, world[..., 0] + 0.5, world[..., 1] + 0.5, 1.0)
        q = local / BOX_HALF
        axis = np.argmax(np.abs(q), -1)
        face = 2 * axis + (np.take_along_axis(q, axis[..., None], -1)[..., 0] > 0)
        a = np.where(axis == 0, local[..., 1], local[..., 0]) + 0.3 * face
        b = np.where(axis == 2, local[..., 1], local[..., 2])
        img = np.where(on_box[..., None], _sample(box_tex, a + 1, b + 1, 0.5), img)
        out.append(((img * 255).round().astype(np.uint8), np.where(np.isfinite(depth), depth, 0.0),
                    on_box, np.where(on_box[..., None], local, world)))
    return tuple(np.stack(x) for x in zip(*out))


def write_recording(path: Path, rgb, depth, k, cam, embodiment="human", task="push_box", masks=None,
                    depth_format="png", meta_extra=None):
    """A recording directory in the documented layout."""
    (path / "rgb").mkdir(parents=True)
    (path / "depth").mkdir()
    for t in range(len(rgb)):
        cv2.imwrite(str(path / "rgb" / f"{t:06d}.png"), rgb[t][..., ::-1])
        if depth_format == "png":
            cv2.imwrite(str(path / "depth" / f"{t:06d}.png"), np.round(depth[t] * 1000).astype(np.uint16))
        else:
            np.save(path / "depth" / f"{t:06d}.npy", depth[t].astype(np.float32))
    (path / "camera.json").write_text(json.dumps(
        {"intrinsics": np.asarray(k).tolist(), "depth_scale": 0.001, "extrinsics": np.asarray(cam).tolist()}))
    meta = {"embodiment": embodiment, "task": task, "task_id": 2, "fps": 10.0, "setting": 1}
    meta.update(meta_extra or {})
    (path / "meta.json").write_text(json.dumps(meta))
    if embodiment == "robot":
        np.save(path / "proprio.npy", np.zeros((len(rgb), 3, 3), np.float32))
        np.save(path / "action.npy", np.zeros((len(rgb), 4), np.float32))
    if masks is not None:
        (path / "masks").mkdir()
        for t, m in enumerate(masks):
            cv2.imwrite(str(path / "masks" / f"{t:06d}.png"), m.astype(np.uint8) * 255)
    return path


def _cfg(**kw) -> PipelineConfig:
    base = dict(workspace_min=(-0.5, -0.5, -0.05), workspace_max=(0.5, 0.6, 0.5), track_grid_stride=6,
                lk_window=11, lk_levels=2, segmenter="none")
    base.update(kw)
    return dataclasses.replace(PipelineConfig(), **base)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    rng = np.random.default_rng(0)
    k = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
    cam = _look_at([0.0, -0.3, 0.4], [0.0, 0.05, 0.0])
    poses = [(_rot_z(np.deg2rad(1.5 * i)), np.array([-0.05 + 0.006 * i, 0.003 * i, 0.05])) for i in range(T)]
    rgb, depth, on_box, surface = render(k, cam, poses, rng)
    root = tmp_path_factory.mktemp("recordings")
    write_recording(root / "push_0", rgb, depth, k, cam)
    return dict(k=k, cam=cam, poses=poses, rgb=rgb, depth=depth, on_box=on_box, surface=surface, root=root)


@pytest.fixture(scope="module")
def stored(scene, tmp_path_factory):
    store = tmp_path_factory.mktemp("store") / "ds"
    summary = preprocess_directory(scene["root"] / "push_0", store, _cfg(), progress=False)
    assert summary.failed == {} and list(summary.written) == ["push_0"]
    reader = DatasetReader(store)
    return reader, reader.load(summary.written["push_0"])


def _project(cam, k, xyz):
    pc = xyz @ np.linalg.inv(cam)[:3, :3].T + np.linalg.inv(cam)[:3, 3]
    return pc[..., :2] / pc[..., 2:] * [k[0, 0], k[1, 1]] + k[:2, 2], pc[..., 2]


def test_tracks_match_the_rendered_motion(scene, stored):
    _, ep = stored
    k, cam = scene["k"], scene["cam"]
    assert ep.tracks.shape[1] == T and (ep.track_query_frame == 0).all()
    # Each track starts on a grid pixel at frame 0; that pixel's rendered surface point is the truth.
    uv, _ = _project(cam, k, ep.tracks[:, 0].astype(np.float64))
    pix = np.rint(uv).astype(int)
    assert np.abs(uv - pix).max() < 0.05
    on = scene["on_box"][0][pix[:, 1], pix[:, 0]]
    local = scene["surface"][0][pix[:, 1], pix[:, 0]]
    truth = np.stack([np.where(on[:, None], local @ r.T + t, local) for r, t in scene["poses"]], axis=1)
    # Truth visibility: the point projects into the image onto its own surface at its own depth.
    tuv, tz = _project(cam, k, truth)
    ti = np.rint(tuv).astype(int)
    inside = (ti[..., 0] >= 0) & (ti[..., 0] < W) & (ti[..., 1] >= 0) & (ti[..., 1] < H)
    tu, tv = ti[..., 0].clip(0, W - 1), ti[..., 1].clip(0, H - 1)
    frames = np.arange(T)[None]
    seen = inside & (np.abs(scene["depth"][frames, tv, tu] - tz) < 0.01) & (scene["on_box"][frames, tv, tu] == on[:, None])
    always = seen.all(axis=1)
    assert always.sum() > 1000 and (always & on).sum() > 150
    err = np.linalg.norm(ep.tracks - truth, axis=-1)
    sel = always[:, None] & ep.track_visible
    assert ep.track_visible[always].mean() > 0.9
    assert np.median(err[sel]) < 0.01
    assert np.median(err[sel & on[:, None]]) < 0.01  # the moving box on its own
    # Moving/static split by trajectory width against the truth (box = moving). LK windows that
    # straddle the box silhouette drag table points along, so the exact match is required away from it.
    full = always & ep.track_visible.all(axis=1)
    moving = trajectory_width(ep.tracks, ep.track_visible) >= DataConfig().static_threshold
    assert (moving[full] == on[full]).mean() > 0.97
    edge_dist = np.full(len(on), np.inf)
    for t in range(T):
        box = scene["on_box"][t].astype(np.uint8)
        d_out = cv2.distanceTransform(1 - box, cv2.DIST_L2, 5)
        d_in = cv2.distanceTransform(box, cv2.DIST_L2, 5)
        edge_dist = np.minimum(edge_dist, np.where(on, d_in[tv[:, t], tu[:, t]], d_out[tv[:, t], tu[:, t]]))
    far = full & (edge_dist > _cfg().lk_window / 2)
    assert far.sum() > 800
    np.testing.assert_array_equal(moving[far], on[far])
    assert ep.extras["track_interpolated"].shape == ep.track_visible.shape


def test_tracks_from_a_late_query_frame_run_backwards(scene):
    """Queries at the last frame: LK runs back in time; box points still follow the motion."""
    k, cam, q = scene["k"], scene["cam"], T - 1
    rec = load_recording(scene["root"] / "push_0")
    cfg = _cfg(query_frames=(-1,), track_grid_stride=12)
    xyz, visible, qf, _ = episode_tracks(rec, scene["rgb"], scene["depth"].astype(np.float32), cfg, None)
    assert (qf == q).all() and visible[:, q].all()
    uv, _ = _project(cam, k, xyz[:, q].astype(np.float64))
    pix = np.rint(uv).astype(int)
    on = scene["on_box"][q][pix[:, 1], pix[:, 0]]
    surf = scene["surface"][q][pix[:, 1], pix[:, 0]]
    truth = np.stack([np.where(on[:, None], surf @ r.T + t, surf) for r, t in scene["poses"]], axis=1)
    box = on[:, None] & visible
    assert box.sum() > 300
    assert np.median(np.linalg.norm(xyz - truth, axis=-1)[box]) < 0.01


def test_imported_2d_tracks_are_lifted_and_short_gaps_filled(scene, tmp_path):
    """CoTracker-style input: the true pixel tracks of box points, hidden for a 2-frame gap."""
    k, cam = scene["k"], scene["cam"]
    ys, xs = np.nonzero(scene["on_box"][0])
    pick = np.linspace(0, len(xs) - 1, 40).astype(int)
    local = scene["surface"][0][ys[pick], xs[pick]]
    truth = np.stack([local @ r.T + t for r, t in scene["poses"]], axis=1)  # (40, T, 3)
    uv, _ = _project(cam, k, truth)
    vis = np.ones((T, 40), bool)
    vis[4:6, :20] = False  # short gap: filled
    vis[1:1 + _cfg().max_gap + 1, 20:25] = False  # one frame too long: stays invisible
    np.savez(tmp_path / "push_0.npz", pred_tracks=uv.transpose(1, 0, 2)[None].astype(np.float32),
             pred_visibility=vis[None])
    rec = load_recording(scene["root"] / "push_0")
    depth = scene["depth"].astype(np.float32)
    xyz, visible, qf, interp = episode_tracks(rec, scene["rgb"], depth, _cfg(), tmp_path / "push_0.npz")
    assert xyz.shape == (40, T, 3) and (qf == 0).all()
    np.testing.assert_array_equal(interp[:20, 4:6], True)
    assert not interp[20:].any() and not visible[20:25, 1:1 + _cfg().max_gap + 1].any()
    err = np.linalg.norm(xyz - truth, axis=-1)
    assert np.median(err[visible & ~interp]) < 0.003  # nearest-pixel depth on a flat face
    assert np.median(err[interp]) < 0.005  # linear in between: the box moves almost linearly


def test_stored_episode_fields(stored):
    reader, ep = stored
    info = reader.episodes[0]
    assert (info.embodiment, info.task_name, info.task_id, info.setting, info.fps) == ("human", "push_box", 2, 1, 10.0)
    assert ep.points.shape == (T, PipelineConfig().n_points, 7) and ep.points_mask.all()
    assert ep.proprio is None and ep.action is None
    pts = ep.points[ep.points_mask]
    lo, hi = np.array(_cfg().workspace_min), np.array(_cfg().workspace_max)
    assert (pts[:, :3] >= lo - 1e-6).all() and (pts[:, :3] <= hi + 1e-6).all()
    assert stored_recordings(reader.root) == {"push_0"}


def test_mask_import_recolours_exactly_the_masked_pixels(tmp_path):
    rng = np.random.default_rng(1)
    h, w = 24, 32
    k = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    cam = _look_at([0.0, -0.2, 0.6], [0.0, 0.0, 0.0])
    rgb = rng.integers(0, 256, (2, h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.4, 0.9, (2, h, w))
    depth[:, 0, :5] = 0.0  # invalid pixels are dropped whatever the mask says
    masks = rng.random((2, h, w)) < 0.3
    rec = write_recording(tmp_path / "masked", rgb, depth, k, cam, masks=masks, depth_format="npy")
    cfg = _cfg(segmenter="auto", voxel_size=1e-5, n_points=h * w, workspace_min=(-5, -5, -5),
               workspace_max=(5, 5, 5), track_grid_stride=8)
    ep = preprocess_episode(rec, cfg)
    for t in range(2):
        pts = ep.points[t][ep.points_mask[t]]
        uv, _ = _project(cam, k, pts[:, :3].astype(np.float64))
        u, v = np.rint(uv).astype(int).T
        assert len(pts) == (depth[t] > 0).sum()
        np.testing.assert_array_equal(pts[:, 6] == 1.0, masks[t][v, u])
        seg = pts[:, 6] == 1.0
        np.testing.assert_array_equal(pts[seg, 3:6], np.broadcast_to([1.0, 0.0, 1.0], (seg.sum(), 3)))
        np.testing.assert_allclose(pts[~seg, 3:6], rgb[t][v[~seg], u[~seg]] / 255.0, atol=1e-6)


# ----------------------------------------------------------------------------- bad inputs
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A valid 3-frame robot recording and a store already holding one episode."""
    rng = np.random.default_rng(2)
    k = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    cam = _look_at([0.0, -0.3, 0.5], [0.0, 0.0, 0.0])
    rgb = rng.integers(0, 256, (3, 24, 32, 3), dtype=np.uint8)
    depth = np.full((3, 24, 32), 0.6)
    root = tmp_path_factory.mktemp("small")
    good = write_recording(root / "good" / "ep_good", rgb, depth, k, cam, embodiment="robot")
    store = root / "store"
    cfg = _cfg(n_points=64, track_grid_stride=8, workspace_min=(-2, -2, -2), workspace_max=(2, 2, 2))
    with DatasetWriter(store) as writer:
        writer.append(preprocess_episode(good, cfg))
    return good, store, cfg


def _snapshot(store: Path) -> dict:
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.rglob("*")) if p.is_file()}


def _truncate(p: Path):
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _depth_wrong_size(p: Path):
    cv2.imwrite(str(p), np.full((20, 32), 600, np.uint16))


def _nan_depth(rec: Path):
    for t in range(3):
        (rec / "depth" / f"{t:06d}.png").unlink()
        d = np.full((24, 32), 0.6, np.float32)
        d[3, 4] = np.nan if t == 1 else 0.6
        np.save(rec / "depth" / f"{t:06d}.npy", d)


def _camera(update):
    def edit(rec: Path):
        cam = json.loads((rec / "camera.json").read_text())
        cam.update(update)
        (rec / "camera.json").write_text(json.dumps(cam))
    return edit


BAD_INPUTS = {
    "truncated_png": (lambda r: _truncate(r / "rgb" / "000001.png"), r"rgb/000001\.png: cannot decode"),
    "depth_wrong_size": (lambda r: _depth_wrong_size(r / "depth" / "000002.png"),
                         r"depth/000002\.png: depth is 20x32, expected 24x32"),
    "nan_depth": (_nan_depth, r"depth/000001\.npy: 1 NaN/inf depth values"),
    "missing_camera": (lambda r: (r / "camera.json").unlink(), r"camera\.json: missing"),
    "frame_counts": (lambda r: (r / "depth" / "000002.png").unlink(),
                     r"frame counts differ: rgb/ has 3 frames, depth/ has 2"),
    "intrinsics_shape": (_camera({"intrinsics": [[40, 0, 15.5], [0, 40, 11.5]]}),
                         r"camera\.json: field 'intrinsics' must have shape \(3, 3\)"),
    "depth_scale": (_camera({"depth_scale": 1000}), r"camera\.json: 'depth_scale' 1000.* implausible"),
    "proprio_length": (lambda r: np.save(r / "proprio.npy", np.zeros((2, 3, 3), np.float32)),
                       r"proprio\.npy: shape \(2, 3, 3\), expected \(3, 3, 3\)"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_a_clear_error_and_leaves_the_store_unchanged(small, tmp_path, case):
    good, store, cfg = small
    rec = tmp_path / "recs" / f"bad_{case}"
    shutil.copytree(good, rec)
    corrupt, message = BAD_INPUTS[case]
    corrupt(rec)
    before = _snapshot(store)
    with pytest.raises(RecordingError, match=message):
        preprocess_episode(rec, cfg)
    summary = preprocess_directory(rec.parent, store, cfg, progress=False)
    assert list(summary.failed) == [rec.name] and not summary.written
    assert str(rec) in summary.failed[rec.name]
    assert _snapshot(store) == before


# ----------------------------------------------------------------------------- directories
def test_directory_is_processed_in_parallel_and_resumes(small, tmp_path, capsys):
    good, _, cfg = small
    root = tmp_path / "recs"
    for name in ("a", "b", "c"):
        shutil.copytree(good, root / name)
    store = tmp_path / "store"
    first = preprocess_directory(root, store, dataclasses.replace(cfg, workers=2), progress=False)
    assert sorted(first.written) == ["a", "b", "c"] and not first.failed
    assert first.written == {"a": "ep_000000", "b": "ep_000001", "c": "ep_000002"}  # recording order
    before = _snapshot(store)
    # Second run through the CLI: everything is already there.
    overrides = ["pipeline.n_points=64", "pipeline.track_grid_stride=8", "pipeline.segmenter=none"]
    assert cli.main(["preprocess", str(root), str(store), "--quiet", *overrides, "--workers", "1"]) == 0
    assert "skipped 3 recording(s)" in capsys.readouterr().out
    assert _snapshot(store) == before
    reader = DatasetReader(store)
    assert stored_recordings(store) == {"a", "b", "c"} and len(reader) == 3
    assert [i.embodiment for i in reader.episodes] == ["robot"] * 3


def test_human_recordings_need_a_segmentation_prompt_and_no_robot_files(small, tmp_path):
    good, _, cfg = small
    rec = tmp_path / "hand"
    shutil.copytree(good, rec)
    meta = json.loads((rec / "meta.json").read_text())
    (rec / "meta.json").write_text(json.dumps(dict(meta, embodiment="human")))
    with pytest.raises(RecordingError, match=r"proprio\.npy: present but .*embodiment 'human'"):
        preprocess_episode(rec, cfg)
    (rec / "proprio.npy").unlink()
    (rec / "action.npy").unlink()
    with pytest.raises(RecordingError, match=r"meta\.json: human episode without masks needs 'segment_box'"):
        preprocess_episode(rec, dataclasses.replace(cfg, segmenter="auto"))
    (rec / "meta.json").write_text(json.dumps(dict(meta, embodiment="human", segment_box=[8, 6, 20, 18])))
    ep = preprocess_episode(rec, dataclasses.replace(cfg, segmenter="auto"))
    assert ep.extras["segment_prompted"][0] and ep.proprio is None
