"""Generic training machinery on the tiny SFCr: exact resume, NaN guard, checkpoints, metrics."""
import json

import jax
import numpy as np
import optax
import pytest

from sfcrp_jax import flow_train as ft
from sfcrp_jax.config import OptimConfig, load_config
from sfcrp_jax.train.checkpoint import Checkpointer
from sfcrp_jax.train.ema import ema_decay, ema_update
from sfcrp_jax.train.loop import NonFiniteLossError, run_training
from sfcrp_jax.train.metrics import read_metrics
from sfcrp_jax.train.optim import lr_schedule
from sfcrp_jax.train.sharding import make_mesh

TINY = ["sfcr.n_groups=8", "sfcr.group_size=8", "sfcr.pointnet_dims=[16,32]", "sfcr.d_model=32",
        "sfcr.n_heads=4", "sfcr.n_layers=1", "sfcr.mlp_ratio=2", "sfcr.horizon=3", "data.horizon=3",
        "data.n_points=64", "data.n_queries=8", "data.batch_size=4", "sfcr.n_tasks=2",
        "flow_train.steps=6", "flow_train.log_every=1", "flow_train.ckpt_every=3",
        "flow_train.eval_every=1000", "flow_train.keep_checkpoints=5", "flow_train.progress=false",
        "flow_train.optim.warmup_steps=2", "flow_train.optim.lr=1e-3"]


class StopAfter:
    """A data iterator that dies after ``n`` batches, as a preempted job would."""

    def __init__(self, it, n):
        self.it, self.n = it, n

    def __next__(self):
        if self.n == 0:
            raise KeyboardInterrupt("preempted")
        self.n -= 1
        return next(self.it)

    def get_state(self):
        return self.it.get_state()

    def set_state(self, s):
        self.it.set_state(s)


class PoisonAt(StopAfter):
    """Yields NaN targets in batch number ``n`` (1-based)."""

    def __next__(self):
        self.n -= 1
        b = next(self.it)
        if self.n == 0:
            b = dict(b, targets=np.full_like(b["targets"], np.nan))
        return b


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(None, TINY)
    scenes = ft.synthetic_flow_scenes(12, 64, 3, 2, seed=1)
    samples = ft.training_samples(scenes, 8, 0.01, seed=0)
    mesh = make_mesh()
    state, step = ft.build_flow_training(cfg, mesh)
    return cfg, samples, mesh, state, step


def run(setup, workdir, batches, resume=False):
    cfg, _, mesh, state, step = setup
    return run_training(cfg=cfg.flow_train, workdir=workdir, state=state, step_fn=step,
                        batches=batches, mesh=mesh, resume=resume, config=cfg)


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


def test_interrupted_and_resumed_run_matches_straight_run(setup, tmp_path):
    cfg, samples, *_ = setup
    straight = run(setup, tmp_path / "a", ft.grain_batches(samples, 4, seed=3))
    with pytest.raises(KeyboardInterrupt):
        run(setup, tmp_path / "b", StopAfter(ft.grain_batches(samples, 4, seed=3), 4))
    assert Checkpointer(tmp_path / "b" / "checkpoints", 5).latest_step() == 3
    resumed = run(setup, tmp_path / "b", ft.grain_batches(samples, 4, seed=3), resume=True)
    assert int(resumed.step) == int(straight.step) == 6
    for a, b in zip(leaves(straight), leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    # the run moved away from its initialisation, so equality is not trivial
    assert any(not np.array_equal(a, b) for a, b in zip(leaves(setup[3].params),
                                                         leaves(straight.params)))
    recs = read_metrics(tmp_path / "b")
    assert [r["step"] for r in recs if r["split"] == "train"] == [1, 2, 3, 4, 5, 6]
    assert (tmp_path / "b" / "config.yaml").exists()
    assert list((tmp_path / "b" / "tb").iterdir())
    assert all(np.isfinite(r["loss"]) and r["steps_per_s"] > 0 for r in recs)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(setup, tmp_path):
    cfg, samples, mesh, state, _ = setup
    with pytest.raises(NonFiniteLossError, match=r"step 5 .*Last good checkpoint: step 3"):
        run(setup, tmp_path, PoisonAt(ft.grain_batches(samples, 4, seed=0), 5))
    ck = Checkpointer(tmp_path / "checkpoints", 5)
    assert ck.all_steps() == [3]
    restored, data_state = ck.restore(state)
    assert int(restored.step) == 3 and data_state == {"next_index": 3}
    assert all(np.all(np.isfinite(x)) for x in leaves(restored))


def test_keeps_only_last_k_checkpoints(setup, tmp_path):
    cfg, samples, mesh, state, step = setup
    tc = cfg.flow_train.__class__(**{**cfg.flow_train.__dict__, "ckpt_every": 2,
                                     "keep_checkpoints": 2})
    run_training(cfg=tc, workdir=tmp_path, state=state, step_fn=step, mesh=mesh,
                 batches=ft.grain_batches(samples, 4, seed=0))
    assert Checkpointer(tmp_path / "checkpoints", 2).all_steps() == [4, 6]
    assert not list((tmp_path / "checkpoints").glob("*tmp*"))


def test_lr_schedule_warmup_then_cosine():
    cfg = OptimConfig(lr=1e-3, warmup_steps=10)
    s = lr_schedule(cfg, 110)
    np.testing.assert_allclose([s(0), s(5), s(10), s(60), s(110)],
                               [0.0, 5e-4, 1e-3, 5e-4, 0.0], atol=1e-9)


def test_ema_decay_and_update_match_reference():
    steps = np.array([0, 1, 10, 10**6])
    ref = np.minimum(1 - (1 + steps.astype(float)) ** -0.75, 0.9999)
    ref[0] = 0.0
    np.testing.assert_allclose(ema_decay(steps, 0.75, 0.9999), ref, rtol=1e-6)
    out = ema_update({"w": np.ones(3)}, {"w": np.zeros(3)}, 0.9)
    np.testing.assert_allclose(out["w"], 0.9)


def test_train_step_guard_leaves_state_unchanged_on_nan(setup):
    cfg, samples, mesh, state, step = setup
    from sfcrp_jax.train.sharding import replicate, shard_batch

    batch = {k: np.stack([s[k] for s in samples[:4]]) for k in samples[0]}
    batch["query_points"][0, 0, 0] = np.inf
    batch["query_mask"][0, 0] = True
    before = leaves(state)
    new, m = step(replicate(state, mesh), shard_batch(batch, mesh))
    assert not bool(m["finite"])
    for a, b in zip(before, leaves(new)):
        np.testing.assert_array_equal(a, b)
