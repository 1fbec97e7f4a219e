"""The dataset store: demonstrations as episodes in one zarr (v3) directory (numpy + zarr only).

Layout of a store ``ROOT``::

    ROOT/zarr.json                 root group; attrs["sfcrp_store"] = {"format", "version"}
    ROOT/index.json                the episode index: the commit point of every write
    ROOT/episodes/ep_000000/       one zarr group per episode (attrs: metadata)
        points (T,N,7) points_mask (T,N)               chunked per frame
        tracks (M,T,3) track_visible (M,T)             chunked in blocks of frames (axis 1)
        proprio (T,3,3) action (T,A)                   robot only, blocks of frames
        track_query_frame (M,) intrinsics (3,3) extrinsics (4,4)
        extras/<name>                                  chunked per frame when axis 0 is T
        derived/<key>.<uid>/<name>                     derived arrays (e.g. predicted flows)
    ROOT/.staging/<uid>/           work directories of live writers (flock-ed)
    ROOT/.lock                     serialises commits (index updates)

Atomicity: an episode (or a set of derived arrays) is written completely into a staging
directory inside the store, renamed into place, and only then listed in ``index.json``, which is
replaced atomically (``os.replace``). Readers see only what the index lists, so a writer killed at
any point leaves the dataset as it was; the next writer removes the leftovers.

Predicted flows (``write_derived(ep, flow_model_id, arrays)``) follow ``PREDICTED_FLOW_LAYOUT``.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional, Sequence

import numpy as np
import zarr

from sfcrp_jax.config import DataConfig
from sfcrp_jax.data.chunks import ChunkError, ChunkedArray, write_array
from sfcrp_jax.data.episode_checks import NAME_RE, check_derived, check_episode
from sfcrp_jax.data.errors import EpisodeValidationError, StoreError

__all__ = ["Episode", "EpisodeInfo", "DatasetWriter", "DatasetReader", "StoreError",
           "EpisodeValidationError", "FORMAT", "VERSION", "PREDICTED_FLOW_LAYOUT"]

FORMAT = "sfcrp-episodes"
VERSION = 1
MARKER = "sfcrp_store"

# Arrays read along axis 1 (frames); all others along axis 0.
_TRACK_FIELDS = ("tracks", "track_visible")
_FRAME_FIELDS = ("points", "points_mask", "proprio", "action")
_STATIC_FIELDS = ("track_query_frame", "intrinsics", "extrinsics")
_CODECS = ("zstd", "lz4", "lz4hc", "blosclz", "zlib")
_ATTR_FIELDS = ("embodiment", "task_id", "task_name", "setting", "fps", "split", "success")

# The layout of derived arrays holding the flows a flow model predicted for an episode, so the
# policy loader can train on them ("PF"). F flow-state frames, Q queries (padded), T horizon.
PREDICTED_FLOW_LAYOUT = {
    "frames": "(F,) int32 flow-state frame index of each row, strictly increasing",
    "flow_start": "(F, Q, 3) float32 query start points F_0, world metres",
    "flow": "(F, Q, T, 3) float32 predicted displacements F_i - F_0, i = 1..T",
    "flow_mask": "(F, Q) bool valid queries",
    "model_digest": "(8,) uint8 fingerprint of the params that computed them (predict_flows)",
}


@dataclass
class Episode:
    """One demonstration video (docs/design.md, "Data model"). T frames, N points, M tracks,
    A action dims.

    points (T,N,7) f32: xyz (m, world), rgb in [0,1], seg flag (1 = robot/hand); points_mask
    (T,N) bool; tracks (M,T,3) f32 world positions at every frame; track_visible (M,T) bool;
    track_query_frame (M,) int (frame each track was sampled at; informative: samplers use a
    track at frame f when it is visible at f); intrinsics
    (3,3); extrinsics (4,4) camera->world; fps; proprio (T,3,3) f32 world positions of gripper
    centre + two fingertips and action (T,A) f32, both required for robot episodes.
    """

    points: np.ndarray
    points_mask: np.ndarray
    tracks: np.ndarray
    track_visible: np.ndarray
    track_query_frame: np.ndarray
    embodiment: str
    task_id: int
    task_name: str
    setting: int
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    fps: float
    proprio: Optional[np.ndarray] = None
    action: Optional[np.ndarray] = None
    split: str = "train"
    success: bool = True
    extras: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class EpisodeInfo:
    """Metadata of one stored episode (from the index; no array is read)."""

    name: str
    index: int
    embodiment: str
    task_id: int
    task_name: str
    setting: int
    n_frames: int
    n_points: int
    n_tracks: int
    split: str
    fps: float
    success: bool = True
    action_dim: int = 0  # 0 = no actions (human)
    has_proprio: bool = False
    extras: tuple[str, ...] = ()
    derived: tuple[str, ...] = ()  # keys of derived array sets


# ----------------------------------------------------------------------------- files
class _Files:
    """Paths, the commit lock and the index of one store directory."""

    def __init__(self, root: Path):
        self.root = root
        self.index = root / "index.json"
        self.episodes = root / "episodes"
        self.staging = root / ".staging"
        self.lock_file = root / ".lock"

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        with open(self.lock_file, "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def check_marker(self) -> None:
        where = self.root
        if not where.exists():
            raise StoreError(f"{where}: no dataset store here (directory does not exist)")
        if not where.is_dir():
            raise StoreError(f"{where}: not a dataset store (not a directory)")
        try:
            meta = json.loads((where / "zarr.json").read_text())
        except FileNotFoundError:
            if (where / ".zgroup").exists():
                raise StoreError(f"{where}: a zarr v2 group, not an sfcrp dataset store (for a "
                                 "DP3 dataset use `sfcrp data import-dp3`)") from None
            raise StoreError(f"{where}: not a dataset store (no zarr.json)") from None
        except (OSError, ValueError) as e:
            raise StoreError(f"{where}: corrupt dataset store: zarr.json unreadable ({e})") \
                from None
        marker = meta.get("attributes", {}).get(MARKER) if isinstance(meta, dict) else None
        if not isinstance(marker, dict) or marker.get("format") != FORMAT:
            raise StoreError(f"{where}: not an sfcrp dataset store (zarr.json has no "
                             f"{MARKER!r} attribute with format {FORMAT!r})")
        if marker.get("version") != VERSION:
            raise StoreError(f"{where}: store format version {marker.get('version')!r}; this "
                             f"code reads version {VERSION}")

    def read_index(self) -> list[dict]:
        try:
            doc = json.loads(self.index.read_text())
            entries = doc["episodes"]
            if doc.get("format") != FORMAT or not isinstance(entries, list):
                raise ValueError("wrong format field")
            for i, e in enumerate(entries):
                if e["index"] != i or not NAME_RE.match(e["name"]):
                    raise ValueError(f"entry {i} is inconsistent")
            return entries
        except FileNotFoundError:
            raise StoreError(f"{self.root}: corrupt dataset store: index.json is missing") \
                from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise StoreError(f"{self.root}: corrupt dataset store: index.json unreadable ({e})") \
                from None

    def write_index(self, entries: list[dict]) -> None:
        tmp = self.root / f".index.json.{uuid.uuid4().hex}"
        with open(tmp, "w") as fh:
            json.dump({"format": FORMAT, "version": VERSION, "episodes": entries}, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.index)

    def new_staging(self) -> "_Staging":
        return _Staging(self.staging)

    def clean(self, entries: list[dict]) -> None:
        """Remove what killed writers left: unlisted episode/derived dirs, idle staging dirs.

        Call with the lock held (no commit can be between its rename and its index update).
        """
        listed = {e["name"]: e for e in entries}
        if self.episodes.is_dir():
            for d in self.episodes.iterdir():
                if d.name == "zarr.json":
                    continue
                if d.name not in listed:
                    shutil.rmtree(d, ignore_errors=True)
                    continue
                der = d / "derived"
                keep = set(listed[d.name].get("derived", {}).values())
                if der.is_dir():
                    for sub in der.iterdir():
                        if sub.name != "zarr.json" and sub.name not in keep:
                            shutil.rmtree(sub, ignore_errors=True)
        for f in self.root.glob(".index.json.*"):
            f.unlink(missing_ok=True)
        if self.staging.is_dir():
            for lock in self.staging.glob("*.lock"):
                with open(lock, "a") as fh:
                    try:
                        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        continue  # a live writer
                    shutil.rmtree(lock.with_suffix(""), ignore_errors=True)
                    lock.unlink(missing_ok=True)


class _Staging:
    """A private work directory inside the store, locked for as long as its owner lives."""

    def __init__(self, staging_root: Path):
        staging_root.mkdir(exist_ok=True)
        uid = uuid.uuid4().hex
        self.dir = staging_root / uid
        self._fh = open(staging_root / f"{uid}.lock", "a")
        fcntl.flock(self._fh, fcntl.LOCK_EX)
        self.dir.mkdir()

    def close(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        Path(self._fh.name).unlink(missing_ok=True)
        self._fh.close()


def _entry_info(e: dict) -> EpisodeInfo:
    names = {f.name for f in fields(EpisodeInfo)}
    kw = {k: v for k, v in e.items() if k in names}
    kw["extras"] = tuple(e.get("extras", ()))
    kw["derived"] = tuple(sorted(e.get("derived", {})))
    return EpisodeInfo(**kw)


def _write_group(directory: Path, attrs: dict) -> zarr.Group:
    group = zarr.open_group(str(directory), mode="w-", zarr_format=3)
    group.attrs.update(attrs)
    return group


def _create_store(root: Path) -> None:
    """A new empty store at ``root``, built beside it and renamed into place."""
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.creating.{uuid.uuid4().hex}"
    try:
        _write_group(tmp, {MARKER: {"format": FORMAT, "version": VERSION}})
        _write_group(tmp / "episodes", {})
        _Files(tmp).write_index([])
        os.rename(tmp, root)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if root.is_dir():
            return  # another writer created it concurrently
        raise StoreError(f"{root}: cannot create dataset store ({e})") from None


# ----------------------------------------------------------------------------- writer
class DatasetWriter:
    """Appends episodes to a store, creating it when ``create`` (default) and it does not exist.

    ``block_frames`` (frames per chunk of tracks, proprio and action; points are chunked per
    frame), ``compressor`` (Blosc codec name) and ``compression_level`` default to DataConfig. Use as a context
    manager or call ``close()``; several writers (processes) may append to one store at once.
    """

    def __init__(self, path: str | os.PathLike, create: bool = True,
                 block_frames: Optional[int] = None,
                 compressor: Optional[str] = None, compression_level: Optional[int] = None):
        defaults = DataConfig()
        self.block_frames = block_frames or defaults.chunk_block_frames
        self.compression_level = (defaults.compression_level if compression_level is None
                                  else compression_level)
        self.compressor = compressor or defaults.compressor
        if self.compressor not in _CODECS:
            raise StoreError(f"compressor {self.compressor!r}: expected one of {_CODECS}")
        self.root = Path(path)
        self._files = _Files(self.root)
        if not self.root.exists() or (self.root.is_dir() and not any(self.root.iterdir())):
            if not create:
                raise StoreError(f"{self.root}: no dataset store here (create=False)")
            if self.root.is_dir():
                self.root.rmdir()
            _create_store(self.root)
        self._files.check_marker()
        with self._files.locked():
            self._files.clean(self._files.read_index())
        self._staging = self._files.new_staging()

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._staging is not None:
            self._staging.close()
            self._staging = None

    def __len__(self) -> int:
        return len(self._files.read_index())

    def append(self, episode: Episode) -> str:
        """Validate, write and commit ``episode``; returns its name (``ep_000123``)."""
        return self.append_all([episode])[0]

    def append_all(self, episodes: Iterable[Episode]) -> list[str]:
        """Validate and write every episode of ``episodes`` (consumed one at a time) into
        staging, then commit them together with one index update; returns their names. A bad
        episode, an error or a kill at any point before that update commits none of them."""
        if self._staging is None:
            raise StoreError(f"{self.root}: writer is closed")
        staged: list[tuple[Path, Episode]] = []
        try:
            guess = len(self._files.read_index())
            for episode in episodes:
                if not isinstance(episode, Episode):
                    raise StoreError(f"{self.root}: append expects an Episode, got "
                                     f"{type(episode).__name__}")
                label = (f"ep_{guess + len(staged):06d} "
                         f"(task {getattr(episode, 'task_name', '?')!r})")
                check_episode(episode, label)
                work = self._staging.dir / uuid.uuid4().hex
                staged.append((work, episode))
                self._write_episode(work, episode)
            return self._commit(staged)
        finally:
            for work, _ in staged:
                shutil.rmtree(work, ignore_errors=True)

    def _write_episode(self, work: Path, ep: Episode) -> None:
        codec = {"cname": self.compressor, "clevel": self.compression_level}
        attrs = {k: getattr(ep, k) for k in _ATTR_FIELDS}
        attrs.update(task_id=int(ep.task_id), setting=int(ep.setting), fps=float(ep.fps),
                     success=bool(ep.success), sfcrp_episode=VERSION)
        g = _write_group(work, attrs)
        write_array(g, "points", ep.points, 0, 1, **codec)
        write_array(g, "points_mask", ep.points_mask, 0, 1, **codec)
        write_array(g, "tracks", ep.tracks, 1, self.block_frames, **codec)
        write_array(g, "track_visible", ep.track_visible, 1, self.block_frames, **codec)
        write_array(g, "track_query_frame", ep.track_query_frame.astype(np.int32), 0,
                    max(1, len(ep.track_query_frame)), **codec)
        write_array(g, "intrinsics", np.asarray(ep.intrinsics, np.float64), 0, 3, **codec)
        write_array(g, "extrinsics", np.asarray(ep.extrinsics, np.float64), 0, 4, **codec)
        for name in ("proprio", "action"):
            if getattr(ep, name) is not None:
                write_array(g, name, getattr(ep, name), 0, self.block_frames, **codec)
        t = ep.points.shape[0]
        ex = g.create_group("extras")
        for name, value in ep.extras.items():
            write_array(ex, name, value, 0, 1 if value.shape[0] == t else value.shape[0],
                        **codec)
        g.create_group("derived")

    def _commit(self, staged: list[tuple[Path, Episode]]) -> list[str]:
        names = []
        with self._files.locked():
            entries = self._files.read_index()
            for work, ep in staged:
                index = len(entries)
                name = f"ep_{index:06d}"
                dest = self._files.episodes / name
                if dest.exists():  # left by a writer killed between rename and index update
                    shutil.rmtree(dest)
                os.rename(work, dest)
                entries.append({
                    "name": name, "index": index, "embodiment": ep.embodiment,
                    "task_id": int(ep.task_id), "task_name": ep.task_name,
                    "setting": int(ep.setting), "n_frames": int(ep.points.shape[0]),
                    "n_points": int(ep.points.shape[1]), "n_tracks": int(ep.tracks.shape[0]),
                    "split": ep.split, "fps": float(ep.fps), "success": bool(ep.success),
                    "action_dim": 0 if ep.action is None else int(ep.action.shape[1]),
                    "has_proprio": ep.proprio is not None, "extras": sorted(ep.extras),
                    "derived": {},
                })
                names.append(name)
            if names:
                self._files.write_index(entries)
        return names


# ----------------------------------------------------------------------------- reader
class DatasetReader:
    """Read-only view of a store: the index at open time, frame windows, whole episodes.

    Picklable (grain workers reopen files lazily). ``write_derived`` is the one mutation: it
    adds derived arrays (e.g. predicted flows) to an existing episode, atomically.
    """

    def __init__(self, path: str | os.PathLike):
        self.root = Path(path)
        self._files = _Files(self.root)
        self._files.check_marker()
        self._entries = self._files.read_index()
        self._arrays: dict[tuple[str, str], ChunkedArray] = {}
        try:
            self.episodes: list[EpisodeInfo] = [_entry_info(e) for e in self._entries]
        except (TypeError, KeyError, AttributeError) as e:
            raise StoreError(f"{self.root}: corrupt dataset store: malformed index.json entry "
                             f"({e})") from None
        self._by_name = {e.name: e for e in self.episodes}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_arrays"] = {}
        return state

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return f"DatasetReader({str(self.root)!r}, episodes={len(self)})"

    # ---- metadata
    def info(self, episode: str | int | EpisodeInfo) -> EpisodeInfo:
        if isinstance(episode, EpisodeInfo):
            episode = episode.name
        if isinstance(episode, (int, np.integer)) and not isinstance(episode, bool):
            if not 0 <= episode < len(self.episodes):
                raise StoreError(f"{self.root}: episode index {episode} out of range "
                                 f"[0, {len(self.episodes)})")
            return self.episodes[int(episode)]
        if episode not in self._by_name:
            raise StoreError(f"{self.root}: no episode named {episode!r}")
        return self._by_name[episode]

    def select(self, tasks: Optional[Iterable[str | int]] = None,
               embodiments: Optional[Iterable[str]] = None,
               splits: Optional[Iterable[str]] = None,
               settings: Optional[Iterable[int]] = None) -> list[EpisodeInfo]:
        """Episodes matching every given filter (None or empty = no filter); tasks by name or id."""
        tasks, embodiments, splits, settings = (
            set(x) if x else None for x in (tasks, embodiments, splits, settings))
        out = []
        for e in self.episodes:
            if tasks is not None and e.task_name not in tasks and e.task_id not in tasks:
                continue
            if embodiments is not None and e.embodiment not in embodiments:
                continue
            if splits is not None and e.split not in splits:
                continue
            if settings is not None and e.setting not in settings:
                continue
            out.append(e)
        return out

    def missing_episodes(self, episodes: Optional[Iterable[EpisodeInfo]] = None) -> list[str]:
        """Names of listed episodes (default all) whose directory is gone (deleted by hand, a
        bad copy)."""
        return [e.name for e in (self.episodes if episodes is None else episodes)
                if not (self._files.episodes / e.name / "zarr.json").is_file()]

    def disk_bytes(self) -> int:
        """Bytes of every file of the store on disk."""
        return sum(f.stat().st_size for f in self.root.rglob("*") if f.is_file())

    # ---- arrays
    def _array(self, info: EpisodeInfo, rel: str, what: str) -> ChunkedArray:
        key = (info.name, rel)
        arr = self._arrays.get(key)
        if arr is None:
            path = self._files.episodes / info.name / rel
            if not (path / "zarr.json").is_file():
                raise StoreError(f"{self.root}: episode {info.name} has no {what}")
            try:
                arr = ChunkedArray(path, 1 if rel in _TRACK_FIELDS else 0)
            except ChunkError as e:
                raise StoreError(f"episode {info.name}: {what}: {e}") from None
            self._arrays[key] = arr
        return arr

    def _field_path(self, info: EpisodeInfo, name: str) -> str:
        known = _FRAME_FIELDS + _TRACK_FIELDS + _STATIC_FIELDS
        if name in known:
            return name
        if name.startswith("extras/"):
            name = name[len("extras/"):]
        if name in info.extras:
            return f"extras/{name}"
        raise StoreError(f"{self.root}: episode {info.name}: unknown field {name!r} (fields: "
                         f"{', '.join(known + tuple(info.extras))})")

    def read(self, episode: str | int | EpisodeInfo, name: str, start: Optional[int] = None,
             stop: Optional[int] = None) -> np.ndarray:
        """Frames ``start:stop`` of one field, without reading the other frames.

        The frame axis is 1 for ``tracks``/``track_visible`` (M, T, ...) and 0 otherwise;
        ``track_query_frame``, ``intrinsics``, ``extrinsics`` ignore the window.
        """
        info = self.info(episode)
        rel = self._field_path(info, name)
        arr = self._array(info, rel, f"field {name!r}")
        try:
            if rel in _STATIC_FIELDS:
                return arr.window()
            return arr.window(start, stop)
        except ChunkError as e:
            raise StoreError(f"episode {info.name}: field {name!r}: {e}") from None

    def read_frames(self, episode: str | int | EpisodeInfo, name: str,
                    frames: Sequence[int] | np.ndarray) -> np.ndarray:
        """Gather arbitrary frames (e.g. ``[f, t-1, t]``) of one frame-indexed field."""
        info = self.info(episode)
        rel = self._field_path(info, name)
        arr = self._array(info, rel, f"field {name!r}")
        try:
            return arr.frames(frames)
        except (ChunkError, IndexError) as e:
            raise StoreError(f"episode {info.name}: field {name!r}: {e}") from None

    def load(self, episode: str | int | EpisodeInfo) -> Episode:
        """The whole episode, bit-exact as written."""
        info = self.info(episode)
        try:
            attrs = dict(zarr.open_group(str(self._files.episodes / info.name), mode="r").attrs)
        except Exception as e:  # zarr raises a variety of types for damaged metadata
            raise StoreError(f"{self.root}: episode {info.name}: unreadable group ({e})") \
                from None
        arrays = {n: self.read(info, n) for n in _TRACK_FIELDS + _STATIC_FIELDS
                  + ("points", "points_mask")}
        for n in ("proprio", "action"):
            has = info.has_proprio if n == "proprio" else info.action_dim > 0
            arrays[n] = self.read(info, n) if has else None
        extras = {n: self.read(info, n) for n in info.extras}
        try:
            meta = {k: attrs[k] for k in _ATTR_FIELDS}
        except KeyError as e:
            raise StoreError(f"{self.root}: episode {info.name}: attribute {e} missing") \
                from None
        return Episode(**arrays, **meta, extras=extras)

    # ---- derived arrays
    def derived_keys(self, episode: str | int | EpisodeInfo) -> tuple[str, ...]:
        return self.info(episode).derived

    def _derived_dir(self, info: EpisodeInfo, key: str) -> str:
        d = self._entries[info.index].get("derived", {}).get(key)
        if d is None:
            raise StoreError(f"{self.root}: episode {info.name} has no derived arrays {key!r} "
                             f"(has: {', '.join(info.derived) or 'none'})")
        return f"derived/{d}"

    def read_derived(self, episode: str | int | EpisodeInfo, key: str, name: str,
                     start: Optional[int] = None, stop: Optional[int] = None) -> np.ndarray:
        """Rows ``start:stop`` (axis 0) of derived array ``name`` under ``key``."""
        info = self.info(episode)
        arr = self._array(info, f"{self._derived_dir(info, key)}/{name}",
                          f"derived array {key}/{name}")
        try:
            return arr.window(start, stop)
        except ChunkError as e:
            raise StoreError(f"episode {info.name}: derived {key}/{name}: {e}") from None

    def read_derived_rows(self, episode: str | int | EpisodeInfo, key: str, name: str,
                          rows: Sequence[int] | np.ndarray) -> np.ndarray:
        info = self.info(episode)
        arr = self._array(info, f"{self._derived_dir(info, key)}/{name}",
                          f"derived array {key}/{name}")
        try:
            return arr.frames(rows)
        except (ChunkError, IndexError) as e:
            raise StoreError(f"episode {info.name}: derived {key}/{name}: {e}") from None

    def load_derived(self, episode: str | int | EpisodeInfo, key: str) -> dict[str, np.ndarray]:
        info = self.info(episode)
        base = self._files.episodes / info.name / self._derived_dir(info, key)
        names = sorted(p.parent.name for p in base.glob("*/zarr.json"))
        return {n: self.read_derived(info, key, n) for n in names}

    def write_derived(self, episode: str | int | EpisodeInfo, key: str,
                      arrays: dict[str, np.ndarray], overwrite: bool = False) -> None:
        """Store ``arrays`` (name -> ndarray; >= 2-d ones chunked per row of axis 0) under ``key``.

        ``key`` is e.g. a flow model id; predicted flows follow ``PREDICTED_FLOW_LAYOUT``.
        Atomic: readers opened later see either the old set or the complete new one.
        """
        info = self.info(episode)
        if not isinstance(key, str) or not NAME_RE.match(key):
            raise StoreError(f"{self.root}: derived key {key!r} must be letters, digits, '_.-'")
        check_derived(arrays, f"{info.name} (derived {key!r})")
        if key in self.derived_keys(info) and not overwrite:
            raise StoreError(f"{self.root}: episode {info.name} already has derived arrays "
                             f"{key!r} (pass overwrite=True to replace them)")
        dirname = f"{key}.{uuid.uuid4().hex[:12]}"
        staging = self._files.new_staging()
        try:
            work = staging.dir / dirname
            g = _write_group(work, {"key": key})
            d = DataConfig()
            for name, value in arrays.items():  # rows of >= 2-d arrays are read one at a time
                write_array(g, name, value, 0, 1 if value.ndim > 1 else len(value),
                            cname=d.compressor, clevel=d.compression_level)
            with self._files.locked():
                entries = self._files.read_index()
                if info.index >= len(entries) or entries[info.index]["name"] != info.name:
                    raise StoreError(f"{self.root}: episode {info.name} vanished from the index")
                os.rename(work, self._files.episodes / info.name / "derived" / dirname)
                old = entries[info.index].setdefault("derived", {}).get(key)
                entries[info.index]["derived"][key] = dirname
                self._files.write_index(entries)
                if old is not None:
                    shutil.rmtree(self._files.episodes / info.name / "derived" / old,
                                  ignore_errors=True)
        finally:
            staging.close()
        self._entries = entries
        self.episodes = [_entry_info(e) for e in entries]
        self._by_name = {e.name: e for e in self.episodes}
        self._arrays = {k: v for k, v in self._arrays.items() if k[0] != info.name}
