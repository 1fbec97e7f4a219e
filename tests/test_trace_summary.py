"""benchmarks/trace_summary.py: kernel ranking and busy time on a synthetic device trace with
known numbers, and on a real (CPU) jax.profiler capture."""
import gzip
import importlib.util
import json
import pathlib

import jax
import jax.numpy as jnp
import pytest

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "trace_summary.py"
_spec = importlib.util.spec_from_file_location("trace_summary", _PATH)
ts = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ts)


def _write(path, events):
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as f:
        json.dump({"displayTimeUnit": "ns", "traceEvents": events + [{}]}, f)


def _meta(pid, tid, proc, thread):
    return [{"ph": "M", "pid": pid, "name": "process_name", "args": {"name": proc}},
            {"ph": "M", "pid": pid, "tid": tid, "name": "thread_name", "args": {"name": thread}}]


def test_device_kernels_ranked_and_busy_time_is_the_union(tmp_path):
    run = tmp_path / "plugins" / "profile" / "2026_01_01_00_00_01"
    x = lambda pid, tid, name, t, d: {"ph": "X", "pid": pid, "tid": tid, "name": name,  # noqa
                                      "ts": t, "dur": d}
    events = (_meta(1, 10, "/host:CPU", "python")
              + _meta(2, 20, "/device:GPU:0", "Stream #7(Compute)")
              + _meta(2, 21, "/device:GPU:0", "Stream #9(Compute)")
              + _meta(2, 22, "/device:GPU:0", "XLA Ops")
              + [x(1, 10, "PjitFunction(f)", 0, 1000),
                 x(2, 20, "gemm", 100, 300), x(2, 20, "gemm", 500, 300),
                 x(2, 21, "fusion", 200, 100),  # overlaps the first gemm: not extra busy time
                 x(2, 20, "fusion", 900, 100),
                 x(2, 22, "gemm", 100, 300)])  # an op-summary line: not counted again
    _write(run / "host.trace.json.gz", events)
    _write(tmp_path / "plugins" / "profile" / "2026_01_01_00_00_00" / "host.trace.json.gz",
           events[:2])  # an older capture in the same log dir is ignored
    s = ts.summarize(tmp_path, top=5, calls=2)
    assert s["source"] == "device" and s["events"] == 4
    assert [(r["name"], r["count"]) for r in s["top"]] == [("gemm", 2), ("fusion", 2)]
    assert s["top"][0]["total_ms"] == pytest.approx(0.6)
    assert s["top"][0]["pct"] == pytest.approx(75.0)
    assert s["total_ms"] == pytest.approx(0.8)
    assert s["busy_ms"] == pytest.approx(0.7)  # [100, 400) + [500, 800) + [900, 1000)
    assert s["wall_ms"] == pytest.approx(0.9) and s["trace_ms"] == pytest.approx(1.0)
    assert s["busy_ms_per_call"] == pytest.approx(0.35)


def test_real_cpu_capture_summarises_host_events(tmp_path):
    f = jax.jit(lambda a: jnp.tanh(a @ a).sum())
    a = jnp.ones((64, 64))
    f(a).block_until_ready()
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        for _ in range(3):
            f(a).block_until_ready()
    s = ts.summarize(tmp_path, top=50, calls=3)
    assert s["source"] in ("host", "device") and s["events"] > 0
    assert 0 < s["busy_ms"] <= s["wall_ms"] + 1e-9 <= s["trace_ms"] + 1e-9
    assert sum(r["pct"] for r in s["top"]) <= 100 + 1e-6
    assert ts.main([str(tmp_path), "--json"]) == 0


def test_missing_trace_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no \\*.trace.json.gz"):
        ts.summarize(tmp_path)
    for extra in ([], ["--latency"], ["--timeline", "3"]):
        assert ts.main([str(tmp_path)] + extra) == 1
        assert "trace_summary:" in capsys.readouterr().err


def _jax011_trace(tmp_path):
    """Two calls laid out as jax 0.11's profiler writes them: the GPU's "Stream #" threads
    under the host's process. Call 0: host 0-50 us, kernels [20, 30) [40, 50) [51, 151),
    block_until_ready ends at 160. Call 1 from 200 us: kernels [230, 240) [300, 310)."""
    x = lambda tid, name, t, d: {"ph": "X", "pid": 1, "tid": tid, "name": name,  # noqa
                                 "ts": t, "dur": d}
    events = (_meta(1, 10, "/host:CPU", "python3") + _meta(1, 20, "/host:CPU",
                                                           "Stream #14(Compute)")
              + [x(10, "PjitFunction(act)", 0, 50), x(10, "$api.py:1 block_until_ready", 60, 100),
                 x(20, "k1", 20, 10), x(20, "k2", 40, 10), x(20, "k3", 51, 100),
                 x(10, "PjitFunction(act)", 200, 20), x(10, "cuLaunchKernel", 205, 5),
                 x(20, "k1", 230, 10), x(20, "k2", 300, 10)])
    _write(tmp_path / "plugins" / "profile" / "r" / "vm.trace.json.gz", events)
    return tmp_path


def test_kernels_on_host_process_streams_latency_and_timeline(tmp_path):
    path = _jax011_trace(tmp_path)
    s = ts.summarize(path, top=5, calls=2)
    assert s["source"] == "device" and s["events"] == 5  # the kernels, not the host events
    assert s["busy_ms"] == pytest.approx(0.14)
    h = ts.summarize(path, top=20, host=True)
    assert h["source"] == "host"
    assert {r["name"] for r in h["top"]} >= {"python3: PjitFunction(act)",
                                             "Stream #14(Compute): k3"}
    c0, c1 = ts.latency(path, gap_us=5.0)
    assert c0 == dict(call=0, kernels=3, to_first_kernel_us=20.0, kernels_us=131.0,
                      busy_us=120.0, idle_us=11.0, after_last_kernel_us=9.0, call_us=160.0,
                      gaps=[dict(us=10.0, after="k1", before="k2")])  # the 1-us gap is below 5
    assert (c1["to_first_kernel_us"], c1["busy_us"], c1["idle_us"]) == (30.0, 20.0, 60.0)
    assert c1["after_last_kernel_us"] == pytest.approx(-90.0)  # the call returned before k2
    assert c1["gaps"] == [dict(us=60.0, after="k1", before="k2")]
    lines = ts.timeline(path, limit=3, skip=1)  # the second call, from its own start
    assert [line.split()[:2] for line in lines] == [["0.0", "20.0"], ["5.0", "5.0"],
                                                   ["30.0", "10.0"]]
    assert lines[2].endswith("k1") and "Stream #14" in lines[2]
    with pytest.raises(ValueError, match="fewer than 3"):
        ts.timeline(path, skip=2)
    assert ts.main([str(path), "--latency"]) == 0
    assert ts.main([str(path), "--timeline", "4"]) == 0
