"""Each task's own simulation settings, composed into ``SimConfig`` as ``sim.<task>`` (e.g.
``sim.open_drawer.engage_radius=0.05``). Jax-free, so ``sfcrp_jax.config`` can import them;
each task module (``sim/tasks/<task>.py``) re-exports its class as ``default_config``'s type.

Episode lengths (``episode_time``, s): the slowest expert plan over settings and embodiments
+ >= 10 %, rounded up to whole seconds (whole ``sim.length_bucket``s at 10 Hz); the slack
lets a learned policy be slower than the expert. Measured by benchmarks/expert_durations.py.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PickBowlConfig:
    """Pick Bowl (sim/tasks/pick_bowl.py)."""

    episode_time: float = 10.0  # s (expert plans end by 9.0 s)


@dataclass(frozen=True)
class OpenDrawerConfig:
    """Open Drawer (sim/tasks/open_drawer.py)."""

    open_threshold: float = 0.08  # m the drawer must be open for success
    move_threshold: float = 0.005  # m open = "started to move" (first stage: hooked)
    travel: float = 0.16  # m, slide joint range
    damping: float = 2.0  # N s/m, slide joint damping
    armature: float = 0.05  # kg, slide joint armature (stabilises the light drawer)
    pull: float = 0.12  # m the expert pulls along the slide axis (x [1, 1.15] per episode)
    hook_offset: float = 0.0  # m added to the hook point along the slide axis (tests: miss)
    episode_time: float = 7.0  # s (expert plans end by 6.0 s)
    # m: the effector (gripper centre) within this distance of the handle bar's surface is
    # "engaging" the handle; a maximal run of engaging control steps is one attempt at the
    # first stage (eval: first-try / retry hooks, the paper's Table III). The robot expert is
    # one attempt for radii 0.045-0.09 m (its back-off peaks below 0.045 m, its hover and
    # retreat stay beyond 0.094 m): 0.07 sits mid-band
    engage_radius: float = 0.07


@dataclass(frozen=True)
class FoldClothConfig:
    """Fold Cloth (sim/tasks/fold_cloth.py): a chain of hinged thin box panels + a hem the
    fingers pinch."""

    panels: int = 4  # even: the far half folds onto the near half
    length: float = 0.3  # m, near edge to far edge (without the hem)
    width: float = 0.1  # m, across the fold (the fingers pinch the hem across it)
    thickness: float = 0.008  # m
    hem: float = 0.02  # m, length of the hem panel at the far edge
    hem_thickness: float = 0.024  # m: a thick (rolled) hem that round fingertips can pinch
    density: float = 200.0  # kg/m^3
    stiffness: float = 0.001  # N m/rad per hinge (rest: flat)
    damping: float = 0.001  # N m s/rad per hinge
    armature: float = 5e-5  # kg m^2 per hinge (stabilises the light panels)
    fold_threshold: float = 0.03  # m, far-edge corner to its mirrored target (success)
    rest_height: float = 0.03  # m, far-edge corners below this = lying (not held up)
    lift_height: float = 0.04  # m, hem height = "lifted" (first stage)
    place_offset: float = 0.0  # m, release point shift along the cloth (+: to the far edge)
    episode_time: float = 10.0  # s (expert plans end by 8.4 s)
