"""Device-resident frame table: every cloud of the training episodes, once, as one array.

Few-demo datasets are small (the paper's R10+H30 is well under a GiB of clouds), while a policy
sample carries three whole clouds (~356 KB at N = 4096), so decoding and copying clouds is what
limits the loader. With a frame table the loader returns ``frame_rows`` (integer rows of the
table, one per state) instead of ``points``/``points_mask``; the jitted step gathers the clouds
on the accelerator (``sfcrp_jax.train.device_frames``) and the model sees exactly the arrays the
plain path would have sent. Numpy only (no jax): the loader workers import it.

Layout: the frames of the chosen episodes in episode order on one flat axis,
  points (F, N, 7) f32, points_mask (F, N) bool   N = DataConfig.n_points, zero padded
  row of (episode e, frame t) = offsets[e] + t    offsets (n_store_episodes,) int64, -1 = absent
Padding equals ``samples.fit_points`` for stored clouds of at most N points; episodes with more
points (random subsets per sample) keep the plain path. Rows are global: with several JAX
processes every process builds the whole table (it is replicated on every device anyway).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from sfcrp_jax.config import ConfigError, DataConfig
from sfcrp_jax.data.store import DatasetReader, EpisodeInfo

MODES = ("auto", "on", "off")
POINT_CHANNELS = 7


@dataclass(frozen=True)
class FrameLayout:
    """Where each episode's frames sit in the table (picklable, small: goes to loader workers)."""

    offsets: np.ndarray  # (n_store_episodes,) int64 first row of each episode, -1 = not in table
    n_frames: int  # F rows
    n_points: int  # N points per row

    @property
    def nbytes(self) -> int:
        """Bytes of points (f32) + points_mask (bool) on each device."""
        return self.n_frames * self.n_points * (POINT_CHANNELS * 4 + 1)

    def describe(self) -> str:
        return (f"device frame table: {self.n_frames} frames x {self.n_points} points = "
                f"{self.nbytes / 2**20:.1f} MiB")

    def rows(self, info: EpisodeInfo, frames) -> np.ndarray:
        """int32 table rows of ``frames`` (scalar or array) of episode ``info``."""
        start = int(self.offsets[info.index])
        if start < 0:
            raise KeyError(f"episode {info.name} is not in the device frame table")
        return (start + np.asarray(frames)).astype(np.int32)


@dataclass(frozen=True)
class FrameTable:
    """The host copy of the table (see module docstring); ``device_frames.put`` places it."""

    layout: FrameLayout
    points: np.ndarray  # (F, N, 7) float32
    points_mask: np.ndarray  # (F, N) bool


def frame_layout(reader: DatasetReader, episodes: Sequence[EpisodeInfo],
                 n_points: int) -> FrameLayout:
    """Layout of every frame of ``episodes`` (duplicates once), in store order."""
    offsets = np.full(len(reader.episodes), -1, np.int64)
    row = 0
    for e in sorted({e.index: e for e in episodes}.values(), key=lambda e: e.index):
        offsets[e.index] = row
        row += e.n_frames
    return FrameLayout(offsets=offsets, n_frames=row, n_points=n_points)


def plan_frame_table(reader: DatasetReader, episodes: Sequence[EpisodeInfo],
                     cfg: DataConfig) -> Optional[FrameLayout]:
    """The layout to use, or None for the plain path, from ``cfg.device_frames``.

    "off": None. "auto": a layout when every episode stores at most ``cfg.n_points`` points
    and the table fits ``cfg.device_frames_max_mib``, else None. "on": a layout, or a
    ConfigError naming what does not fit.
    """
    mode = cfg.device_frames
    if mode not in MODES:
        raise ConfigError(f"data.device_frames must be one of {'|'.join(MODES)}, got {mode!r}")
    if (cfg.device_frames_max_mib < 0 or cfg.device_frames_read_frames < 1
            or cfg.device_frames_read_threads < 0):
        raise ConfigError("data.device_frames_max_mib and data.device_frames_read_threads must "
                          "be >= 0 and data.device_frames_read_frames >= 1, got "
                          f"{cfg.device_frames_max_mib}, {cfg.device_frames_read_threads} and "
                          f"{cfg.device_frames_read_frames}")
    if mode == "off" or not episodes:
        return None
    wide = [e for e in episodes if e.n_points > cfg.n_points]
    if wide:
        if mode == "on":
            raise ConfigError(
                f"data.device_frames=on needs stored clouds of at most data.n_points="
                f"{cfg.n_points} points; episode {wide[0].name} has {wide[0].n_points} (such "
                "clouds are subsampled per sample): set data.device_frames=off or auto")
        return None
    layout = frame_layout(reader, episodes, cfg.n_points)
    mib = layout.nbytes / 2**20
    if mib > cfg.device_frames_max_mib:
        if mode == "on":
            raise ConfigError(
                f"data.device_frames=on: the frame table of {len(episodes)} episodes "
                f"({layout.n_frames} frames x {cfg.n_points} points) is {mib:.1f} MiB, over "
                f"data.device_frames_max_mib={cfg.device_frames_max_mib}: raise the limit or "
                "set data.device_frames=off")
        return None
    return layout


def read_frame_table(reader: DatasetReader, layout: FrameLayout, read_frames: int) -> FrameTable:
    """Fill the table from the store, ``read_frames`` frames per read (one window of one
    episode in memory besides the table)."""
    n = layout.n_points
    points = np.zeros((layout.n_frames, n, POINT_CHANNELS), np.float32)
    mask = np.zeros((layout.n_frames, n), bool)
    for index in np.flatnonzero(layout.offsets >= 0):
        info = reader.info(int(index))
        row = int(layout.offsets[index])
        for lo in range(0, info.n_frames, read_frames):
            hi = min(lo + read_frames, info.n_frames)
            pts = reader.read(info, "points", lo, hi)
            if pts.shape[1] > n or pts.shape[2] != POINT_CHANNELS:
                raise ValueError(f"episode {info.name}: points {pts.shape} do not fit the frame "
                                 f"table rows ({n}, {POINT_CHANNELS})")
            points[row + lo:row + hi, :pts.shape[1]] = pts
            mask[row + lo:row + hi, :pts.shape[1]] = reader.read(info, "points_mask", lo, hi)
    return FrameTable(layout=layout, points=points, points_mask=mask)
