"""`sfcrp predict-flows`: SFCr flows of every policy frame stored under the checkpoint id and
read back by the PF policy loader; identical to the agent's execution-time flow function."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax.agent import make_flow_fn
from sfcrp_jax.cli import main
from sfcrp_jax.config import load_config, save_config
from sfcrp_jax.data.loader import policy_loader
from sfcrp_jax.data.store import DatasetReader, DatasetWriter
from sfcrp_jax.data.synthetic import synthetic_episode
from sfcrp_jax.flow_loss import build_flow_training
from sfcrp_jax.predict_flows import load_flow_model
from sfcrp_jax.train import sharding
from sfcrp_jax.train.checkpoint import Checkpointer

SFCR = ["sfcr.n_groups=16", "sfcr.group_size=8", "sfcr.pointnet_dims=[16,32]",
        "sfcr.d_model=32", "sfcr.n_heads=4", "sfcr.n_layers=1", "sfcr.mlp_ratio=2",
        "sfcr.horizon=8", "sfcr.n_tasks=2"]


@pytest.fixture(scope="module")
def predicted(tmp_path_factory):
    root = tmp_path_factory.mktemp("pf")
    rng = np.random.default_rng(0)
    store = root / "store"
    with DatasetWriter(store) as w:
        for i in range(2):
            w.append(synthetic_episode(rng, n_frames=11 + 4 * i, n_points=256, n_tracks=32))
        w.append(synthetic_episode(rng, n_frames=9, n_points=256, embodiment="human"))
    cfg = load_config("policy_tiny", SFCR)
    run = root / "sfcr_run"
    state, _ = build_flow_training(cfg, sharding.make_mesh(jax.local_devices()))
    save_config(cfg, run)
    ckpt = Checkpointer(run / "checkpoints", 1, async_save=False)
    ckpt.save(3, state, {"note": "untrained"})
    ckpt.close()
    assert main(["predict-flows", str(run), str(store), "--batch-size", "4"]) == 0
    return cfg, run, store


def test_every_robot_frame_has_a_flow_under_the_checkpoint_id(predicted):
    cfg, run, store = predicted
    reader = DatasetReader(store)
    key = "sfcr_run.step3"
    robot = [e for e in reader.episodes if e.embodiment == "robot"]
    human = [e for e in reader.episodes if e.embodiment == "human"]
    assert all(key in reader.derived_keys(e) for e in robot)
    assert all(key not in reader.derived_keys(e) for e in human)
    q, t = cfg.query.max_queries, cfg.data.horizon
    for e in robot:
        d = reader.load_derived(e, key)
        np.testing.assert_array_equal(d["frames"], np.arange(e.n_frames))
        assert d["flow_start"].shape == (e.n_frames, q, 3)
        assert d["flow"].shape == (e.n_frames, q, t, 3) and d["flow_mask"].any(axis=1).all()


def test_stored_flows_equal_the_execution_time_flow_function(predicted):
    cfg, run, store = predicted
    reader = DatasetReader(store)
    _, params, step = load_flow_model(run)
    assert step == 3
    flow_fn = jax.jit(make_flow_fn(params, cfg))
    info = reader.episodes[1]
    d = reader.load_derived(info, "sfcr_run.step3")
    for f in (0, 5, info.n_frames - 1):  # rows from full, padded and last batches
        start, flow, mask = flow_fn(jnp.asarray(reader.read(info, "points", f, f + 1)[0]),
                                    jnp.asarray(reader.read(info, "points_mask", f, f + 1)[0]),
                                    jnp.asarray(reader.read(info, "proprio", f, f + 1)[0]),
                                    info.task_id, jax.random.PRNGKey(0))
        np.testing.assert_array_equal(mask, d["flow_mask"][f])
        np.testing.assert_allclose(start, d["flow_start"][f], atol=1e-6)
        np.testing.assert_allclose(flow, d["flow"][f], atol=1e-5)
        gripper = reader.read(info, "proprio", f, f + 1)[0, 0]
        starts = d["flow_start"][f][d["flow_mask"][f]]
        # in-box grid queries, as at execution
        assert (np.abs(starts - gripper) <= cfg.query.box_half_extent).all()


def test_pf_loader_reads_the_predicted_flows(predicted):
    cfg, _, store = predicted
    reader = DatasetReader(store)
    batch = next(iter(policy_loader(store, cfg.data, cfg.fcrp, cfg.query,
                                    flow_key="sfcr_run.step3", batch_size=4, shard=(0, 1))))
    for i in range(4):
        info = reader.episodes[int(batch["episode"][i])]
        d = reader.load_derived(info, "sfcr_run.step3")
        f = int(batch["frames"][i, 0])
        np.testing.assert_allclose(batch["flow"][i], d["flow"][f])
        np.testing.assert_allclose(batch["flow_start"][i], d["flow_start"][f])


def test_flow_anchored_action_limits_from_the_stored_flows_cover_every_sample(predicted):
    from sfcrp_jax import normalizer as nz
    from sfcrp_jax.config import replace
    from sfcrp_jax.policy import batch_relative_actions
    from sfcrp_jax.policy_train import action_proprio_limits

    cfg, _, store = predicted
    cfg = replace(cfg, fcrp=replace(cfg.fcrp, action_anchor="flow", use_predicted_flow=True,
                                    flow_id="sfcr_run.step3"))
    reader = DatasetReader(store)
    acc = nz.LimitsAccumulator()
    action_proprio_limits(reader, reader.episodes, cfg, acc)
    plain = nz.LimitsAccumulator()
    action_proprio_limits(reader, reader.episodes,
                          replace(cfg, fcrp=replace(cfg.fcrp, action_anchor="none")), plain)
    assert not np.allclose(acc.lo["action"][:3], plain.lo["action"][:3])  # the anchor counts
    seen = 0
    for batch in policy_loader(store, cfg.data, cfg.fcrp, cfg.query, flow_key="sfcr_run.step3",
                               batch_size=4, shard=(0, 1), num_epochs=1, num_workers=0):
        rel = np.asarray(batch_relative_actions(batch, cfg.fcrp))[batch["action_mask"]]
        assert (rel >= acc.lo["action"] - 1e-5).all() and (rel <= acc.hi["action"] + 1e-5).all()
        seen += len(rel)
    assert seen > 0


def test_load_params_restores_the_saved_params_without_an_optimizer(predicted, monkeypatch):
    """Params-only loading: the EMA params of the checkpoint (flow_train keeps EMA), read into
    the model init's shapes with no optimiser and no train step built."""
    import sfcrp_jax.flow_loss as fl
    from sfcrp_jax.runs import load_params

    cfg, run, _ = predicted
    state, _ = build_flow_training(cfg, sharding.make_mesh(jax.local_devices()))

    def refuse(*a, **k):
        raise AssertionError("load_params built an optimiser / train step")

    monkeypatch.setattr(fl, "make_optimizer", refuse)
    monkeypatch.setattr(fl, "build_flow_training", refuse)
    loaded = load_params(run)
    assert loaded.step == 3 and loaded.norm is None and loaded.config == cfg
    want = state.ema_params if cfg.flow_train.ema else state.params
    jax.tree.map(np.testing.assert_array_equal, loaded.params, want)
    with pytest.raises(FileNotFoundError, match="not a flow run directory"):
        load_params(run / "nowhere", kind="flow")


def test_flows_of_another_run_under_the_same_id_are_recomputed_not_reused(predicted, tmp_path,
                                                                           capsys):
    """A second SFCr run in a directory of the same name, at the same step, has the same flow id:
    its flows replace the first run's (the params digest differs); the same run again keeps
    them (an interrupted call resumes)."""
    import shutil

    from sfcrp_jax.config import replace as config_replace
    from sfcrp_jax.predict_flows import DIGEST, params_digest, predict_flows

    cfg, run, store = predicted
    store2 = tmp_path / "store"
    shutil.copytree(store, store2)
    reader = DatasetReader(store2)
    info = next(e for e in reader.episodes if e.embodiment == "robot")
    before = reader.load_derived(info, "sfcr_run.step3")
    _, params, _ = load_flow_model(run)
    np.testing.assert_array_equal(before[DIGEST], params_digest(params))

    assert predict_flows(run, store2, batch_size=4, progress=False) == "sfcr_run.step3"
    again = DatasetReader(store2).load_derived(info, "sfcr_run.step3")
    np.testing.assert_array_equal(again["flow"], before["flow"])
    assert "recomputed" not in capsys.readouterr().err

    other = tmp_path / "elsewhere" / "sfcr_run"  # same name, same step, other seed
    cfg2 = config_replace(cfg, **{"flow_train.seed": cfg.flow_train.seed + 1})
    state, _ = build_flow_training(cfg2, sharding.make_mesh(jax.local_devices()))
    save_config(cfg2, other)
    ckpt = Checkpointer(other / "checkpoints", 1, async_save=False)
    ckpt.save(3, state, {"note": "untrained, other seed"})
    ckpt.close()
    assert predict_flows(other, store2, batch_size=4, progress=False) == "sfcr_run.step3"
    assert "recomputed" in capsys.readouterr().err
    after = DatasetReader(store2).load_derived(info, "sfcr_run.step3")
    _, params2, _ = load_flow_model(other)
    np.testing.assert_array_equal(after[DIGEST], params_digest(params2))
    assert not np.allclose(after["flow"], before["flow"])
