"""Per-process cache of the small per-episode arrays the samplers index every sample.

Tracks, their visibility, proprio and actions of an episode are a few MB at most, and every
sample gathers from them (a 33-frame track window is ~3 chunks to decode), while the large
clouds are read frame by frame from the store. ``EpisodeTables`` keeps the decoded small arrays
of recently used episodes, least recently used evicted past ``DataConfig.cache_mib`` (per
process: each grain worker has its own), together with the per-frame motion class of every
track (``track_motion.window_motion``) and the per-frame visible-in-gripper-box mask of the
policy's ground-truth flow, computed once per episode.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from sfcrp_jax.data.store import DatasetReader, EpisodeInfo
from sfcrp_jax.data.track_motion import window_motion


@dataclass
class EpisodeTable:
    tracks: np.ndarray  # (M, T, 3) f32
    visible: np.ndarray  # (M, T) bool
    proprio: Optional[np.ndarray]  # (T, 3, 3) f32
    action: Optional[np.ndarray]  # (T, A) f32
    motion: dict = field(default_factory=dict)  # (horizon, stride, threshold) -> (M, T) int8
    in_box: dict = field(default_factory=dict)  # half extent -> (T, M) bool
    derived_frames: dict = field(default_factory=dict)  # derived key -> (F,) frames of its rows

    @property
    def nbytes(self) -> int:
        arrays = [self.tracks, self.visible, self.proprio, self.action, *self.motion.values(),
                  *self.in_box.values(), *self.derived_frames.values()]
        return sum(a.nbytes for a in arrays if a is not None)

    def rows_of(self, reader: DatasetReader, info: EpisodeInfo, key: str) -> np.ndarray:
        """Flow-state frames of the rows of derived set ``key`` (e.g. predicted flows)."""
        if key not in self.derived_frames:
            self.derived_frames[key] = reader.read_derived(info, key, "frames")
        return self.derived_frames[key]

    def visible_in_box(self, half_extent) -> np.ndarray:
        """(T, M) bool: track visible at frame t and inside the box of ``half_extent`` (m)
        around the gripper centre at t (robot episodes: needs proprio)."""
        key = tuple(np.atleast_1d(half_extent).tolist())
        if key not in self.in_box:
            rel = np.abs(self.tracks - self.proprio[None, :, 0])  # (M, T, 3)
            inside = np.all(rel <= half_extent, axis=-1) & self.visible
            self.in_box[key] = np.ascontiguousarray(inside.T)
        return self.in_box[key]

    def motion_class(self, horizon: int, stride: int, threshold: float) -> np.ndarray:
        key = (horizon, stride, threshold)
        if key not in self.motion:
            self.motion[key] = window_motion(self.tracks, horizon, stride, threshold)
        return self.motion[key]


class EpisodeTables:
    """LRU of ``EpisodeTable`` by episode index; thread-safe; picklable (empties on pickle)."""

    def __init__(self, reader: DatasetReader, budget_mib: float):
        self.reader = reader
        self.budget = int(budget_mib * 2**20)
        self._tables: OrderedDict[int, EpisodeTable] = OrderedDict()
        self._lock = threading.Lock()

    def __getstate__(self):
        return {"reader": self.reader, "budget": self.budget}

    def __setstate__(self, state):
        self.__init__(state["reader"], state["budget"] / 2**20)

    def get(self, info: EpisodeInfo) -> EpisodeTable:
        with self._lock:
            table = self._tables.get(info.index)
            if table is not None:
                self._tables.move_to_end(info.index)
                return table
        r = self.reader
        table = EpisodeTable(
            tracks=r.read(info, "tracks"), visible=r.read(info, "track_visible"),
            proprio=r.read(info, "proprio") if info.has_proprio else None,
            action=r.read(info, "action") if info.action_dim else None)
        with self._lock:
            self._tables[info.index] = table
            total = sum(t.nbytes for t in self._tables.values())
            while total > self.budget and len(self._tables) > 1:
                _, old = self._tables.popitem(last=False)
                total -= old.nbytes
        return table
