"""CPU benchmark of data_pipeline at 640x480: frames/s per core, and the voxel step vs open3d.

Prints one JSON line per case. Single core: OpenCV and the BLAS pools are limited to one thread,
and times are CPU seconds of this process, so "fps" is frames per second per CPU core. The video is synthetic (a smooth random texture
translated by sub-pixel steps over a tilted, rippled depth plane), made here so nothing is
downloaded. open3d is the optional ``[open3d]`` extra; without it a line says it is unavailable.

    python benchmarks/pipeline.py            # 30 frames
    python benchmarks/pipeline.py --small    # 6 frames, quick check
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from data_pipeline.backproject import backproject, in_box, pixel_rays  # noqa: E402
from data_pipeline.segment import grabcut  # noqa: E402
from data_pipeline.track import fill_gaps, grid_pixels, lift_tracks, lk_track  # noqa: E402
from data_pipeline.voxel import voxel_downsample  # noqa: E402
from sfcrp_jax.config import PipelineConfig  # noqa: E402

H, W = 480, 640


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def synthetic_video(n_frames: int, seed: int = 0):
    """rgb (T,H,W,3) uint8, depth (T,H,W) m, intrinsics, extrinsics (camera 0.8 m above a table)."""
    rng = np.random.default_rng(seed)
    big = cv2.resize(rng.random((60, 80, 3)).astype(np.float32), (W + 64, H + 64), interpolation=cv2.INTER_CUBIC)
    big = (big.clip(0, 1) * 255).astype(np.uint8)
    rgb = np.stack([cv2.warpAffine(big, np.float32([[1, 0, -32 + 0.7 * t], [0, 1, -32 + 0.4 * t]]), (W, H),
                                   flags=cv2.INTER_LINEAR) for t in range(n_frames)])
    v, u = np.mgrid[0:H, 0:W]
    base = 0.8 + 0.0004 * (v - H / 2) + 0.01 * np.sin(u / 40.0)
    depth = np.stack([base + 0.002 * t for t in range(n_frames)]).astype(np.float32)
    k = np.array([[600.0, 0, (W - 1) / 2], [0, 600.0, (H - 1) / 2], [0, 0, 1]])
    e = np.eye(4)
    e[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # looking straight down
    e[2, 3] = 0.85
    return rgb, depth, k, e


def timed(fn, repeats: int):
    """(best CPU seconds of this process, result). CPU time, not wall time: on a shared machine
    the wall clock also counts other processes' turns, the CPU time only this one's work."""
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="6 frames instead of 30")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    cfg = PipelineConfig()
    n = args.frames or (6 if args.small else 30)
    rgb, depth, k, e = synthetic_video(n)
    common = dict(device=cpu_name(), cores=1, width=W, height=H, frames=n,
                  load_average=round(os.getloadavg()[0], 2))  # a busy shared CPU slows every case
    rays = pixel_rays(H, W, k)
    ws_lo, ws_hi = cfg.workspace_min, cfg.workspace_max

    def clouds():
        kept = 0
        for t in range(n):
            xyz, ok = backproject(depth[t], k, e, cfg.min_depth, cfg.max_depth, rays)
            ok &= in_box(xyz, ws_lo, ws_hi)
            vx, _, _ = voxel_downsample(xyz[ok], rgb[t].reshape(-1, 3)[ok] / np.float32(255), cfg.voxel_size)
            kept += len(vx)
        return kept / n

    def backproject_only():
        for t in range(n):
            xyz, ok = backproject(depth[t], k, e, cfg.min_depth, cfg.max_depth, rays)
            ok &= in_box(xyz, ws_lo, ws_hi)
        return int(ok.sum())

    gray = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in rgb])
    queries = grid_pixels(H, W, cfg.track_grid_stride)

    def tracks():
        pix, vis = lk_track(gray, 0, queries, cfg.lk_window, cfg.lk_levels, cfg.fb_threshold)
        xyz, v = lift_tracks(pix, vis, depth, k, e, cfg.min_depth, cfg.max_depth, ws_lo, ws_hi)
        return fill_gaps(xyz, v, cfg.max_gap)[1].mean()

    t_bp, n_valid = timed(backproject_only, args.repeats)
    t_cl, n_vox = timed(clouds, args.repeats)
    t_tr, vis_frac = timed(tracks, args.repeats)
    rows = [
        dict(case="backproject+crop", fps=n / t_bp, ms_per_frame=1e3 * t_bp / n, points_per_frame=n_valid),
        dict(case="backproject+crop+voxel", fps=n / t_cl, ms_per_frame=1e3 * t_cl / n,
             voxel_size=cfg.voxel_size, voxels_per_frame=float(n_vox)),
        dict(case="tracking(LK fwd-bwd)+lift+gaps", fps=n / t_tr, ms_per_frame=1e3 * t_tr / n,
             queries=len(queries), lk_window=cfg.lk_window, lk_levels=cfg.lk_levels,
             visible_fraction=float(vis_frac)),
        dict(case="total(backproject+voxel+tracking)", fps=n / (t_cl + t_tr), ms_per_frame=1e3 * (t_cl + t_tr) / n),
    ]
    box = (W // 2 - 80, H // 2 - 80, W // 2 + 80, H // 2 + 80)
    t_gc, _ = timed(lambda: grabcut(rgb[0], box, cfg.grabcut_iterations, cfg.grabcut_context), args.repeats)
    rows.append(dict(case="grabcut(160x160 box)", fps=1.0 / t_gc, ms_per_frame=1e3 * t_gc,
                     iterations=cfg.grabcut_iterations))
    for r in rows:
        print(json.dumps({**common, **r}))

    # Voxel step on one frame's cloud against open3d's voxel_down_sample (points + colours).
    xyz, ok = backproject(depth[0], k, e, cfg.min_depth, cfg.max_depth, rays)
    pts, col = xyz[ok], rgb[0].reshape(-1, 3)[ok] / np.float32(255)
    reps = max(args.repeats, 10)
    t_ours, (vx, _, _) = timed(lambda: voxel_downsample(pts, col, cfg.voxel_size), reps)
    base = dict(common, case="voxel_vs_open3d", frames=1, points=len(pts), voxel_size=cfg.voxel_size,
                ours_voxels=len(vx))
    try:
        import open3d as o3d
    except ImportError as err:
        print(json.dumps(dict(base, ours_ms=1e3 * t_ours, open3d="unavailable", reason=str(err))))
        return 0

    def o3d_full():  # what a numpy pipeline pays to use open3d: conversion in and out
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
        pcd.colors = o3d.utility.Vector3dVector(col.astype(np.float64))
        down = pcd.voxel_down_sample(cfg.voxel_size)
        return np.asarray(down.points, np.float32), np.asarray(down.colors, np.float32)

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    pcd.colors = o3d.utility.Vector3dVector(col.astype(np.float64))
    # Interleaved, best of each: a shared CPU's load then hits both sides alike.
    t_ours = t_o3d = t_o3d_conv = np.inf
    for _ in range(reps):
        t_ours = min(t_ours, timed(lambda: voxel_downsample(pts, col, cfg.voxel_size), 1)[0])
        t, down = timed(lambda: pcd.voxel_down_sample(cfg.voxel_size), 1)
        t_o3d = min(t_o3d, t)
        t_o3d_conv = min(t_o3d_conv, timed(o3d_full, 1)[0])
    print(json.dumps(dict(base, ours_ms=1e3 * t_ours, open3d=o3d.__version__, open3d_ms=1e3 * t_o3d,
                          open3d_with_conversion_ms=1e3 * t_o3d_conv, open3d_voxels=len(down.points),
                          ratio_ours_over_open3d=t_ours / t_o3d,
                          ratio_ours_over_open3d_with_conversion=t_ours / t_o3d_conv)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
