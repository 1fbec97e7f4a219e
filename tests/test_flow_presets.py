"""The SFCr data-setting presets select the episodes the paper's settings describe."""
import numpy as np
import pytest

from sfcrp_jax.config import load_config
from sfcrp_jax.data.selection import select_episodes
from sfcrp_jax.data.store import DatasetReader, DatasetWriter
from sfcrp_jax.data.synthetic import synthetic_episode


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Pick Bowl: 3 robot demos on each of settings 0-3, 4 human videos on each of 0-5."""
    path = tmp_path_factory.mktemp("presets") / "store"
    rng = np.random.default_rng(0)
    with DatasetWriter(path) as w:
        for emb, settings, n in (("robot", range(4), 3), ("human", range(6), 4)):
            for s in settings:
                for _ in range(n):
                    w.append(synthetic_episode(rng, n_frames=4, n_points=8, n_tracks=4,
                                               embodiment=emb, setting=s))
    return DatasetReader(path)


def split(store, preset, *overrides):
    sel = select_episodes(store, load_config(preset, overrides).data)
    count = lambda eps, emb: sum(e.embodiment == emb for e in eps)  # noqa: E731
    return sel, count(sel.train, "robot"), count(sel.train, "human")


def test_data_settings(store):
    held = load_config("flow_r10_h30").data.heldout_robot_episodes
    _, r, h = split(store, "flow_r10_h30")
    assert (r, h) == (12 - held, 24)
    assert split(store, "flow_r10_h0")[1:] == (12 - held, 0)
    # Pick Bowl settings count as tasks: 1 robot demo on each of #0-#3, up to 9 (here all 4)
    # human videos on each of #0-#5
    assert split(store, "flow_r1_h9")[1:] == (4, 24)
    assert split(store, "flow_r1_h30")[1:] == (4, 24)
    assert split(store, "flow_r1_h9", "data.max_human_episodes=2")[1:] == (4, 12)
    # counted per task name instead: 1 robot demo and 9 human videos in all
    assert split(store, "flow_r1_h9", "data.setting_tasks=[]")[1:] == (1, 9)
    sel, r, h = split(store, "flow_r0_h30")
    assert (r, h) == (0, 24) and len(sel.heldout) == held


@pytest.mark.parametrize("fold", range(4))
def test_four_fold_holds_out_one_pick_bowl_setting(store, fold):
    sel, r, h = split(store, f"flow_fold{fold}")
    assert {e.setting for e in sel.heldout} == {fold} and len(sel.heldout) == 3
    assert r == 9 and fold in {e.setting for e in sel.train if e.embodiment == "human"}


def test_without_segmentation_presets():
    for preset in ("flow_wo_sg", "flow_r0_h30_wo_sg"):
        s = load_config(preset).sfcr
        assert not s.seg_recolour and s.group_drop_p == 0.0
    assert load_config("flow_r0_h30_wo_sg").data.max_robot_episodes == 0
    assert load_config("flow_r10_h30").sfcr.seg_recolour


def test_tiny_preset_is_consistent():
    from sfcrp_jax.flow_loss import check_flow_config

    check_flow_config(load_config("flow_tiny"))
