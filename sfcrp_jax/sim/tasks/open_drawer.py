"""Open Drawer #0-#4: hook the drawer's handle bar with the fingers and pull the drawer open.

A cabinet (free body: one solid carcass box resting on the table, heavy enough not to slide)
holds a drawer on a slide joint along the cabinet's outward axis (local +x). The drawer front
carries a handle bar standing off the front on two posts; the expert closes the fingers, lowers
them into the gap between bar and front and pulls along the slide axis, so only the contacts of
the fingers with the bar move the drawer. Settings vary the cabinet pose (position and yaw);
every setting randomises the position by +-``cfg.randomisation`` in x and y. Robot
demonstrations cover settings #0-#2, human ones all five.

Success: the drawer is open more than ``cfg.open_drawer.open_threshold``. First stage (handle
hooked): a finger touches the handle bar while the drawer has opened more than
``cfg.open_drawer.move_threshold``.
Attempts (``engaging``): the effector (gripper centre) is within ``cfg.open_drawer.engage_radius``
of the handle bar's surface. The robot expert's approach (pre-hook, hook, pull, back-off) stays
within 0.045 m of it and its hover / retreat keyframes lie >= 0.094 m away, so the default
0.07 m makes its whole hook one attempt; a policy that misses, backs off past the radius and
comes again makes two (the second a retry).
Phases: reached (the effector near the expert's hook point, between bar and front), hooked (a
finger touches the bar), pulled (the first stage: hooked and the drawer moving), succeeded.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sfcrp_jax.config import ConfigError, SimConfig
from sfcrp_jax.sim import experts
from sfcrp_jax.sim.embodiments import FINGERS
from sfcrp_jax.sim.scene import add_box
from sfcrp_jax.sim.task_configs import OpenDrawerConfig
from sfcrp_jax.sim.tasks import Task, register, touching, within, yaw_quat

# setting -> (cabinet front x, y (m), yaw (deg)); the front faces +x rotated by yaw
SETTINGS = np.array([
    (0.32, 0.00, 0.0),
    (0.30, 0.12, -12.0),
    (0.34, -0.10, 10.0),
    (0.28, 0.20, -15.0),
    (0.36, -0.18, 15.0),
])
# cabinet geometry (m), cabinet frame: origin at the bottom centre of the front face, x outwards
DEPTH, HALF_WIDTH, HEIGHT = 0.2, 0.14, 0.15
CABINET_MASS = 12.0  # kg: the pull never drags it (friction * weight >> pull force)
FRONT_T = 0.008  # half thickness of the drawer front
FRONT_Z = (0.02, 0.13)  # drawer front bottom / top above the cabinet bottom
TRAY_DEPTH = 0.16
DRAWER_MASS = 0.4  # kg
BAR_HALF = (0.006, 0.05, 0.006)  # handle bar half sizes
BAR_GAP = 0.05  # free space between the drawer front and the bar
BAR_Z = 0.1  # bar centre above the cabinet bottom
# expert geometry
HOOK_DEPTH = 0.02  # fingertip below the bar centre when hooked
PRE_HOOK_DZ = 0.05  # straight descent into the gap from this height above the hook point
HOVER_DZ = 0.12
BACK_OFF = 0.015  # release: move back towards the cabinet before lifting out of the gap
RETREAT_DZ = 0.12


def default_config() -> OpenDrawerConfig:
    """Open Drawer's simulation settings (``sim.open_drawer``) with their defaults."""
    return OpenDrawerConfig()


@dataclasses.dataclass(frozen=True)
class OpenDrawerIds:
    cabinet_qpos: int  # qpos address of the cabinet's free joint
    cabinet_body: int
    drawer_qpos: int  # qpos address of the drawer slide
    drawer_body: int
    bar_geom: int
    finger_geoms: np.ndarray  # (F,) geoms of both fingers
    effector_body: int


class OpenDrawer(Task):
    name = "open_drawer"
    task_id = 1
    n_settings = len(SETTINGS)
    robot_settings = (0, 1, 2)
    phase_names = ("reached", "hooked", "pulled", "succeeded")

    def add_to(self, spec: mujoco.MjSpec, cfg: SimConfig) -> None:
        fr = [cfg.friction, 0.005, 0.0001]
        spec.add_material(name="cabinet", rgba=[0.45, 0.50, 0.42, 1.0])
        spec.add_material(name="drawer", rgba=[0.80, 0.68, 0.45, 1.0])
        spec.add_material(name="handle", rgba=[0.15, 0.15, 0.17, 1.0])
        cab = spec.worldbody.add_body(name="cabinet", pos=[*SETTINGS[0, :2], 0.0])
        cab.add_freejoint(name="cabinet_free")
        add_box(cab, "cabinet_carcass", (-0.5 * DEPTH, 0, 0.5 * HEIGHT),
                (0.5 * DEPTH, HALF_WIDTH, 0.5 * HEIGHT), "cabinet", "support", mass=CABINET_MASS,
                friction=fr)
        drawer = cab.add_body(name="drawer", pos=[0, 0, 0])
        drawer.add_joint(name="drawer_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0],
                         range=[0.0, cfg.open_drawer.travel],
                         limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                         damping=cfg.open_drawer.damping, armature=cfg.open_drawer.armature)
        zb, zt = FRONT_Z
        hw = HALF_WIDTH - 0.01
        m_part = DRAWER_MASS / 5
        add_box(drawer, "drawer_front", (FRONT_T, 0, 0.5 * (zb + zt)),
                (FRONT_T, hw, 0.5 * (zt - zb)),
                "drawer", "grasped", mass=m_part, friction=fr)
        # the tray hides inside the carcass while closed; visual only
        tray_h = 0.5 * (zt - zb) - 0.01
        add_box(drawer, "drawer_bottom", (-0.5 * TRAY_DEPTH, 0, zb + 0.004),
                (0.5 * TRAY_DEPTH, hw - 0.005, 0.004), "drawer", "visual", mass=m_part)
        for sign in (1.0, -1.0):
            add_box(drawer, f"drawer_side{sign:+.0f}",
                    (-0.5 * TRAY_DEPTH, sign * (hw - 0.01), zb + tray_h),
                    (0.5 * TRAY_DEPTH, 0.005, tray_h), "drawer", "visual", mass=m_part)
        bx = 2 * FRONT_T + BAR_GAP + BAR_HALF[0]
        add_box(drawer, "drawer_handle_bar", (bx, 0, BAR_Z), BAR_HALF, "handle", "grasped",
                mass=m_part, friction=fr)
        for sign in (1.0, -1.0):  # posts: visual, outside the span the fingers use
            add_box(drawer, f"drawer_handle_post{sign:+.0f}",
                    (2 * FRONT_T + 0.5 * BAR_GAP, sign * (BAR_HALF[1] - 0.004), BAR_Z),
                    (0.5 * BAR_GAP, 0.004, 0.005), "handle", "visual", mass=0.01)

    def bind(self, scene) -> OpenDrawerIds:
        m = scene.mj_model
        fingers = [g for g in range(m.ngeom)
                   if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) in FINGERS
                   and m.geom_contype[g]]
        return OpenDrawerIds(
            cabinet_qpos=scene.joint_qpos("cabinet_free"),
            cabinet_body=scene.body("cabinet"),
            drawer_qpos=scene.joint_qpos("drawer_slide"),
            drawer_body=scene.body("drawer"),
            bar_geom=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "drawer_handle_bar"),
            finger_geoms=np.asarray(fingers, np.int32),
            effector_body=scene.body("effector"),
        )

    # ------------------------------------------------------------------ pure functions
    def reset_qpos(self, key, setting, qpos0, ids, cfg):
        s = jnp.asarray(SETTINGS, jnp.float32)[setting]
        r = cfg.randomisation
        xy = s[:2] + jax.random.uniform(key, (2,), minval=-r, maxval=r)
        pose = jnp.concatenate([xy, jnp.zeros(1), yaw_quat(jnp.deg2rad(s[2]))])
        a = ids.cabinet_qpos
        return qpos0.at[a:a + 7].set(pose).at[ids.drawer_qpos].set(0.0)

    @staticmethod
    def opening(data, ids) -> jax.Array:
        """() m the drawer is pulled out of the cabinet."""
        return data.qpos[ids.drawer_qpos]

    @staticmethod
    def hooked(data, ids) -> jax.Array:
        """() bool: a finger touches the handle bar."""
        c = data._impl.contact
        g = c.geom
        fingers = jnp.asarray(ids.finger_geoms)
        touch = (((g[:, 0] == ids.bar_geom) & jnp.isin(g[:, 1], fingers))
                 | ((g[:, 1] == ids.bar_geom) & jnp.isin(g[:, 0], fingers)))
        return jnp.any(touch & (c.dist < 0))

    def first_stage(self, data, setting, ids, cfg):
        return self.hooked(data, ids) & (self.opening(data, ids) > cfg.open_drawer.move_threshold)

    def grasp_point(self, data, setting, ids):
        """(3,) world m: the expert's hook target without its noise (between bar and front,
        ``HOOK_DEPTH`` below the bar's centre)."""
        axis = data.xmat[ids.cabinet_body][:, 0]
        hook = data.geom_xpos[ids.bar_geom] - axis * (BAR_HALF[0] + 0.5 * BAR_GAP)
        return hook.at[2].add(-HOOK_DEPTH)

    def phases(self, data, setting, ids, cfg, reach_radius):
        hooked = self.hooked(data, ids)
        return jnp.stack([
            within(data.xpos[ids.effector_body], self.grasp_point(data, setting, ids),
                   reach_radius),
            hooked,
            hooked & (self.opening(data, ids) > cfg.open_drawer.move_threshold),
            self.success(data, setting, ids, cfg)])

    def success(self, data, setting, ids, cfg):
        return self.opening(data, ids) > cfg.open_drawer.open_threshold

    @staticmethod
    def bar_distance(data, ids) -> jax.Array:
        """() m from the effector (gripper centre) to the handle bar's surface (0 inside it)."""
        rot = data.geom_xmat[ids.bar_geom]  # (3, 3) bar frame -> world
        local = rot.T @ (data.xpos[ids.effector_body] - data.geom_xpos[ids.bar_geom])
        half = jnp.asarray(BAR_HALF, local.dtype)
        return jnp.linalg.norm(local - jnp.clip(local, -half, half))

    def engaging(self, data, setting, ids, cfg):
        if not cfg.open_drawer.engage_radius > 0:
            raise ConfigError(f"sim.open_drawer.engage_radius={cfg.open_drawer.engage_radius}: "
                              "expected a distance > 0 (m) from the handle bar")
        return self.bar_distance(data, ids) < cfg.open_drawer.engage_radius

    def expert_waypoints(self, key, data, setting, ids, embodiment, cfg):
        ecfg = experts.expert_config(cfg, embodiment)
        k_hover, k_hook, k_pull, k_plan = jax.random.split(key, 4)
        axis = data.xmat[ids.cabinet_body][:, 0]  # slide direction (world), horizontal
        bar = data.geom_xpos[ids.bar_geom]
        hook = bar - axis * (BAR_HALF[0] + 0.5 * BAR_GAP - cfg.open_drawer.hook_offset)
        hook = experts.jitter(k_hook, hook.at[2].add(-HOOK_DEPTH), ecfg.approach_noise)
        pre = hook.at[2].add(PRE_HOOK_DZ)
        hover = experts.jitter(k_hover, hook.at[2].add(HOVER_DZ), ecfg.hover_noise)
        pull_len = cfg.open_drawer.pull * jax.random.uniform(k_pull, (), minval=1.0, maxval=1.15)
        pulled = hook + axis * pull_len
        back = pulled - axis * BACK_OFF
        retreat = back.at[2].add(RETREAT_DZ)
        start = data.xpos[ids.effector_body]
        wp = jnp.stack([start, hover, pre, hook, pulled, back, retreat])
        cmd = jnp.ones((7,))  # fingers closed: together they form the hook
        dwell = jnp.array([0.0, 0.0, ecfg.close_time, 0.0, 0.0, 0.0, 0.0])
        arc = jnp.array([False, True, False, False, False, False, False])
        return experts.make_plan(k_plan, wp, cmd, dwell, ecfg, arc_moves=arc)


register(OpenDrawer())
