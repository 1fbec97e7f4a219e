"""Writing and reading frame-chunked zarr v3 arrays (numpy + zarr only).

Every array the store writes is chunked along one *frame axis* only (one frame per chunk for
clouds, a block of frames for the small per-frame arrays) and full size along the others, compressed with Blosc/zstd, with every
chunk written (``write_empty_chunks``) so that a missing chunk file means corruption rather than
"all fill value".

Reading a handful of frames through zarr's generic (async) machinery costs an order of
magnitude more than decoding the chunk itself, and the loaders read several frames per
sample. ``ChunkedArray`` therefore reads chunks of arrays whose metadata match exactly the layout
written here straight from the chunk files laid out by the zarr v3 spec (default chunk key
encoding ``c/i/j/k``, ``bytes`` + ``blosc`` codecs); any other layout falls back to zarr.
``write_array`` mirrors it: zarr writes an array's metadata and the store its chunk files
(a demonstration through zarr's generic write takes ~2x as long; ``benchmarks/store_write.py``).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numcodecs
import numpy as np
import zarr
from zarr.codecs import BloscCodec

_BLOSC = numcodecs.Blosc()  # decoding only; blosc reads its parameters from the chunk header
_DTYPES = {"float32", "float64", "int32", "int64", "uint8", "bool", "int8", "int16", "uint16"}


class ChunkError(RuntimeError):
    """A chunk file is missing or does not decode to the size the array metadata promise."""


def write_array(group: zarr.Group, name: str, data: np.ndarray, frame_axis: int,
                frames_per_chunk: int, cname: str, clevel: int) -> None:
    """Write ``data`` (>= 1-d) as ``group[name]``, ``frames_per_chunk`` along ``frame_axis``,
    whole along the other axes, Blosc(``cname``, ``clevel``) with bit-shuffle.

    zarr writes the array's metadata; the chunks of a local array whose dtype ``ChunkedArray``
    reads directly are encoded and written here, the mirror of that read path (zarr's generic
    write takes ~2x as long per episode; ``benchmarks/store_write.py``); zarr reads them back
    like its own (tests/test_store.py)."""
    data = np.ascontiguousarray(data)
    chunks = list(data.shape)
    chunks[frame_axis] = min(frames_per_chunk, data.shape[frame_axis])
    chunks = tuple(max(1, c) for c in chunks)  # zero-size axes still need a chunk size
    shuffle = "bitshuffle" if data.dtype.itemsize > 1 else "noshuffle"
    arr = group.create_array(
        name, shape=data.shape, chunks=chunks, dtype=data.dtype, compressors=BloscCodec(cname=cname, clevel=clevel, shuffle=shuffle),
        fill_value=0, config={"write_empty_chunks": True},
    )
    if not data.size:
        return
    root = _local_path(arr)
    if root is None or data.dtype.name not in _DTYPES:
        arr[...] = data
        return
    codec = numcodecs.Blosc(cname=cname, clevel=clevel, shuffle=numcodecs.Blosc.BITSHUFFLE
                            if shuffle == "bitshuffle" else numcodecs.Blosc.NOSHUFFLE)
    per = chunks[frame_axis]
    n = data.shape[frame_axis]
    key = ["0"] * data.ndim
    for c in range(-(-n // per)):
        block = np.take(data, np.arange(c * per, min(n, (c + 1) * per)), axis=frame_axis)
        if block.shape[frame_axis] < per:  # the last chunk is full size, padded with the fill
            pad = [(0, 0)] * data.ndim
            pad[frame_axis] = (0, per - block.shape[frame_axis])
            block = np.pad(block, pad)
        key[frame_axis] = str(c)
        file = root.joinpath("c", *key)
        file.parent.mkdir(parents=True, exist_ok=True)
        file.write_bytes(codec.encode(np.ascontiguousarray(block)))


def _local_path(arr: zarr.Array) -> Optional[Path]:
    """The directory of ``arr`` when it lives in a local (file system) store, else None."""
    store = arr.store
    root = getattr(store, "root", None)
    if not isinstance(store, zarr.storage.LocalStore) or root is None:
        return None
    return Path(root) / arr.path if arr.path else Path(root)


@dataclass(frozen=True)
class _Layout:
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: np.dtype


def _fast_layout(meta: dict) -> Optional[_Layout]:
    """The layout if ``meta`` (an array's zarr.json) is one ``ChunkedArray`` decodes itself."""
    try:
        if meta.get("zarr_format") != 3 or meta.get("node_type") != "array":
            return None
        if meta["data_type"] not in _DTYPES:
            return None
        grid = meta["chunk_grid"]
        enc = meta["chunk_key_encoding"]
        if grid["name"] != "regular" or enc["name"] != "default":
            return None
        if enc.get("configuration", {}).get("separator", "/") != "/":
            return None
        codecs = meta["codecs"]
        if len(codecs) != 2 or codecs[0]["name"] != "bytes" or codecs[1]["name"] != "blosc":
            return None
        if codecs[0].get("configuration", {}).get("endian", "little") != "little":
            return None
        shape = tuple(int(s) for s in meta["shape"])
        chunks = tuple(int(c) for c in grid["configuration"]["chunk_shape"])
        if len(shape) == 0 or len(chunks) != len(shape):
            return None
        return _Layout(shape, chunks, np.dtype(meta["data_type"]).newbyteorder("<"))
    except (KeyError, TypeError, ValueError):
        return None


class ChunkedArray:
    """Read-only view of one zarr v3 array that gathers windows along its frame axis.

    ``path`` is the array directory. Arrays chunked only along ``frame_axis`` use the direct
    chunk path; others are read through zarr.
    """

    def __init__(self, path: str | os.PathLike, frame_axis: int = 0):
        self.path = Path(path)
        try:
            meta = json.loads((self.path / "zarr.json").read_text())
        except (OSError, ValueError) as e:
            raise ChunkError(f"{self.path}: unreadable array metadata ({e})") from None
        if meta.get("node_type") != "array":
            raise ChunkError(f"{self.path}: zarr.json does not describe an array")
        self.shape = tuple(int(s) for s in meta.get("shape", ()))
        self.dtype = np.dtype(meta.get("data_type", "float32")) if meta.get(
            "data_type") in _DTYPES else None
        self._layout = _fast_layout(meta)
        self.frame_axis = frame_axis if self.shape else 0
        if self._layout is not None and any(
                c < n for a, (n, c) in enumerate(zip(self.shape, self._layout.chunks))
                if a != self.frame_axis):
            self._layout = None  # chunked along another axis: let zarr gather
        self._zarr: Optional[zarr.Array] = None

    # zarr handles are not shared between processes (grain workers): reopen lazily.
    def __getstate__(self):
        state = dict(self.__dict__)
        state["_zarr"] = None
        return state

    def _zarr_array(self) -> zarr.Array:
        if self._zarr is None:
            self._zarr = zarr.open_array(str(self.path), mode="r")
        return self._zarr

    def _chunk(self, index: int) -> np.ndarray:
        lay = self._layout
        key = ["0"] * len(lay.shape)
        key[self.frame_axis] = str(index)
        file = self.path.joinpath("c", *key)
        try:
            raw = file.read_bytes()
        except FileNotFoundError:
            raise ChunkError(f"{self.path}: chunk file {file.relative_to(self.path)} is missing") \
                from None
        shape = list(lay.chunks)
        try:
            flat = np.frombuffer(_BLOSC.decode(raw), dtype=lay.dtype)
            return flat.reshape(shape)
        except (RuntimeError, ValueError) as e:
            raise ChunkError(f"{self.path}: chunk {file.relative_to(self.path)} is corrupt ({e})") \
                from None

    def frames(self, idx: Sequence[int] | np.ndarray) -> np.ndarray:
        """Gather frames ``idx`` (ints in range) along the frame axis; a new array."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        n = self.shape[self.frame_axis] if self.shape else 0
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"{self.path}: frames {idx.min()}..{idx.max()} outside [0, {n})")
        if self._layout is None:
            sel = [slice(None)] * len(self.shape)
            sel[self.frame_axis] = idx
            return np.asarray(self._zarr_array().oindex[tuple(sel)])
        per = self._layout.chunks[self.frame_axis]
        out_shape = list(self.shape)
        out_shape[self.frame_axis] = idx.size
        if idx.size == 0 or 0 in self.shape:
            return np.empty(out_shape, dtype=self._layout.dtype)
        chunk_of = idx // per
        parts = []
        for c in np.unique(chunk_of):
            take = np.flatnonzero(chunk_of == c)
            parts.append((take, np.take(self._chunk(int(c)), idx[take] - c * per,
                                        axis=self.frame_axis)))
        if len(parts) == 1:
            return parts[0][1]
        out = np.empty(out_shape, dtype=self._layout.dtype)
        moved = np.moveaxis(out, self.frame_axis, 0)
        for take, data in parts:
            moved[take] = np.moveaxis(data, self.frame_axis, 0)
        return out

    def window(self, start: Optional[int] = None, stop: Optional[int] = None) -> np.ndarray:
        """Frames ``start:stop`` (python slice semantics, step 1) along the frame axis."""
        if not self.shape:
            return np.asarray(self._zarr_array()[...])
        n = self.shape[self.frame_axis]
        lo, hi, _ = slice(start, stop).indices(n)
        if self._layout is None:
            sel = [slice(None)] * len(self.shape)
            sel[self.frame_axis] = slice(lo, hi)
            return np.asarray(self._zarr_array()[tuple(sel)])
        return self.frames(np.arange(lo, max(lo, hi)))
