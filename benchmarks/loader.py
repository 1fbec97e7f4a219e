"""Loader throughput: samples/s of flow and policy batches with 0, 1, 2 grain worker processes.

Builds a synthetic store (``sfcrp_jax.data.synthetic``: T frames, N points, M tracks per episode)
in a temporary directory, or reuses ``--store``, then times ``--batches`` batches per case after
one warm-up batch (worker start-up and first reads are reported separately as ``first_batch_s``).
Prints one JSON line per case. A CPU benchmark: run it on the host that feeds the GPU.

``--frames-mode plain device``: "plain" sends the clouds through the loader; "device" builds the
device-resident frame table of the loader's episodes (``data.frame_table``; ``table_build_s`` to
read it from the store, ``table_put_s`` to place it on ``jax.devices()[0]``) and the loader sends
frame rows; ``gather_ms`` is the jitted on-device gather of one batch's clouds from the table.
``--min-seconds S`` keeps timing each case for S seconds (worker processes buffer batches while
the first one is awaited; fast cases need a few seconds to show the steady rate).

    python benchmarks/loader.py                 # 50 episodes, T=100, N=4096, M=1024, batch 256
    python benchmarks/loader.py --small         # quick check
    python benchmarks/loader.py --workers 0,4,8,14 --frames-mode plain device --min-seconds 5
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from dataclasses import replace

import numpy as np

from sfcrp_jax.config import DataConfig, FCrPConfig, QueryConfig
from sfcrp_jax.data.frame_table import read_frame_table
from sfcrp_jax.data.loader import batch_nbytes, flow_loader, frame_layout, policy_loader
from sfcrp_jax.data.store import DatasetReader, DatasetWriter
from sfcrp_jax.data.synthetic import synthetic_episode


def build_store(path: str, episodes: int, frames: int, points: int, tracks: int,
                compressor: str) -> float:
    """Write the synthetic store; returns seconds taken."""
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    with DatasetWriter(path, compressor=compressor) as w:
        for i in range(episodes):
            w.append(synthetic_episode(rng, frames, points, tracks,
                                       "robot" if i % 2 == 0 else "human", setting=i % 4))
    return time.perf_counter() - t0


def time_case(make, batches: int, min_seconds: float) -> dict:
    """Times at least ``batches`` batches and ``min_seconds`` after the first batch (long
    enough that batches the workers buffered meanwhile do not inflate the rate)."""
    t0 = time.perf_counter()
    it = iter(make())
    try:
        first = next(it)
        t1, c1 = time.perf_counter(), time.process_time()
        n = 0
        while n < batches or time.perf_counter() - t1 < min_seconds:
            next(it)
            n += 1
        t2, c2 = time.perf_counter(), time.process_time()
        batches = n
    finally:
        if hasattr(it, "close"):
            it.close()
    bsz = len(first["episode"])
    # CPU of this process (all its threads): with workers = 0 the whole per-sample cost, with
    # workers > 0 only what the consumer pays.
    return {"first_batch_s": round(t1 - t0, 3), "timed_batches": batches,
            "batches_per_s": round(batches / (t2 - t1), 3),
            "samples_per_s": round(batches * bsz / (t2 - t1), 1),
            "main_cpu_ms_per_sample": round((c2 - c1) / (batches * bsz) * 1e3, 3),
            "bytes_per_batch": batch_nbytes(first), "bytes_per_sample": batch_nbytes(first) // bsz,
            "batch": bsz, "example": first}


def device_table(reader, cfg: DataConfig, kind: str):
    """(layout, frames on device 0, timing row) of the frame table of a ``kind`` loader."""
    import jax

    from sfcrp_jax.train.device_frames import put_frames
    from sfcrp_jax.train.sharding import make_mesh

    on = replace(cfg, device_frames="on", device_frames_max_mib=2**30)
    t0 = time.perf_counter()
    layout = frame_layout(reader, on, kind)
    table = read_frame_table(reader, layout, cfg.device_frames_read_frames)
    t1 = time.perf_counter()
    frames = put_frames(table, make_mesh(jax.devices()[:1]))
    jax.block_until_ready(frames)
    t2 = time.perf_counter()
    return layout, frames, {"table_frames": layout.n_frames,
                            "table_mib": round(layout.nbytes / 2**20, 1),
                            "table_build_s": round(t1 - t0, 3), "table_put_s": round(t2 - t1, 3)}


def gather_ms(batch: dict, frames, reps: int = 10) -> float:
    """Mean ms of the jitted on-device gather of ``batch``'s clouds (rows already on device)."""
    import jax

    from sfcrp_jax.train.device_frames import ROWS_KEY, gather_frames

    fn = jax.jit(lambda rows, fr: gather_frames({ROWS_KEY: rows}, fr))
    rows = jax.device_put(np.asarray(batch[ROWS_KEY]))
    jax.block_until_ready(fn(rows, frames))
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn(rows, frames)
    jax.block_until_ready(out)
    return round((time.perf_counter() - t0) / reps * 1e3, 3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true", help="tiny store and batches (smoke test)")
    p.add_argument("--store", default="", help="existing store to read (else a temp one)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--points", type=int, default=4096)
    p.add_argument("--tracks", type=int, default=1024)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--batches", type=int, default=8, help="timed batches per case (at least)")
    p.add_argument("--min-seconds", type=float, default=0.0,
                   help="time each case for at least this long (steady state with workers)")
    p.add_argument("--compressor", default=DataConfig().compressor, help="codec of a new store")
    p.add_argument("--workers", default="0,1,2")
    p.add_argument("--kinds", default="flow,policy")
    p.add_argument("--threads", type=int, default=DataConfig().read_threads)
    p.add_argument("--device-threads", type=int,
                   default=DataConfig().device_frames_read_threads,
                   help="threads per process of the frame-row (device) loaders")
    p.add_argument("--frames-mode", nargs="+", default=["plain"], choices=["plain", "device"],
                   help="clouds through the loader (plain) and/or a device frame table (device)")
    args = p.parse_args()
    if args.small:
        args.episodes, args.frames, args.points, args.tracks = 6, 30, 512, 128
        args.batch, args.batches = 32, 2

    import jax

    device = jax.devices()[0].device_kind
    tmp = None
    path = args.store
    build_s = 0.0
    if not path:
        tmp = tempfile.mkdtemp(prefix="sfcrp_loader_bench_")
        path = os.path.join(tmp, "store")
        build_s = build_store(path, args.episodes, args.frames, args.points, args.tracks,
                              args.compressor)
    try:
        reader = DatasetReader(path)
        cfg = DataConfig(n_points=args.points, batch_size=args.batch, read_threads=args.threads,
                         device_frames_read_threads=args.device_threads,
                         heldout_robot_episodes=0)
        fcfg, qcfg = FCrPConfig(), QueryConfig()
        shm = shutil.disk_usage("/dev/shm").total if os.path.isdir("/dev/shm") else 0
        common = {"bench": "loader", "device_kind": device, "cpu_count": os.cpu_count(),
                  "dev_shm_gib": round(shm / 2**30, 1),  # worker batches travel through it
                  "episodes": len(reader), "frames": args.frames, "points": args.points,
                  "tracks": args.tracks,
                  "compressor": args.compressor if not args.store else "",
                  "store_mib": round(reader.disk_bytes() / 2**20, 1),
                  "store_build_s": round(build_s, 1)}
        for kind in args.kinds.split(","):
            for mode in args.frames_mode:
                layout, frames, table_row = None, None, {}
                if mode == "device":
                    layout, frames, table_row = device_table(reader, cfg, kind)
                for workers in (int(w) for w in args.workers.split(",")):
                    if kind == "flow":
                        make = lambda: flow_loader(  # noqa: E731
                            reader, cfg, num_workers=workers, shard=(0, 1), layout=layout)
                    else:
                        make = lambda: policy_loader(  # noqa: E731
                            reader, cfg, fcfg, qcfg, num_workers=workers, shard=(0, 1),
                            layout=layout)
                    case = time_case(make, args.batches, args.min_seconds)
                    if frames is not None:
                        case["gather_ms"] = gather_ms(case.pop("example"), frames)
                    case.pop("example", None)
                    threads = args.threads if mode == "plain" else args.device_threads
                    row = dict(common, kind=kind, frames_mode=mode, workers=workers,
                               read_threads=threads, **case,
                               **table_row, load_avg_1m=round(os.getloadavg()[0], 2))
                    print(json.dumps(row), flush=True)
                del frames
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
