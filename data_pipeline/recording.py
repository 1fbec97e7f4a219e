"""One recorded episode on disk: find its files, validate them, read its frames.

Layout of a recording directory (see ``data_pipeline/README.md``)::

    rgb/000000.png ...      colour frames, PNG or JPG (8-bit, 3 channels)
    depth/000000.png ...    depth frames: 16-bit PNG (units of ``depth_scale`` metres) or .npy (metres)
    camera.json             intrinsics, depth_scale, extrinsics (camera -> world, 4x4)
    meta.json               embodiment, task, task_id, fps, optional setting / split / success / segment_box
    proprio.npy             robot only: (T, 3, 3) gripper centre + two fingertips, world frame, metres
    action.npy              robot only: (T, A)
    masks/000000.png ...    optional robot/hand masks (nonzero = robot/hand)

Every check raises :class:`RecordingError` naming the file and what was expected; nothing is
written anywhere by this module.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
DEPTH_SUFFIXES = (".png", ".npy")
MASK_SUFFIXES = (".png",)
EMBODIMENTS = ("robot", "human")
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")  # task names, splits (the store's rule)
# A depth scale above this many metres per unit is almost surely "units per metre" (e.g. 1000).
_MAX_PLAUSIBLE_DEPTH_SCALE = 0.1


class RecordingError(ValueError):
    """A recording file that is missing, unreadable or inconsistent with the others."""


@dataclass(frozen=True)
class Recording:
    """Validated metadata of one recording; frames are read on demand by :func:`load_frames`.

    ``intrinsics`` (3, 3) pinhole matrix in pixels (OpenCV convention: x right, y down, z forward,
    pixel centres at integer coordinates); ``extrinsics`` (4, 4) camera -> world; ``depth_scale``
    metres per unit of a 16-bit depth PNG (unused for .npy depth, which is in metres).
    """

    path: Path
    name: str
    rgb_files: tuple[Path, ...]
    depth_files: tuple[Path, ...]
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    depth_scale: float
    image_size: Optional[tuple[int, int]]  # (height, width) stated in camera.json, if any
    embodiment: str
    task_name: str
    task_id: int
    fps: float
    setting: int
    split: str
    success: bool
    segment_box: Optional[tuple[float, float, float, float]]  # (x0, y0, x1, y1) px, first frame
    proprio: Optional[np.ndarray]
    action: Optional[np.ndarray]

    @property
    def n_frames(self) -> int:
        return len(self.rgb_files)


# ----------------------------------------------------------------------------- small readers
def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise RecordingError(f"{path}: missing (every recording needs {path.name})")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RecordingError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise RecordingError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _frame_files(folder: Path, suffixes: tuple[str, ...], what: str) -> tuple[Path, ...]:
    if not folder.is_dir():
        raise RecordingError(f"{folder}: missing {what} folder")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    if not files:
        raise RecordingError(f"{folder}: no {what} frames (expected files ending {'/'.join(suffixes)})")
    return tuple(files)


def _number(data: dict, key: str, path: Path, kind=float):
    if key not in data:
        raise RecordingError(f"{path}: missing field {key!r}")
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind is int and not float(v).is_integer()):
        raise RecordingError(f"{path}: field {key!r} must be a {kind.__name__}, got {v!r}")
    if not np.isfinite(v):
        raise RecordingError(f"{path}: field {key!r} must be finite, got {v!r}")
    return kind(v)


def _matrix(data: dict, key: str, shape: tuple[int, int], path: Path) -> np.ndarray:
    try:
        m = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordingError(f"{path}: field {key!r} must be a numeric {shape[0]}x{shape[1]} matrix") from None
    if m.shape != shape:
        raise RecordingError(f"{path}: field {key!r} must have shape {shape}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise RecordingError(f"{path}: field {key!r} has non-finite entries")
    return m


def _intrinsics(cam: dict, path: Path) -> np.ndarray:
    if "intrinsics" in cam:
        k = _matrix(cam, "intrinsics", (3, 3), path)
    elif all(f in cam for f in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = (_number(cam, f, path) for f in ("fx", "fy", "cx", "cy"))
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        raise RecordingError(f"{path}: needs 'intrinsics' (3x3) or all of 'fx', 'fy', 'cx', 'cy'")
    if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        raise RecordingError(
            f"{path}: 'intrinsics' must be [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {k.tolist()}"
        )
    return k


def _extrinsics(cam: dict, path: Path) -> np.ndarray:
    if "extrinsics" not in cam:
        raise RecordingError(f"{path}: missing field 'extrinsics' (4x4 camera -> world)")
    e = _matrix(cam, "extrinsics", (4, 4), path)
    r = e[:3, :3]
    if not np.allclose(e[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(r @ r.T, np.eye(3), atol=1e-4) \
            or np.linalg.det(r) < 0:
        raise RecordingError(
            f"{path}: 'extrinsics' must be a rigid transform [[R, t], [0, 0, 0, 1]] with R a rotation"
        )
    return e


def _depth_scale(cam: dict, path: Path, needed: bool) -> float:
    if "depth_scale" not in cam:
        if needed:
            raise RecordingError(f"{path}: missing field 'depth_scale' (metres per 16-bit depth PNG unit)")
        return 1.0
    s = _number(cam, "depth_scale", path)
    if s <= 0:
        raise RecordingError(f"{path}: 'depth_scale' must be > 0 metres per unit, got {s}")
    if needed and s > _MAX_PLAUSIBLE_DEPTH_SCALE:
        raise RecordingError(
            f"{path}: 'depth_scale' {s} metres per unit is implausible; it is metres per unit "
            f"(0.001 for millimetre PNGs), not units per metre"
        )
    return s


def _array(path: Path, ndim: int, n_frames: int, tail: tuple[int, ...] | None, what: str) -> np.ndarray:
    if not path.is_file():
        raise RecordingError(f"{path}: missing ({what} is required for robot episodes)")
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise RecordingError(f"{path}: unreadable .npy: {e}") from None
    if a.ndim != ndim or a.shape[0] != n_frames or (tail is not None and a.shape[1:] != tail):
        want = f"({n_frames}, {', '.join(map(str, tail))})" if tail else f"({n_frames}, A)"
        raise RecordingError(f"{path}: shape {a.shape}, expected {want} (one row per rgb frame)")
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise RecordingError(f"{path}: must be finite numbers")
    return a.astype(np.float32)


def _meta(meta: dict, path: Path):
    emb = meta.get("embodiment")
    if emb not in EMBODIMENTS:
        raise RecordingError(f"{path}: 'embodiment' must be one of {EMBODIMENTS}, got {emb!r}")
    task = meta.get("task")
    if not isinstance(task, str) or not NAME_RE.match(task):
        raise RecordingError(f"{path}: 'task' must be a task name of letters, digits and '_.-', got {task!r}")
    task_id = _number(meta, "task_id", path, int)
    if task_id < 0:
        raise RecordingError(f"{path}: 'task_id' must be >= 0, got {task_id}")
    fps = _number(meta, "fps", path)
    if fps <= 0:
        raise RecordingError(f"{path}: 'fps' must be > 0, got {fps}")
    setting = _number(meta, "setting", path, int) if "setting" in meta else 0
    split = meta.get("split", "train")
    if not isinstance(split, str) or not NAME_RE.match(split):
        raise RecordingError(f"{path}: 'split' must be a name of letters, digits and '_.-', got {split!r}")
    success = meta.get("success", True)
    if not isinstance(success, bool):
        raise RecordingError(f"{path}: 'success' must be true or false, got {success!r}")
    box = meta.get("segment_box")
    if box is not None:
        b = np.asarray(box, dtype=np.float64) if isinstance(box, list) else np.zeros(0)
        if b.shape != (4,) or not np.all(np.isfinite(b)) or b[2] <= b[0] or b[3] <= b[1]:
            raise RecordingError(f"{path}: 'segment_box' must be [x0, y0, x1, y1] pixels with x1>x0, y1>y0")
        box = tuple(float(x) for x in b)
    return emb, task, task_id, fps, setting, split, success, box


# ----------------------------------------------------------------------------- public API
def load_recording(path: str | Path) -> Recording:
    """Read and cross-check a recording's metadata and file lists (frames are not decoded)."""
    path = Path(path)
    if not path.is_dir():
        raise RecordingError(f"{path}: recording directory does not exist")
    rgb_files = _frame_files(path / "rgb", RGB_SUFFIXES, "rgb")
    depth_files = _frame_files(path / "depth", DEPTH_SUFFIXES, "depth")
    if len(rgb_files) != len(depth_files):
        raise RecordingError(
            f"{path}: frame counts differ: rgb/ has {len(rgb_files)} frames, depth/ has {len(depth_files)}"
        )
    for r, d in zip(rgb_files, depth_files):
        if r.stem != d.stem:
            raise RecordingError(f"{path}: frame names differ: {r.name} in rgb/ pairs with {d.name} in depth/")
    if len({d.suffix.lower() for d in depth_files}) != 1:
        raise RecordingError(f"{path / 'depth'}: mixes .png and .npy depth frames")

    cam_path = path / "camera.json"
    cam = _read_json(cam_path)
    intrinsics = _intrinsics(cam, cam_path)
    extrinsics = _extrinsics(cam, cam_path)
    depth_scale = _depth_scale(cam, cam_path, needed=depth_files[0].suffix.lower() == ".png")
    image_size = None
    if "width" in cam or "height" in cam:
        image_size = (_number(cam, "height", cam_path, int), _number(cam, "width", cam_path, int))

    meta_path = path / "meta.json"
    emb, task, task_id, fps, setting, split, success, box = _meta(_read_json(meta_path), meta_path)
    t = len(rgb_files)
    proprio = action = None
    if emb == "robot":
        proprio = _array(path / "proprio.npy", 3, t, (3, 3), "proprio.npy (T, 3, 3)")
        action = _array(path / "action.npy", 2, t, None, "action.npy (T, A)")
    else:
        for extra in ("proprio.npy", "action.npy"):
            if (path / extra).exists():
                raise RecordingError(
                    f"{path / extra}: present but {meta_path} says embodiment 'human' (human episodes carry "
                    f"no proprio/action); fix the embodiment or remove the file"
                )
    return Recording(
        path=path, name=path.name, rgb_files=rgb_files, depth_files=depth_files, intrinsics=intrinsics,
        extrinsics=extrinsics, depth_scale=depth_scale, image_size=image_size, embodiment=emb,
        task_name=task, task_id=task_id, fps=fps, setting=setting, split=split, success=success,
        segment_box=box, proprio=proprio, action=action,
    )


def read_image(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image file; a truncated or corrupt file raises RecordingError naming it."""
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise RecordingError(f"{path}: unreadable: {e}") from None
    img = cv2.imdecode(buf, flags) if buf.size else None
    if img is None:
        raise RecordingError(f"{path}: cannot decode image (truncated or corrupt file?)")
    return img


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an 8-bit PNG/JPG (OpenCV reads BGR; converted here)."""
    img = read_image(path)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise RecordingError(f"{path}: expected an 8-bit colour image, got dtype {img.dtype} shape {img.shape}")
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    """(H, W) float32 depth in metres; 0 marks invalid. NaN/inf/negative values raise RecordingError."""
    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise RecordingError(f"{path}: unreadable .npy: {e}") from None
        if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
            raise RecordingError(f"{path}: expected a 2-D float array of metres, got {d.dtype} {d.shape}")
        d = d.astype(np.float32)
    else:
        raw = read_image(path)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise RecordingError(
                f"{path}: expected a single-channel 16-bit PNG, got dtype {raw.dtype} shape {raw.shape}"
            )
        d = raw.astype(np.float32) * np.float32(depth_scale)
    bad = ~np.isfinite(d)
    if bad.any():
        raise RecordingError(f"{path}: {int(bad.sum())} NaN/inf depth values (mark invalid depth with 0)")
    if (d < 0).any():
        raise RecordingError(f"{path}: negative depth values (mark invalid depth with 0)")
    return d


def read_mask(path: Path) -> np.ndarray:
    """(H, W) bool mask from a PNG; nonzero in any channel = robot/hand."""
    m = read_image(path)
    return (m.reshape(m.shape[0], m.shape[1], -1) != 0).any(axis=-1)


def load_frames(rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """All frames: rgb (T, H, W, 3) uint8 and depth (T, H, W) float32 metres, sizes cross-checked."""
    first = read_rgb(rec.rgb_files[0])
    h, w = first.shape[:2]
    if rec.image_size is not None and rec.image_size != (h, w):
        raise RecordingError(
            f"{rec.rgb_files[0]}: image is {h}x{w} (HxW) but {rec.path / 'camera.json'} says "
            f"{rec.image_size[0]}x{rec.image_size[1]}"
        )
    k = rec.intrinsics
    if not (0 <= k[0, 2] < w and 0 <= k[1, 2] < h):
        raise RecordingError(
            f"{rec.path / 'camera.json'}: principal point ({k[0, 2]}, {k[1, 2]}) lies outside the "
            f"{w}x{h} (WxH) images"
        )
    rgb = np.empty((rec.n_frames, h, w, 3), np.uint8)
    depth = np.empty((rec.n_frames, h, w), np.float32)
    for t, (rp, dp) in enumerate(zip(rec.rgb_files, rec.depth_files)):
        img = first if t == 0 else read_rgb(rp)
        if img.shape[:2] != (h, w):
            raise RecordingError(f"{rp}: image is {img.shape[0]}x{img.shape[1]}, expected {h}x{w} like {rec.rgb_files[0].name}")
        d = read_depth(dp, rec.depth_scale)
        if d.shape != (h, w):
            raise RecordingError(f"{dp}: depth is {d.shape[0]}x{d.shape[1]}, expected {h}x{w} like the rgb frames")
        rgb[t], depth[t] = img, d
    return rgb, depth


def load_masks(folder: Path, rec: Recording, size: tuple[int, int]) -> np.ndarray:
    """(T, H, W) bool masks from ``folder/<frame>.png``, one per rgb frame, names matching rgb/."""
    folder = Path(folder)
    files = _frame_files(folder, MASK_SUFFIXES, "mask")
    by_stem = {p.stem: p for p in files}
    missing = [r.stem for r in rec.rgb_files if r.stem not in by_stem]
    if missing:
        raise RecordingError(
            f"{folder}: no mask for {len(missing)} of {rec.n_frames} frames (first: {missing[0]}.png)"
        )
    out = np.empty((rec.n_frames,) + tuple(size), bool)
    for t, r in enumerate(rec.rgb_files):
        m = read_mask(by_stem[r.stem])
        if m.shape != tuple(size):
            raise RecordingError(f"{by_stem[r.stem]}: mask is {m.shape[0]}x{m.shape[1]}, expected {size[0]}x{size[1]}")
        out[t] = m
    return out
