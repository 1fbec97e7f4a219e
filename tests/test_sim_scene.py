"""Scene construction, embodiments, task registry and expert plans (no physics compile)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sfcrp_jax.config import load_config
from sfcrp_jax.sim import experts
from sfcrp_jax.sim.embodiments import EMBODIMENTS, seg_geoms
from sfcrp_jax.sim.scene import build_scene, count_collision_pairs
from sfcrp_jax.sim.tasks import get_task, task_names

CFG = load_config(None, []).sim
ALLOWED = {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
           mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_MESH}


@pytest.fixture(scope="module", params=EMBODIMENTS)
def scene(request):
    return build_scene("pick_bowl", request.param, CFG)


def test_scene_uses_supported_geoms_and_materials(scene):
    m = scene.mj_model
    assert {int(t) for t in m.geom_type} <= {int(t) for t in ALLOWED}
    assert m.nmat >= 1 and np.all(m.geom_matid >= 0)
    assert m.opt.timestep == CFG.timestep and m.opt.iterations == CFG.solver_iterations


def test_collision_pairs_are_few_and_counted_like_mujoco(scene):
    m = scene.mj_model
    # the filter keeps: 2 bowl bases x (table, platform) + 2 bowls x 4 walls x 2 fingers
    assert scene.n_pairs == count_collision_pairs(m) == 2 * 2 + 2 * 4 * 2
    # cross-check against the contacts MuJoCo actually finds with everything overlapping
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    pairs = {tuple(sorted((int(c.geom1), int(c.geom2)))) for c in d.contact[: d.ncon]}
    assert len(pairs) <= scene.n_pairs


def test_seg_geoms_marks_exactly_the_embodiment(scene):
    m = scene.mj_model
    seg = seg_geoms(m)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(m.ngeom)]
    prefix = "robot_" if scene.embodiment == "robot" else "hand_"
    assert seg.shape == (m.ngeom,) and seg.dtype == bool
    assert [n.startswith(prefix) for n in names] == list(seg)
    finger_bodies = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)
                     for b in ("effector", "finger_left", "finger_right")}
    assert {int(m.geom_bodyid[i]) for i in np.flatnonzero(seg)} <= finger_bodies


def test_human_hand_differs_from_gripper():
    r = build_scene("pick_bowl", "robot", CFG).mj_model
    h = build_scene("pick_bowl", "human", CFG).mj_model
    fingers = lambda m: {int(m.geom_type[i]) for i in np.flatnonzero(seg_geoms(m) & (m.geom_contype > 0))}
    assert fingers(r) == {int(mujoco.mjtGeom.mjGEOM_BOX)}
    assert fingers(h) == {int(mujoco.mjtGeom.mjGEOM_CAPSULE)}


def test_task_registry():
    assert "pick_bowl" in task_names()
    t = get_task("pick_bowl")
    assert t.n_settings == 7 and t.robot_settings == (0, 1, 2, 3)
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        get_task("nope")
    with pytest.raises(ValueError, match="unknown embodiment"):
        build_scene("pick_bowl", "octopus", CFG)


def _plan(key, profile):
    ecfg = CFG.robot_expert if profile == "cosine" else CFG.human_expert
    pos = jnp.array([[0.4, 0.0, 0.2], [0.45, 0.1, 0.1], [0.45, 0.1, 0.02], [0.45, 0.1, 0.15]])
    cmd = jnp.array([0.0, 0.0, 0.0, 1.0])
    dwell = jnp.array([0.0, 0.0, 0.0, 0.5])
    return experts.make_plan(key, pos, cmd, dwell, ecfg, arc_moves=jnp.array([0, 1, 0, 0], bool)), ecfg


@pytest.mark.parametrize("profile", experts.PROFILES)
def test_plan_timing_and_noise(profile):
    plan, ecfg = _plan(jax.random.PRNGKey(0), profile)
    t = np.asarray(plan.times)
    assert t[0] == 0 and np.all(np.diff(t) > 0)
    d = np.linalg.norm(np.diff(np.asarray(plan.pos), axis=0), axis=1)
    lo = np.maximum(d / (ecfg.speed * (1 + ecfg.speed_jitter)), ecfg.min_segment)
    hi = np.maximum(d / (ecfg.speed * (1 - ecfg.speed_jitter)), ecfg.min_segment) + ecfg.pause_max
    seg = np.diff(t) - np.asarray(plan.dwell)[1:]
    assert np.all(seg >= lo - 1e-5) and np.all(seg <= hi + 1e-5)
    act = jax.vmap(lambda s: experts.plan_action(plan, s, profile))(jnp.asarray(t))
    np.testing.assert_allclose(act[:, :3], plan.pos, atol=1e-5)  # keyframes are reached on time
    # the effector waits through the dwell (gripper closing) before the last move
    hold = experts.plan_action(plan, t[2] + 0.5 * float(plan.dwell[3]), profile)
    np.testing.assert_allclose(hold[:3], plan.pos[2], atol=1e-6)
    assert hold[3] == 1.0
    late = experts.plan_action(plan, t[-1] + 5.0, profile)
    np.testing.assert_allclose(late, jnp.concatenate([plan.pos[-1], plan.cmd[-1:]]))
    other, _ = _plan(jax.random.PRNGKey(1), profile)
    assert not np.allclose(other.times, plan.times)  # per-episode timing noise


def test_human_moves_arc_sideways():
    plan, ecfg = _plan(jax.random.PRNGKey(0), "minjerk")
    t = np.asarray(plan.times)
    start = t[0] + float(plan.dwell[1])  # the move waits through the random pause first
    mid = experts.plan_action(plan, 0.5 * (start + t[1]), "minjerk")[:3]
    chord = 0.5 * (plan.pos[0] + plan.pos[1])
    np.testing.assert_allclose(np.linalg.norm(mid - chord), ecfg.arc_height, rtol=1e-4)


def test_demo_jobs_parse():
    from sfcrp_jax.config import ConfigError
    from sfcrp_jax.sim.demos import jobs_from_config, make_job, parse_job, parse_settings

    assert parse_settings("0-3", "pick_bowl") == (0, 1, 2, 3)
    assert parse_settings("1,5", "pick_bowl") == (1, 5)
    assert parse_settings("all", "pick_bowl") == tuple(range(7))
    assert parse_settings("robot", "pick_bowl") == (0, 1, 2, 3)
    for bad in ("7", "x", "2-9"):
        with pytest.raises(ConfigError, match="settings"):
            parse_settings(bad, "pick_bowl")
    job = parse_job("pick_bowl:human:4-6:30")
    assert job.settings == (4, 5, 6) and job.counts == (30, 30, 30) and job.episodes == 90
    spread = make_job("pick_bowl", "robot", "0-2", "10t")
    assert spread.counts == (4, 3, 3)
    with pytest.raises(ConfigError, match="TASK:EMBODIMENT"):
        parse_job("pick_bowl:robot:0")
    with pytest.raises(ConfigError, match="embodiment"):
        parse_job("pick_bowl:alien:0:1")
    paper = {(j.task, j.embodiment): j for j in jobs_from_config(load_config("gen_r10h30", []))}
    assert paper["pick_bowl", "robot"].counts == (10,) * 4
    assert paper["pick_bowl", "human"].counts == (30,) * 7
    assert all(j.episodes == (10 if e == "robot" else 30) for (t, e), j in paper.items()
               if t != "pick_bowl")


def test_gen_demos_command_line_selects_jobs():
    import argparse

    from sfcrp_jax.commands.demos import jobs_from_args, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["gen-demos", "--task", "pick_bowl", "--settings", "0-3",
                              "--embodiment", "human", "--episodes", "10", "OUT", "sim.seed=3"])
    cfg = load_config(args.preset, args.overrides)
    assert args.out == "OUT" and cfg.sim.seed == 3
    (job,) = jobs_from_args(cfg, args)
    assert (job.task, job.embodiment, job.settings, job.counts) == ("pick_bowl", "human",
                                                                    (0, 1, 2, 3), (10,) * 4)
    args = parser.parse_args(["gen-demos", "--preset", "gen_pick_bowl", "OUT"])
    jobs = jobs_from_args(load_config(args.preset, args.overrides), args)
    assert [(j.embodiment, j.episodes) for j in jobs] == [("robot", 40), ("human", 210)]


def test_gen_demos_rounds_fill_static_batches():
    from sfcrp_jax.sim.demos import JobProgress, make_job

    job = make_job("pick_bowl", "robot", "0-2", "5t")  # counts (2, 2, 1)
    p = JobProgress.start(job, max_attempts=2)
    rounds = p.next_round(batch=4)
    assert [len(b) for b in rounds] == [4, 4]  # 5 needed, padded to whole batches
    assert sorted(set(sum(rounds, []))) == [0, 1, 2]
    p.need.update({0: 0, 1: 0, 2: 1})
    p.tries.update({0: 4, 1: 4, 2: 2})  # setting 2 used its whole budget (1 x 2)
    assert p.next_round(batch=4) == []
    assert not p.summary(job)["complete"] and p.summary(job)["settings"]["0"]["kept"] == 2
