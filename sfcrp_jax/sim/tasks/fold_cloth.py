"""Fold Cloth #0-#3: grasp the cloth's far edge and fold it over the near half.

MJX's JAX backend has no flex, so the cloth is a chain of ``cfg.fold_cloth.panels`` thin box panels
along its length (local +x, from the near edge to the far edge), each a body hinged to the
previous one about the cloth's width axis, with the hinge stiffness/damping of the config.
The hinges lie on the top surface of the shared edges, so a panel folded by 180 degrees lands
on top of its neighbour. A narrow, thick hem panel at the far edge is what the fingers pinch
(across the cloth's width); its limp seam lets the cloth turn while the fingers keep their
orientation. Each far panel collides with the near panel it is folded onto (explicit contact
pairs: k with n-1-k, the hem with panel 0), so the folded half rests on the near half instead
of sinking through it; box-box pairs are what MJX pays most for, so only these exist.

Settings vary the cloth pose (position and yaw); every setting randomises the position by
+-``cfg.randomisation`` in x and y. Robot demonstrations cover #0-#1, human ones all four.
Success: both far-edge corners lie within ``cfg.fold_cloth.fold_threshold`` (horizontally) of their
mirrored targets, the near-edge corners, and below ``cfg.fold_cloth.rest_height``. First stage: the
hem is lifted above ``cfg.fold_cloth.lift_height``. Phases: reached (the effector near the expert's
pinch point on the hem), grasped (both fingers touch the hem), lifted (first stage), released
(no finger on the hem, the hem below the lift height), succeeded.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sfcrp_jax.config import SimConfig
from sfcrp_jax.sim import experts
from sfcrp_jax.sim.embodiments import FINGERS, get_embodiment
from sfcrp_jax.sim.scene import EFFECTOR, OBJECT, STATIC
from sfcrp_jax.sim.task_configs import FoldClothConfig
from sfcrp_jax.sim.tasks import Task, body_geoms, register, touching, within, yaw_quat

# setting -> (near-edge centre x, y (m), yaw (deg)); the cloth runs along +x rotated by yaw
# (the fingers close along world y: a yawed hem is pinched at its corners and slips)
SETTINGS = np.array([
    (0.30, 0.00, 0.0),
    (0.28, 0.12, 0.0),
    (0.33, -0.10, 0.0),
    (0.26, -0.20, 0.0),
])
# expert geometry (m)
GRASP_Z = 0.006  # effector height when pinching the hem (fingertips reach 5 mm lower)
HOVER_DZ = 0.08
# carry keyframes on the half circle (deg from the table); at the last the hem is lowered to
# PLACE_Z and released
ARC_DEG = (60.0, 120.0, 180.0)
PRESHAPE_GAP = 0.003  # m per side: the fingers first close to just inside the hem's width
PLACE_Z = 0.03  # hem height when released over the near edge
RETREAT_Z = 0.18


def default_config() -> FoldClothConfig:
    """Fold Cloth's simulation settings (``sim.fold_cloth``) with their defaults."""
    return FoldClothConfig()


@dataclasses.dataclass(frozen=True)
class FoldClothIds:
    cloth_qpos: int  # qpos address of the first panel's free joint
    hinge_qpos: np.ndarray  # (P,) qpos addresses of the hinges (P-1 between panels + hem)
    panel_body: np.ndarray  # (P,) body ids of the panels, near to far
    hem_body: int
    hem_geom: int
    effector_body: int
    panel_length: float
    half_width: float
    finger_geoms: np.ndarray  # (2, ngeom) bool: geoms of the left / right finger
    hem_geoms: np.ndarray  # (ngeom,) bool: the hem's geom


def _bits(hem: bool) -> dict:
    """Contact bits of a panel: all rest on the table, only the hem touches the fingers."""
    return {"contype": OBJECT, "conaffinity": STATIC | (EFFECTOR if hem else 0)}


class FoldCloth(Task):
    name = "fold_cloth"
    task_id = 2
    n_settings = len(SETTINGS)
    robot_settings = (0, 1)
    phase_names = ("reached", "grasped", "lifted", "released", "succeeded")

    def add_to(self, spec: mujoco.MjSpec, cfg: SimConfig) -> None:
        n = cfg.fold_cloth.panels
        if n < 2 or n % 2:
            raise ValueError(f"sim.fold_cloth.panels must be an even number >= 2, got {n}")
        spec.add_material(name="cloth", rgba=[0.20, 0.45, 0.70, 1.0])
        spec.add_material(name="cloth_alt", rgba=[0.30, 0.55, 0.80, 1.0])
        spec.add_material(name="cloth_hem", rgba=[0.85, 0.85, 0.30, 1.0])
        c = cfg.fold_cloth
        length, hw, h = c.length / n, 0.5 * c.width, 0.5 * c.thickness
        fr = [cfg.friction, 0.005, 0.0001]
        parent = spec.worldbody
        pos = [*SETTINGS[0, :2], 2 * h]
        for k in range(n + 1):
            hem = k == n
            name = "cloth_hem" if hem else f"cloth_panel_{k}"
            body = parent.add_body(name=name, pos=pos)
            if k == 0:
                body.add_freejoint(name="cloth_free")
            else:  # positive angle folds the panel up and back over its parent; the hem's
                # seam is limp, so the cloth turning does not twist the hem in the pinch
                body.add_joint(name=f"{name}_hinge", type=mujoco.mjtJoint.mjJNT_HINGE,
                               axis=[0, -1, 0], stiffness=0.0 if hem else c.stiffness,
                               damping=0.0 if hem else c.damping, armature=c.armature)
            lx = 0.5 * (c.hem if hem else length)
            hz = 0.5 * c.hem_thickness if hem else h  # the hem also rests on the table
            body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX,
                          pos=[lx, 0, hz - 2 * h], size=[lx, hw, hz], density=c.density,
                          friction=fr,
                          material="cloth_hem" if hem else ("cloth", "cloth_alt")[k % 2],
                          **_bits(hem))
            parent, pos = body, [2 * lx, 0, 0]
        # folded layers: far panel k onto near panel n-1-k, the hem onto panel 0 (the middle
        # pair are parent and child, which MuJoCo never collides)
        names = [f"cloth_panel_{k}_geom" for k in range(n)] + ["cloth_hem_geom"]
        for k in range(n // 2 + 1, n + 1):
            spec.add_pair(geomname1=names[n - 1 - k if k < n else 0], geomname2=names[k],
                          condim=3, friction=[cfg.friction, cfg.friction, 0.005, 0.0001, 0.0001])

    def bind(self, scene) -> FoldClothIds:
        m = scene.mj_model
        n = sum(1 for b in range(m.nbody)
                if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "")
                .startswith("cloth_panel_"))
        panels = [scene.body(f"cloth_panel_{k}") for k in range(n)]
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "cloth_panel_0_geom")
        hinges = [f"cloth_panel_{k}_hinge" for k in range(1, n)] + ["cloth_hem_hinge"]
        return FoldClothIds(
            cloth_qpos=scene.joint_qpos("cloth_free"),
            hinge_qpos=np.array([scene.joint_qpos(j) for j in hinges]),
            panel_body=np.array(panels),
            hem_body=scene.body("cloth_hem"),
            hem_geom=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "cloth_hem_geom"),
            effector_body=scene.body("effector"),
            panel_length=float(2 * m.geom_size[g, 0]),
            half_width=float(m.geom_size[g, 1]),
            finger_geoms=body_geoms(m, [scene.body(f) for f in FINGERS]),
            hem_geoms=np.arange(m.ngeom) == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM,
                                                             "cloth_hem_geom"),
        )

    # ------------------------------------------------------------------ pure functions
    def reset_qpos(self, key, setting, qpos0, ids, cfg):
        s = jnp.asarray(SETTINGS, jnp.float32)[setting]
        r = cfg.randomisation
        xy = s[:2] + jax.random.uniform(key, (2,), minval=-r, maxval=r)
        quat = yaw_quat(jnp.deg2rad(s[2]))
        a = ids.cloth_qpos
        z = qpos0[a + 2]
        qpos = qpos0.at[a:a + 7].set(jnp.concatenate([xy, z[None], quat]))
        return qpos.at[jnp.asarray(ids.hinge_qpos)].set(0.0)

    def edges(self, data, ids):
        """World positions (m) of the far-edge corners (2, 3) and the near-edge corners (2, 3)."""
        corners = jnp.array([[0.0, ids.half_width, 0.0], [0.0, -ids.half_width, 0.0]])
        near = data.xpos[ids.panel_body[0]] + corners @ data.xmat[ids.panel_body[0]].T
        # the far edge is the hinge line of the hem: its body origin, +-half width
        far = data.xpos[ids.hem_body] + corners @ data.xmat[ids.hem_body].T
        return far, near

    def first_stage(self, data, setting, ids, cfg):
        return data.xpos[ids.hem_body][2] > cfg.fold_cloth.lift_height

    def success(self, data, setting, ids, cfg):
        far, near = self.edges(data, ids)
        close = jnp.linalg.norm(far[:, :2] - near[:, :2], axis=-1) < cfg.fold_cloth.fold_threshold
        down = far[:, 2] < cfg.fold_cloth.rest_height
        return jnp.all(close & down)

    def grasp_point(self, data, setting, ids):
        """(3,) world m: the expert's pinch target without its noise (the hem's centre at the
        effector's pinch height)."""
        return data.geom_xpos[ids.hem_geom].at[2].set(GRASP_Z)

    def phases(self, data, setting, ids, cfg, reach_radius):
        fingers, hem = jnp.asarray(ids.finger_geoms), jnp.asarray(ids.hem_geoms)
        left, right = touching(data, fingers[0], hem), touching(data, fingers[1], hem)
        down = data.xpos[ids.hem_body][2] < cfg.fold_cloth.lift_height
        return jnp.stack([
            within(data.xpos[ids.effector_body], self.grasp_point(data, setting, ids),
                   reach_radius),
            left & right,
            self.first_stage(data, setting, ids, cfg),
            ~left & ~right & down,
            self.success(data, setting, ids, cfg)])

    def expert_waypoints(self, key, data, setting, ids, embodiment, cfg):
        ecfg = experts.expert_config(cfg, embodiment)
        k_hover, k_grasp, k_place, k_plan = jax.random.split(key, 4)
        axis = data.xmat[ids.panel_body[0]][:, 0]  # near -> far edge, horizontal
        hem = data.geom_xpos[ids.hem_geom]
        far, near = self.edges(data, ids)
        grasp = jnp.array([hem[0], hem[1], GRASP_Z + ecfg.grasp_height_offset])
        grasp = experts.jitter(k_grasp, grasp, ecfg.approach_noise)
        hover = experts.jitter(k_hover, grasp.at[2].add(HOVER_DZ), ecfg.hover_noise)
        # carry the hem over along a half circle about the fold line (the middle hinge), so the
        # cloth neither stretches (dragging the near half) nor bunches. The radius shrinks by
        # half a hem so that the hem ends centred on the near edge: flat pads keep the hem's
        # orientation (far edge then half a hem inside), round fingertips let it turn over
        # (half a hem outside)
        fold = data.xpos[ids.panel_body[len(ids.panel_body) // 2]]
        r0 = jnp.dot(hem - fold, axis)
        angle = jnp.deg2rad(jnp.asarray(ARC_DEG, jnp.float32))
        radius = r0 - 0.5 * cfg.fold_cloth.hem * angle / jnp.pi
        arc_pts = (fold[None, :2] + (radius * jnp.cos(angle))[:, None] * axis[None, :2]
                   + (grasp - hem)[None, :2])
        arc_z = GRASP_Z + radius * jnp.sin(angle)
        carry = jnp.concatenate([arc_pts, arc_z[:, None]], axis=1)
        place = carry[-1].at[2].set(PLACE_Z)
        place = place.at[:2].add(axis[:2] * cfg.fold_cloth.place_offset)
        place = experts.jitter(k_place, place, ecfg.approach_noise)
        retreat = place.at[2].set(RETREAT_Z)
        # close in two steps: slowly onto the hem's sides (fast fingers would tunnel into the
        # thin hem), then squeeze
        emb = get_embodiment(embodiment)
        preshape = (emb.open_q - (ids.half_width - PRESHAPE_GAP)) / (emb.open_q - emb.close_q)
        wp = jnp.concatenate([jnp.stack([data.xpos[ids.effector_body], hover, grasp, grasp]),
                              carry[:-1], jnp.stack([place, retreat])])
        n_arc = len(ARC_DEG) - 1
        cmd = jnp.array([0.0, 0.0, 0.0, preshape] + [1.0] * (n_arc + 1) + [0.0])
        half = 0.5 * ecfg.close_time
        dwell = jnp.array([0.0, 0.0, 0.0, half, half] + [0.0] * n_arc + [ecfg.close_time])
        arc = jnp.array([False, True] + [False] * (n_arc + 4))
        return experts.make_plan(k_plan, wp, cmd, dwell, ecfg, arc_moves=arc)


register(FoldCloth())
