"""Robot/hand segmentation: box prompts (AprilTag, previous mask, user box) -> OpenCV GrabCut.

Imported masks from any external segmenter (FastSAM, SAM 2, ...) are read by
``recording.load_masks``; this module is the built-in fallback, prompted as the paper prompts
FastSAM: robot frames by a box around the AprilTag on the gripper, human frames by the previous
frame's mask (the first frame by a user-given box).
"""
from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np

Box = tuple[int, int, int, int]  # (x0, y0, x1, y1) pixels, x1/y1 exclusive


def detect_apriltags(rgb: np.ndarray, family: str) -> list[tuple[int, np.ndarray]]:
    """Tags in an (H, W, 3) uint8 RGB image: [(id, corners (4, 2) float32 px)], sorted by id.

    ``family`` names an OpenCV aruco dictionary, e.g. ``"DICT_APRILTAG_36h11"``.
    """
    if not hasattr(cv2.aruco, family):
        raise ValueError(f"pipeline.tag_family: {family!r} is not an OpenCV aruco dictionary")
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, family)),
                                       cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    if ids is None:
        return []
    found = [(int(i), c.reshape(4, 2).astype(np.float32)) for i, c in zip(ids.ravel(), corners)]
    return sorted(found, key=lambda x: x[0])


def clip_box(x0: float, y0: float, x1: float, y1: float, size: tuple[int, int]) -> Optional[Box]:
    """Integer box clipped to an (H, W) image, or None when nothing of it is left."""
    h, w = size
    b = (int(np.clip(np.floor(x0), 0, w)), int(np.clip(np.floor(y0), 0, h)),
         int(np.clip(np.ceil(x1), 0, w)), int(np.clip(np.ceil(y1), 0, h)))
    return b if b[2] - b[0] >= 2 and b[3] - b[1] >= 2 else None


def box_from_tag(corners: np.ndarray, scale: float, offset: Sequence[float], size: tuple[int, int]) -> Optional[Box]:
    """Square box around a tag: side ``scale`` tag sides, centre shifted by ``offset`` tag sides (x, y)."""
    side = float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))
    cx, cy = corners.mean(axis=0) + np.asarray(offset, np.float32) * side
    half = 0.5 * scale * side
    return clip_box(cx - half, cy - half, cx + half, cy + half, size)


def box_from_mask(mask: np.ndarray, margin: float) -> Optional[Box]:
    """Bounding box of a (H, W) bool mask grown by ``margin`` of its size on each side; None if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    mx, my = margin * (x1 - x0), margin * (y1 - y0)
    return clip_box(x0 - mx, y0 - my, x1 + mx, y1 + my, mask.shape)


def grabcut(rgb: np.ndarray, box: Box, iterations: int, context: float) -> np.ndarray:
    """(H, W) bool foreground of GrabCut initialised with ``box`` (outside = background).

    GrabCut runs on a crop of the box grown by ``context`` of its size per side, which is both
    faster and keeps the background model local.
    """
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = box
    cx0, cy0, cx1, cy1 = clip_box(x0 - context * (x1 - x0), y0 - context * (y1 - y0),
                                  x1 + context * (x1 - x0), y1 + context * (y1 - y0), (h, w))
    crop = np.ascontiguousarray(rgb[cy0:cy1, cx0:cx1, ::-1])
    # GrabCut needs some background outside the rect: keep a 1-px frame of the crop outside it.
    rx0, ry0 = max(x0 - cx0, 1), max(y0 - cy0, 1)
    rx1, ry1 = min(x1 - cx0, crop.shape[1] - 1), min(y1 - cy0, crop.shape[0] - 1)
    out = np.zeros((h, w), bool)
    if rx1 - rx0 < 2 or ry1 - ry0 < 2:
        return out
    gc_mask = np.zeros(crop.shape[:2], np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(crop, gc_mask, (rx0, ry0, rx1 - rx0, ry1 - ry0), bgd, fgd, iterations, cv2.GC_INIT_WITH_RECT)
    out[cy0:cy1, cx0:cx1] = (gc_mask == cv2.GC_FGD) | (gc_mask == cv2.GC_PR_FGD)
    return out


def segment_video(rgb: np.ndarray, embodiment: str, first_box: Optional[Sequence[float]], *, tag_family: str,
                  tag_id: int, tag_box_scale: float, tag_box_offset: Sequence[float], mask_box_margin: float,
                  iterations: int, context: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame robot/hand masks of an (T, H, W, 3) uint8 RGB video.

    Prompt per frame, first that applies: robot -> box around the AprilTag (``tag_id``, -1 = any);
    both -> the previous frame's mask box; frame 0 -> ``first_box``. Frames with no prompt get an
    empty mask.
    Returns masks (T, H, W) bool and prompted (T,) bool.
    """
    t_len, h, w = rgb.shape[:3]
    masks = np.zeros((t_len, h, w), bool)
    prompted = np.zeros(t_len, bool)
    prev_box = None
    for t in range(t_len):
        box = None
        if embodiment == "robot":
            tags = [c for i, c in detect_apriltags(rgb[t], tag_family) if tag_id < 0 or i == tag_id]
            if tags:
                box = box_from_tag(tags[0], tag_box_scale, tag_box_offset, (h, w))
        if box is None and t > 0:
            box = box_from_mask(masks[t - 1], mask_box_margin) or prev_box
        if box is None and t == 0 and first_box is not None:
            box = clip_box(*first_box, (h, w))
        if box is not None:
            masks[t] = grabcut(rgb[t], box, iterations, context)
            prompted[t] = True
            prev_box = box
    return masks, prompted
