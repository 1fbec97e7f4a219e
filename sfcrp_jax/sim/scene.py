"""Tabletop scene assembled programmatically with ``mujoco.MjSpec``.

A scene = the shared table (``base_spec``) + one embodiment (``embodiments.py``) + one task's
bodies (``tasks/``). Only geom types that both MJX collision and ``mjx.ray`` handle are used
(plane, sphere, capsule, ellipsoid, box, convex mesh) and every geom has a material, which
``mjx.ray`` needs.

Contacts are filtered by contype/conaffinity bits so that only the pairs a task needs are
generated (MJX cost grows with the number of candidate pairs):

- ``STATIC``   table top, platforms: touch task objects' support geoms only;
- ``SUPPORT``  the parts of a movable object that rest on static geoms (e.g. a bowl's base);
- ``GRASPED``  the parts of a movable object that fingers touch (e.g. a bowl's walls);
- ``EFFECTOR`` finger geoms of the gripper / hand (palms are visual only).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np

from sfcrp_jax.config import SimConfig

# contype bits
STATIC, OBJECT, EFFECTOR = 1, 2, 4
# geom group of embodiment geoms: the robot/hand segmentation flag (see embodiments.seg_geoms)
EFFECTOR_GROUP = 3

# (name, rgba) of the materials every scene declares
MATERIALS = {
    "table": (0.55, 0.42, 0.30, 1.0),
    "platform": (0.25, 0.45, 0.75, 1.0),
    "bowl": (0.85, 0.25, 0.20, 1.0),
    "bowl_alt": (0.95, 0.75, 0.15, 1.0),
    "robot": (0.30, 0.30, 0.33, 1.0),
    "robot_finger": (0.75, 0.75, 0.78, 1.0),
    "hand": (0.92, 0.72, 0.60, 1.0),
    "hand_finger": (0.85, 0.62, 0.50, 1.0),
}


def geom_contacts(role: str) -> dict:
    """contype/conaffinity keyword arguments of a geom with ``role``.

    role: "static" | "support" | "grasped" | "effector" | "visual".
    """
    table = {
        "static": (STATIC, 0),
        "support": (OBJECT, STATIC),
        "grasped": (OBJECT, EFFECTOR),
        "effector": (EFFECTOR, 0),
        "visual": (0, 0),
    }
    if role not in table:
        raise ValueError(f"unknown geom contact role {role!r}; expected one of {sorted(table)}")
    contype, conaffinity = table[role]
    return {"contype": contype, "conaffinity": conaffinity}


def add_box(body, name: str, pos: Sequence[float], half: Sequence[float], material: str,
            role: str, **kw) -> None:
    """Add a box geom (half-sizes in metres) with the contact bits of ``role``."""
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(pos), size=list(half),
                  material=material, **geom_contacts(role), **kw)


def base_spec(cfg: SimConfig) -> mujoco.MjSpec:
    """Physics options, materials, lights and the table top (a plane at z = 0)."""
    spec = mujoco.MjSpec()
    spec.modelname = "sfcrp_tabletop"
    opt = spec.option
    opt.timestep = cfg.timestep
    opt.iterations = cfg.solver_iterations
    opt.ls_iterations = cfg.ls_iterations
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    for name, rgba in MATERIALS.items():
        spec.add_material(name=name, rgba=list(rgba))
    spec.worldbody.add_light(name="top", pos=[0.4, 0.0, 1.5], dir=[0, 0, -1])
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.5, 1.5, 0.05],
                            material="table", friction=[cfg.friction, 0.005, 0.0001],
                            **geom_contacts("static"))
    return spec


@dataclasses.dataclass(frozen=True)
class Scene:
    """A compiled scene: the C model (for ``mujoco`` tools) and names resolved to ids."""

    mj_model: mujoco.MjModel
    task: str
    embodiment: str
    n_pairs: int  # candidate collision pairs after contype/conaffinity filtering

    def body(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise KeyError(f"scene {self.task}/{self.embodiment} has no body {name!r}")
        return i

    def site(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, name)
        if i < 0:
            raise KeyError(f"scene {self.task}/{self.embodiment} has no site {name!r}")
        return i

    def joint_qpos(self, name: str) -> int:
        """qpos address of joint ``name``."""
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if i < 0:
            raise KeyError(f"scene {self.task}/{self.embodiment} has no joint {name!r}")
        return int(self.mj_model.jnt_qposadr[i])

    def joint_dof(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if i < 0:
            raise KeyError(f"scene {self.task}/{self.embodiment} has no joint {name!r}")
        return int(self.mj_model.jnt_dofadr[i])


def count_collision_pairs(m: mujoco.MjModel) -> int:
    """Geom pairs that pass MuJoCo's filter (different bodies, not both static, bit match)."""
    body = m.geom_bodyid
    static = np.array([m.body_weldid[b] == 0 for b in body])
    ct, ca = m.geom_contype, m.geom_conaffinity
    n = 0
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if body[i] == body[j] or (static[i] and static[j]):
                continue
            if (ct[i] & ca[j]) or (ct[j] & ca[i]):
                n += 1
    return n + m.npair


def build_scene(task: str, embodiment: str, cfg: SimConfig) -> Scene:
    """Compile the scene of ``task`` with ``embodiment`` ("robot" | "human")."""
    from sfcrp_jax.sim.embodiments import get_embodiment
    from sfcrp_jax.sim.tasks import get_task

    spec = base_spec(cfg)
    get_embodiment(embodiment).add_to(spec, cfg)
    get_task(task).add_to(spec, cfg)
    m = spec.compile()
    return Scene(mj_model=m, task=task, embodiment=embodiment, n_pairs=count_collision_pairs(m))

