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


def _on_stream(e: dict, threads: dict) -> bool:
    """Whether ``e`` is a GPU kernel (or copy): an event of a "Stream #" thread."""
    return threads.get(e["_tkey"], "").startswith("Stream")


def _named(events: list[dict], start: str) -> list[dict]:
    """The events whose name starts with ``start``, in time order."""
    return sorted((e for e in events if str(e.get("name", "")).startswith(start)),
                  key=lambda e: float(e["ts"]))


def summarize(path, top: int = 20, calls: int = 1, host: bool = False) -> dict:
    """Summary dict: source ("device" kernels, or "host" events of XLA's threads when the
    trace has no device), trace_ms (first to last event of the whole capture, profiler
    start/stop included), wall_ms (first to last ranked event), busy_ms (union of the ranked
    events' time, per device summed), total_ms (sum of their durations), per-call values
    (/ ``calls``) and
    ``top``: [{name, count, total_ms, pct}] by total time (pct of total_ms). host: rank the
    host's events instead (every thread, the Python one included), named "thread: event"."""
    files = trace_files(path)
    events, procs, threads = load_events(files)
    if not events:
        raise ValueError(f"{path}: trace has no complete (ph='X') events")
    device = [e for e in events if procs.get(e["_key"], "").startswith("/device:")]
    # kernels are on the "Stream #" threads; other device threads (op/module summaries in
    # some xprof versions) would count the same time twice
    # (jax 0.11's profiler puts those threads under the host's process)
    streams = [e for e in events if _on_stream(e, threads)]
    # no device: XLA's own host threads (not the Python thread with its tracer events)
    host_events = [e for e in events if threads.get(e["_tkey"], "") != "python"] or events
    ranked, source = (streams, "device") if streams else (device, "device") if device else (
        host_events, "host")
    if host:  # where the host's time goes: launches, graph updates, dispatch
        ranked = [dict(e, name=f"{threads.get(e['_tkey'], '?')}: {e.get('name', '')}")
                  for e in events if not procs.get(e["_key"], "").startswith("/device:")]
        source = "host"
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


def timeline(path, start: str = "PjitFunction", limit: int = 60, skip: int = 0) -> list[str]:
    """One line per event (host and device, in time order) from the ``skip``-th event whose
    name starts with ``start`` (a jitted call) to its end, at most ``limit`` lines: offset and
    duration in us, thread, name. Shows where a call's latency goes (host work before the first
    kernel, device idle, the wait at the end)."""
    files = trace_files(path)
    events, _, threads = load_events(files)
    calls = _named(events, start)
    if len(calls) <= skip:
        raise ValueError(f"{path}: fewer than {skip + 1} events named {start}*")
    c = calls[skip]
    t0, t1 = float(c["ts"]), float(c["ts"]) + float(c["dur"])
    inside = sorted((e for e in events if t0 <= float(e["ts"]) <= t1 + 5e3),
                    key=lambda e: float(e["ts"]))
    return [f"{float(e['ts']) - t0:9.1f} {float(e['dur']):8.1f}  "
            f"{threads.get(e['_tkey'], '?')[:24]:24s} {str(e.get('name', ''))[:90]}"
            for e in inside[:limit]]


def latency(path, start: str = "PjitFunction", gap_us: float = 3.0, top: int = 8) -> list[dict]:
    """Where each jitted call's latency goes, one dict per call (events named ``start``*):
    ``to_first_kernel_us`` (call start to its first kernel on a "Stream #" thread),
    ``kernels_us`` (first kernel start to last kernel end), ``busy_us`` (union of the
    kernels), ``idle_us`` (gaps between them), ``after_last_kernel_us`` (last kernel end to
    the end of the call's ``block_until_ready``, or of the call itself), and the ``top``
    widest gaps over ``gap_us`` with the kernels on either side."""
    files = trace_files(path)
    events, _, threads = load_events(files)
    kernels = sorted((e for e in events if _on_stream(e, threads)), key=lambda e: float(e["ts"]))
    calls = _named(events, start)
    waits = [e for e in events if "block_until_ready" in str(e.get("name", ""))]
    out = []
    for i, c in enumerate(calls):
        t0 = float(c["ts"])
        t_next = float(calls[i + 1]["ts"]) if i + 1 < len(calls) else float("inf")
        ks = [k for k in kernels if t0 <= float(k["ts"]) < t_next]
        if not ks:
            continue
        end = max(float(k["ts"]) + float(k["dur"]) for k in ks)
        w = [float(e["ts"]) + float(e["dur"]) for e in waits if t0 <= float(e["ts"]) < t_next]
        t_end = max(w) if w else t0 + float(c["dur"])
        gaps, prev = [], ks[0]
        reach = float(prev["ts"]) + float(prev["dur"])
        for k in ks[1:]:
            g = float(k["ts"]) - reach
            if g > gap_us:
                gaps.append((g, str(prev.get("name", "")), str(k.get("name", ""))))
            if float(k["ts"]) + float(k["dur"]) > reach:
                reach, prev = float(k["ts"]) + float(k["dur"]), k
        busy = _busy_us([(float(k["ts"]), float(k["ts"]) + float(k["dur"])) for k in ks])
        out.append(dict(
            call=i, kernels=len(ks), to_first_kernel_us=round(float(ks[0]["ts"]) - t0, 1),
            kernels_us=round(end - float(ks[0]["ts"]), 1), busy_us=round(busy, 1),
            idle_us=round(end - float(ks[0]["ts"]) - busy, 1),
            after_last_kernel_us=round(t_end - end, 1), call_us=round(t_end - t0, 1),
            gaps=[dict(us=round(g, 1), after=a[:60], before=b[:60])
                  for g, a, b in sorted(gaps, reverse=True)[:top]]))
    return out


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
    p.add_argument("--host", action="store_true",
                   help="rank the host's events (launches, dispatch) instead of kernels")
    p.add_argument("--timeline", type=int, metavar="N",
                   help="print the first N events of the second jitted call in time order")
    p.add_argument("--latency", action="store_true",
                   help="per jitted call: host time to its first kernel, device busy / idle, "
                        "the wait after its last kernel, the widest idle gaps")
    p.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    args = p.parse_args(argv)
    try:
        if args.latency:
            for row in latency(args.path):
                print(json.dumps(row))
            return 0
        if args.timeline:
            print("\n".join(timeline(args.path, limit=args.timeline, skip=1)))
            return 0
        s = summarize(args.path, args.top, args.calls, args.host)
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
