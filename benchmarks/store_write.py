"""Store write speed: seconds per episode of ``DatasetWriter.append`` (what gen-demos pays per
kept demonstration after observing it), with the store's own chunk writer and with zarr's
generic write (``--paths direct zarr``). A CPU benchmark: run it on the host that writes.

Episodes are ``data.synthetic.synthetic_episode`` of the paper's sizes by default (T frames, N
points of 7 channels, M tracks); the timing excludes the first append (imports, the store's
creation). ``--store`` appends the first ``--episodes`` episodes of a real store instead (e.g. a
main job's ``RUN_DIR/demos``).

    python benchmarks/store_write.py                     # T=100, N=4096, M=1024, 6 episodes
    python benchmarks/store_write.py --store RUN_DIR/demos
    python benchmarks/store_write.py --paths direct zarr --episodes 10
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from unittest import mock

import numpy as np

from sfcrp_jax.data import chunks
from sfcrp_jax.data.store import DatasetReader, DatasetWriter, Episode
from sfcrp_jax.data.synthetic import synthetic_episode


def time_appends(path: str, episodes: list[Episode]) -> float:
    with DatasetWriter(path) as writer:
        writer.append(episodes[0])
        t0 = time.perf_counter()
        for ep in episodes[1:]:
            writer.append(ep)
        return (time.perf_counter() - t0) / (len(episodes) - 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--points", type=int, default=4096)
    p.add_argument("--tracks", type=int, default=1024)
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--store", default=None, help="append this store's episodes")
    p.add_argument("--paths", nargs="+", default=["direct", "zarr"], choices=["direct", "zarr"])
    a = p.parse_args()
    if a.store:
        reader = DatasetReader(a.store)
        eps = [reader.load(e) for e in reader.episodes[:a.episodes]]
    else:
        rng = np.random.default_rng(0)
        eps = [synthetic_episode(rng, n_frames=a.frames, n_points=a.points, n_tracks=a.tracks)
               for _ in range(a.episodes)]
    for path in a.paths:
        tmp = tempfile.mkdtemp()
        try:
            if path == "zarr":  # every chunk through zarr's generic write
                with mock.patch.object(chunks, "_local_path", lambda arr: None):
                    s = time_appends(f"{tmp}/store", eps)
            else:
                s = time_appends(f"{tmp}/store", eps)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        ep = eps[0]
        print(json.dumps({"bench": "store_write", "path": path, "store": a.store or "synthetic",
                          "frames": ep.points.shape[0], "points": ep.points.shape[1],
                          "tracks": ep.tracks.shape[0],
                          "s_per_episode": round(s, 4)}), flush=True)


if __name__ == "__main__":
    main()
