"""Experiment: keep the packed UNet's smallest conv weights resident in the GPU's L2.

At batch 1 every DDIM step streams ~0.5 GB of bf16 weights through a 50 MB L2, so nothing
survives from one step to the next, and the ~20 small convs per step (<= 12.6 MB each) pay
DRAM latency on each of their few weight tiles. CUDA can set part of the L2 aside for
"persisting" lines and mark one address window per stream as persisting
(``cuCtxSetLimit(CU_LIMIT_PERSISTING_L2_CACHE_SIZE)`` + the stream's access policy window).
Here: copy the chosen weights into adjacent buffers (one jitted copy), then, from a
``buffer_callback`` (the only way to reach XLA's compute stream), set the limit and the
window over them. GPU only (libcuda through ctypes); ``select`` also runs on the CPU.
"""
from __future__ import annotations

import ctypes

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.buffer_callback import buffer_callback

CU_LIMIT_PERSISTING_L2_CACHE_SIZE = 0x06
CU_LAUNCH_ATTRIBUTE_ACCESS_POLICY_WINDOW = 1
CU_ACCESS_PROPERTY_NORMAL, CU_ACCESS_PROPERTY_PERSISTING = 0, 2
CU_DEVICE_ATTRIBUTE_L2_CACHE_SIZE = 38
CU_DEVICE_ATTRIBUTE_MAX_PERSISTING_L2_CACHE_SIZE = 108
CU_DEVICE_ATTRIBUTE_MAX_ACCESS_POLICY_WINDOW_SIZE = 109


class _Window(ctypes.Structure):  # CUaccessPolicyWindow
    _fields_ = [("base_ptr", ctypes.c_void_p), ("num_bytes", ctypes.c_size_t),
                ("hitRatio", ctypes.c_float), ("hitProp", ctypes.c_int),
                ("missProp", ctypes.c_int)]


class _AttrValue(ctypes.Union):  # CUlaunchAttributeValue (64 bytes)
    _fields_ = [("accessPolicyWindow", _Window), ("pad", ctypes.c_char * 64)]


def _cuda():
    return ctypes.CDLL("libcuda.so.1")


def _check(rc: int, what: str) -> None:
    if rc != 0:
        raise RuntimeError(f"{what} failed: CUresult {rc}")


def l2_info() -> dict:
    """L2 size, the most of it that may persist, the largest window (bytes) of device 0."""
    cu = _cuda()
    _check(cu.cuInit(0), "cuInit")
    dev = ctypes.c_int()
    _check(cu.cuDeviceGet(ctypes.byref(dev), 0), "cuDeviceGet")
    out = {}
    for name, attr in (("l2_bytes", CU_DEVICE_ATTRIBUTE_L2_CACHE_SIZE),
                       ("max_persisting_bytes", CU_DEVICE_ATTRIBUTE_MAX_PERSISTING_L2_CACHE_SIZE),
                       ("max_window_bytes", CU_DEVICE_ATTRIBUTE_MAX_ACCESS_POLICY_WINDOW_SIZE)):
        v = ctypes.c_int()
        _check(cu.cuDeviceGetAttribute(ctypes.byref(v), attr, dev), "cuDeviceGetAttribute")
        out[name] = v.value
    return out


def select(tree, budget_bytes: int, key: str = "w") -> tuple[list, list]:
    """Paths and leaves of ``tree``'s ``key`` leaves (the packed conv weights), smallest
    first, while their sum stays within ``budget_bytes``."""
    leaves = [(p, x) for p, x in jax.tree_util.tree_leaves_with_path(tree)
              if getattr(p[-1], "key", None) == key]
    leaves.sort(key=lambda px: px[1].nbytes)
    chosen, total = [], 0
    for p, x in leaves:
        if total + x.nbytes > budget_bytes:
            break
        chosen.append((p, x))
        total += x.nbytes
    return [p for p, _ in chosen], [x for _, x in chosen]


def replace(tree, paths: list, new: list):
    """``tree`` with the leaves at ``paths`` replaced by ``new``."""
    by_path = dict(zip(map(jax.tree_util.keystr, paths), new))
    return jax.tree_util.tree_map_with_path(
        lambda p, x: by_path.get(jax.tree_util.keystr(p), x), tree)


def adjacent_copies(arrays: list) -> list:
    """Copies of ``arrays`` made in one jitted call (so allocated one after another)."""
    return jax.jit(lambda xs: [jnp.copy(x) for x in xs])(arrays)


def span(arrays: list) -> tuple[int, int]:
    """(lowest device address, bytes up to the end of the highest) of ``arrays``."""
    ptrs = [(x.unsafe_buffer_pointer(), x.nbytes) for x in arrays]
    lo = min(p for p, _ in ptrs)
    return lo, max(p + n for p, n in ptrs) - lo


def on_stream(fn):
    """``fn(ctx)``'s result, run from a ``buffer_callback`` (``ctx.stream``: XLA's compute
    stream, which nothing else in jax exposes)."""
    seen = []
    f = jax.jit(buffer_callback(lambda ctx, out, x: seen.append(fn(ctx)),
                                jax.ShapeDtypeStruct((1,), jnp.float32), has_side_effect=True))
    jax.block_until_ready(f(jnp.zeros((1,), jnp.float32)))
    return seen[0]


def set_window(base: int, nbytes: int, persist_bytes: int) -> dict:
    """Set the persisting L2 set-aside to ``persist_bytes`` and XLA's compute stream's access
    policy window to [base, base + nbytes) (hit ratio persist / window, at most 1); nbytes 0
    clears it and resets persisting lines. Returns the stream handle and the hit ratio."""
    cu = _cuda()
    hit = 0.0 if nbytes == 0 else min(1.0, persist_bytes / nbytes)

    def cb(ctx):
        if nbytes == 0:
            _check(cu.cuCtxResetPersistingL2Cache(), "cuCtxResetPersistingL2Cache")
        _check(cu.cuCtxSetLimit(CU_LIMIT_PERSISTING_L2_CACHE_SIZE,
                                ctypes.c_size_t(persist_bytes)), "cuCtxSetLimit")
        v = _AttrValue()
        v.accessPolicyWindow = _Window(ctypes.c_void_p(base or None), nbytes, hit,
                                       CU_ACCESS_PROPERTY_PERSISTING, CU_ACCESS_PROPERTY_NORMAL)
        _check(cu.cuStreamSetAttribute(ctypes.c_void_p(ctx.stream),
                                       CU_LAUNCH_ATTRIBUTE_ACCESS_POLICY_WINDOW,
                                       ctypes.byref(v)), "cuStreamSetAttribute")
        return int(ctx.stream)

    return dict(stream=on_stream(cb), hit_ratio=hit)


def pin(tree, budget_mb: float) -> tuple:
    """``tree`` with its smallest conv weights (up to ``budget_mb``, capped by the device's
    persisting size) copied next to each other and marked persisting on XLA's stream; 0 clears
    any window. Returns (tree, row fields)."""
    if budget_mb <= 0:
        set_window(0, 0, 0)
        return tree, dict(l2_pin_mb=0)
    info = l2_info()
    budget = min(int(budget_mb * 2**20), info["max_persisting_bytes"])
    paths, xs = select(tree, budget)
    xs = adjacent_copies(xs)
    lo, n = span(xs)
    n = min(n, info["max_window_bytes"])
    w = set_window(lo, n, budget)
    total = int(np.sum([x.nbytes for x in xs]))
    return replace(tree, paths, xs), dict(
        l2_pin_mb=budget_mb, l2_pinned_arrays=len(xs), l2_pinned_mb=round(total / 2**20, 2),
        l2_span_mb=round(n / 2**20, 2), l2_hit_ratio=round(w["hit_ratio"], 3),
        l2_stream=w["stream"], **info)


def stream() -> int:
    """XLA's compute stream as a buffer_callback sees it now."""
    return on_stream(lambda ctx: int(ctx.stream))
