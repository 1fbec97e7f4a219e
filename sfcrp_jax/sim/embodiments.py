"""The two embodiments: a parallel-jaw robot gripper and a two-finger human hand.

Both are a body ``effector`` on three world-axis slide joints (so its qpos is its world
position; orientation fixed with the fingers pointing down), pulled by a ``connect`` equality
towards the mocap body ``effector_target`` that the env drives. The effector thus has real
velocities, which the contacts' friction needs (a teleported mocap body drags nothing). It
carries two fingers on slide joints along world y, each driven by a position actuator; effector
and fingers are gravity-compensated. The fingers' joint value is the distance of the finger's inner surface from
the centre line, so the jaw opening is ``2 * q``. Shared names let the env treat both alike:

- bodies ``effector_target`` (mocap), ``effector``, ``finger_left`` (+y), ``finger_right`` (-y);
- joints ``finger_left_slide``, ``finger_right_slide``; actuators of the same names;
- sites ``grip_centre`` (between the fingertips), ``tip_left``, ``tip_right`` (proprio).

Only finger geoms collide (with task objects' grasped parts); palms are visual. Every
embodiment geom is in geom group ``scene.EFFECTOR_GROUP``: that is the robot/hand segmentation.
"""
from __future__ import annotations

import dataclasses
from typing import Tuple

import mujoco
import numpy as np

from sfcrp_jax.config import SimConfig
from sfcrp_jax.sim.scene import EFFECTOR_GROUP, add_box, geom_contacts

EMBODIMENTS = ("robot", "human")
PROPRIO_SITES = ("grip_centre", "tip_left", "tip_right")
FINGERS = ("finger_left", "finger_right")


@dataclasses.dataclass(frozen=True)
class Embodiment:
    """Geometry and finger drive of one embodiment (metres, newtons)."""

    name: str
    home: Tuple[float, float, float]  # effector start position (world)
    open_q: float  # finger joint value when open (half jaw opening)
    close_q: float  # finger joint target when closed (inside any object: squeezes)
    max_q: float  # joint range upper limit
    kp: float  # position actuator stiffness, N/m
    kv: float  # actuator damping, N s/m
    max_force: float  # actuator force limit, N
    finger_mass: float  # kg
    finger_reach: float  # m, finger length below the fingertip site (tip lies at z = 0)

    def finger_target(self, command):
        """Finger joint target for a gripper command in [0 (open), 1 (closed)]."""
        return self.open_q + command * (self.close_q - self.open_q)

    def add_to(self, spec: mujoco.MjSpec, cfg: SimConfig) -> None:
        # both at the origin in the model so that the connect anchor has no offset; the env's
        # reset puts them at ``home``
        spec.worldbody.add_body(name="effector_target", pos=[0, 0, 0], mocap=True)
        eff = spec.worldbody.add_body(name="effector", pos=[0, 0, 0], gravcomp=1.0)
        for axis, name in ((1, 0, 0), "x"), ((0, 1, 0), "y"), ((0, 0, 1), "z"):
            eff.add_joint(name=f"effector_{name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(axis))
        eff.add_site(name="grip_centre", pos=[0, 0, 0], size=[0.004, 0, 0])
        spec.add_equality(name="effector_follow", type=mujoco.mjtEq.mjEQ_CONNECT,
                          objtype=mujoco.mjtObj.mjOBJ_BODY, name1="effector",
                          name2="effector_target", data=[0.0] * 12, solref=[0.01, 1.0])
        for side, sign in (("left", 1.0), ("right", -1.0)):
            f = eff.add_body(name=f"finger_{side}", pos=[0, 0, 0], gravcomp=1.0)
            f.add_joint(name=f"finger_{side}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE,
                        axis=[0, sign, 0], range=[0.0, self.max_q], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                        armature=0.01)
            f.add_site(name=f"tip_{side}", pos=[0, 0, 0], size=[0.003, 0, 0])
            self._add_finger_geoms(f, side, sign, cfg)
            a = spec.add_actuator(name=f"finger_{side}_slide", target=f"finger_{side}_slide",
                                  trntype=mujoco.mjtTrn.mjTRN_JOINT)
            a.set_to_position(kp=self.kp, kv=self.kv)
            a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            a.forcerange = [-self.max_force, self.max_force]
            a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            a.ctrlrange = [0.0, self.max_q]
        self._add_palm(eff)

    # geometry; subclasses differ here
    def _add_finger_geoms(self, body, side, sign, cfg) -> None:
        raise NotImplementedError

    def _add_palm(self, body) -> None:
        raise NotImplementedError


class RobotGripper(Embodiment):
    """Grey parallel-jaw gripper with box fingers."""

    def _add_finger_geoms(self, body, side, sign, cfg):
        t, w, h = 0.006, 0.011, 0.5 * (self.finger_reach + 0.05)
        add_box(body, f"robot_{side}_pad", (0, sign * t, h - self.finger_reach), (w, t, h),
                "robot_finger", "effector", group=EFFECTOR_GROUP, mass=self.finger_mass,
                friction=[cfg.friction, 0.005, 0.0001])

    def _add_palm(self, body):
        top = 0.05
        add_box(body, "robot_palm", (0, 0, top + 0.012), (0.022, self.max_q + 0.015, 0.012),
                "robot", "visual", group=EFFECTOR_GROUP, mass=0.1)
        add_box(body, "robot_wrist", (0, 0, top + 0.07), (0.018, 0.018, 0.045),
                "robot", "visual", group=EFFECTOR_GROUP, mass=0.1)


class HumanHand(Embodiment):
    """Skin-coloured hand: ellipsoid palm, capsule thumb (+y) and index (-y), two more fingers."""

    radius = 0.009

    def _add_finger_geoms(self, body, side, sign, cfg):
        r = self.radius
        y = sign * r
        body.add_geom(name=f"hand_{side}_finger", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      fromto=[0, y, r - self.finger_reach, 0, y, 0.06], size=[r, 0, 0],
                      material="hand_finger", group=EFFECTOR_GROUP, mass=self.finger_mass,
                      friction=[cfg.friction, 0.005, 0.0001], **geom_contacts("effector"))
        if side == "right":  # middle and ring fingers curl behind the index; visual only
            for k, dx in enumerate((0.021, -0.021)):
                body.add_geom(name=f"hand_curl_{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                              fromto=[dx, y - 0.01, 0.012, dx, y - 0.012, 0.06], size=[0.0085, 0, 0],
                              material="hand_finger", group=EFFECTOR_GROUP, mass=0.005,
                              **geom_contacts("visual"))

    def _add_palm(self, body):
        body.add_geom(name="hand_palm", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, pos=[0, 0, 0.085],
                      size=[0.045, self.max_q + 0.01, 0.022], material="hand", group=EFFECTOR_GROUP,
                      mass=0.2, **geom_contacts("visual"))
        body.add_geom(name="hand_wrist", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      fromto=[0, 0, 0.1, 0.06, 0, 0.2], size=[0.025, 0, 0], material="hand",
                      group=EFFECTOR_GROUP, mass=0.2, **geom_contacts("visual"))


_REGISTRY = {
    "robot": RobotGripper(name="robot", home=(0.45, 0.0, 0.22), open_q=0.075, close_q=0.02,
                          max_q=0.08, kp=150.0, kv=8.0, max_force=12.0, finger_mass=0.05,
                          finger_reach=0.005),
    "human": HumanHand(name="human", home=(0.42, 0.05, 0.24), open_q=0.07, close_q=0.02,
                       max_q=0.08, kp=120.0, kv=6.0, max_force=10.0, finger_mass=0.04,
                       finger_reach=0.005),
}


def get_embodiment(name: str) -> Embodiment:
    if name not in _REGISTRY:
        raise ValueError(f"unknown embodiment {name!r}; expected one of {list(_REGISTRY)}")
    return _REGISTRY[name]


def seg_geoms(model) -> np.ndarray:
    """(ngeom,) bool: geom belongs to the robot gripper / human hand (``mujoco`` or ``mjx`` model)."""
    return np.asarray(model.geom_group) == EFFECTOR_GROUP


def proprio(data, site_ids) -> "jax.Array":
    """(3, 3) world positions of gripper centre, left and right fingertip (m)."""
    return data.site_xpos[np.asarray(site_ids)]
