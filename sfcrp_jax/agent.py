"""Deploy-time SFCrP runner: flow cadence, skip-near-grasp, flow-state-action alignment.

The core is a pure, jittable ``agent_step(state, obs, key) -> (state, action, info)`` built by
``make_agent_step(flow_fn, plan_fn, cfg)`` (one environment) or ``make_batched_agent_step``
(E environments, models run batched and only at steps where some environment needs them) over
two model functions:

- ``flow_fn(cloud (N, C), mask (N,), proprio (3, 3), task_id, key) -> (flow_start (Q, 3),
  flow (Q, T, 3), flow_mask (Q,))``: world query starts and displacements predicted at the
  current state (SFCr with in-box grid queries);
- ``plan_fn(raw, key) -> (H, A)`` absolute actions from one raw policy sample (the layout of
  ``sfcrp_jax.policy`` without the batch axis: points/points_mask/proprio of
  (s_f, s_{t-1}, s_t), flow_start, flow, flow_mask, offset = t - f).

Per control step t: the flow is re-predicted every ``flow_every`` steps (and at t = 0) unless the
current plan closes the gripper within the next ``skip_window`` steps (skip-near-grasp, allowed only
while the offset t - f stays inside the trained range until the next check); the policy re-plans
every ``n_action`` steps with the newest flow and the offset t - f, the plan being the H actions
from s_f; the action returned is the plan's entry for step t (absolute gripper target + command).
Without flow (DP3 baseline) the "flow state" is s_{t - fixed_offset}.
``sfcrp_jax.deploy.SFCrPAgent`` wraps it with trained SFCr / FCrP parameters.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from sfcrp_jax.batching import chunked_vmap
from sfcrp_jax.config import Config, FCrPConfig, InferConfig
from sfcrp_jax.run_checks import check_cadence, replan_offset_max

FlowFn = Callable[..., tuple[jax.Array, jax.Array]]
PlanFn = Callable[[dict, jax.Array], jax.Array]


class AgentObs(NamedTuple):
    """What the agent sees each step: cloud (N, C) world, mask (N,), proprio (3, 3) world."""

    cloud: jax.Array
    mask: jax.Array
    proprio: jax.Array


class AgentState(NamedTuple):
    """t: () steps taken; flow_step: () f; state_f / prev: AgentObs at s_f and s_{t-1};
    flow_start (Q, 3) + flow (Q, T, 3) + flow_mask (Q,); plan (H, A) absolute from plan_step;
    task_id ()."""

    t: jax.Array
    flow_step: jax.Array
    state_f: AgentObs
    prev: AgentObs
    flow_start: jax.Array
    flow: jax.Array
    flow_mask: jax.Array
    plan: jax.Array
    plan_step: jax.Array
    task_id: jax.Array


def init_state(obs: AgentObs, task_id, n_queries: int, flow_horizon: int,
               cfg: FCrPConfig) -> AgentState:
    """Empty state before step 0 (no flow, no plan; the gripper held open)."""
    zero = jnp.zeros((), jnp.int32)
    return AgentState(t=zero, flow_step=zero, state_f=obs, prev=obs,
                      flow_start=jnp.zeros((n_queries, 3), jnp.float32),
                      flow=jnp.zeros((n_queries, flow_horizon, 3), jnp.float32),
                      flow_mask=jnp.zeros((n_queries,), bool),
                      plan=jnp.zeros((cfg.horizon, cfg.action_dim), jnp.float32),
                      plan_step=zero, task_id=jnp.asarray(task_id, jnp.int32))


def plan_closes_gripper(plan: jax.Array, index: jax.Array, window: int,
                        threshold: float) -> jax.Array:
    """() bool: the gripper is open at plan[index - 1] and closed somewhere in
    plan[index:index + window] (indices clipped to the plan)."""
    h = plan.shape[0]
    cmds = plan[jnp.clip(index + jnp.arange(window), 0, h - 1), 3]
    now = plan[jnp.clip(index - 1, 0, h - 1), 3]
    return (now <= threshold) & jnp.any(cmds > threshold)


def flow_due(state: AgentState, cfg: FCrPConfig) -> tuple[jax.Array, jax.Array]:
    """(predict, skipped) () bools for step ``state.t``: cadence, skip-near-grasp, offset bound."""
    t = state.t
    due = (t % cfg.flow_every) == 0
    near = plan_closes_gripper(state.plan, t - state.plan_step, cfg.skip_window,
                               cfg.gripper_closed_above)
    # after a skip, re-plans until the next check use offsets up to t - f + flow_every - gcd
    in_range = ((t - state.flow_step) + replan_offset_max(cfg.flow_every, cfg.n_action)
                < cfg.max_offset)
    skip = due & (t > 0) & cfg.skip_near_grasp & near & in_range
    return due & ~skip, skip


def _where_env(pred: jax.Array, new, old):
    """Per-environment select of two batched pytrees (pred (E,))."""
    def pick(a, b):
        return jnp.where(pred.reshape(pred.shape + (1,) * (a.ndim - 1)), a, b)
    return jax.tree.map(pick, new, old)


def _only_where_needed(pred: jax.Array, fn: Callable, states):
    """``fn(states)`` for the environments where ``pred`` (E,) holds, the others unchanged;
    nothing is computed when it holds nowhere (the models run only on their cadence)."""
    return jax.lax.cond(jnp.any(pred), lambda s: _where_env(pred, fn(s), s), lambda s: s, states)


def make_batched_agent_step(flow_fn: FlowFn, plan_fn: PlanFn, cfg: FCrPConfig) -> Callable:
    """Pure ``step(states, obs, keys) -> (states, actions (E, A), info)`` for E environments
    (every leaf with a leading axis E; keys (E,)). The flow model and the policy run, batched
    over all environments, only at steps where at least one environment needs them, so a
    synchronised rollout pays for SFCr every ``flow_every`` steps and for FCrP every
    ``n_action`` steps. info: dict of (E,) arrays predicted_flow, skipped_flow, replanned,
    offset (t - f at this step). ``cfg.flow_chunk`` > 0: SFCr runs on that many
    environments at a time (``lax.map``), same flows, bounded memory."""
    use_flow = cfg.use_flow
    if cfg.flow_chunk < 0:
        raise ValueError(f"FCrPConfig.flow_chunk={cfg.flow_chunk}: expected >= 0")
    check_cadence(cfg)  # re-plans only at offsets t - f the policy trained on

    def new_flow(s: AgentState, obs: AgentObs, key):
        start, flow, fmask = flow_fn(obs.cloud, obs.mask, obs.proprio, s.task_id, key)
        return s._replace(flow_start=start.astype(s.flow_start.dtype),
                          flow=flow.astype(s.flow.dtype), flow_mask=fmask, flow_step=s.t,
                          state_f=obs)

    def new_plan(s: AgentState, prev: AgentObs, obs: AgentObs, key):
        f = s.state_f
        raw = dict(points=jnp.stack([f.cloud, prev.cloud, obs.cloud]),
                   points_mask=jnp.stack([f.mask, prev.mask, obs.mask]),
                   proprio=jnp.stack([f.proprio, prev.proprio, obs.proprio]),
                   flow_start=s.flow_start, flow=s.flow, flow_mask=s.flow_mask,
                   offset=s.t - s.flow_step)
        return s._replace(plan=plan_fn(raw, key).astype(s.plan.dtype), plan_step=s.flow_step)

    def no_flow_state(s: AgentState, prev: AgentObs, obs: AgentObs):
        back = jnp.minimum(s.t, max(cfg.fixed_offset, 0))
        return s._replace(flow_step=(s.t - back).astype(jnp.int32),
                          state_f=prev if cfg.fixed_offset > 0 else obs)

    def step(states: AgentState, obs: AgentObs, keys: jax.Array):
        k_flow, k_plan = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
        prev = _where_env(states.t == 0, obs, states.prev)
        if use_flow:
            predict, skipped = jax.vmap(lambda s: flow_due(s, cfg))(states)
            states = _only_where_needed(predict, lambda s: chunked_vmap(
                new_flow, cfg.flow_chunk)(s, obs, k_flow), states)
        else:
            predict = skipped = jnp.zeros(states.t.shape, bool)
            states = jax.vmap(no_flow_state)(states, prev, obs)
        replan = (states.t % cfg.n_action) == 0
        offset = states.t - states.flow_step
        states = _only_where_needed(
            replan, lambda s: jax.vmap(new_plan)(s, prev, obs, k_plan), states)
        index = jnp.clip(states.t - states.plan_step, 0, cfg.horizon - 1)
        actions = states.plan[jnp.arange(index.shape[0]), index]
        info = dict(predicted_flow=predict, skipped_flow=skipped, replanned=replan,
                    offset=offset)
        return states._replace(t=states.t + 1, prev=obs), actions, info

    return step


def make_agent_step(flow_fn: FlowFn, plan_fn: PlanFn, cfg: FCrPConfig) -> Callable:
    """Pure ``agent_step(state, obs, key) -> (state, action (A,), info)`` for one environment
    (``make_batched_agent_step`` with E = 1, so a model runs only at its own steps); jit it.
    A ``jax.vmap`` of it is correct but runs both models every step (cond becomes select):
    use ``make_batched_agent_step`` for many environments.
    """
    batched = make_batched_agent_step(flow_fn, plan_fn, cfg)

    def agent_step(state: AgentState, obs: AgentObs, key: jax.Array):
        add = lambda x: jnp.asarray(x)[None]  # noqa: E731
        states, actions, info = batched(jax.tree.map(add, state), jax.tree.map(add, obs),
                                        key[None])
        first = lambda x: x[0]  # noqa: E731
        return jax.tree.map(first, states), actions[0], jax.tree.map(first, info)

    return agent_step


def make_flow_fn(sfcr_params, config: Config, n_crop: Optional[int] = None) -> FlowFn:
    """SFCr as a ``FlowFn``: grid queries from the box crop around the gripper (``config.query``),
    one forward pass: query starts (Q, 3), displacements (Q, T, 3) and the query mask."""
    from sfcrp_jax.flow import box_queries
    from sfcrp_jax.nn.sfcr import sfcr_offsets

    n_crop = n_crop or config.fcrp.n_crop_points

    def flow_fn(cloud, mask, proprio, task_id, key):
        del key  # SFCr is deterministic at execution
        queries, qmask = box_queries(cloud, mask, proprio[0], config.query, n_crop)
        off = sfcr_offsets(sfcr_params, cloud, mask, queries, qmask, task_id, config=config.sfcr)
        return queries, off, qmask

    return flow_fn


def make_plan_fn(policy_params, norm, config: Config,
                 infer: Optional[InferConfig] = None) -> PlanFn:
    """FCrP as a ``PlanFn`` (one sample, absolute actions); ``infer``: how its UNet is computed
    (default ``sfcrp_jax.infer.MODULE``, the flax module; policy_params prepared for it)."""
    from sfcrp_jax.infer import MODULE
    from sfcrp_jax.nn.fcrp import FCrPNet
    from sfcrp_jax.policy import make_act_fn

    act = make_act_fn(FCrPNet(config.fcrp), config.diffusion, infer or MODULE)

    def plan_fn(raw, key):
        batch = jax.tree.map(lambda x: jnp.asarray(x)[None], raw)
        return act(policy_params, norm, batch, key)[0]

    return plan_fn
