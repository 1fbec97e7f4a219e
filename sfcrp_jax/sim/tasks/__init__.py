"""Task registry and the ``Task`` interface.

A task is one module in this package defining a ``Task`` subclass and calling ``register``.
Modules are discovered automatically, so adding a task = adding one file here. A task owns:

- its bodies (``add_to``: adds bodies/geoms to the shared scene spec; geoms use the contact roles
  of ``scene.geom_contacts`` so that only the pairs it needs exist);
- its settings (``n_settings``; ``reset_qpos``: object placement per setting with the config's
  randomisation, a pure function of a key and a traced setting index);
- its checks (``success``, ``first_stage``: booleans from an ``mjx.Data``);
- its expert (``expert_waypoints``: a waypoint plan for either embodiment, turned into actions
  by ``experts.py``);
- its settings section (``settings(cfg)``: ``cfg.<name>``, a dataclass of
  ``sim/task_configs.py`` composed into ``SimConfig``, e.g. ``sim.open_drawer.engage_radius``;
  the task module's ``default_config()`` gives its defaults), which holds its episode length in
  seconds (``episode_time``; ``episode_steps(cfg, task)`` turns it into control steps for every
  rollout).
- its phases (``phase_names``, ``phases``): the steps of the task in order (Pick Bowl: reached
  the bowl, grasped, lifted, released, succeeded), so that an evaluation says where a failed
  trial stopped; "reached" is the effector within a radius of ``grasp_point``;
- optionally, attempts at its first stage (``engaging``: the effector is at the first stage's
  target; the closed-loop evaluation counts maximal runs of engaging steps as attempts and
  splits first-stage successes into first-try and retry, the paper's Table III). Tasks that do
  not override it report no attempts (``counts_attempts`` is False).

``bind(scene)`` resolves names to ids once (outside jit); the returned object is what the
pure methods receive as ``ids``.
"""
from __future__ import annotations

import abc
import dataclasses
import importlib
import math
import pkgutil
from typing import Any, Dict, Optional

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax.config import ConfigError, SimConfig


class Task(abc.ABC):
    """One tabletop task. Subclasses set ``name``, ``task_id``, ``n_settings``."""

    name: str = ""
    task_id: int = -1
    n_settings: int = 0
    # settings with robot demonstrations (the rest are evaluation-only / human-only)
    robot_settings: tuple = ()

    def settings(self, cfg: SimConfig):
        """This task's section of ``cfg`` (``cfg.<name>``)."""
        return getattr(cfg, self.name)

    @abc.abstractmethod
    def add_to(self, spec, cfg: SimConfig) -> None:
        """Add the task's bodies to ``spec`` (a ``mujoco.MjSpec``)."""

    @abc.abstractmethod
    def bind(self, scene) -> Any:
        """Static ids (ints / numpy arrays) the pure methods need; called once per scene."""

    @abc.abstractmethod
    def reset_qpos(self, key: jax.Array, setting: jax.Array, qpos0: jax.Array, ids: Any,
                   cfg: SimConfig) -> jax.Array:
        """(nq,) initial joint positions for ``setting`` (traced int32), randomised by ``key``."""

    @abc.abstractmethod
    def success(self, data, setting: jax.Array, ids: Any, cfg: SimConfig) -> jax.Array:
        """() bool: the task is solved in state ``data``."""

    @abc.abstractmethod
    def first_stage(self, data, setting: jax.Array, ids: Any, cfg: SimConfig) -> jax.Array:
        """() bool: the first stage (e.g. object lifted) holds in state ``data``."""

    @abc.abstractmethod
    def expert_waypoints(self, key: jax.Array, data, setting: jax.Array, ids: Any,
                         embodiment: str, cfg: SimConfig):
        """An ``experts.Plan`` of waypoints for ``embodiment`` from the reset state ``data``."""

    # the task's phases in order; the last is the task solved (evaluate latches them in order)
    phase_names: tuple = ("first_stage", "succeeded")

    def phases(self, data, setting: jax.Array, ids: Any, cfg: SimConfig,
               reach_radius: float) -> jax.Array:
        """(len(phase_names),) bool: each phase's condition in state ``data`` (not latched; the
        closed-loop evaluation counts a phase once it holds at a step by which every earlier
        phase has been reached). reach_radius (m): "reached" = the effector within it of
        ``grasp_point``. Default: first stage, success."""
        return jnp.stack([self.first_stage(data, setting, ids, cfg),
                          self.success(data, setting, ids, cfg)])

    def engaging(self, data, setting: jax.Array, ids: Any, cfg: SimConfig) -> Optional[jax.Array]:
        """() bool: the effector is at the first stage's target in state ``data`` (Open Drawer:
        near the handle bar); a maximal run of engaging control steps is one attempt at the first
        stage (``evaluate.count_attempts``). Default None: the task does not count attempts."""
        return None

    @property
    def counts_attempts(self) -> bool:
        """Whether the task defines ``engaging`` (its evaluation reports first-try / retry)."""
        return type(self).engaging is not Task.engaging


def body_geoms(model, bodies) -> np.ndarray:
    """(len(bodies), ngeom) bool: the geoms of each body (an int or a sequence of ints)."""
    gb = np.asarray(model.geom_bodyid)
    return np.stack([np.isin(gb, np.atleast_1d(b)) for b in bodies])


def touching(data, geoms_a: jax.Array, geoms_b: jax.Array) -> jax.Array:
    """() bool: some geom of set a (ngeom,) bool penetrates some geom of set b in ``data``."""
    c = data._impl.contact
    g0, g1 = c.geom[:, 0], c.geom[:, 1]
    pair = (geoms_a[g0] & geoms_b[g1]) | (geoms_a[g1] & geoms_b[g0])
    return jnp.any(pair & (c.dist < 0))


def within(effector: jax.Array, point: jax.Array, radius: float) -> jax.Array:
    """() bool: the effector (3,) within ``radius`` m of ``point`` (3,)."""
    return jnp.linalg.norm(effector - point) < radius


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """(4,) MuJoCo (w, x, y, z) quaternion of a rotation by ``yaw`` radians about world z."""
    return jnp.stack([jnp.cos(0.5 * yaw), 0.0 * yaw, 0.0 * yaw, jnp.sin(0.5 * yaw)])


_TASKS: Dict[str, Task] = {}
_DISCOVERED = False


_SIM_FIELDS = {f.name for f in dataclasses.fields(SimConfig)}


def register(task: Task) -> Task:
    if not task.name or task.task_id < 0 or task.n_settings <= 0:
        raise ValueError(f"task {task!r} must set name, task_id and n_settings")
    if task.name not in _SIM_FIELDS:
        raise ValueError(f"task {task.name!r} has no SimConfig section sim.{task.name} "
                         "(add its settings dataclass to sim/task_configs.py)")
    for other in _TASKS.values():
        if other.name != task.name and other.task_id == task.task_id:
            raise ValueError(f"task id {task.task_id} of {task.name!r} already used by {other.name!r}")
    _TASKS[task.name] = task
    return task


def _discover() -> None:
    """Import every task module once (a module imported directly registers itself earlier)."""
    global _DISCOVERED
    if not _DISCOVERED:
        for info in pkgutil.iter_modules(__path__):
            importlib.import_module(f"{__name__}.{info.name}")
        _DISCOVERED = True


def get_task(name: str) -> Task:
    _discover()
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {sorted(_TASKS)}")
    return _TASKS[name]


def task_names() -> list[str]:
    _discover()
    return sorted(_TASKS)


def episode_steps(cfg: SimConfig, task: str | Task, override: int = 0) -> int:
    """Control steps per rollout of ``task`` (a name or a ``Task``): the one place gen-demos,
    the closed-loop evaluation and the benchmarks get it from.

    ``override`` > 0 (a caller's own length, e.g. ``eval.episode_steps``) wins, then
    ``cfg.episode_steps`` > 0, else the task's ``cfg.<task>.episode_time`` seconds (seconds,
    not steps, so the length covers the expert's plans, timed in seconds) at the control
    rate (``cfg.substeps * cfg.timestep`` s per step, as ``Env.dt``), rounded up.
    """
    if cfg.episode_steps < 0:
        raise ConfigError(f"sim.episode_steps={cfg.episode_steps}: expected 0 (each task's own "
                          "length) or a number of control steps > 0")
    if override > 0:
        return int(override)
    if cfg.episode_steps > 0:
        return int(cfg.episode_steps)
    task = get_task(task) if isinstance(task, str) else task
    seconds = task.settings(cfg).episode_time
    if not seconds > 0:
        raise ConfigError(f"sim.{task.name}.episode_time={seconds}: expected seconds > 0")
    # the tolerance keeps 9.0 s at 0.1 s per step 90 steps despite float rounding
    return math.ceil(seconds / (cfg.substeps * cfg.timestep) - 1e-6)
