"""Validation of an ``Episode`` before it is written: shapes, dtypes, finiteness, required fields.

Every failure raises ``EpisodeValidationError`` naming the episode and the field, with the
expected and the actual value, so a bad producer is found at the write, not at training time.
"""
from __future__ import annotations

import re
from typing import Any, Optional

import numpy as np

from sfcrp_jax.data.errors import EpisodeValidationError

EMBODIMENTS = ("robot", "human")
POINT_CHANNELS = 7  # xyz, rgb in [0, 1], seg flag
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class _Checker:
    def __init__(self, label: str):
        self.label = label

    def fail(self, field: str, msg: str):
        raise EpisodeValidationError(self.label, field, msg)

    def array(self, field: str, value: Any, shape: tuple, kind: str,
              dtype: Optional[np.dtype] = None) -> np.ndarray:
        """``value`` as an ndarray of ``shape`` (None = any size) and dtype kind 'f', 'b' or 'i'."""
        if not isinstance(value, np.ndarray):
            self.fail(field, f"expected a numpy array, got {type(value).__name__}")
        if value.ndim != len(shape) or any(
                want is not None and got != want for want, got in zip(shape, value.shape)):
            want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
            self.fail(field, f"expected shape {want}, got {value.shape}")
        if dtype is not None and value.dtype != dtype:
            self.fail(field, f"expected dtype {np.dtype(dtype).name}, got {value.dtype.name}"
                      " (cast explicitly)")
        if kind == "b" and value.dtype != np.bool_:
            self.fail(field, f"expected dtype bool, got {value.dtype.name}")
        if kind == "i" and value.dtype.kind not in "iu":
            self.fail(field, f"expected an integer dtype, got {value.dtype.name}")
        if kind == "f" and value.dtype.kind != "f":
            self.fail(field, f"expected a floating dtype, got {value.dtype.name}")
        if kind == "f" and not np.all(np.isfinite(value)):
            bad = np.argwhere(~np.isfinite(value))[0]
            self.fail(field, f"non-finite value (NaN/inf) at index {tuple(int(b) for b in bad)}")
        return value


def check_episode(ep, label: str) -> None:
    """Raise EpisodeValidationError unless ``ep`` (an Episode) is storable as is."""
    c = _Checker(label)
    f32 = np.dtype(np.float32)
    pts = c.array("points", ep.points, (None, None, POINT_CHANNELS), "f", f32)
    t, n = pts.shape[:2]
    if t < 1 or n < 1:
        c.fail("points", f"expected at least one frame and one point, got shape {pts.shape}")
    mask = c.array("points_mask", ep.points_mask, (t, n), "b")
    valid = pts[mask]
    if valid.size:
        if valid[:, 3:6].min() < 0.0 or valid[:, 3:6].max() > 1.0:
            c.fail("points", "rgb channels 3:6 must lie in [0, 1] for valid points, got range "
                   f"[{valid[:, 3:6].min():.4g}, {valid[:, 3:6].max():.4g}]")
        if not np.all((valid[:, 6] == 0.0) | (valid[:, 6] == 1.0)):
            c.fail("points", "seg flag channel 6 must be 0 or 1 for valid points")
    tracks = c.array("tracks", ep.tracks, (None, t, 3), "f", f32)
    m = tracks.shape[0]
    c.array("track_visible", ep.track_visible, (m, t), "b")
    qf = c.array("track_query_frame", ep.track_query_frame, (m,), "i")
    if m and (qf.min() < 0 or qf.max() >= t):
        c.fail("track_query_frame", f"frames must lie in [0, {t}), got range "
               f"[{qf.min()}, {qf.max()}]")
    if ep.embodiment not in EMBODIMENTS:
        c.fail("embodiment", f"expected one of {EMBODIMENTS}, got {ep.embodiment!r}")
    for name in ("task_id", "setting"):
        v = getattr(ep, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            c.fail(name, f"expected a non-negative int, got {v!r}")
    for name in ("task_name", "split"):
        v = getattr(ep, name)
        if not isinstance(v, str) or not NAME_RE.match(v):
            c.fail(name, f"expected a non-empty name of letters, digits, '_.-', got {v!r}")
    c.array("intrinsics", ep.intrinsics, (3, 3), "f")
    ext = c.array("extrinsics", ep.extrinsics, (4, 4), "f")
    if not np.allclose(ext[3], (0.0, 0.0, 0.0, 1.0)):
        c.fail("extrinsics", f"last row must be [0, 0, 0, 1], got {ext[3].tolist()}")
    fps = ep.fps
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.number)) or not (
            np.isfinite(fps) and fps > 0):
        c.fail("fps", f"expected a positive finite number, got {fps!r}")
    if not isinstance(ep.success, (bool, np.bool_)):
        c.fail("success", f"expected a bool, got {ep.success!r}")
    robot = ep.embodiment == "robot"
    if ep.proprio is None:
        if robot:
            c.fail("proprio", "required for robot episodes: (T, 3, 3) gripper centre + fingertips")
    else:
        c.array("proprio", ep.proprio, (t, 3, 3), "f", f32)
    if ep.action is None:
        if robot:
            c.fail("action", "required for robot episodes: (T, A) float32")
    else:
        a = c.array("action", ep.action, (t, None), "f", f32)
        if a.shape[1] < 1:
            c.fail("action", f"expected at least one action dimension, got shape {a.shape}")
    if not isinstance(ep.extras, dict):
        c.fail("extras", f"expected a dict of name -> array, got {type(ep.extras).__name__}")
    _check_named_arrays(c, ep.extras, "extras")


def _check_named_arrays(c: _Checker, arrays: dict, kind: str) -> None:
    """Each value a numeric/bool ndarray (>= 1-d, finite if float) under a plain name."""
    for key, value in arrays.items():
        field = f"{kind}[{key!r}]"
        if not isinstance(key, str) or not NAME_RE.match(key):
            c.fail(field, "names must be letters, digits and '_.-'")
        if not isinstance(value, np.ndarray) or value.ndim < 1 or value.dtype.kind not in "fiub":
            c.fail(field, "expected a numeric or bool numpy array with at least one dimension")
        if value.dtype.kind == "f":
            c.array(field, value, value.shape, "f")


def check_derived(arrays: Any, label: str) -> None:
    """Derived arrays: a non-empty dict of name -> numeric ndarray (>= 1-d), finite floats."""
    c = _Checker(label)
    if not isinstance(arrays, dict) or not arrays:
        c.fail("arrays", "expected a non-empty dict of name -> numpy array")
    _check_named_arrays(c, arrays, "derived")
