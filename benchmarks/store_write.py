"""Store write speed: seconds per episode of ``DatasetWriter.append`` (what gen-demos pays per
kept demonstration after observing it), with the store's own chunk writer and with zarr's
generic write (``--paths direct zarr``). A CPU benchmark: run it on the host that writes.

Episodes are random data of the paper's sizes by default (T frames, N points of 7 channels, M
tracks); the timing excludes the first append (imports, the store's creation).

    python benchmarks/store_write.py                     # T=100, N=4096, M=1024, 6 episodes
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
from sfcrp_jax.data.store import DatasetWriter, Episode


def episode(rng: np.random.Generator, t: int, n: int, m: int) -> Episode:
    points = np.concatenate([rng.normal(0, 0.1, (t, n, 3)),
                             rng.integers(0, 2, (t, n, 4))], -1).astype(np.float32)
    return Episode(points=points, points_mask=np.ones((t, n), bool),
                   tracks=rng.normal(0, 0.1, (m, t, 3)).astype(np.float32),
                   track_visible=rng.random((m, t)) > 0.1,
                   track_query_frame=np.zeros(m, np.int32), embodiment="robot", task_id=0,
                   task_name="pick_bowl", setting=0, intrinsics=np.eye(3), extrinsics=np.eye(4),
                   fps=10.0, proprio=rng.normal(0, 0.1, (t, 3, 3)).astype(np.float32),
                   action=rng.normal(0, 0.1, (t, 4)).astype(np.float32), success=True,
                   extras={"first_stage": np.zeros(t, bool)})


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
    p.add_argument("--paths", nargs="+", default=["direct", "zarr"], choices=["direct", "zarr"])
    a = p.parse_args()
    rng = np.random.default_rng(0)
    eps = [episode(rng, a.frames, a.points, a.tracks) for _ in range(a.episodes)]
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
        print(json.dumps({"bench": "store_write", "path": path, "frames": a.frames,
                          "points": a.points, "tracks": a.tracks,
                          "s_per_episode": round(s, 4)}), flush=True)


if __name__ == "__main__":
    main()
