"""The ``sfcrp`` command under bad input: one-line errors (no traceback), overrides typed
anywhere, a closed stdout pipe, JSON-clean stdout."""
import os
import subprocess
import sys

import numpy as np
import pytest

from sfcrp_jax.cli import build_parser, main, parse_args
from sfcrp_jax.data.store import DatasetWriter
from sfcrp_jax.data.synthetic import synthetic_episode

TINY_FLOW = ["sfcr.n_groups=8", "sfcr.group_size=4", "sfcr.pointnet_dims=[8]", "sfcr.d_model=16",
             "sfcr.n_heads=2", "sfcr.n_layers=1", "sfcr.horizon=2", "data.horizon=2",
             "data.n_points=64", "data.n_queries=4", "data.batch_size=2", "flow_train.steps=2",
             "flow_train.progress=false"]


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """A good store, a foreign directory and a store with a deleted chunk file."""
    root = tmp_path_factory.mktemp("stores")
    for name in ("good", "corrupt"):
        rng = np.random.default_rng(0)
        with DatasetWriter(root / name) as w:
            for emb in ("robot", "robot", "human"):
                w.append(synthetic_episode(rng, n_frames=12, n_points=64, n_tracks=32,
                                           embodiment=emb))
    (root / "corrupt" / "episodes/ep_000001/points/c/3/0/0").unlink()
    (root / "foreign").mkdir()
    (root / "foreign" / "notes.txt").write_text("not a store")
    return root


def _one_line(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "Traceback" not in "\n".join(err), err
    assert all(n in err[-1] for n in needles), err
    return err[-1]


@pytest.mark.parametrize("which, needle", [("missing", "directory does not exist"),
                                           ("foreign", "no zarr.json")])
def test_commands_on_a_missing_or_foreign_store_fail_in_one_line(stores, tmp_path, capsys,
                                                                 which, needle):
    path = str(stores / which)
    run = ["--workdir", str(tmp_path / "run")]
    for argv in (["train-flow", "default", f"data.path={path}", *run],
                 ["train-policy", "policy_tiny", f"data.path={path}", *run],
                 ["predict-flows", str(tmp_path / "no_flow_run"), path]):
        assert main(argv) == 1, argv
        _one_line(capsys, f"sfcrp {argv[0]}: ", path, needle)
    assert not (tmp_path / "run").exists()  # nothing written
    if which == "foreign":  # gen-demos creates a missing store; a foreign one is refused
        assert main(["gen-demos", path, "--quiet"]) == 1
        _one_line(capsys, "sfcrp gen-demos: ", "no zarr.json")


def test_train_flow_on_a_corrupt_store_names_the_episode(stores, tmp_path, capsys):
    argv = ["train-flow", "default", f"data.path={stores / 'corrupt'}", *TINY_FLOW,
            "--workdir", str(tmp_path / "run")]
    assert main(argv) == 1
    _one_line(capsys, "sfcrp train-flow: ", "ep_000001", "chunk file c/3/0/0 is missing")


def test_predict_flows_without_a_flow_run_fails_in_one_line(stores, tmp_path, capsys):
    assert main(["predict-flows", str(tmp_path / "nowhere"), str(stores / "good")]) == 1
    _one_line(capsys, "sfcrp predict-flows: ", "not a flow run directory")


def test_out_of_range_value_fails_before_anything_runs(stores, tmp_path, capsys):
    argv = ["train-flow", "default", f"data.path={stores / 'good'}", "flow_train.log_every=0",
            "--workdir", str(tmp_path / "run")]
    assert main(argv) == 2
    _one_line(capsys, "sfcrp train-flow: config error: flow_train.log_every=0: must be >= 1")
    assert not (tmp_path / "run").exists()


def test_overrides_may_follow_options():
    parser = build_parser("train-flow")
    args = parse_args(parser, ["train-flow", "P", "a.b=1", "--resume", "c.d=2", "--workdir",
                               "D", "e.f=3"])
    assert (args.preset, args.overrides, args.resume, args.workdir) == (
        "P", ["a.b=1", "c.d=2", "e.f=3"], True, "D")
    with pytest.raises(SystemExit):
        parse_args(parser, ["train-flow", "P", "--resume", "--bogus"])
    with pytest.raises(SystemExit):  # a command without overrides takes none
        parse_args(build_parser("data"), ["data", "info", "PATH", "k=v"])


def _cli(*argv, **kw):
    return subprocess.Popen([sys.executable, "-m", "sfcrp_jax.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_data_info_into_a_closed_pipe_exits_quietly(stores):
    child = _cli("data", "info", str(stores / "good"))
    child.stdout.close()  # the reader (e.g. `head -1`) is gone before anything is printed
    err = child.stderr.read()
    assert child.wait() == 141 and "Traceback" not in err and "BrokenPipe" not in err, err


def test_mjx_import_notice_stays_off_stdout():
    child = _cli("gen-demos", "--help", env={**os.environ, "PYTHONPATH": os.getcwd()})
    out, _ = child.communicate()
    assert child.returncode == 0 and out.startswith("usage: sfcrp gen-demos"), out[:200]


def test_train_policy_on_a_store_without_robot_episodes_fails_in_one_line(tmp_path, capsys):
    with DatasetWriter(tmp_path / "human") as w:
        w.append(synthetic_episode(np.random.default_rng(0), 12, 64, 32, embodiment="human"))
    argv = ["train-policy", "policy_tiny", f"data.path={tmp_path / 'human'}",
            "fcrp.use_predicted_flow=false", "--workdir", str(tmp_path / "run")]
    assert main(argv) == 2
    _one_line(capsys, "sfcrp train-policy: config error: ", "give no samples")
