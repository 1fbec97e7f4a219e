"""Recording directory -> ``Episode`` (clouds, segmentation, 3D tracks) -> dataset store.

``preprocess_episode`` composes the pure steps of ``backproject``, ``voxel``, ``segment`` and
``track``; ``preprocess_directory`` runs it over a folder of recordings in a process pool and
appends the episodes to the store in recording order, skipping recordings already there
(resumable).
"""
from __future__ import annotations

import functools
import itertools
import multiprocessing
import zlib
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import cv2
import numpy as np
from tqdm import tqdm

from data_pipeline.backproject import backproject, in_box, pixel_rays
from data_pipeline.recording import Recording, RecordingError, load_frames, load_masks, load_recording
from data_pipeline.segment import segment_video
from data_pipeline.track import fill_gaps, grid_pixels, lift_tracks, lk_track, load_tracks
from data_pipeline.voxel import sample_fixed, statistical_outliers, voxel_downsample
from sfcrp_jax.config import PipelineConfig
from sfcrp_jax.data.store import DatasetReader, DatasetWriter, Episode

# recolour of robot/hand points (docs/design.md, "SFCr")
ROBOT_COLOUR = np.array([1.0, 0.0, 1.0], np.float32)
SEGMENTERS = ("auto", "masks", "grabcut", "none")


# ----------------------------------------------------------------------------- per-frame cloud
def frame_cloud(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, rays: np.ndarray,
                intrinsics: np.ndarray, extrinsics: np.ndarray, cfg: PipelineConfig,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One frame's scene cloud.

    Back-projects every pixel, drops invalid depth and points outside the workspace box, recolours
    masked (robot/hand) points (1, 0, 1) with seg flag 1, voxel-downsamples (robot and scene points
    never merged), optionally removes statistical outliers, and samples/pads to ``cfg.n_points``.
    Args: rgb (H, W, 3) uint8, depth (H, W) m, mask (H, W) bool, rays from ``pixel_rays``,
      intrinsics (3, 3), extrinsics (4, 4) camera -> world.
    Returns points (n_points, 7) float32 [xyz world m, rgb in [0, 1], seg], mask (n_points,) bool.
    """
    xyz, valid = backproject(depth, intrinsics, extrinsics, cfg.min_depth, cfg.max_depth, rays)
    valid &= in_box(xyz, cfg.workspace_min, cfg.workspace_max)
    colour = rgb.reshape(-1, 3)[valid].astype(np.float32) / np.float32(255.0)
    seg = mask.reshape(-1)[valid]
    colour[seg] = ROBOT_COLOUR
    vxyz, vcol, vseg = voxel_downsample(xyz[valid], colour, cfg.voxel_size, labels=seg)
    if cfg.outlier_removal and len(vxyz) > cfg.outlier_neighbors:
        keep = statistical_outliers(vxyz, cfg.outlier_neighbors, cfg.outlier_std_ratio)
        vxyz, vcol, vseg = vxyz[keep], vcol[keep], vseg[keep]
    pts = np.concatenate([vxyz, np.clip(vcol, 0.0, 1.0), vseg[:, None].astype(np.float32)], axis=1)
    return sample_fixed(pts, cfg.n_points, rng)


# ----------------------------------------------------------------------------- segmentation
def _segmentation(rec: Recording, rgb: np.ndarray, cfg: PipelineConfig,
                  masks_dir: Optional[Path]) -> tuple[np.ndarray, np.ndarray]:
    """Robot/hand masks (T, H, W) and per-frame 'had a prompt or a mask' flags (T,)."""
    t_len, h, w = rgb.shape[:3]
    folder = Path(masks_dir) if masks_dir is not None else rec.path / "masks"
    mode = cfg.segmenter
    if mode == "auto":
        mode = "masks" if folder.is_dir() else "grabcut"
    if mode == "none":
        return np.zeros((t_len, h, w), bool), np.zeros(t_len, bool)
    if mode == "masks":
        return load_masks(folder, rec, (h, w)), np.ones(t_len, bool)
    if rec.embodiment == "human" and rec.segment_box is None:
        raise RecordingError(
            f"{rec.path / 'meta.json'}: human episode without masks needs 'segment_box' [x0, y0, x1, y1] "
            f"(the hand in the first frame) to prompt GrabCut; or give masks (--masks DIR or "
            f"{rec.path / 'masks'}/), or set pipeline.segmenter=none"
        )
    return segment_video(
        rgb, rec.embodiment, rec.segment_box, tag_family=cfg.tag_family, tag_id=cfg.tag_id,
        tag_box_scale=cfg.tag_box_scale, tag_box_offset=cfg.tag_box_offset,
        mask_box_margin=cfg.mask_box_margin, iterations=cfg.grabcut_iterations,
        context=cfg.grabcut_context)


# ----------------------------------------------------------------------------- tracks
def _query_frames(cfg: PipelineConfig, t_len: int) -> list[int]:
    out = []
    for q in cfg.query_frames:
        if not -t_len <= q < t_len:
            raise RecordingError(f"pipeline.query_frames: frame {q} outside a {t_len}-frame recording")
        out.append(q % t_len)
    return sorted(set(out))


def episode_tracks(rec: Recording, rgb: np.ndarray, depth: np.ndarray, cfg: PipelineConfig,
                   tracks_path: Optional[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """3D tracks of an episode: imported 2D tracks, or LK on grid queries at ``cfg.query_frames``.

    LK queries are the grid pixels with a valid 3D point (depth and workspace) at their query
    frame. Tracks not visible at their own query frame are dropped.
    Returns xyz (M, T, 3) float32, visible (M, T) bool, query_frame (M,) int32, interpolated (M, T).
    """
    t_len, h, w = depth.shape
    if tracks_path is not None:
        pix, vis2d, qf = load_tracks(tracks_path, t_len)
    else:
        gray = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in rgb])
        grid = grid_pixels(h, w, cfg.track_grid_stride)
        gi = grid.astype(np.int64)
        rays = pixel_rays(h, w, rec.intrinsics)
        parts = []
        for q in _query_frames(cfg, t_len):
            xyz, ok = backproject(depth[q], rec.intrinsics, rec.extrinsics, cfg.min_depth, cfg.max_depth, rays)
            ok &= in_box(xyz, cfg.workspace_min, cfg.workspace_max)
            queries = grid[ok.reshape(h, w)[gi[:, 1], gi[:, 0]]]
            p, v = lk_track(gray, q, queries, cfg.lk_window, cfg.lk_levels, cfg.fb_threshold)
            parts.append((p, v, np.full(len(queries), q, np.int32)))
        pix = np.concatenate([p for p, _, _ in parts], axis=1)
        vis2d = np.concatenate([v for _, v, _ in parts], axis=1)
        qf = np.concatenate([f for _, _, f in parts])
    xyz, vis = lift_tracks(pix, vis2d, depth, rec.intrinsics, rec.extrinsics, cfg.min_depth,
                           cfg.max_depth, cfg.workspace_min, cfg.workspace_max)
    keep = vis[np.arange(len(qf)), qf]
    xyz, vis, interp = fill_gaps(xyz[keep], vis[keep], cfg.max_gap)
    return xyz, vis, qf[keep], interp


# ----------------------------------------------------------------------------- one episode
def check_config(cfg: PipelineConfig) -> None:
    """Raise ValueError naming the ``pipeline.*`` key of an unusable value."""
    if cfg.segmenter not in SEGMENTERS:
        raise ValueError(f"pipeline.segmenter: expected one of {SEGMENTERS}, got {cfg.segmenter!r}")
    if cfg.voxel_size <= 0:
        raise ValueError(f"pipeline.voxel_size: must be > 0, got {cfg.voxel_size}")
    for key in ("n_points", "track_grid_stride", "lk_window", "workers", "grabcut_iterations"):
        if getattr(cfg, key) < 1:
            raise ValueError(f"pipeline.{key}: must be >= 1, got {getattr(cfg, key)}")
    if not 0 <= cfg.min_depth < cfg.max_depth:
        raise ValueError(f"pipeline.min_depth: must lie in [0, max_depth={cfg.max_depth}), got {cfg.min_depth}")
    for key in ("lk_levels", "max_gap"):
        if getattr(cfg, key) < 0:
            raise ValueError(f"pipeline.{key}: must be >= 0, got {getattr(cfg, key)}")
    if cfg.fb_threshold <= 0:
        raise ValueError(f"pipeline.fb_threshold: must be > 0 px, got {cfg.fb_threshold}")
    if not np.all(np.asarray(cfg.workspace_min) < np.asarray(cfg.workspace_max)):
        raise ValueError("pipeline.workspace_min must be below pipeline.workspace_max on every axis")


def preprocess_episode(recording_dir: str | Path, cfg: PipelineConfig, masks_dir: Optional[Path] = None,
                       tracks_path: Optional[Path] = None) -> Episode:
    """Load, validate and convert one recording into an ``Episode`` (writes nothing).

    Args:
      recording_dir: a recording directory (layout in ``data_pipeline/README.md``).
      masks_dir: per-frame robot/hand mask PNGs (default ``recording_dir/masks`` if present).
      tracks_path: CoTracker-style 2D tracks (.npz or folder); default: LK on grid queries.
    Raises RecordingError naming the offending file on bad input.
    """
    check_config(cfg)
    rec = load_recording(recording_dir)
    rgb, depth = load_frames(rec)
    masks, prompted = _segmentation(rec, rgb, cfg, masks_dir)
    t_len, h, w = depth.shape
    rays = pixel_rays(h, w, rec.intrinsics)
    rng = np.random.default_rng([cfg.seed, zlib.crc32(rec.name.encode())])
    points = np.empty((t_len, cfg.n_points, 7), np.float32)
    points_mask = np.empty((t_len, cfg.n_points), bool)
    for t in range(t_len):
        points[t], points_mask[t] = frame_cloud(rgb[t], depth[t], masks[t], rays, rec.intrinsics,
                                                rec.extrinsics, cfg, rng)
    tracks, visible, query_frame, interpolated = episode_tracks(rec, rgb, depth, cfg, tracks_path)
    return Episode(
        points=points, points_mask=points_mask, tracks=tracks, track_visible=visible,
        track_query_frame=query_frame, embodiment=rec.embodiment, task_id=rec.task_id,
        task_name=rec.task_name, setting=rec.setting, intrinsics=rec.intrinsics.astype(np.float32),
        extrinsics=rec.extrinsics.astype(np.float32), fps=rec.fps, proprio=rec.proprio,
        action=rec.action, split=rec.split, success=rec.success,
        extras={"track_interpolated": interpolated, "segment_prompted": prompted},
    )


# ----------------------------------------------------------------------------- directories
SOURCE_EXTRA = "recording"  # extras key: utf-8 bytes of the recording's directory name


def find_recordings(root: str | Path) -> list[Path]:
    """``root`` itself if it is a recording (has camera.json), else its sub-directories, sorted.

    Every sub-directory counts as a recording, so a stray folder fails loudly instead of being
    silently left out.
    """
    root = Path(root)
    if not root.is_dir():
        raise RecordingError(f"{root}: recordings directory does not exist")
    if (root / "camera.json").exists():
        return [root]
    found = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not found:
        raise RecordingError(f"{root}: no recording directories inside (and no camera.json)")
    return found


def stored_recordings(store: str | Path) -> set[str]:
    """Names of the recordings already in a store (empty if the store does not exist yet)."""
    store = Path(store)
    if not store.exists() or (store.is_dir() and not any(store.iterdir())):
        return set()
    reader = DatasetReader(store)
    return {bytes(reader.read(info, SOURCE_EXTRA)).decode()
            for info in reader.episodes if SOURCE_EXTRA in info.extras}


@dataclass
class PreprocessSummary:
    """What ``preprocess_directory`` did: recording name -> episode name / error message."""

    written: dict[str, str] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def _episode_inputs(rec_dir: Path, masks_dir: Optional[Path], tracks_dir: Optional[Path]):
    masks = None if masks_dir is None else Path(masks_dir) / rec_dir.name
    tracks = None
    if tracks_dir is not None:
        npz = Path(tracks_dir) / f"{rec_dir.name}.npz"
        tracks = npz if npz.exists() else Path(tracks_dir) / rec_dir.name
        if not tracks.exists():
            raise RecordingError(f"{tracks_dir}: no tracks for {rec_dir.name} ({npz.name} or {rec_dir.name}/)")
    if masks is not None and not masks.is_dir():
        raise RecordingError(f"{masks_dir}: no mask folder {rec_dir.name}/ for recording {rec_dir}")
    return masks, tracks


def _episode_or_error(rec_dir: Path, cfg: PipelineConfig, masks_dir: Optional[Path],
                      tracks_dir: Optional[Path]) -> tuple[Optional[Episode], str]:
    """(episode tagged with its recording name, "") or (None, error message); runs in a worker."""
    try:
        masks, tracks = _episode_inputs(rec_dir, masks_dir, tracks_dir)
        ep = preprocess_episode(rec_dir, cfg, masks, tracks)
    except (RecordingError, ValueError, cv2.error) as e:
        return None, str(e)
    ep.extras[SOURCE_EXTRA] = np.frombuffer(rec_dir.name.encode(), np.uint8).copy()
    return ep, ""


def _init_worker() -> None:
    cv2.setNumThreads(1)  # one process per core already; OpenCV's own threads would oversubscribe


def _in_order(items: list, work, workers: int) -> Iterator[tuple]:
    """Yield ``(item, work(item))`` in the order of ``items``.

    With ``workers`` > 1, a process pool computes up to ``2 * workers`` items ahead, so results
    (whole episodes) waiting for their turn stay few.
    """
    if workers <= 1 or len(items) <= 1:
        for item in items:
            yield item, work(item)
        return
    ctx = multiprocessing.get_context("spawn")  # no inherited locks/threads from the parent
    with ProcessPoolExecutor(min(workers, len(items)), mp_context=ctx, initializer=_init_worker) as pool:
        queue = iter(items)
        pending = deque((item, pool.submit(work, item)) for item in itertools.islice(queue, 2 * workers))
        while pending:
            item, fut = pending.popleft()
            result = fut.result()
            for nxt in itertools.islice(queue, 1):
                pending.append((nxt, pool.submit(work, nxt)))
            yield item, result


def preprocess_directory(root: str | Path, store: str | Path, cfg: PipelineConfig,
                         masks_dir: Optional[Path] = None, tracks_dir: Optional[Path] = None,
                         progress: bool = True) -> PreprocessSummary:
    """Preprocess every recording under ``root`` into the store at ``store``.

    Recordings already in the store (by directory name) are skipped, so an interrupted run
    resumes. ``cfg.workers`` > 1 preprocesses recordings in parallel processes; episodes are
    appended in sorted recording order whatever finishes first, so episode indices are
    reproducible. A failing recording writes nothing and is reported in ``failed``; the others
    go on. The store is created with the first episode written.
    """
    check_config(cfg)
    store = Path(store)
    recordings = find_recordings(root)
    done = stored_recordings(store)
    summary = PreprocessSummary(skipped=[r.name for r in recordings if r.name in done])
    todo = [r for r in recordings if r.name not in done]
    work = functools.partial(_episode_or_error, cfg=cfg, masks_dir=masks_dir, tracks_dir=tracks_dir)
    writer = None
    with tqdm(total=len(todo), desc="preprocess", unit="episode", disable=not (progress and todo)) as bar:
        try:
            for rec, (ep, error) in _in_order(todo, work, cfg.workers):
                if ep is not None:
                    writer = writer or DatasetWriter(store, create=True)
                    try:
                        summary.written[rec.name] = writer.append(ep)
                    except ValueError as e:  # the store's validation (EpisodeValidationError)
                        error = str(e)
                if error:
                    summary.failed[rec.name] = error
                bar.update(1)
        finally:
            if writer is not None:
                writer.close()
    return summary
