"""Batched MJX environment: pure ``reset(key, setting)`` / ``step(state, action)`` on a State.

One ``Env`` = one compiled scene (task + embodiment) on the MJX JAX backend. Its methods are pure
functions of arrays for a single environment; batch them with ``jax.vmap`` and run episodes with
``rollout`` (a ``lax.scan`` over control steps), so that a whole closed loop
(policy -> step -> camera) is one jitted function with static shapes.

Action (4,): effector target position (world m; clipped to the reachable box and moved towards at
most ``max_speed``) + gripper command in [0 (open), 1 (closed)]. One control step runs
``cfg.substeps`` physics steps, the mocap effector moving linearly to the target over them.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from sfcrp_jax.sim.mjx_quiet import mjx

from sfcrp_jax.batching import chunked_vmap
from sfcrp_jax.config import SimConfig
from sfcrp_jax.sim import embodiments, experts
from sfcrp_jax.sim.scene import Scene, build_scene
from sfcrp_jax.sim.tasks import get_task

ACTION_DIM = 4
# Environments stepped at once on a CPU backend. jaxlib's batched LAPACK Cholesky (MJX's Newton
# solver factorises every environment's constraint Hessian) splits a large batch into tasks on
# the CPU thread pool and waits for them from a thread of that pool; two such factorisations at
# once inside a loop can occupy every thread of a small pool and wait forever (2 cores: batch
# 128 deadlocks, 64 runs; docs/design.md, "Simulation suite"). Accelerators vmap every environment.
CPU_ENV_CHUNK = 32


def vmap_envs(fn: Callable) -> Callable:
    """``jax.vmap(fn)`` over the leading (environment) axis of every argument; on a CPU backend
    with more than ``CPU_ENV_CHUNK`` environments, in chunks of that many
    (``batching.chunked_vmap``: the same per-environment results; ``CPU_ENV_CHUNK`` says why)."""
    return chunked_vmap(fn, CPU_ENV_CHUNK if jax.default_backend() == "cpu" else 0)


@struct.dataclass
class State:
    """One environment. data: the ``mjx.Data`` (poses in ``xpos``/``xquat``/``xmat``,
    ``geom_xpos``/``geom_xmat``); setting () int32; t () int32 control steps taken;
    proprio (3, 3) gripper centre + left/right fingertip (m); lifted () bool first stage reached
    at any step so far; success () bool task solved now; key: PRNG key of this environment.
    """

    data: mjx.Data
    setting: jax.Array
    t: jax.Array
    proprio: jax.Array
    lifted: jax.Array
    success: jax.Array
    key: jax.Array


@struct.dataclass
class Frame:
    """What a rollout records per control step (after the step): enough for the camera
    (geom poses), the tracks (body poses) and the dataset (proprio, action, flags)."""

    geom_xpos: jax.Array  # (ngeom, 3)
    geom_xmat: jax.Array  # (ngeom, 3, 3)
    xpos: jax.Array  # (nbody, 3)
    xquat: jax.Array  # (nbody, 4)
    proprio: jax.Array  # (3, 3)
    action: jax.Array  # (4,)
    lifted: jax.Array  # () bool
    success: jax.Array  # () bool


# a policy maps (its carry, state) -> (new carry, action (4,))
Policy = Callable[[Any, State], Tuple[Any, jax.Array]]


class Env:
    """A task scene with one embodiment. Static data (model, ids) live on the instance."""

    def __init__(self, cfg: SimConfig, task: Optional[str] = None, embodiment: Optional[str] = None):
        self.cfg = cfg
        self.task = get_task(task or cfg.task)
        self.embodiment = embodiments.get_embodiment(embodiment or cfg.embodiment)
        self.scene: Scene = build_scene(self.task.name, self.embodiment.name, cfg)
        m = self.scene.mj_model
        self.mj_model = m
        self.model = mjx.put_model(m, impl="jax")
        self.ids = self.task.bind(self.scene)
        self.seg = embodiments.seg_geoms(m)  # (ngeom,) bool robot/hand geoms
        self.proprio_sites = np.array([self.scene.site(s) for s in embodiments.PROPRIO_SITES])
        self.finger_qpos = np.array([self.scene.joint_qpos(f"{f}_slide") for f in embodiments.FINGERS])
        self.effector_qpos = np.array([self.scene.joint_qpos(f"effector_{a}") for a in "xyz"])
        self.dt = cfg.substeps * cfg.timestep  # s per control step
        self._data0 = mjx.make_data(self.model, impl="jax")

    @property
    def fps(self) -> float:
        return 1.0 / self.dt

    # ------------------------------------------------------------------ pure functions
    def reset(self, key: jax.Array, setting: jax.Array) -> State:
        """Initial state of ``setting`` (int, may be traced), randomised by ``key``."""
        setting = jnp.asarray(setting, jnp.int32)
        k_task, k_home, k_env = jax.random.split(key, 3)
        qpos = self.task.reset_qpos(k_task, setting, jnp.asarray(self.mj_model.qpos0), self.ids,
                                    self.cfg)
        home = jnp.asarray(self.embodiment.home) + jax.random.uniform(
            k_home, (3,), minval=-self.cfg.home_noise, maxval=self.cfg.home_noise)
        qpos = qpos.at[self.finger_qpos].set(self.embodiment.open_q).at[self.effector_qpos].set(home)
        ctrl = jnp.full((self.mj_model.nu,), self.embodiment.open_q)
        d = self._data0.replace(qpos=qpos, mocap_pos=home[None], ctrl=ctrl)
        # positions only: step() recomputes contacts and forces from qpos/qvel anyway, and
        # kinematics compiles far faster than a full forward pass
        d = mjx.kinematics(self.model, d)
        return self._observe(State(data=d, setting=setting, t=jnp.zeros((), jnp.int32),
                                   proprio=jnp.zeros((3, 3)), lifted=jnp.zeros((), bool),
                                   success=jnp.zeros((), bool), key=k_env))

    def step(self, state: State, action: jax.Array) -> State:
        """Advance one control step under ``action`` (4,)."""
        cfg = self.cfg
        d = state.data
        target = jnp.clip(action[:3], jnp.asarray(cfg.effector_min), jnp.asarray(cfg.effector_max))
        start = d.mocap_pos[0]
        delta = target - start
        dist = jnp.linalg.norm(delta)
        delta = delta * jnp.minimum(1.0, cfg.max_speed * self.dt / jnp.maximum(dist, 1e-9))
        command = jnp.clip(action[3], 0.0, 1.0)
        ctrl = jnp.full((self.mj_model.nu,), self.embodiment.finger_target(command))

        def physics(d, i):
            frac = (i + 1).astype(jnp.float32) / cfg.substeps
            d = d.replace(mocap_pos=(start + frac * delta)[None], ctrl=ctrl)
            return mjx.step(self.model, d), None

        d, _ = jax.lax.scan(physics, d, jnp.arange(cfg.substeps))
        return self._observe(state.replace(data=d, t=state.t + 1))

    def _observe(self, state: State) -> State:
        d = state.data
        lifted = self.task.first_stage(d, state.setting, self.ids, self.cfg)
        return state.replace(
            proprio=embodiments.proprio(d, self.proprio_sites),
            lifted=state.lifted | lifted,
            success=self.task.success(d, state.setting, self.ids, self.cfg))

    def frame(self, state: State, action: jax.Array) -> Frame:
        d = state.data
        return Frame(geom_xpos=d.geom_xpos, geom_xmat=d.geom_xmat, xpos=d.xpos, xquat=d.xquat,
                     proprio=state.proprio, action=action, lifted=state.lifted,
                     success=state.success)

    def rollout(self, policy: Policy, carry: Any, state: State, n_steps: int
                ) -> Tuple[State, Frame]:
        """Run ``n_steps`` control steps; returns the final state and per-step Frames (T, ...).

        Frame t holds the state the policy observed at step t (frame 0 = ``state``) and the
        action it chose there, as a demonstration stores them.
        """
        def body(c, _):
            carry, state = c
            carry, action = policy(carry, state)
            return (carry, self.step(state, action)), self.frame(state, action)

        (_, state), frames = jax.lax.scan(body, (carry, state), None, length=n_steps)
        return state, frames

    # ------------------------------------------------------------------ experts
    def expert_plan(self, key: jax.Array, state: State) -> experts.Plan:
        """The scripted expert's plan for this embodiment from the reset ``state``."""
        return self.task.expert_waypoints(key, state.data, state.setting, self.ids,
                                          self.embodiment.name, self.cfg)

    def expert_policy(self) -> Policy:
        """Policy whose carry is an ``experts.Plan``: follows it in time (state.t * dt)."""
        profile = experts.expert_config(self.cfg, self.embodiment.name).profile

        def policy(plan, state):
            # the target for the end of this control step
            return plan, experts.plan_action(plan, (state.t + 1) * self.dt, profile)

        return policy

    def expert_start(self, key: jax.Array, setting: jax.Array) -> Tuple[State, experts.Plan]:
        """Reset one environment and plan its scripted expert (vmap over ``key``/``setting``)."""
        k_reset, k_plan = jax.random.split(key)
        state = self.reset(k_reset, setting)
        return state, self.expert_plan(k_plan, state)

    def expert_episode(self, key: jax.Array, setting: jax.Array, n_steps: int
                       ) -> Tuple[State, Frame, experts.Plan]:
        """Reset + expert rollout of one environment (vmap over ``key``/``setting``)."""
        state, plan = self.expert_start(key, setting)
        final, frames = self.rollout(self.expert_policy(), plan, state, n_steps)
        return final, frames, plan

    # ------------------------------------------------------------------ compiled, batched
    @functools.lru_cache(maxsize=None)
    def batched_expert_start(self):
        """jit(vmap(expert_start)): (keys (B,), settings (B,)) -> (States, Plans)."""
        return jax.jit(vmap_envs(self.expert_start))

    @functools.lru_cache(maxsize=None)
    def batched_plan_rollout(self, n_steps: int):
        """jit(vmap): (States (B,), Plans (B,)) -> (final States, Frames (B, n_steps)) of the
        expert policy following the given plans. Compiled once per (n_steps, B), shared by every
        caller of this Env (gen-demos, tests, benchmarks)."""
        policy = self.expert_policy()
        return jax.jit(vmap_envs(lambda s, p: self.rollout(policy, p, s, n_steps)))
