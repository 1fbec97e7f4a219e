"""Open Drawer on MJX: expert success per embodiment, a hook that misses the handle, tracks on
the drawer front along the slide axis, the scene's contacts. One compiled batched rollout per
embodiment, shared by all tests (the missing hook runs in the robot batch)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sfcrp_jax.config import load_config
from sfcrp_jax.sim import tracks
from sfcrp_jax.sim.tasks import episode_steps, get_task
from sim_helpers import CFG, Run, any_faulty_succeeds, expert_rates, expert_rollouts

TASK = get_task("open_drawer")
N_PER_SETTING = 4
MISS = 0.07  # m along the slide axis: the fingers come down in front of the handle bar


@pytest.fixture(scope="module")
def robot():
    return expert_rollouts("open_drawer", "robot", seed=0, n_per_setting=N_PER_SETTING,
                           bad_overrides={"open_drawer.hook_offset": MISS}, n_bad=TASK.n_settings)


@pytest.fixture(scope="module")
def human():
    return expert_rollouts("open_drawer", "human", seed=1, n_per_setting=N_PER_SETTING)


def _opening(r: Run, data) -> np.ndarray:
    return np.asarray(data.qpos)[:, r.env.ids.drawer_qpos]



def test_robot_expert_opens_the_drawer(robot):
    good = slice(0, robot.n_good)
    assert min(expert_rates(robot)) >= 0.95  # opened, handle hooked
    opening = _opening(robot, robot.final.data)[good]
    assert np.median(opening) > CFG.open_drawer.open_threshold + 0.01, opening
    assert np.all(opening <= CFG.open_drawer.travel + 1e-3)


def test_human_expert_opens_the_drawer(human):
    assert min(expert_rates(human)) >= 0.90


def test_gen_demos_rolls_out_the_drawers_own_shorter_length(robot):
    from sfcrp_jax.sim.demos import DemoGenerator

    cfg = load_config(None, [])
    gen = DemoGenerator(cfg, "open_drawer", "robot", env=robot.env)
    n = episode_steps(cfg.sim, "open_drawer")
    # the fixture rolled the task's length too (sim_helpers' default)
    assert gen.episode_steps == n == robot.frames.action.shape[1] < episode_steps(cfg.sim, "pick_bowl")
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    _, frames, _ = jax.eval_shape(gen.rollouts, keys, jnp.array([0, 1], jnp.int32))  # traced only
    assert frames.action.shape == (2, n, 4) and frames.success.shape == (2, n)
    assert gen.env.batched_plan_rollout(n) is gen.env.batched_plan_rollout(int(n))  # one compile
    # every demo is cut at its expert's end + margin (bucketed), none by the shorter rollout
    d = np.asarray(robot.plans.duration)
    lengths = gen.demo_length(d)
    need = np.ceil(d / gen.env.dt) + cfg.sim.end_margin
    assert np.all((lengths >= need) & (lengths <= n) & (lengths % cfg.sim.length_bucket == 0))


def test_hook_that_misses_the_handle_does_not_open(robot):
    bad = slice(robot.n_good, None)
    assert not any_faulty_succeeds(robot)
    assert np.all(_opening(robot, robot.final.data)[bad] < 0.01)


def test_drawer_front_tracks_move_along_the_slide_axis(robot):
    ids = robot.env.ids
    m = robot.env.mj_model
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "drawer_front")
    rng = np.random.default_rng(0)
    local = m.geom_pos[g] + rng.uniform(-1, 1, (32, 3)) * m.geom_size[g]  # drawer body frame
    body = jnp.full((len(local),), ids.drawer_body, jnp.int32)
    xpos = jnp.asarray(robot.frames.xpos)  # (B, T, nbody, 3)
    rot = jax.vmap(jax.vmap(tracks.quat_to_mat))(jnp.asarray(robot.frames.xquat))
    pts = np.asarray(jax.vmap(lambda x, r: tracks.carry(body, jnp.asarray(local), x, r))(xpos, rot))
    disp = pts - pts[:, :, :1]  # (B, M, T, 3) from the first frame
    axis = np.asarray(robot.states.data.xmat)[:, ids.cabinet_body, :, 0]  # (B, 3) slide axis
    along = np.einsum("bmtk,bk->bmt", disp, axis)
    across = disp - along[..., None] * axis[:, None, None]
    assert np.abs(across).max() < 2e-3
    # every point moves exactly as far as the slide joint opens
    rel = np.asarray(xpos[:, :, ids.drawer_body] - xpos[:, :, ids.cabinet_body])
    opening = np.einsum("btk,bk->bt", rel, axis)
    assert np.abs(along - (opening - opening[:, :1])[:, None]).max() < 1e-3
    assert (opening[: robot.n_good, -1] > CFG.open_drawer.open_threshold).mean() >= 0.95
    # the cabinet (a static part) stays put while the drawer is pulled
    cab = np.asarray(xpos[:, :, ids.cabinet_body])
    assert np.abs(cab - cab[:, :1]).max() < 2e-3


def test_scene_contacts_and_bodies():
    from sfcrp_jax.sim.scene import build_scene

    for emb in ("robot", "human"):
        sc = build_scene("open_drawer", emb, CFG)
        m = sc.mj_model
        assert sc.n_pairs == 5  # cabinet-table, 2 fingers x (handle bar, drawer front)
        assert mujoco.mjtGeom.mjGEOM_CYLINDER not in set(m.geom_type)
        drawer, cab = sc.body("drawer"), sc.body("cabinet")
        assert m.body_parentid[drawer] == cab and drawer != cab
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "drawer_slide")
        assert m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
        np.testing.assert_allclose(m.jnt_range[j], [0.0, CFG.open_drawer.travel])
        assert m.dof_damping[m.jnt_dofadr[j]] == pytest.approx(CFG.open_drawer.damping)
    assert set(TASK.robot_settings) < set(range(TASK.n_settings))


def test_settings_vary_the_cabinet_pose(robot):
    ids = robot.env.ids
    q = np.asarray(robot.states.data.qpos)[:, ids.cabinet_qpos:ids.cabinet_qpos + 7]
    yaw = 2 * np.arctan2(q[:, 6], q[:, 3])
    per = [yaw[robot.settings == s].mean() for s in range(TASK.n_settings)]
    assert len(np.unique(np.round(per, 3))) >= 3
    # randomisation within +-cfg.randomisation of the setting's position
    from sfcrp_jax.sim.tasks.open_drawer import SETTINGS
    dev = q[:, :2] - SETTINGS[robot.settings, :2]
    assert np.abs(dev).max() <= CFG.randomisation + 1e-6
    assert np.abs(dev).max() > 0.3 * CFG.randomisation
