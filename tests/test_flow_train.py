"""SFCr training end to end on CPU: overfits rigid-motion scenes, evaluates, plots, CLI."""
import numpy as np
import pytest

from sfcrp_jax.cli import main
from sfcrp_jax.config import ConfigError, load_config
from sfcrp_jax.data.store import DatasetWriter
from sfcrp_jax.data.synthetic import synthetic_episode
from sfcrp_jax.data.synthetic_flow import grain_batches, synthetic_flow_scenes, training_samples
from sfcrp_jax.flow_eval import subset_sums
from sfcrp_jax import flow_loss as flow_loss_mod
from sfcrp_jax.flow_loss import check_flow_config
from sfcrp_jax.flow_train import train_flow
from sfcrp_jax.train.metrics import read_metrics

OVERFIT = ["sfcr.n_groups=16", "sfcr.group_size=8", "sfcr.pointnet_dims=[32,64]",
           "sfcr.d_model=32", "sfcr.n_heads=4", "sfcr.n_layers=2", "sfcr.mlp_ratio=2",
           "sfcr.horizon=4", "data.horizon=4", "data.n_points=256", "data.n_queries=16",
           "data.batch_size=8", "sfcr.n_tasks=2", "flow_train.steps=500",
           "flow_train.log_every=100", "flow_train.ckpt_every=500", "flow_train.eval_every=500",
           "flow_train.optim.lr=5e-3", "flow_train.optim.warmup_steps=20",
           "flow_train.progress=false", "flow_train.plot_samples=2"]


@pytest.fixture(scope="module")
def overfit(tmp_path_factory):
    cfg = load_config(None, OVERFIT)
    scenes = synthetic_flow_scenes(16, 256, 4, 2, seed=0)
    samples = training_samples(scenes, 16, cfg.data.static_threshold, seed=0)
    workdir = tmp_path_factory.mktemp("overfit")
    train_flow(cfg, grain_batches(samples, 8, seed=0), scenes, workdir=workdir)
    return scenes, workdir


def zero_motion_ade_cm(scenes):
    tr, vis = scenes["tracks"], scenes["track_visible"]
    err = np.linalg.norm(tr[:, :, 1:] - tr[:, :, :1], axis=-1)
    return 100 * err[vis[:, :, 1:]].mean()


def test_synthetic_scenes_have_moving_and_static_parts():
    scenes = synthetic_flow_scenes(4, 128, 4, 2, seed=0)
    disp = np.linalg.norm(scenes["tracks"][:, :, -1] - scenes["tracks"][:, :, 0], axis=-1)
    valid = scenes["points_mask"]
    assert (disp[valid] < 1e-6).mean() > 0.4 and (disp[valid] > 0.02).mean() > 0.3
    # rigid: distances between moving points are preserved over time
    s = scenes["tracks"][0][disp[0] > 0.02]
    d0 = np.linalg.norm(s[:, None, 0] - s[None, :, 0], axis=-1)
    d4 = np.linalg.norm(s[:, None, -1] - s[None, :, -1], axis=-1)
    np.testing.assert_allclose(d0, d4, atol=1e-5)


def test_overfits_below_1cm_and_zero_motion_baseline(overfit):
    scenes, workdir = overfit
    ev = [r for r in read_metrics(workdir) if r["split"] == "eval"][-1]
    baseline = zero_motion_ade_cm(scenes)
    assert baseline > 3.0
    assert ev["random_ade_cm"] < 1.0, ev
    assert ev["random_ade_cm"] < 0.25 * baseline
    assert ev["box_ade_cm"] < 0.5 * baseline
    np.testing.assert_allclose(ev["random_ade_m"] * 100, ev["random_ade_cm"], rtol=1e-6)
    assert ev["random_fde_cm"] >= ev["random_ade_cm"]  # error grows along the horizon
    train = [r for r in read_metrics(workdir) if r["split"] == "train"]
    assert train[-1]["loss"] < 0.2 * train[0]["loss"]


def test_eval_splits_moving_static_effector_and_settings(overfit):
    scenes, workdir = overfit
    ev = [r for r in read_metrics(workdir) if r["split"] == "eval"][-1]
    # every in-box query of these scenes moves: a subset with no query has no number
    assert "box_static_ade_cm" not in ev
    for kind, subs in (("random", ("moving", "static", "effector", "still")),
                       ("box", ("moving", "effector", "still"))):
        for sub in subs:
            assert f"{kind}_{sub}_ade_cm" in ev and f"{kind}_{sub}_fde_cm" in ev, (kind, sub)
    # the overfit model predicts motion: far better than standing still on the moving points
    assert ev["box_moving_ade_cm"] < 0.5 * ev["box_still_ade_cm"]
    # "all" is the count-weighted mean of its moving and static parts
    lo, hi = sorted([ev["random_static_ade_cm"], ev["random_moving_ade_cm"]])
    assert lo - 1e-5 <= ev["random_ade_cm"] <= hi + 1e-5
    settings = sorted({k.split("/")[0] for k in ev if "/" in k})
    assert settings == [f"{t}#{t}" for t in sorted(set(scenes["task_id"].tolist()))]
    assert all(f"{s}/box_moving_ade_cm" in ev for s in settings)


def test_subset_sums_match_numpy_reference():
    import jax

    rng = np.random.default_rng(0)
    s, q, t = 2, 5, 3
    target = rng.normal(size=(s, q, t, 3))
    out = {"query": rng.normal(size=(s, q, 3)), "pred": rng.normal(size=(s, q, t, 3)),
           "target": target, "valid": rng.random((s, q, t)) > 0.2,
           "moving": rng.random((s, q)) > 0.5, "effector": rng.random((s, q)) > 0.5}
    with jax.enable_x64(True):  # the float64 reference's precision
        sums = jax.device_get(subset_sums(out))
    err = np.linalg.norm(out["pred"] - target, axis=-1)
    for i in range(s):  # one sum per sample
        for sub, sel in (("moving", out["moving"]), ("static", ~out["moving"]),
                         ("effector", out["effector"])):
            ref = [err[i, j, k] for j in range(q) for k in range(t)
                   if sel[i, j] and out["valid"][i, j, k]]
            np.testing.assert_allclose(sums[sub]["ade_sum"][i], np.sum(ref))
            assert sums[sub]["ade_count"][i] == len(ref)
            last = [err[i, j, -1] for j in range(q) if sel[i, j] and out["valid"][i, j, -1]]
            np.testing.assert_allclose(sums[sub]["fde_sum"][i], np.sum(last))
        still = [np.linalg.norm(out["query"][i, j] - target[i, j, k]) for j in range(q)
                 for k in range(t) if out["moving"][i, j] and out["valid"][i, j, k]]
        np.testing.assert_allclose(sums["still"]["ade_sum"][i], np.sum(still))


def test_run_directory_has_plot_config_tensorboard(overfit):
    _, workdir = overfit
    png = workdir / "plots" / "flow_step0000500.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (workdir / "config.yaml").read_text().count("n_groups: 16") == 1
    assert list((workdir / "tb").iterdir())
    assert (workdir / "checkpoints" / "500").is_dir()


def test_cli_train_flow_on_a_store(tmp_path):
    rng = np.random.default_rng(0)
    store = tmp_path / "store"
    with DatasetWriter(store) as w:
        for i, emb in enumerate(["robot", "robot", "robot", "human", "human"]):
            w.append(synthetic_episode(rng, n_frames=12, n_points=64, n_tracks=32,
                                       embodiment=emb))
    run = tmp_path / "run"
    args = ["train-flow", "default", f"data.path={store}", "data.heldout_robot_episodes=1",
            "sfcr.n_groups=8", "sfcr.group_size=4", "sfcr.pointnet_dims=[8]", "sfcr.d_model=16",
            "sfcr.n_heads=2", "sfcr.n_layers=1", "sfcr.horizon=2", "data.horizon=2",
            "data.n_points=64", "data.n_queries=4", "data.batch_size=2", "flow_train.steps=2",
            "flow_train.eval_samples=2", "flow_train.eval_tracks=16", "flow_train.plot_samples=0",
            "flow_train.progress=false", "--workdir", str(run)]
    assert main(args) == 0
    recs = read_metrics(run)
    assert [r["step"] for r in recs if r["split"] == "train"] == [2]
    ev = recs[-1]
    assert ev["split"] == "eval" and ev["box_ade_cm"] > 0 and ev["random_fde_cm"] > 0
    assert (run / "checkpoints" / "2").is_dir()
    assert main(args) == 1  # an existing run is not overwritten without --resume
    saved = (run / "config.yaml").read_text()
    # overrides after options; a resume that changes the schedule is refused, nothing written
    assert main(args + ["--resume", "flow_train.steps=3"]) == 2
    assert (run / "config.yaml").read_text() == saved
    assert main(args + ["--resume", "flow_train.steps=3", "--allow-config-change"]) == 0
    assert [r["step"] for r in read_metrics(run) if r["split"] == "train"] == [2, 3]
    assert "steps: 3" in (run / "config.yaml").read_text()


def test_horizon_mismatch_is_a_config_error():
    with pytest.raises(ConfigError, match="data.horizon"):
        check_flow_config(load_config(None, ["sfcr.horizon=8"]))


@pytest.mark.parametrize("loss", ["l1", "l2"])
def test_flow_loss_matches_numpy_reference(loss, monkeypatch):
    import dataclasses

    import jax

    cfg = dataclasses.replace(load_config(None, OVERFIT).sfcr, loss=loss, offset_scale=0.1)
    rng = np.random.default_rng(1)
    b, q, t = 2, 3, 4
    pred = rng.normal(0, 0.05, (b, q, t, 3)).astype(np.float32)
    batch = {"targets": rng.normal(0, 0.05, (b, q, t, 3)).astype(np.float32),
             "target_mask": rng.random((b, q, t)) > 0.3, "query_mask": rng.random((b, q)) > 0.2}
    monkeypatch.setattr(flow_loss_mod, "batched_offsets", lambda *a, **k: jax.numpy.asarray(pred))
    value, _ = flow_loss_mod.flow_loss(None, batch, None, config=cfg)
    valid = batch["target_mask"] & batch["query_mask"][:, :, None]
    d = (pred - batch["targets"])[valid] / 0.1
    ref = np.abs(d).mean() if loss == "l1" else (d ** 2).mean()
    np.testing.assert_allclose(float(value), ref, rtol=1e-5)
