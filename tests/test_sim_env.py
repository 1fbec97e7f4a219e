"""MJX env + scripted experts on Pick Bowl: success rates, a real failure, determinism,
batched vs single-env agreement. One compiled batched rollout per embodiment, shared."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax.config import load_config, replace
from sfcrp_jax.sim.env import Env
from sfcrp_jax.sim.tasks.pick_bowl import BOWLS, PLATFORM_HALF, PLATFORM_POS
from sim_helpers import Run

# batched rollouts that run longer than they compile: XLA's default CPU optimisation
pytestmark = pytest.mark.xla_optimized

# these seeds' plans end by 8.5 s (asserted): 90 steps hold them + the end margin, the task's
# own 100 (sim.pick_bowl.episode_time) would only add run time; gen-demos below has the same
# override
STEPS = ["sim.episode_steps=90"]
CFG = load_config(None, STEPS).sim
N_PER_SETTING = 16
N_SETTINGS = 7
TOO_HIGH = 0.06  # m: fingers close above the rim


def _run(embodiment: str, seed: int, n_bad: int) -> Run:
    env = Env(CFG, task="pick_bowl", embodiment=embodiment)
    settings = np.concatenate([np.repeat(np.arange(N_SETTINGS), N_PER_SETTING),
                               np.arange(n_bad) % N_SETTINGS]).astype(np.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(settings))
    states, plans = env.batched_expert_start()(keys, settings)
    if n_bad:  # the same physics, an expert whose grasp waypoint is too high
        bad_cfg = replace(CFG, **{f"{embodiment}_expert.grasp_height_offset": TOO_HIGH})
        bad_env = Env(bad_cfg, task="pick_bowl", embodiment=embodiment)
        _, bad = bad_env.batched_expert_start()(keys[-n_bad:], settings[-n_bad:])
        plans = jax.tree.map(lambda a, b: a.at[-n_bad:].set(b), plans, bad)
    n_steps = int(np.ceil(float(jnp.max(plans.duration)) / env.dt)) + CFG.end_margin
    assert n_steps <= CFG.episode_steps
    if embodiment == "robot":  # the compiled rollout gen-demos uses (same Env, n_steps, batch)
        n_steps = CFG.episode_steps
    final, frames = env.batched_plan_rollout(n_steps)(states, plans)
    return Run(env, settings, states, final, frames, plans, len(settings) - n_bad)


@pytest.fixture(scope="module")
def robot():
    return _run("robot", seed=0, n_bad=N_SETTINGS)


@pytest.fixture(scope="module")
def human():
    return _run("human", seed=1, n_bad=0)


def _rates(r: Run, flag):
    flag = np.asarray(flag)[: r.n_good]
    s = r.settings[: r.n_good]
    return {int(k): float(flag[s == k].mean()) for k in np.unique(s)}


def test_robot_expert_succeeds(robot):
    rates = _rates(robot, robot.final.success)
    assert min(rates.values()) >= 0.95, rates
    assert min(_rates(robot, robot.final.lifted).values()) >= 0.95
    # success = the bowl rests on the platform, its own instance (#6: the tall bowl)
    ids = robot.env.ids
    inst = np.where(robot.settings == 6, 1, 0)
    body = np.asarray(ids.bowl_body)[inst]
    pos = np.asarray(robot.final.data.xpos)[np.arange(len(body)), body]
    ok = np.asarray(robot.final.success)
    assert np.all(np.abs(pos[ok, :2] - PLATFORM_POS) < PLATFORM_HALF[:2])
    parked = np.asarray(robot.final.data.xpos)[np.arange(len(body)), np.asarray(ids.bowl_body)[1 - inst]]
    assert np.all(parked[:, 0] > 2.0)  # the unused bowl never moved into the workspace


def test_closing_too_high_does_not_lift(robot):
    bad = slice(robot.n_good, None)
    assert not np.any(np.asarray(robot.final.lifted)[bad])
    assert not np.any(np.asarray(robot.final.success)[bad])
    # nothing but physics differs: the bowl stays where it was reset
    ids = robot.env.ids
    b = np.asarray(ids.bowl_body)[np.where(robot.settings[bad] == 6, 1, 0)]
    start = np.asarray(robot.states.data.xpos)[bad][np.arange(len(b)), b]
    end = np.asarray(robot.final.data.xpos)[bad][np.arange(len(b)), b]
    np.testing.assert_allclose(end, start, atol=0.01)


def test_human_expert_succeeds(human):
    rates = _rates(human, human.final.success)
    assert min(rates.values()) >= 0.90, rates


def test_human_is_faster_than_robot(robot, human):
    r = np.asarray(robot.plans.duration)[: robot.n_good].mean()
    h = np.asarray(human.plans.duration).mean()
    assert h < 0.9 * r
    for run in (robot, human):  # demos of ~5-12 s at 10 Hz
        frames = np.asarray(run.plans.duration)[: run.n_good] / run.env.dt + CFG.end_margin
        assert frames.min() > 40 and frames.max() < 120, (frames.min(), frames.max())


def test_proprio_is_gripper_and_fingertips(robot):
    env, f = robot.env, robot.frames
    p = np.asarray(f.proprio)  # (B, T, 3, 3)
    # fingers slide along y only: the tips share the centre's x and z
    np.testing.assert_allclose(p[..., 1:, [0, 2]], p[..., :1, [0, 2]].repeat(2, -2), atol=1e-5)
    gap = p[..., 1, 1] - p[..., 2, 1]  # jaw opening along y
    assert gap.max() > 2 * env.embodiment.open_q - 0.005
    # closed on a bowl: the jaw holds the bowl's outer width (contact, no interpenetration)
    closed = np.asarray(f.action)[..., 3] > 0.5
    lifted = closed & np.asarray(f.lifted)
    half = np.where(robot.settings == 6, BOWLS[1].half_width, BOWLS[0].half_width)
    width = (2 * half)[:, None].repeat(gap.shape[1], 1)
    assert np.all(np.abs(gap[lifted] - width[lifted]) < 0.006)
    # the effector follows its targets (real dynamics, small lag): reached one step later
    err = np.linalg.norm(p[:, 1:, 0, :] - np.asarray(f.action)[:, :-1, :3], axis=-1)
    assert np.median(err) < 0.005


def test_reset_is_deterministic_and_randomised(robot):
    env = robot.env
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    reset = jax.jit(jax.vmap(env.reset))
    a, b = reset(keys, jnp.zeros(3, jnp.int32)), reset(keys, jnp.zeros(3, jnp.int32))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    bowl = np.asarray(a.data.xpos)[:, env.ids.bowl_body[0]]
    assert np.all(np.abs(bowl[:, :2] - [0.45, 0.10]) <= CFG.randomisation + 1e-6)
    assert np.ptp(bowl[:, 0]) > 0.0


def test_single_env_steps_match_batch_and_repeat(robot):
    env, i, n = robot.env, 3, 25  # through the grasp of env 3
    step = jax.jit(env.step)
    s0 = jax.tree.map(lambda x: x[i], robot.states)
    actions = robot.frames.action[i, :n]

    def go():
        s = s0
        for t in range(n):
            s = step(s, actions[t])
        return s

    s, again = go(), go()
    for x, y in zip(jax.tree.leaves(s), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_allclose(s.data.xpos, robot.frames.xpos[i, n], atol=1e-4)
    np.testing.assert_allclose(s.proprio, robot.frames.proprio[i, n], atol=1e-4)


def test_gen_demos_keeps_successes_into_store(robot, tmp_path):
    from sfcrp_jax.data.store import DatasetReader, DatasetWriter
    from sfcrp_jax.sim.demos import DemoGenerator, JobProgress, keep_successes, make_job

    # the fixture's batch is exactly what gen-demos rolls out (same compiled function)
    cfg = load_config(None, STEPS)
    gen = DemoGenerator(cfg, "pick_bowl", "robot", env=robot.env)
    job = make_job("pick_bowl", "robot", "0,6", 1)
    progress = JobProgress.start(job, cfg.sim.max_attempts)
    keys = jax.random.split(jax.random.PRNGKey(0), len(robot.settings))
    pick = np.flatnonzero(np.isin(robot.settings, (0, 6)))
    pick = np.concatenate([pick[robot.n_good > pick], pick[robot.n_good <= pick]])  # + failures
    sub = lambda x: jax.tree.map(lambda a: a[pick], x)  # noqa: E731
    lengths = gen.demo_length(np.asarray(robot.plans.duration)[pick])
    assert len(set(lengths.tolist())) > 1  # several length buckets ...
    with DatasetWriter(tmp_path / "demos") as w:
        n = keep_successes(gen, w, progress, keys[pick], robot.settings[pick].tolist(),
                           sub(robot.frames), sub(robot.plans))
    assert gen.observe_batch._cache_size() == 1  # ... one compiled observation
    stats = progress.summary(job)
    assert n == 2 and stats["complete"] and stats["settings"]["0"]["rollouts"] == 17
    assert stats["settings"]["0"]["success_rate"] == pytest.approx(16 / 17)  # 1 closes too high
    r = DatasetReader(tmp_path / "demos")
    assert sorted(e.setting for e in r.episodes) == [0, 6]
    ep = r.load(0)
    t = int(gen.demo_length(np.asarray(robot.plans.duration)[pick[0]]))
    assert t % cfg.sim.length_bucket == 0 and 50 <= t <= gen.episode_steps == cfg.sim.episode_steps
    assert ep.points.shape == (t, cfg.data.n_points, 7) and ep.action.shape == (t, 4)
    assert ep.proprio.shape == (t, 3, 3) and ep.fps == pytest.approx(1.0 / robot.env.dt)
    assert ep.tracks.shape == (CFG.n_tracks, t, 3)
    np.testing.assert_allclose(ep.action, robot.frames.action[pick[0], :t])
    seg = ep.points[..., 6][ep.points_mask]
    assert 0 < seg.mean() < 0.5  # the gripper is seen and flagged, the scene dominates
    # tracks on the bowl travel with it to the platform; the static scene stays put
    moved = np.linalg.norm(ep.tracks[:, -1] - ep.tracks[:, 0], axis=-1)
    assert moved.max() > 0.2 and np.median(moved) < 0.01
    # actions are the expert's targets: the gripper closes once and opens once
    cmd = ep.action[:, 3] > 0.5
    assert np.count_nonzero(np.diff(cmd.astype(int))) == 2


def test_observe_batch_cuts_each_episode_to_its_length(robot):
    from sfcrp_jax.sim import tracks
    from sfcrp_jax.sim.demos import DemoGenerator

    small = ["sim.camera.width=16", "sim.camera.height=12", "data.n_points=64", "sim.n_tracks=10"]
    cfg = load_config(None, STEPS + small)
    gen = DemoGenerator(cfg, "pick_bowl", "robot", env=robot.env)
    rows, lengths = [0, 20, 40], [3, 25, 90]  # fewer frames than query frames .. all of them
    frames = jax.tree.map(lambda x: x[np.asarray(rows)], robot.frames)
    settings = robot.settings[rows].tolist()
    keys = jax.random.split(jax.random.PRNGKey(3), len(rows))
    order = [2, 0, 1]
    batch = gen.episodes(keys, frames, lengths, settings, order)
    nq = cfg.sim.camera.n_query_frames
    for i, ep in zip(order, batch):
        n = lengths[i]
        assert ep.points.shape == (n, 64, 7) and ep.points_mask.shape == (n, 64)
        assert ep.tracks.shape == (10, n, 3) and ep.track_visible.shape == (10, n)
        assert ep.proprio.shape == (n, 3, 3) and ep.extras["first_stage"].shape == (n,)
        assert ep.setting == settings[i] and ep.track_query_frame.dtype == np.int32
        assert np.all(ep.track_query_frame < n)
        assert set(ep.track_query_frame.tolist()) == set(tracks.query_frames(n, nq).tolist())
        np.testing.assert_array_equal(ep.action, np.asarray(robot.frames.action)[rows[i], :n])
        # alone (a batch of 1, its frames cut to its length): the same episode
        alone = gen.episode(keys[i], jax.tree.map(lambda x: x[i, :n], frames), settings[i])
        for k in ("points", "points_mask", "tracks", "track_visible", "track_query_frame",
                  "proprio", "action"):
            np.testing.assert_allclose(getattr(ep, k), getattr(alone, k), atol=1e-6, err_msg=k)
    assert gen.observe_batch._cache_size() == 2  # B = 3 and B = 1, whatever the lengths
