"""The pure steps of data_pipeline against small numpy references (no store involved)."""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import cv2
import numpy as np
import pytest

from data_pipeline.backproject import backproject, in_box, pixel_rays
from data_pipeline.recording import RecordingError
from data_pipeline.segment import box_from_mask, detect_apriltags, grabcut, segment_video
from data_pipeline.track import fill_gaps, grid_pixels, lift_tracks, lk_track, load_tracks
from sfcrp_jax.data.track_motion import trajectory_width
from data_pipeline.voxel import sample_fixed, statistical_outliers, voxel_downsample
from sfcrp_jax.config import PipelineConfig

CFG = PipelineConfig()
TAG_FAMILY = "DICT_APRILTAG_36h11"


def _rigid(angle: float, t) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    e = np.eye(4)
    e[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    e[:3, 3] = t
    return e


def _smooth_texture(rng, h, w, cells, channels=3):
    lo = rng.random((cells, cells, channels)).astype(np.float32)
    return (cv2.resize(lo, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_data_pipeline_never_imports_jax():
    code = ("import sys, data_pipeline, data_pipeline.recording, data_pipeline.backproject, "
            "data_pipeline.voxel, data_pipeline.segment, data_pipeline.track, data_pipeline.preprocess, "
            "sfcrp_jax.commands.preprocess; assert 'jax' not in sys.modules, sorted(m for m in sys.modules "
            "if m.startswith('jax'))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_backproject_matches_hand_computed_reference():
    k = np.array([[50.0, 0.0, 1.5], [0.0, 40.0, 1.0], [0.0, 0.0, 1.0]])
    e = _rigid(0.3, [0.1, -0.2, 0.5])
    depth = np.array([[0.5, 0.0, 1.0, 3.5], [0.05, 0.8, 1.2, 2.0], [1.9, 0.3, 0.7, 0.6]], np.float32)
    xyz, valid = backproject(depth, k, e, min_depth=0.1, max_depth=2.0)
    for v in range(3):
        for u in range(4):
            z = float(depth[v, u])
            cam = np.array([(u - 1.5) * z / 50.0, (v - 1.0) * z / 40.0, z])
            ref = e[:3, :3] @ cam + e[:3, 3]
            i = v * 4 + u
            assert valid[i] == (0.1 <= z <= 2.0)
            np.testing.assert_allclose(xyz[i], ref, atol=1e-6)
    np.testing.assert_allclose(pixel_rays(3, 4, k)[5], [(1 - 1.5) / 50, 0.0, 1.0], atol=1e-7)


def test_in_box():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0.5, -0.1], [0.2, 0.9, 0.3]], np.float32)
    np.testing.assert_array_equal(in_box(pts, (0, 0, 0), (0.5, 1, 1)), [True, False, False, True])


def test_voxel_downsample_matches_loop_reference():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.015, 0.025, (80, 3)).astype(np.float32)
    col = rng.random((80, 3)).astype(np.float32)
    lab = rng.integers(0, 2, 80)
    out_xyz, out_col, out_lab = voxel_downsample(xyz, col, 0.01, labels=lab)
    groups: dict[tuple, list[int]] = {}
    for i in range(80):
        key = tuple(int(np.floor(c / np.float32(0.01))) for c in xyz[i]) + (int(lab[i]),)
        groups.setdefault(key, []).append(i)
    keys = sorted(groups)
    assert len(out_xyz) == len(keys)
    for j, key in enumerate(keys):
        idx = groups[key]
        np.testing.assert_allclose(out_xyz[j], xyz[idx].mean(0), atol=1e-6)
        np.testing.assert_allclose(out_col[j], col[idx].mean(0), atol=1e-6)
        assert out_lab[j] == key[3]


def test_sample_fixed_subsets_and_pads():
    rng = np.random.default_rng(1)
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    out, mask = sample_fixed(pts, 4, rng)
    assert mask.all() and len(np.unique(out[:, 0])) == 4 and np.all(np.diff(out[:, 0]) > 0)
    assert set(out[:, 0]) <= set(pts[:, 0])
    out, mask = sample_fixed(pts, 12, rng)
    np.testing.assert_array_equal(mask, [True] * 10 + [False] * 2)
    np.testing.assert_array_equal(out[:10], pts)
    assert not out[10:].any()


def test_statistical_outliers_through_the_open3d_extra(monkeypatch):
    rng = np.random.default_rng(2)
    xyz = np.concatenate([rng.normal(0, 0.01, (300, 3)), [[0.5, 0.5, 0.5], [-0.4, 0.3, 0.6]]])
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "open3d", None)  # as on an install without the extra
        with pytest.raises(RuntimeError, match=r"sfcrp_jax\[open3d\]"):
            statistical_outliers(xyz, 20, 2.0)
    try:
        import open3d  # noqa: F401
    except ImportError:
        return  # the default install: only the error above applies
    keep = statistical_outliers(xyz, 20, 2.0)
    assert not keep[-2:].any() and keep[:300].mean() > 0.9


def test_frame_cloud_outlier_removal_is_the_optional_open3d_extra(monkeypatch):
    from data_pipeline.preprocess import frame_cloud

    k = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    depth = np.full((24, 32), 0.5, np.float32)
    depth[3, 4] = depth[20, 30] = 1.5  # two flying pixels far behind the wall
    rgb = np.full((24, 32, 3), 100, np.uint8)
    cfg = dataclasses.replace(CFG, outlier_removal=True, voxel_size=1e-4, n_points=24 * 32,
                              workspace_min=(-5, -5, -5), workspace_max=(5, 5, 5))
    args = (rgb, depth, np.zeros((24, 32), bool), pixel_rays(24, 32, k), k, np.eye(4), cfg,
            np.random.default_rng(0))
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "open3d", None)  # as on an install without the extra
        with pytest.raises(RuntimeError, match=r"pipeline\.outlier_removal=true needs open3d"):
            frame_cloud(*args)
    try:
        import open3d  # noqa: F401
    except ImportError:
        return  # the default install: only the error above applies
    pts, mask = frame_cloud(*args)
    z = pts[mask, 2]
    assert mask.sum() >= 24 * 32 - 2 - 10 and z.max() < 1.0


def test_fill_gaps_interpolates_short_gaps_only():
    t = np.arange(10, dtype=np.float32)
    xyz = np.stack([t, 2 * t, -t], axis=-1)[None].copy()
    vis = np.array([[1, 0, 0, 1, 0, 0, 0, 0, 1, 0]], bool)
    xyz[~vis] = 99.0  # garbage where not visible
    out, v, interp = fill_gaps(xyz, vis, max_gap=3)
    np.testing.assert_array_equal(interp[0], [0, 1, 1, 0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(v[0], [1, 1, 1, 1, 0, 0, 0, 0, 1, 0])
    np.testing.assert_allclose(out[0, 1:3], np.stack([t, 2 * t, -t], -1)[1:3], atol=1e-6)
    np.testing.assert_allclose(out[0, 4:8], np.broadcast_to(xyz[0, 3], (4, 3)))  # held, not interpolated
    np.testing.assert_allclose(out[0, 9], xyz[0, 8])
    assert np.isfinite(out).all()


def test_trajectory_width_matches_brute_force():
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(5, 6, 3)).astype(np.float32)
    vis = rng.random((5, 6)) > 0.3
    w = trajectory_width(xyz, vis)
    for m in range(5):
        p = xyz[m][vis[m]]
        ref = max((np.linalg.norm(a - b) for a in p for b in p), default=0.0)
        assert w[m] == pytest.approx(ref, abs=1e-6)


def test_lift_tracks_uses_depth_at_the_tracked_pixel():
    k = np.array([[30.0, 0, 8.0], [0, 30.0, 6.0], [0, 0, 1]])
    e = _rigid(0.2, [0.0, 0.1, 0.3])
    depth = np.full((2, 12, 16), 0.8, np.float32)
    depth[1, 4, 10] = 0.0  # invalid at the second frame's tracked pixel
    pix = np.array([[[10.0, 4.0], [3.0, 2.0], [20.0, 1.0]], [[10.2, 3.9], [3.0, 2.0], [2.0, 2.0]]], np.float32)
    vis = np.array([[True, True, True], [True, False, True]])
    xyz, v = lift_tracks(pix, vis, depth, k, e, 0.1, 2.0, (-5, -5, -5), (5, 5, 5))
    ref, _ = backproject(depth[0], k, e, 0.1, 2.0)
    np.testing.assert_allclose(xyz[0, 0], ref[4 * 16 + 10], atol=1e-6)
    np.testing.assert_array_equal(v, [[True, False], [True, False], [False, True]])


def test_load_tracks_reads_cotracker_layouts(tmp_path):
    rng = np.random.default_rng(4)
    tr = rng.uniform(0, 10, (1, 5, 7, 2)).astype(np.float32)  # CoTracker: (B, T, N, 2)
    vi = rng.random((1, 5, 7)) > 0.2
    q = np.stack([np.arange(7) % 5, tr[0, 0, :, 0], tr[0, 0, :, 1]], -1)[None].astype(np.float32)
    np.savez(tmp_path / "ep.npz", pred_tracks=tr, pred_visibility=vi, queries=q)
    pix, vis, qf = load_tracks(tmp_path / "ep.npz", 5)
    np.testing.assert_array_equal(pix, tr[0])
    np.testing.assert_array_equal(vis, vi[0])
    np.testing.assert_array_equal(qf, np.arange(7) % 5)
    folder = tmp_path / "ep2"
    folder.mkdir()
    np.save(folder / "tracks.npy", tr[0])
    np.save(folder / "visibility.npy", vi[0].astype(np.float32))
    pix, vis, qf = load_tracks(folder, 5)
    np.testing.assert_array_equal(vis, vi[0])
    np.testing.assert_array_equal(qf, np.argmax(vi[0], axis=0))
    with pytest.raises(RecordingError, match=r"ep\.npz.*expected \(6, N, 2\)"):
        load_tracks(tmp_path / "ep.npz", 6)


def test_lk_follows_a_subpixel_shift_and_loses_points_at_a_cut():
    rng = np.random.default_rng(5)
    base = cv2.cvtColor(_smooth_texture(rng, 120, 160, 24), cv2.COLOR_RGB2GRAY)
    shift = np.array([1.7, -0.9], np.float32)
    frames = [cv2.warpAffine(base, np.float32([[1, 0, s * shift[0]], [0, 1, s * shift[1]]]), (160, 120),
                             flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) for s in range(4)]
    frames.append(rng.integers(0, 255, (120, 160), np.uint8))  # scene cut: nothing is trackable
    gray = np.stack(frames)
    q = grid_pixels(120, 160, 16)
    q = q[(q[:, 0] > 20) & (q[:, 0] < 140) & (q[:, 1] > 20) & (q[:, 1] < 100)]
    pix, vis = lk_track(gray, 1, q, CFG.lk_window, 2, CFG.fb_threshold)
    for t in range(4):
        np.testing.assert_allclose(np.median(np.abs(pix[t] - (q + (t - 1) * shift)), 0), 0.0, atol=0.05)
    assert vis[:4].mean() > 0.95
    assert vis[4].mean() < 0.2


def _gripper_scene(rng, h=120, w=160, offset=(0, 0)):
    """Textured background + a magenta-ish U-shaped 'gripper' (palm + two fingers); returns img, truth."""
    img = _smooth_texture(rng, h, w, 12)
    img = (img * 0.6 + 40).astype(np.uint8)  # keep the background away from the gripper colour
    truth = np.zeros((h, w), bool)
    ox, oy = offset
    truth[26 + oy:56 + oy, 50 + ox:110 + ox] = True  # palm
    truth[56 + oy:95 + oy, 50 + ox:62 + ox] = True  # left finger
    truth[56 + oy:95 + oy, 98 + ox:110 + ox] = True  # right finger
    colour = np.array([210, 40, 200], np.float32)
    noise = rng.normal(0, 8, (h, w, 3))
    img[truth] = np.clip(colour + noise[truth], 0, 255).astype(np.uint8)
    return img, truth


def test_grabcut_segments_a_box_prompted_gripper():
    img, truth = _gripper_scene(np.random.default_rng(6))
    box = (42, 22, 118, 103)
    mask = grabcut(img, box, CFG.grabcut_iterations, CFG.grabcut_context)
    assert _iou(mask, truth) > 0.8
    assert box_from_mask(truth, 0.0) == (50, 26, 110, 95)


def test_apriltag_detection_finds_a_rendered_tag():
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    tag = cv2.aruco.generateImageMarker(dictionary, 7, 40)
    img = np.full((120, 160, 3), 90, np.uint8)
    img[25:75, 45:95] = 255  # white quiet zone
    img[30:70, 50:90] = tag[..., None]
    # A mild perspective warp so detection is not of an axis-aligned square only.
    src = np.float32([[0, 0], [159, 0], [159, 119], [0, 119]])
    dst = np.float32([[4, 2], [155, 6], [150, 117], [2, 113]])
    hmat = cv2.getPerspectiveTransform(src, dst)
    warped = cv2.warpPerspective(img, hmat, (160, 120), borderValue=(90, 90, 90))
    found = detect_apriltags(warped, TAG_FAMILY)
    assert [i for i, _ in found] == [7]
    outer = np.float32([[49.5, 29.5], [89.5, 29.5], [89.5, 69.5], [49.5, 69.5]])
    expect = cv2.perspectiveTransform(outer[None], hmat)[0]
    assert np.abs(np.sort(found[0][1], 0) - np.sort(expect, 0)).max() < 1.5
    with pytest.raises(ValueError, match="tag_family"):
        detect_apriltags(warped, "DICT_NOPE")


def test_segment_video_prompts_from_tag_and_previous_mask():
    rng = np.random.default_rng(7)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    tag = cv2.aruco.generateImageMarker(dictionary, 3, 20)
    frames, truths = [], []
    for t in range(3):
        img, truth = _gripper_scene(rng, offset=(4 * t, 2 * t))
        y, x = 29 + 2 * t, 70 + 4 * t  # tag on the palm, with a white quiet zone
        img[y - 3:y + 23, x - 3:x + 23] = 255
        img[y:y + 20, x:x + 20] = tag[..., None]
        frames.append(img)
        truths.append(truth)
    rgb, truths = np.stack(frames), np.stack(truths)
    kw = dict(tag_family=TAG_FAMILY, tag_id=3, tag_box_scale=4.6, tag_box_offset=(0.0, 0.9),
              mask_box_margin=CFG.mask_box_margin, iterations=CFG.grabcut_iterations,
              context=CFG.grabcut_context)
    masks, prompted = segment_video(rgb, "robot", None, **kw)
    assert prompted.all()
    assert min(_iou(m, g) for m, g in zip(masks, truths)) > 0.8
    # Human video: the first box comes from the user, later boxes from the previous mask.
    masks, prompted = segment_video(rgb, "human", (42, 22, 118, 103), **kw)
    assert prompted.all()
    assert min(_iou(m, g) for m, g in zip(masks, truths)) > 0.8
    masks, prompted = segment_video(rgb, "human", None, **kw)  # no prompt at all
    assert not prompted.any() and not masks.any()


def test_voxel_key_sort_matches_a_stable_argsort_on_both_paths():
    from data_pipeline.voxel import _sort_keys

    rng = np.random.default_rng(8)
    for high in (50, 2 ** 60):  # packed sort, then the argsort fallback (keys too wide to pack)
        key = rng.integers(0, high, 1000, dtype=np.int64)
        sorted_key, order = _sort_keys(key)
        ref = np.argsort(key, kind="stable")
        np.testing.assert_array_equal(order, ref)
        np.testing.assert_array_equal(sorted_key, key[ref])


@pytest.mark.parametrize("key,value", [("segmenter", "sam"), ("voxel_size", 0.0), ("min_depth", 3.0),
                                       ("n_points", 0), ("fb_threshold", 0.0), ("workspace_max", (0, 0, -1))])
def test_unusable_pipeline_config_names_its_key(key, value):
    from data_pipeline.preprocess import check_config

    with pytest.raises(ValueError, match=rf"pipeline\.{key}"):
        check_config(dataclasses.replace(CFG, **{key: value}))
