"""benchmarks/fcrp.py: the GPU commands written in benchmarks/README.md parse, as do those of
benchmarks/persist_timeline.py (a wrong flag there wastes a scarce GPU call), and a --small
run gives error-free rows in which the packed sampler agrees with the flax module on the same
params, batch and key."""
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


def _readme_commands(script: str = "fcrp") -> list[list[str]]:
    """Every ``python benchmarks/SCRIPT.py ...`` command of benchmarks/README.md (continuation
    lines joined, comments dropped, after any ``VAR=value`` environment prefix), as argv
    lists; and those of its ``device_run.sh`` lines: ``X="python3 benchmarks/SCRIPT.py ..."``
    shell variables and their uses in ``"run|pre NAME SECONDS $X more flags"`` specs, and
    specs spelling the command out."""
    text = (_ROOT / "benchmarks" / "README.md").read_text().replace("\\\n", " ")
    py = rf"python3? benchmarks/{script}\.py"
    cmds = [shlex.split(m, comments=True) for m in re.findall(
        rf"^(?:\w+=\S+ )*{py}([^\n]*)$", text, re.M)]
    shell = dict(re.findall(r'\b(\w+)="((?:python3? benchmarks/\w+\.py)?[^"$]*)"', text))
    for name, rest in re.findall(r'"(?:run|pre) \S+ \d+ \$(\w+)([^"]*)"', text):
        if re.match(py, shell.get(name, "")):
            more = re.sub(r"\$(\w+)", lambda m: shell[m.group(1)], rest)
            cmds.append(shlex.split(shell[name].split(f"{script}.py", 1)[1] + more))
    cmds += [shlex.split(m) for m in re.findall(
        rf'"(?:run|pre) \S+ \d+ (?:env \S+ )?{py}([^"]*)"', text)]
    return cmds


def test_readme_commands_parse():
    cmds = _readme_commands()
    assert len(cmds) >= 5, cmds
    assert any("--persist-per-sm" in argv for argv in cmds)  # the device_run.sh specs too
    for argv in cmds:
        bench.parse_args(argv)  # argparse exits (SystemExit) on a flag or value it rejects
    timeline = _load("persist_timeline")
    cmds = _readme_commands("persist_timeline")
    assert any("--prefetch" in argv for argv in cmds), cmds
    for argv in cmds:
        timeline.parse_args(argv)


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
    diff = [v for k, v in rows[2].items() if k.startswith("max_abs_diff_vs_")]
    assert len(diff) == 1 and diff[0] < 1e-4, rows[2]  # metres
