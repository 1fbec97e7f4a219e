"""Task registry and the ``Task`` interface.

A task is one module in this package defining a ``Task`` subclass and calling ``register``.
Modules are discovered automatically, so adding a task = adding one file here. A task owns:

- its bodies (``add_to``: adds bodies/geoms to the shared scene spec; geoms use the contact roles
  of ``scene.geom_contacts`` so that only the pairs it needs exist);
- its settings (``n_settings``; ``reset_qpos``: object placement per setting with the config's
  randomisation, a pure function of a key and a traced setting index);
- its checks (``success``, ``first_stage``: booleans from an ``mjx.Data``);
- its expert (``expert_waypoints``: a waypoint plan for either embodiment, turned into actions
  by ``experts.py``).

``bind(scene)`` resolves names to ids once (outside jit); the returned object is what the
pure methods receive as ``ids``.
"""
from __future__ import annotations

import abc
import importlib
import pkgutil
from typing import Any, Dict

import jax
import jax.numpy as jnp

from sfcrp_jax.config import SimConfig


class Task(abc.ABC):
    """One tabletop task. Subclasses set ``name``, ``task_id``, ``n_settings``."""

    name: str = ""
    task_id: int = -1
    n_settings: int = 0
    # settings with robot demonstrations (the rest are evaluation-only / human-only)
    robot_settings: tuple = ()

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


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """(4,) MuJoCo (w, x, y, z) quaternion of a rotation by ``yaw`` radians about world z."""
    return jnp.stack([jnp.cos(0.5 * yaw), 0.0 * yaw, 0.0 * yaw, jnp.sin(0.5 * yaw)])


_TASKS: Dict[str, Task] = {}
_DISCOVERED = False


def register(task: Task) -> Task:
    if not task.name or task.task_id < 0 or task.n_settings <= 0:
        raise ValueError(f"task {task!r} must set name, task_id and n_settings")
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
