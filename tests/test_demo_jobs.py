"""gen-demos continues an interrupted job: only the missing episodes, no duplicates. A fake
generator (deterministic successes and episodes from the rollout keys) stands in for MJX, so
only the job bookkeeping runs."""
from typing import NamedTuple
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from sfcrp_jax.config import load_config
from sfcrp_jax.data import store as store_mod
from sfcrp_jax.data.store import DatasetReader
from sfcrp_jax.data.synthetic import synthetic_episode
from sfcrp_jax.sim import demos


class Frames(NamedTuple):
    success: np.ndarray  # (B, T)
    seed: np.ndarray  # (B, T)


class FakeGenerator:
    def __init__(self, cfg, task, embodiment, env=None):
        self.embodiment = embodiment

    def rollouts(self, keys, settings):
        bits = np.asarray(jax.random.key_data(keys) if jax.dtypes.issubdtype(
            keys.dtype, jax.dtypes.prng_key) else keys)[:, -1].astype(np.int64)
        ok = bits % 3 != 0  # about a third fail
        return None, Frames(np.repeat(ok[:, None], 4, 1), np.repeat(bits[:, None], 4, 1)), \
            SimpleNamespace(duration=np.zeros(len(bits)))

    def demo_length(self, duration):
        return np.full(np.shape(duration), 4)

    def episodes(self, keys, frames, lengths, settings, rows):
        return [synthetic_episode(np.random.default_rng(int(frames.seed[i, 0])), 4, 8, 4,
                                  self.embodiment, setting=int(settings[i])) for i in rows]


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(demos, "DemoGenerator", FakeGenerator)


CFG = load_config(None, ["sim.batch_size=3"])
JOBS = [demos.make_job("pick_bowl", "robot", "0-1", 4), demos.make_job("pick_bowl", "human",
                                                                     "0", 3)]


def _die_after_appends(monkeypatch, n):
    """DatasetWriter.append raises KeyboardInterrupt (a kill) once ``n`` episodes are in;
    returns the function that puts the real append back."""
    real, seen = store_mod.DatasetWriter.append, []

    def killed(self, ep):
        if len(seen) == n:
            raise KeyboardInterrupt
        seen.append(1)
        return real(self, ep)

    monkeypatch.setattr(store_mod.DatasetWriter, "append", killed)
    return lambda: monkeypatch.setattr(store_mod.DatasetWriter, "append", real)


def _points(path):
    r = DatasetReader(path)
    return [(e.embodiment, e.setting, r.read(e, "points").tobytes()) for e in r.episodes]


def test_rerun_after_interruption_writes_only_the_missing_episodes(fake, tmp_path, monkeypatch):
    straight = demos.generate(CFG, JOBS, str(tmp_path / "a"), progress=False)
    assert all(s["complete"] for s in straight)
    want = _points(tmp_path / "a")
    assert len(want) == 11 and len(set(w[2] for w in want)) == 11

    restore = _die_after_appends(monkeypatch, 5)
    with pytest.raises(KeyboardInterrupt):
        demos.generate(CFG, JOBS, str(tmp_path / "b"), progress=False)
    restore()
    assert len(DatasetReader(tmp_path / "b")) == 5
    again = demos.generate(CFG, JOBS, str(tmp_path / "b"), progress=False)
    assert _points(tmp_path / "b") == want  # as if never interrupted: no duplicates
    assert [s["settings"] for s in again] == [s["settings"] for s in straight]
    done = demos.generate(CFG, JOBS, str(tmp_path / "b"), progress=False)  # nothing left to do
    assert all(s["complete"] and s["already_stored"] for s in done)
    assert _points(tmp_path / "b") == want
    # another job (here: another seed) is not mistaken for this one
    other = load_config(None, ["sim.batch_size=3", "sim.seed=1"])
    demos.generate(other, JOBS[:1], str(tmp_path / "b"), progress=False)
    assert len(DatasetReader(tmp_path / "b")) == 11 + 8


def test_main_demos_stage_continues_and_refuses_other_jobs(fake, tmp_path, monkeypatch):
    from sfcrp_jax.main_job import _stage_demos

    cfg = load_config(None, ["sim.batch_size=3", "sim.demo_jobs=[pick_bowl:robot:0-1:4]"])
    demos.generate(cfg, demos.jobs_from_config(cfg)[:1], str(tmp_path / "a"), progress=False)
    restore = _die_after_appends(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        _stage_demos(cfg, tmp_path / "run")
    restore()
    assert _points(_stage_demos(cfg, tmp_path / "run")) == _points(tmp_path / "a")
    assert (tmp_path / "run" / "demos.done.json").exists()
    with store_mod.DatasetWriter(tmp_path / "run2" / "demos") as w:
        w.append(synthetic_episode(np.random.default_rng(0), 4, 8, 4))
    with pytest.raises(SystemExit, match="1 episodes of other demonstration jobs"):
        _stage_demos(cfg, tmp_path / "run2")


def test_fingerprint_names_what_the_episodes_depend_on():
    job = JOBS[0]
    fp = demos.job_fingerprint(CFG, job)
    more_jobs = load_config(None, ["sim.batch_size=3", "sim.demo_jobs=[pick_bowl:human:0:1]"])
    assert np.array_equal(demos.job_fingerprint(more_jobs, job), fp)  # the job list: no
    for change in ("sim.seed=1", "sim.n_tracks=7", "data.n_points=99", "sim.camera.width=9"):
        assert not np.array_equal(demos.job_fingerprint(
            load_config(None, ["sim.batch_size=3", change]), job), fp), change
    assert not np.array_equal(demos.job_fingerprint(CFG, JOBS[1]), fp)


def test_test_split_jobs_are_held_out_and_draw_their_own_initial_states(fake, tmp_path):
    from sfcrp_jax.config import ConfigError
    from sfcrp_jax.data.selection import select_episodes

    job = demos.parse_job("pick_bowl:robot:4-6:2:test")
    assert (job.settings, job.counts, job.split) == ((4, 5, 6), (2, 2, 2), "test")
    assert demos.parse_job("pick_bowl:robot:0:1").split == "train"
    with pytest.raises(ConfigError, match="split 'val'"):
        demos.parse_job("pick_bowl:robot:0:1:val")
    train = demos.make_job("pick_bowl", "robot", "4-6", 2)
    assert not np.array_equal(np.asarray(demos._job_key(CFG, job)),
                              np.asarray(demos._job_key(CFG, train)))
    stats = demos.generate(CFG, [JOBS[0], job], str(tmp_path / "s"), progress=False)
    assert [s["split"] for s in stats] == ["train", "test"] and all(s["complete"] for s in stats)
    reader = DatasetReader(tmp_path / "s")
    split = select_episodes(reader, load_config(None, ["data.heldout_robot_episodes=0"]).data)
    assert sorted(e.setting for e in split.heldout) == [4, 4, 5, 5, 6, 6]
    assert {e.split for e in split.heldout} == {"test"} and len(split.train) == 8
    held = {r.read(e, "points").tobytes() for r in [reader] for e in split.heldout}
    assert not held & {reader.read(e, "points").tobytes() for e in split.train}


def test_held_out_test_demos_do_not_make_a_setting_seen():
    from sfcrp_jax.eval_cli import seen_settings

    ep = lambda s, split: SimpleNamespace(task_name="pick_bowl", setting=s, split=split)  # noqa: E731
    episodes = [ep(0, "train"), ep(1, "train"), ep(4, "test"), ep(1, "test")]
    assert seen_settings(load_config(None), "pick_bowl", episodes) == (0, 1)


def test_jobs_of_a_task_and_embodiment_share_one_generator_and_batch(fake, monkeypatch,
                                                                      tmp_path):
    """A held-out job reuses its training job's generator (its compiled rollouts and
    observation) and rolls out the same batch shape; other embodiments get their own."""
    built, shapes = [], []

    class Counting(FakeGenerator):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            built.append(self.embodiment)

        def rollouts(self, keys, settings):
            shapes.append((self.embodiment, len(settings)))
            return super().rollouts(keys, settings)

    monkeypatch.setattr(demos, "DemoGenerator", Counting)
    cfg = load_config(None, ["sim.batch_size=8"])
    test = demos.parse_job("pick_bowl:robot:4-6:1:test")  # 3 episodes
    stats = demos.generate(cfg, [JOBS[0], JOBS[1], test], str(tmp_path / "g"), progress=False)
    assert all(s["complete"] for s in stats)
    assert built == ["robot", "human"]
    # robot jobs: 8 and 3 episodes -> batch min(8, 8) for both; human: 3 episodes -> 3
    assert {b for e, b in shapes if e == "robot"} == {8}
    assert {b for e, b in shapes if e == "human"} == {3}
    assert all(s["seconds"]["rollout_calls"] >= 1 for s in stats)
