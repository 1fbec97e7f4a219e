"""Summarise a ``jax.profiler.trace`` capture: top device kernels by total time, device-busy
vs wall time. Works on any benchmark's trace directory.

``jax.profiler.trace(DIR)`` writes ``DIR/plugins/profile/<run>/<host>.trace.json.gz`` (and
``perfetto_trace.json.gz`` with ``create_perfetto_trace=True``): Chrome trace-event JSON,
``{"traceEvents": [...]}``. Metadata events (``ph == "M"``) name processes ("/host:CPU",
"/device:GPU:0", ...) and threads (GPU kernels run on "Stream #N(...)" threads); complete
events (``ph == "X"``) carry ``name``, ``ts`` and ``dur`` in microseconds. On a machine with
no device (CPU-only jax) there are no device processes: the summary then ranks the events
it has (XLA's host threads), and says so.

  python benchmarks/trace_summary.py DIR [--top 20] [--calls 5]    # table on stdout
  python benchmarks/trace_summary.py DIR --json                    # one JSON line
"""
from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib
import sys


def trace_files(path: str | pathlib.Path) -> list[pathlib.Path]:
    """Trace JSON files of the newest capture under ``path`` (a trace file itself, a run
    directory, or a ``jax.profiler.trace`` log dir): the per-host ``*.trace.json.gz``, or
    ``perfetto_trace.json.gz`` when those are absent (both hold the same events)."""
    path = pathlib.Path(path)
    if path.is_file():
        return [path]
    files = sorted(path.rglob("*.trace.json.gz")) or sorted(path.rglob("perfetto_trace.json.gz"))
    if not files:
        raise FileNotFoundError(f"{path}: no *.trace.json.gz (a jax.profiler.trace directory?)")
    newest = max(f.parent for f in files)  # run directories are named by timestamp
    return [f for f in files if f.parent == newest]


def load_events(files: list[pathlib.Path]) -> tuple[list[dict], dict, dict]:
    """(complete events, {(file, pid): process name}, {(file, pid, tid): thread name});
    events get a ``_key`` (file index, pid) so several hosts' pids never collide."""
    events, procs, threads = [], {}, {}
    for i, f in enumerate(files):
        with gzip.open(f, "rt") as fh:
            data = json.load(fh)
        raw = data.get("traceEvents", []) if isinstance(data, dict) else data
        for e in raw:
            ph = e.get("ph")
            if ph == "M" and e.get("name") == "process_name":
                procs[(i, e.get("pid"))] = str(e.get("args", {}).get("name", ""))
            elif ph == "M" and e.get("name") == "thread_name":
                name = str(e.get("args", {}).get("name", ""))
                threads[(i, e.get("pid"), e.get("tid"))] = name
            elif ph == "X" and "dur" in e and "ts" in e:
                events.append(dict(e, _key=(i, e.get("pid")),
                                   _tkey=(i, e.get("pid"), e.get("tid"))))
    return events, procs, threads


def _busy_us(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of [start, end) intervals."""
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if e > end:
            total += e - max(s, end)
            end = e
    return total


def summarize(path, top: int = 20, calls: int = 1) -> dict:
    """Summary dict: source ("device" kernels, or "host" events of XLA's threads when the
    trace has no device), trace_ms (first to last event of the whole capture, profiler
    start/stop included), wall_ms (first to last ranked event), busy_ms (union of the ranked
    events' time, per device summed), total_ms (sum of their durations), per-call values
    (/ ``calls``) and
    ``top``: [{name, count, total_ms, pct}] by total time (pct of total_ms)."""
    files = trace_files(path)
    events, procs, threads = load_events(files)
    if not events:
        raise ValueError(f"{path}: trace has no complete (ph='X') events")
    device = [e for e in events if procs.get(e["_key"], "").startswith("/device:")]
    # kernels are on the "Stream #" threads; other device threads (op/module summaries in
    # some xprof versions) would count the same time twice
    streams = [e for e in device if threads.get(e["_tkey"], "").startswith("Stream")]
    # no device: XLA's own host threads (not the Python thread with its tracer events)
    host = [e for e in events if threads.get(e["_tkey"], "") != "python"] or events
    ranked, source = (streams, "device") if streams else (device, "device") if device else (
        host, "host")
    by_name: dict[str, list[float]] = collections.defaultdict(list)
    for e in ranked:
        by_name[str(e.get("name", ""))].append(float(e["dur"]))
    total_us = sum(sum(d) for d in by_name.values())
    per_proc = collections.defaultdict(list)
    for e in ranked:
        per_proc[e["_key"]].append((float(e["ts"]), float(e["ts"]) + float(e["dur"])))
    busy_us = sum(_busy_us(iv) for iv in per_proc.values())
    span = lambda evs: (max(float(e["ts"]) + float(e["dur"]) for e in evs)  # noqa: E731
                        - min(float(e["ts"]) for e in evs))
    wall_us, trace_us = span(ranked), span(events)
    rows = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:top]
    return dict(
        trace=[str(f) for f in files], source=source,
        processes=sorted({procs.get(e["_key"], "?") for e in ranked}),
        events=len(ranked), kernels_per_call=round(len(ranked) / calls, 1),
        trace_ms=trace_us / 1e3, wall_ms=wall_us / 1e3, busy_ms=busy_us / 1e3,
        total_ms=total_us / 1e3,
        busy_ms_per_call=busy_us / 1e3 / calls,
        busy_pct_of_wall=100 * busy_us / max(wall_us, 1e-9),
        top=[dict(name=n, count=len(d), total_ms=sum(d) / 1e3,
                  pct=100 * sum(d) / max(total_us, 1e-9)) for n, d in rows])


def print_table(s: dict, width: int = 90, out=sys.stdout) -> None:
    print(f"trace: {', '.join(s['trace'])}", file=out)
    print(f"ranked: {s['source']} events of {', '.join(s['processes'])} "
          f"({s['events']} events, {s['kernels_per_call']} per call)", file=out)
    print(f"capture {s['trace_ms']:.3f} ms | wall {s['wall_ms']:.3f} ms | "
          f"busy {s['busy_ms']:.3f} ms "
          f"({s['busy_pct_of_wall']:.1f} % of wall, {s['busy_ms_per_call']:.3f} ms per call) | "
          f"sum of durations {s['total_ms']:.3f} ms", file=out)
    print(f"{'count':>7} {'total ms':>10} {'%':>6}  name", file=out)
    for r in s["top"]:
        name = r["name"] if len(r["name"]) <= width else r["name"][: width - 3] + "..."
        print(f"{r['count']:>7} {r['total_ms']:>10.3f} {r['pct']:>6.1f}  {name}", file=out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("path", help="jax.profiler.trace directory (or one *.trace.json.gz)")
    p.add_argument("--top", type=int, default=20, help="kernels to list")
    p.add_argument("--calls", type=int, default=1,
                   help="calls of the traced function in the capture (per-call numbers)")
    p.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    args = p.parse_args(argv)
    try:
        s = summarize(args.path, args.top, args.calls)
    except (FileNotFoundError, ValueError) as e:
        print(f"trace_summary: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(s))
    else:
        print_table(s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
