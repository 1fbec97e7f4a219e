"""Shared benchmark helpers: timing jitted functions and printing JSON lines."""
from __future__ import annotations

import json
import statistics
import time
from typing import Any, Callable

import jax


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d.platform)}"


def time_fn(fn: Callable[..., Any], *args, warmup: int = 2, iters: int = 10) -> float:
    """Median wall-clock milliseconds of ``fn(*args)`` after warm-up, synchronising on the result."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def traced(fn: Callable[[], Any], n_calls: int, log_dir: str, top: int = 10) -> dict:
    """``n_calls`` calls of a compiled ``fn`` under ``jax.profiler.trace(log_dir)``, then
    ``trace_summary.summarize`` of the capture (device kernels: busy_ms_per_call, top, ...)."""
    import trace_summary  # benchmarks/ is on sys.path wherever common is imported

    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        for _ in range(n_calls):
            jax.block_until_ready(fn())
    return trace_summary.summarize(log_dir, top=top, calls=n_calls)


def emit(**row: Any) -> None:
    """Print one JSON result row, tagged with the device."""
    row.setdefault("device", device_name())
    print(json.dumps(row), flush=True)
