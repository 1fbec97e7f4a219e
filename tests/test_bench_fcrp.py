"""benchmarks/fcrp.py: the GPU commands written in benchmarks/README.md parse, as do those of
benchmarks/pdl_chain.py, skinny_gemm.py and call_overhead.py (a wrong flag there wastes a scarce
GPU call), and a --small run gives error-free rows in which the packed sampler agrees with the
flax module on the same params, batch and key; pdl_chain's chains match numpy and its Mosaic GPU kernels
lower for CUDA, the PDL one with the grid-dependency instructions; skinny_gemm's split-K
layout gives x @ W and its Hopper matmul lowers for CUDA."""
import importlib.util
import json
import pathlib
import re
import shlex
import sys

import pytest

_ROOT = pathlib.Path(__file__).resolve().parents[1]
# the script imports its sibling modules (trace_summary, common) as run from benchmarks/
sys.path.insert(0, str(_ROOT / "benchmarks"))


def _load(script: str):
    spec = importlib.util.spec_from_file_location(f"bench_{script}",
                                                  _ROOT / "benchmarks" / f"{script}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _load("fcrp")
chain = _load("pdl_chain")
skinny = _load("skinny_gemm")
overhead = _load("call_overhead")
l2_pin = _load("l2_pin")


def _readme_commands(script: str = "fcrp") -> list[list[str]]:
    """Every ``python benchmarks/SCRIPT.py ...`` command of benchmarks/README.md (continuation
    lines joined, comments dropped, after any ``VAR=value`` environment prefix), as argv
    lists; and those of its ``device_run.sh`` lines: ``"run|pre NAME SECONDS ..."`` specs
    spelling the command out or using shell variables (``X="python3 benchmarks/SCRIPT.py
    ..."``, ``N="env VAR=value $X"``), each use read with the variables as assigned at that
    point of the file (the file assigns ``C`` several times)."""
    text = (_ROOT / "benchmarks" / "README.md").read_text().replace("\\\n", " ")
    py = rf"(?:env \S+ )?python3? benchmarks/{script}\.py"
    cmds = [shlex.split(m, comments=True) for m in re.findall(
        rf"^(?:\w+=\S+ )*{py}([^\n]*)$", text, re.M)]
    shell: dict[str, str] = {}

    def expand(value: str) -> str:
        return re.sub(r"\$(\w+)", lambda m: shell.get(m.group(1), m.group(0)), value)

    for m in re.finditer(r'\b(\w+)="([^"]*)"|"(?:run|pre) \S+ \d+ ([^"]*)"', text):
        if m.group(1):
            shell[m.group(1)] = expand(m.group(2))
        elif (cmd := re.match(py + "(.*)", expand(m.group(3)), re.S)):
            cmds.append(shlex.split(cmd.group(1)))
    return cmds


def test_readme_commands_parse():
    # (script, its parser, a flag its README commands must include: the device_run.sh specs
    # are read too)
    for script, module, flag in (("fcrp", bench, "--solvers"),
                                 ("pdl_chain", chain, "--channels"),
                                 ("skinny_gemm", skinny, "--shapes"),
                                 ("call_overhead", overhead, "--waits")):
        cmds = _readme_commands(script)
        assert any(flag in argv for argv in cmds), (script, cmds)
        for argv in cmds:
            module.parse_args(argv)  # argparse exits (SystemExit) on a flag or value it rejects
    assert len(_readme_commands()) >= 5


def test_bad_flag_rejected():
    with pytest.raises(SystemExit):
        bench.parse_args(["--unet", "fused"])


def test_small_run_rows(capsys):
    bench.main(["--small", "--modes", "dp3", "--dtypes", "fp32", "--cases", "act", "train",
                "--act-batches", "2", "--train-batches", "2", "--unet", "module", "packed",
                "--iters", "1"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line]
    assert [(r["case"], r["unet"]) for r in rows] == [
        ("act", "module"), ("train", "module"), ("act", "packed")]
    for r in rows:
        assert "error" not in r, r
        assert r["ms"] > 0 and r["batch"] == 2
    for r in (rows[0], rows[2]):  # act rows: the host's enqueue and the back-to-back pace
        assert 0 < r["dispatch_ms"] and 0 < r["pipelined_ms"], r
    diff = [v for k, v in rows[2].items() if k.startswith("max_abs_diff_vs_")]
    assert len(diff) == 1 and diff[0] < 1e-4, rows[2]  # metres


def test_pdl_chain_small_rows_match_numpy(capsys):
    chain.main(["--small", "--iters", "1", "--warmup", "0"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line]
    assert [r["variant"] for r in rows] == ["gemm", "xla", "triton"]  # no Mosaic off the GPU
    for r in rows:
        assert r["finite"] and r["rel_err"] < 0.03 and r["ms"] > 0, r  # bf16 through 4 links
    assert rows[0]["us_above_gemm"] is None and rows[1]["us_above_gemm"] is not None


def test_pdl_chain_mosaic_kernels_lower_for_cuda_and_only_the_pdl_one_waits():
    import functools

    import jax
    import jax.numpy as jnp

    x = jax.ShapeDtypeStruct((16, 512), jnp.bfloat16)
    ws = jax.ShapeDtypeStruct((2, 512, 512), jnp.bfloat16)
    text = {}
    for v in ("mosaic", "mosaic_pdl"):
        fn = jax.jit(functools.partial(chain.chain, v, block=256))
        text[v] = jax.export.export(fn, platforms=("cuda",))(x, ws).mlir_module()
        assert text[v].count("@mosaic_gpu_v2") == 2, v  # one kernel per link
    # the kernels' inline PTX: a wait and a launch trigger in each PDL kernel, none without
    assert text["mosaic_pdl"].count("griddepcontrol.wait") == 2
    assert "griddepcontrol.launch_dependents" in text["mosaic_pdl"]
    assert "griddepcontrol" not in text["mosaic"]
    with pytest.raises(SystemExit):
        chain.parse_args(["--channels", "1000", "--block", "256"])


@pytest.mark.parametrize("rows,split", [(20, 2), (12, 4), (8, 8), (8, 1)])
def test_skinny_gemm_split_layout_is_the_product(rows, split):
    import jax.numpy as jnp
    import numpy as np

    r = np.random.default_rng(split)
    x, w = r.standard_normal((rows, 64)), r.standard_normal((64, 48))
    assert split in skinny.splits(rows)
    a, ws = skinny.split_rows(jnp.asarray(x), split), skinny.split_weights(jnp.asarray(w), split)
    assert a.shape == (64, 64 // split) and ws.shape == (64 // split, 48 * split)
    got = skinny.split_product(lambda p, q: p @ q, jnp.asarray(x, jnp.float32),
                               jnp.asarray(ws, jnp.float32), split, jnp.float32)
    np.testing.assert_allclose(np.asarray(got), x @ w, rtol=1e-4, atol=1e-4)
    assert skinny.splits(20) == [1, 2] and skinny.splits(8) == [1, 2, 4, 8]


def test_skinny_gemm_small_rows_and_mgpu_lowering(capsys):
    import functools

    import jax
    import jax.numpy as jnp

    with pytest.raises(SystemExit):  # a conv the UNet does not have
        skinny.parse_args(["--shapes", "2048x1000"])
    skinny.main(["--small", "--iters", "1"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line]
    assert [(r["variant"], r["split"]) for r in rows] == [
        ("xla", 1), ("xla_split", 2), ("xla", 1), ("xla_split", 2), ("xla_split", 4)]
    assert all(r["rel_err"] < 0.02 and r["us"] > 0 for r in rows), rows  # bf16 outputs
    # the biggest conv's weight (2048 x 5 * 2048) at every config the sweep would time
    cfgs = skinny.mgpu_configs(2048, 10240, 8, 2)
    assert len({c[:2] for c in cfgs}) == len(cfgs) == 4  # the deepest ring per tile shape
    assert len(skinny.mgpu_configs(2048, 10240, 8, 2, every_depth=True)) > len(cfgs)
    for tn, tk, steps in cfgs[:2]:
        dot = functools.partial(skinny.mgpu_dot, tile_n=tn, tile_k=tk, steps=steps)
        fn = jax.jit(lambda x, w: skinny.split_product(dot, x, w, 8, jnp.bfloat16))
        text = jax.export.export(fn, platforms=("cuda",))(
            jax.ShapeDtypeStruct((8, 2048), jnp.bfloat16),
            jax.ShapeDtypeStruct((256, 8 * 10240), jnp.bfloat16)).mlir_module()
        assert text.count("@mosaic_gpu_v2") == 1, (tn, tk, steps)
    # swap AB: W^T (T Cout, Cin) @ x^T, both ways of splitting the CTA between warpgroups
    cfgs = skinny.mgpu_t_configs(2048, 10240, 2)
    assert {c[0] for c in cfgs} == {"M", "N"} and all(c[2] >= 4 for c in cfgs), cfgs
    for wg, tk, steps in (cfgs[0], cfgs[-1]):
        fn = jax.jit(functools.partial(skinny.mgpu_t_dot, wg=wg, tile_k=tk, steps=steps,
                                       dtype=jnp.bfloat16))
        out = jax.eval_shape(fn, jax.ShapeDtypeStruct((20, 2048), jnp.bfloat16),
                             jax.ShapeDtypeStruct((10240, 2048), jnp.bfloat16))
        assert out.shape == (20, 10240), (wg, out.shape)
        text = jax.export.export(fn, platforms=("cuda",))(
            jax.ShapeDtypeStruct((20, 2048), jnp.bfloat16),
            jax.ShapeDtypeStruct((10240, 2048), jnp.bfloat16)).mlir_module()
        assert text.count("@mosaic_gpu_v2") == 1, (wg, tk, steps)


def test_l2_pin_selects_the_smallest_conv_weights_within_budget():
    import jax
    import jax.numpy as jnp
    tree = {"blocks": [{"c1": {"w": jnp.zeros((4, 8)), "b": jnp.zeros(3)}},
                       {"c1": {"w": jnp.zeros((40, 8)), "b": jnp.zeros(3)}}],
            "up": [{"w": jnp.ones((2, 2))}]}
    paths, xs = l2_pin.select(tree, budget_bytes=200)  # 16 + 128 bytes fit, 1280 do not
    assert [jax.tree_util.keystr(p) for p in paths] == ["['up'][0]['w']",
                                                         "['blocks'][0]['c1']['w']"]
    copies = l2_pin.adjacent_copies(xs)
    new = l2_pin.replace(tree, paths, [c + 1 for c in copies])
    assert float(new["up"][0]["w"].sum()) == 8 and float(new["blocks"][0]["c1"]["w"].sum()) == 32
    assert float(new["blocks"][1]["c1"]["w"].sum()) == 0 and new["blocks"][0]["c1"]["b"] is (
        tree["blocks"][0]["c1"]["b"])  # the rest untouched
    lo, n = l2_pin.span(copies)
    assert lo > 0 and n >= sum(c.nbytes for c in copies)
    assert l2_pin.select(tree, 0) == ([], [])


def test_call_overhead_small_rows(capsys):
    overhead.main(["--small", "--cmdbuf", "off", "--waits", "spin", "host"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line]
    assert [(r["case"], r.get("wait")) for r in rows] == [
        ("gemm_chain", None), ("gemm_chain_wait", "spin"), ("gemm_chain_wait", "host"),
        ("act", None), ("act_wait", "spin"), ("act_wait", "host"), ("act_packed_args", None),
        ("act_out_donated", None), ("trivial_same_args", None)]
    for r in rows:
        assert r["ms"] >= r["ms_min"] > 0, r
        if r.get("wait") is None:
            assert r["dispatch_ms"] > 0 and r["pipelined_ms"] > 0, r
    assert rows[7]["args"] == rows[3]["args"] + 1 > rows[8]["args"]
    # the small leaves in one array per dtype: far fewer arguments, the same actions
    assert rows[6]["args"] < rows[3]["args"] // 4 and rows[6]["max_abs_diff_vs_act"] == 0.0


def test_act_rows_with_params_as_constants(capsys):
    # the params compiled into the act (SFCrPAgent's default) give the arguments' actions
    bench.main(["--small", "--modes", "dp3", "--dtypes", "fp32", "--cases", "act",
                "--act-batches", "1", "--unet", "packed", "--params-as", "arguments",
                "constants", "--iters", "1"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line]
    assert [r["params_as"] for r in rows] == ["arguments", "constants"]
    assert all("error" not in r and r["ms"] > 0 for r in rows), rows
    diff = [v for k, v in rows[1].items() if k.startswith("max_abs_diff_vs_")]
    assert len(diff) == 1 and diff[0] < 1e-4, rows[1]  # metres


def test_act_rows_per_solver(capsys):
    # the Picard solver with one sweep per step is the sequential sampler; the spec names it
    assert bench.solver_fields("picard4@1e-3") == dict(solver="picard", picard_iters=4,
                                                       picard_tol=1e-3)
    for bad in ("picard0", "picard", "jacobi4", "picard4@x"):
        with pytest.raises(SystemExit):
            bench.parse_args(["--solvers", bad])
    bench.main(["--small", "--modes", "dp3", "--dtypes", "fp32", "--cases", "act",
                "--act-batches", "1", "--unet", "module", "--solvers", "sequential",
                "picard10", "--iters", "1"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line]
    assert [(r["solver"], r["picard_iters"]) for r in rows] == [("sequential", 0),
                                                                 ("picard", 10)]
    assert all("error" not in r and r["ms"] > 0 for r in rows), rows
    diff = [v for k, v in rows[1].items() if k.startswith("max_abs_diff_vs_")]
    assert len(diff) == 1 and diff[0] < 1e-4, rows[1]  # metres
