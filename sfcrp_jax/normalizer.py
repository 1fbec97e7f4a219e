"""Limits normaliser to [-1, 1] (Diffusion Policy's ``LinearNormalizer(mode="limits")``).

A normaliser is a plain pytree ``{field: {"scale": (D,), "offset": (D,)}}`` acting on the last
axis: ``normalize(x) = x * scale + offset`` maps the fitted [min, max] of each dimension onto
[-1, 1]. A dimension whose range is below ``range_eps`` (e.g. a constant gripper command) gets
scale 1 and maps its value to -1, as in Diffusion Policy. Limits are fitted on the training data
(``LimitsAccumulator`` over masked batches) and saved next to the checkpoint as ``.npz``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import jax.numpy as jnp
import numpy as np

Normalizer = dict  # {field: {"scale": array (D,), "offset": array (D,)}}


def fit_limits(lo: np.ndarray, hi: np.ndarray, range_eps: float = 1e-4) -> dict:
    """Scale/offset (float32, (D,)) mapping per-dimension [lo, hi] onto [-1, 1]."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ValueError(f"fit_limits: lo {lo.shape} and hi {hi.shape} must be equal 1-D shapes")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("fit_limits: limits are not finite (no valid data seen for a field?)")
    rng = hi - lo
    rng = np.where(rng < range_eps, 2.0, rng)
    scale = 2.0 / rng
    offset = -1.0 - scale * lo
    return {"scale": scale.astype(np.float32), "offset": offset.astype(np.float32)}


def identity(dims: Mapping[str, int]) -> Normalizer:
    """A normaliser that changes nothing, for fields of the given sizes."""
    return {k: {"scale": np.ones(d, np.float32), "offset": np.zeros(d, np.float32)}
            for k, d in dims.items()}


def normalize(norm: Normalizer, field: str, x):
    """``x (..., D) -> x * scale + offset`` for ``field``."""
    return x * norm[field]["scale"] + norm[field]["offset"]


def unnormalize(norm: Normalizer, field: str, y):
    """Inverse of ``normalize``."""
    return (y - norm[field]["offset"]) / norm[field]["scale"]


class LimitsAccumulator:
    """Running masked per-dimension min/max over batches (numpy, outside jit)."""

    def __init__(self):
        self.lo: dict[str, np.ndarray] = {}
        self.hi: dict[str, np.ndarray] = {}

    def update(self, field: str, x, mask=None) -> None:
        """x (..., D); mask (True = counts) over leading axes of x: its shape is a prefix of
        x.shape[:-1] (e.g. a (B, Q) query mask for (B, Q, T, 3) flows)."""
        x = np.asarray(x, np.float64)
        flat = x.reshape(-1, x.shape[-1])
        if mask is not None:
            m = np.asarray(mask, bool)
            m = m.reshape(m.shape + (1,) * (x.ndim - 1 - m.ndim))
            m = np.broadcast_to(m, x.shape[:-1]).reshape(-1)
            flat = flat[m]
        if flat.shape[0] == 0:
            return
        lo, hi = flat.min(0), flat.max(0)
        if field in self.lo:
            lo, hi = np.minimum(lo, self.lo[field]), np.maximum(hi, self.hi[field])
        self.lo[field], self.hi[field] = lo, hi

    def fit(self, range_eps: float = 1e-4) -> Normalizer:
        return {k: fit_limits(self.lo[k], self.hi[k], range_eps) for k in self.lo}


def to_jax(norm: Normalizer) -> Normalizer:
    return {k: {n: jnp.asarray(v) for n, v in d.items()} for k, d in norm.items()}


def save(norm: Normalizer, path: str | os.PathLike) -> Path:
    """Write ``FIELD.scale`` / ``FIELD.offset`` arrays to ``path`` (.npz) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = {f"{k}.{n}": np.asarray(v) for k, d in norm.items() for n, v in d.items()}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **flat)
    os.replace(tmp, path)
    return path


def load(path: str | os.PathLike) -> Normalizer:
    """Read a normaliser written by ``save``; raises ValueError naming the file if malformed."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"normaliser file {path} does not exist")
    norm: Normalizer = {}
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            field, _, part = name.rpartition(".")
            if part not in ("scale", "offset") or not field:
                raise ValueError(f"{path}: unexpected array {name!r} (want FIELD.scale/offset)")
            norm.setdefault(field, {})[part] = z[name].astype(np.float32)
    for field, d in norm.items():
        if set(d) != {"scale", "offset"} or d["scale"].shape != d["offset"].shape:
            raise ValueError(f"{path}: field {field!r} needs scale and offset of one shape")
        if not np.all(np.isfinite(d["scale"])) or np.any(d["scale"] == 0):
            raise ValueError(f"{path}: field {field!r} has a zero or non-finite scale")
    return norm
