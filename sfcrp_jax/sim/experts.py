"""Scripted experts: waypoint plans turned into actions with per-episode noise.

A task describes an episode as waypoints of the effector (gripper centre, world metres) with a
gripper command and a dwell time each (``Task.expert_waypoints``); ``make_plan`` times the moves
for one embodiment: nominal speed times a random per-episode factor, a random pause at every
waypoint, the embodiment's time profile (robot: cosine ease; human: minimum jerk, faster, with a
sideways arc on long moves). ``plan_action`` reads the plan at a time: a pure function, vmapped
over environments and scanned over time like any policy.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from sfcrp_jax.config import ExpertConfig, SimConfig

PROFILES = ("cosine", "minjerk")


@struct.dataclass
class Plan:
    """Keyframes of one episode: the effector reaches ``pos[k]`` at ``times[k]``.

    pos (K, 3) m; cmd (K,) gripper command held while moving towards keyframe k (0 open,
    1 closed); times (K,) s, non-decreasing, ``times[0] = 0``; dwell (K,) s the effector stays
    at keyframe k-1 before moving to k; arc (K, 3) m, sideways bulge of the move to keyframe k.
    """

    pos: jax.Array
    cmd: jax.Array
    times: jax.Array
    dwell: jax.Array
    arc: jax.Array

    @property
    def duration(self) -> jax.Array:
        return self.times[..., -1]


def expert_config(cfg: SimConfig, embodiment: str) -> ExpertConfig:
    if embodiment == "robot":
        return cfg.robot_expert
    if embodiment == "human":
        return cfg.human_expert
    raise ValueError(f"unknown embodiment {embodiment!r}; expected 'robot' or 'human'")


def jitter(key: jax.Array, x: jax.Array, half: float, dims: int = 2) -> jax.Array:
    """``x`` (3,) with uniform noise in [-half, half] added to its first ``dims`` coordinates."""
    noise = jax.random.uniform(key, (dims,), minval=-half, maxval=half)
    return x.at[:dims].add(noise)


def make_plan(key: jax.Array, pos: jax.Array, cmd: jax.Array, dwell: jax.Array,
              ecfg: ExpertConfig, arc_moves: jax.Array | None = None) -> Plan:
    """Time the waypoints ``pos`` (K, 3) for one embodiment.

    cmd (K,): command while moving to each waypoint; dwell (K,) s: time spent at the previous
    waypoint before moving (e.g. the gripper closing), added to the move; arc_moves (K,) bool:
    moves that bulge sideways by ``ecfg.arc_height`` (perpendicular to the move, horizontal).
    """
    if ecfg.profile not in PROFILES:
        raise ValueError(f"expert profile {ecfg.profile!r}; expected one of {PROFILES}")
    k_speed, k_pause, k_arc = jax.random.split(key, 3)
    n = pos.shape[0]
    factor = jax.random.uniform(k_speed, (), minval=1.0 - ecfg.speed_jitter,
                                maxval=1.0 + ecfg.speed_jitter)
    dist = jnp.linalg.norm(jnp.diff(pos, axis=0), axis=-1)
    move = jnp.maximum(dist / (ecfg.speed * factor), jnp.where(dist > 0, ecfg.min_segment, 0.0))
    pause = jax.random.uniform(k_pause, (n - 1,), minval=0.0, maxval=ecfg.pause_max)
    dwell = dwell.at[1:].add(pause)
    seg = move + dwell[1:]
    times = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(seg)])
    d = jnp.diff(pos, axis=0)
    side = jnp.stack([-d[:, 1], d[:, 0], jnp.zeros_like(d[:, 0])], axis=-1)
    side = side / jnp.maximum(jnp.linalg.norm(side, axis=-1, keepdims=True), 1e-6)
    sign = jnp.where(jax.random.bernoulli(k_arc, 0.5), 1.0, -1.0)
    if arc_moves is None:
        arc_moves = jnp.zeros((n,), bool)
    arc = jnp.concatenate([jnp.zeros((1, 3)), side * (sign * ecfg.arc_height)], axis=0)
    arc = arc * arc_moves[:, None]
    return Plan(pos=pos, cmd=cmd, times=times, dwell=dwell, arc=arc)


def _profile(s: jax.Array, profile: str) -> jax.Array:
    if profile == "minjerk":
        return s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)
    return 0.5 - 0.5 * jnp.cos(jnp.pi * s)


def plan_action(plan: Plan, t: jax.Array, profile: str) -> jax.Array:
    """(4,) action at time ``t`` (s): effector target position (3, world m) + gripper command."""
    n = plan.times.shape[0]
    k = jnp.clip(jnp.searchsorted(plan.times, t, side="right"), 1, n - 1)  # moving towards k
    t0, t1 = plan.times[k - 1] + plan.dwell[k], plan.times[k]
    s = jnp.clip((t - t0) / jnp.maximum(t1 - t0, 1e-6), 0.0, 1.0)
    w = _profile(s, profile)
    p = plan.pos[k - 1] + w * (plan.pos[k] - plan.pos[k - 1]) + jnp.sin(jnp.pi * s) * plan.arc[k]
    done = t >= plan.times[-1]
    p = jnp.where(done, plan.pos[-1], p)
    c = jnp.where(done, plan.cmd[-1], plan.cmd[k])
    return jnp.concatenate([p, c[None]])
