"""Fold Cloth on MJX: expert success per embodiment, a pinch above the hem, panel tracks that
follow their bodies and end folded, the hinged-panel model. One compiled batched rollout per
embodiment, shared by all tests (the pinch above the hem runs in the robot batch)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sfcrp_jax.config import load_config, replace
from sfcrp_jax.sim import tracks
from sfcrp_jax.sim.scene import build_scene
from sfcrp_jax.sim.tasks import get_task
from sim_helpers import CFG, any_faulty_succeeds, expert_rates, expert_rollouts

# batched rollouts that run longer than they compile: XLA's default CPU optimisation
pytestmark = pytest.mark.xla_optimized

TASK = get_task("fold_cloth")
N_PER_SETTING = 3
TOO_HIGH = 0.04  # m: the fingertips close above the hem
# these seeds' plans end by 8.4 s (asserted): 90 steps hold them, the task's 100 would only add
# run time to these contact-rich rollouts
N_STEPS = 90


@pytest.fixture(scope="module")
def robot():
    return expert_rollouts("fold_cloth", "robot", seed=0, n_per_setting=N_PER_SETTING,
                           bad_overrides={"robot_expert.grasp_height_offset": TOO_HIGH},
                           n_bad=2, compiler_options=None, n_steps=N_STEPS)


@pytest.fixture(scope="module")
def human():
    # contact-rich: runs longer than it compiles, so XLA's default optimisation pays off
    return expert_rollouts("fold_cloth", "human", seed=1, n_per_setting=N_PER_SETTING,
                           compiler_options=None, n_steps=N_STEPS)


def test_robot_expert_folds_the_cloth(robot):
    assert min(expert_rates(robot)) >= 0.95  # folded, hem lifted


def test_human_expert_folds_the_cloth(human):
    assert min(expert_rates(human)) >= 0.90


def test_pinching_above_the_hem_does_not_fold(robot):
    bad = slice(robot.n_good, None)
    assert not any_faulty_succeeds(robot)
    panels = np.asarray(robot.env.ids.panel_body)
    start = np.asarray(robot.states.data.xpos)[bad][:, panels]
    end = np.asarray(robot.final.data.xpos)[bad][:, panels]
    assert np.abs(end - start).max() < 0.01  # the cloth stays where it lay


def _panel_points(env, n_per_panel: int = 16):
    """Body ids (M,) and body-frame points (M, 3) on the top faces of all panels, and the
    geom id of each point's panel (M,)."""
    m = env.mj_model
    rng = np.random.default_rng(0)
    body, local, geom = [], [], []
    for b in np.asarray(env.ids.panel_body):
        g = int(np.flatnonzero(m.geom_bodyid == b)[0])
        u = rng.uniform(-1, 1, (n_per_panel, 2)) * m.geom_size[g, :2]
        top = np.concatenate([u, np.full((n_per_panel, 1), m.geom_size[g, 2])], axis=1)
        body.append(np.full(n_per_panel, b))
        local.append(m.geom_pos[g] + top)
        geom.append(np.full(n_per_panel, g))
    return (np.concatenate(body).astype(np.int32), np.concatenate(local).astype(np.float32),
            np.concatenate(geom))


def test_panel_tracks_follow_their_bodies_and_end_folded(robot, human):
    for run in (robot, human):
        env = run.env
        body, local, geom = _panel_points(env)
        xpos = jnp.asarray(run.frames.xpos)  # (B, T, nbody, 3)
        rot = jax.vmap(jax.vmap(tracks.quat_to_mat))(jnp.asarray(run.frames.xquat))
        pts = np.asarray(jax.vmap(lambda x, r: tracks.carry(jnp.asarray(body), jnp.asarray(local),
                                                            x, r))(xpos, rot))  # (B, M, T, 3)
        # in the frame of its panel's geom (as the simulator posed it), every point stays put
        gpos = np.asarray(run.frames.geom_xpos)[:, :, geom]  # (B, T, M, 3)
        gmat = np.asarray(run.frames.geom_xmat)[:, :, geom]  # (B, T, M, 3, 3)
        in_geom = np.einsum("btmji,btmj->bmti", gmat, np.swapaxes(pts, 1, 2) - gpos)
        m = env.mj_model
        want = (local - m.geom_pos[geom])[None, :, None]
        assert np.abs(in_geom - want).max() < 1e-4
        # folded episodes: the far half lies on the near half, which stayed where it was
        ok = np.asarray(run.final.success)
        near0 = np.asarray(run.states.data.xpos)[:, env.ids.panel_body[0]]
        axis = np.asarray(run.states.data.xmat)[:, env.ids.panel_body[0], :, 0]
        along = np.einsum("bmk,bk->bm", pts[:, :, -1] - near0[:, None], axis)
        n = len(env.ids.panel_body)
        far = np.asarray(env.ids.panel_body)[n // 2:]
        is_far = np.isin(body, far)
        half = 0.5 * CFG.fold_cloth.length
        assert np.all(along[ok][:, is_far] > -0.03) and np.all(along[ok][:, is_far] < half + 0.03)
        assert np.all(pts[ok][:, is_far, -1, 2] > 0.5 * CFG.fold_cloth.thickness)  # on top
        moved = np.linalg.norm(pts[ok][:, ~is_far, -1] - pts[ok][:, ~is_far, 0], axis=-1)
        assert moved.max() < 0.03


def test_cloth_model_follows_the_config():
    n = 6
    cfg = replace(CFG, **{"fold_cloth.panels": n, "fold_cloth.stiffness": 0.003,
                   "fold_cloth.damping": 0.002})
    sc = build_scene("fold_cloth", "robot", cfg)
    m = sc.mj_model
    panels = [sc.body(f"cloth_panel_{k}") for k in range(n)]
    assert len(set(panels)) == n  # separate bodies, a chain
    assert [int(m.body_parentid[b]) for b in panels[1:]] == panels[:-1]
    hinges = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"cloth_panel_{k}_hinge")
              for k in range(1, n)]
    assert all(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE for j in hinges)
    np.testing.assert_allclose(m.jnt_stiffness[hinges], 0.003)
    np.testing.assert_allclose(m.dof_damping[m.jnt_dofadr[hinges]], 0.002)
    assert mujoco.mjtGeom.mjGEOM_CYLINDER not in set(m.geom_type)
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "cloth_panel_0_geom")
    c = cfg.fold_cloth
    np.testing.assert_allclose(m.geom_size[g], [c.length / (2 * n), c.width / 2, c.thickness / 2])
    # explicit layer pairs: far panel k on near panel n-1-k (but the middle: parent and
    # child), the hem on panel 0
    pairs = {(int(a), int(b)) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    gid = [int(np.flatnonzero(m.geom_bodyid == b)[0]) for b in panels]
    hem = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "cloth_hem_geom")
    assert pairs == {(gid[n - 1 - k], gid[k]) for k in range(n // 2 + 1, n)} | {(gid[0], hem)}
    # panels + hem on the table, the layer pairs, the two fingers x the hem
    assert sc.n_pairs == (n + 1) + n // 2 + 2
    k = CFG.fold_cloth.panels
    assert build_scene("fold_cloth", "human", CFG).n_pairs == (k + 1) + k // 2 + 2
    with pytest.raises(ValueError, match="fold_cloth.panels"):
        build_scene("fold_cloth", "robot", replace(CFG, **{"fold_cloth.panels": 5}))


def test_phases_of_the_expert(robot):
    """The robot expert came within the evaluation's reach radius of the hem's pinch point
    (frames: effector and hem poses) and ends released and folded; the pinch above the hem
    never reached it."""
    from types import SimpleNamespace

    env, frames, good = robot.env, robot.frames, slice(0, robot.n_good)
    radius = load_config(None).eval.reach_radius
    hem = frames.geom_xpos[:, :, env.ids.hem_geom]  # (B, T, 3)
    point = jax.vmap(jax.vmap(lambda g: TASK.grasp_point(
        SimpleNamespace(geom_xpos=jnp.zeros_like(frames.geom_xpos[0, 0]).at[
            env.ids.hem_geom].set(g)), 0, env.ids)))(hem)
    eff = frames.xpos[:, :, env.ids.effector_body]
    closest = np.asarray(jnp.linalg.norm(eff - point, axis=-1)).min(axis=1)
    assert (closest[good] < radius).all() and (closest[robot.n_good:] > radius).all(), closest
    final = jax.jit(jax.vmap(lambda d, s: TASK.phases(d, s, env.ids, env.cfg, radius)))(
        robot.final.data, robot.final.setting)
    final = np.asarray(final)[good]  # reached, grasped, lifted, released, succeeded now
    assert not final[:, :3].any() and final[:, 3:].all(), final
