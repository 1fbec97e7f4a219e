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


def emit(**row: Any) -> None:
    """Print one JSON result row, tagged with the device."""
    row.setdefault("device", device_name())
    print(json.dumps(row), flush=True)
