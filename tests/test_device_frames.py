"""Device-resident frame table: batches of frame rows gathered on device equal the plain-path
batches bit for bit, training on them is identical, resume is exact, and bad settings fail
with errors naming the setting."""
from dataclasses import replace

import jax
import numpy as np
import pytest

from sfcrp_jax.config import ConfigError, DataConfig, FCrPConfig, QueryConfig, load_config
from sfcrp_jax.data.frame_table import plan_frame_table, read_frame_table
from sfcrp_jax.data.loader import flow_loader, frame_layout, policy_loader
from sfcrp_jax.data.store import DatasetReader, DatasetWriter
from sfcrp_jax.data.synthetic import synthetic_episode
from sfcrp_jax.train import sharding
from sfcrp_jax.train.device_frames import ROWS_KEY, gather_frames, put_frames

CFG = DataConfig(n_points=64, horizon=6, frame_stride=2, n_queries=16, batch_size=8,
                 heldout_robot_episodes=0, read_threads=2, device_frames="on",
                 device_frames_read_frames=5)
FCFG = FCrPConfig(horizon=10, max_offset=5)
QCFG = QueryConfig(max_queries=24, box_half_extent=0.06)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("device_frames") / "ds"
    with DatasetWriter(path) as w:
        w.append(synthetic_episode(rng, 14, 64, 32, "robot"))
        w.append(synthetic_episode(rng, 11, 48, 24, "human", setting=1))  # N < n_points: padded
        w.append(synthetic_episode(rng, 12, 40, 24, "robot", setting=2))  # padded robot
    return DatasetReader(path)


@pytest.fixture(scope="module")
def mesh():
    return sharding.make_mesh(jax.local_devices()[:1])


_gather = jax.jit(gather_frames)


def _on_device(batch, frames):
    return jax.device_get(_gather({k: np.asarray(v) for k, v in batch.items()}, frames))


def _assert_same(plain, gathered):
    assert plain.keys() == gathered.keys()
    for k in plain:
        a, b = np.asarray(plain[k]), np.asarray(gathered[k])
        assert a.dtype == b.dtype and a.shape == b.shape, k
        np.testing.assert_array_equal(a, b, err_msg=k)


def _loaders(kind, store, **kw):
    layout = frame_layout(store, CFG, kind, **({"flow_key": ""} if kind == "policy" else {}))
    if kind == "flow":
        make = lambda layout: flow_loader(store, CFG, shard=(0, 1), layout=layout, **kw)  # noqa
    else:
        make = lambda layout: policy_loader(store, CFG, FCFG, QCFG, flow_key="",  # noqa: E731
                                            shard=(0, 1), layout=layout, **kw)
    return layout, make


@pytest.mark.parametrize("kind", ["policy", "flow"])
def test_gathered_batches_equal_the_plain_path(store, mesh, kind):
    layout, make = _loaders(kind, store)
    table = read_frame_table(store, layout, CFG.device_frames_read_frames)
    frames = put_frames(table, mesh)
    plain, dev = iter(make(None)), iter(make(layout))
    for _ in range(3):
        p, d = next(plain), next(dev)
        assert "points" not in d and d[ROWS_KEY].dtype == np.int32
        assert d[ROWS_KEY].shape == ((8, 3) if kind == "policy" else (8,))
        _assert_same(p, _on_device(d, frames))
    # the table holds every frame of the used episodes, zero padded like the loader pads
    used = np.flatnonzero(layout.offsets >= 0).tolist()
    assert used == ([0, 2] if kind == "policy" else [0, 1, 2])
    ep = store.info(2)
    rows = layout.rows(ep, np.arange(ep.n_frames))
    np.testing.assert_array_equal(table.points[rows][:, :40], store.read(2, "points"))
    assert not table.points[rows][:, 40:].any() and not table.points_mask[rows][:, 40:].any()


def test_resume_and_workers_match(store):
    layout, make = _loaders("policy", store)
    ref = [next(it) for it in [iter(make(layout))] for _ in range(5)]
    it = iter(make(layout))
    for _ in range(2):
        next(it)
    state = it.get_state()
    resumed = iter(make(layout))
    resumed.set_state(state)
    for want in ref[2:]:
        _assert_same(want, next(resumed))
    _, make_w = _loaders("policy", store, num_workers=1)
    worker = iter(make_w(layout))
    try:
        for want in ref[:2]:  # the layout travels to the worker process
            _assert_same(want, next(worker))
    finally:
        worker.close()


def test_settings_fail_clearly(store):
    eps = list(store.episodes)
    with pytest.raises(ConfigError, match=r"MiB, over data.device_frames_max_mib=0"):
        plan_frame_table(store, eps, replace(CFG, device_frames_max_mib=0))
    assert plan_frame_table(store, eps, replace(CFG, device_frames="auto",
                                                device_frames_max_mib=0)) is None
    assert plan_frame_table(store, eps, replace(CFG, device_frames="off")) is None
    with pytest.raises(ConfigError, match=r"data.n_points=32 points; episode .* has 64"):
        plan_frame_table(store, eps, replace(CFG, n_points=32))
    assert plan_frame_table(store, eps, replace(CFG, n_points=32, device_frames="auto")) is None
    with pytest.raises(ConfigError, match="data.device_frames must be one of auto|on|off"):
        plan_frame_table(store, eps, replace(CFG, device_frames="yes"))
    layout = frame_layout(store, CFG, "policy", flow_key="")
    with pytest.raises(ValueError, match=r"episodes \[1\] are not in the device frame table"):
        flow_loader(store, CFG, shard=(0, 1), layout=layout)


def test_training_on_frame_rows_is_identical(store, mesh):
    """The shared jitted step with the table as an argument (here SFCr's, the cheapest to
    compile; FCrP's goes through the same ``jit_step_with_frames``, end to end in
    test_policy_train) gives the plain path's losses and parameters exactly."""
    from sfcrp_jax.flow_loss import build_flow_training, frame_groups
    from sfcrp_jax.nn.sfcr import group_indices

    cfg = load_config("default", [
        "sfcr.n_groups=8", "sfcr.group_size=8", "sfcr.pointnet_dims=[8,16]", "sfcr.d_model=16",
        "sfcr.n_heads=2", "sfcr.n_layers=1", "sfcr.mlp_ratio=2", "sfcr.horizon=6",
        "sfcr.n_tasks=2", "data.n_points=64", "data.horizon=6", "data.n_queries=8",
        "data.batch_size=8", "data.heldout_robot_episodes=0"])
    layout = frame_layout(store, cfg.data, "flow")
    assert layout is not None  # "auto": the table is tiny
    frames = put_frames(read_frame_table(store, layout, 4), mesh)
    # sfcr.precompute_groups: FPS + kNN once per table frame, the same indices as in the step
    grouped = frames._replace(groups=frame_groups(frames, cfg.sfcr, chunk=4))
    direct = jax.vmap(lambda p, m: group_indices(p, m, cfg.sfcr))(frames.points,
                                                                 frames.points_mask)
    jax.tree.map(np.testing.assert_array_equal, grouped.groups, direct)
    runs = []
    for lay, table in ((None, None), (layout, frames), (layout, grouped)):
        batches = iter(flow_loader(store, cfg.data, shard=(0, 1), layout=lay))
        state, step = build_flow_training(cfg, mesh, table)
        state = sharding.replicate(state, mesh)
        losses = []
        for _ in range(3):
            state, metrics = step(state, sharding.shard_batch(next(batches), mesh))
            losses.append(float(metrics["loss"]))
        runs.append((losses, jax.device_get(state.params)))
    assert runs[0][0] == runs[1][0] and len(set(runs[0][0])) == 3
    jax.tree.map(np.testing.assert_array_equal, runs[0][1], runs[1][1])
    np.testing.assert_allclose(runs[2][0], runs[0][0], rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                 runs[2][1], runs[0][1])
