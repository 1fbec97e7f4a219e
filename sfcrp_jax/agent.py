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
``SFCrPAgent`` wraps it with trained SFCr / FCrP parameters.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from sfcrp_jax.config import Config, FCrPConfig
from sfcrp_jax.run_checks import (SAMPLER_FIELDS, check_cadence, check_flow_run,
                                  check_flow_run_given, replan_offset_max)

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


def _batched(fn: Callable, chunk: int, *xs):
    """``jax.vmap(fn)(*xs)``, or with ``chunk`` > 0 ``lax.map`` over chunks of that many
    environments (the last chunk may be smaller)."""
    if chunk <= 0:
        return jax.vmap(fn)(*xs)
    return jax.lax.map(lambda a: fn(*a), xs, batch_size=chunk)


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
            states = _only_where_needed(predict, lambda s: _batched(
                new_flow, cfg.flow_chunk, s, obs, k_flow), states)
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


def make_plan_fn(policy_params, norm, config: Config) -> PlanFn:
    """FCrP as a ``PlanFn`` (one sample, absolute actions)."""
    from sfcrp_jax.nn.fcrp import FCrPNet
    from sfcrp_jax.policy import make_act_fn

    act = make_act_fn(FCrPNet(config.fcrp), config.diffusion)

    def plan_fn(raw, key):
        batch = jax.tree.map(lambda x: jnp.asarray(x)[None], raw)
        return act(policy_params, norm, batch, key)[0]

    return plan_fn


def _jitted_step(models: Callable, cfg: FCrPConfig) -> Callable:
    """``jit(step(params, state, obs, key))``: the agent step of ``models(params)``."""
    from sfcrp_jax.packed_leaves import unpacked
    from sfcrp_jax.policy import act_compiler_options

    def step(params, state, obs, key):
        return make_agent_step(*models(unpacked(params)), cfg)(state, obs, key)

    return jax.jit(step, compiler_options=act_compiler_options(cfg))


PARAMS_AS = ("constants", "arguments")  # SFCrPAgent.from_params: how the step gets weights
# SAMPLER_FIELDS (run_checks): the DiffusionConfig fields a deployed policy may change
# (SFCrPAgent.from_runs(sampler=)): how the trained denoiser is sampled, never the schedule
# or prediction it was trained for


def _trained_models(p, config: Config) -> tuple[Optional[FlowFn], PlanFn]:
    """(flow_fn, plan_fn) of trained params p = {sfcr, policy (prepared), norm}."""
    flow = make_flow_fn(p["sfcr"], config) if config.fcrp.use_flow else None
    return flow, make_plan_fn(p["policy"], p["norm"], config)


@functools.lru_cache(maxsize=8)
def trained_step_fn(config: Config) -> Callable:
    """The jitted step of ``SFCrPAgent.from_params(..., params_as="arguments")`` agents of
    ``config``, shared by all of them: params {sfcr, policy, norm} (packed or not) are its
    first argument."""
    return _jitted_step(lambda p: _trained_models(p, config), config.fcrp)


class SFCrPAgent:
    """Stateful convenience wrapper for one environment (or a vmapped batch via ``step_fn``).

    ``agent = SFCrPAgent.from_params(...)`` (or ``from_runs``); ``agent.reset(obs, task_id)``;
    ``action = agent.act(obs)`` each control step. The jitted pure core is
    ``agent.step_fn(agent.params, state, obs, key)``; for batched simulation use
    ``make_batched_agent_step``.

    models(params) -> (flow_fn, plan_fn) builds the models inside the jitted step. Models
    without params (tests): ``SFCrPAgent(lambda _: (flow_fn, plan_fn), None, cfg, ...)``.
    """

    def __init__(self, models: Callable[[Any], tuple[Optional[FlowFn], PlanFn]], params,
                 cfg: FCrPConfig, n_queries: int, flow_horizon: int, seed: int = 0,
                 step_fn: Optional[Callable] = None):
        """step_fn: the jitted step of these models, if one exists already (``from_params``
        shares one per config); by default it is jitted here."""
        self.cfg = cfg
        self.n_queries, self.flow_horizon = n_queries, flow_horizon
        self.params = params
        self.step_fn = step_fn or _jitted_step(models, cfg)
        self.key = jax.random.PRNGKey(seed)
        self.state: Optional[AgentState] = None
        self.last_info: dict[str, Any] = {}

    @classmethod
    def from_params(cls, sfcr_params, policy_params, norm, config: Config, seed: int = 0,
                    params_as: str = "constants"):
        """From trained params (sfcr_params may be None without flow); the policy's are
        prepared for inference once, here. params_as:

        - ``"constants"``: compiled into this agent's step (jax embeds closed-over arrays in
          the program), so a call passes only the state, observation and key: the fastest
          control step (bf16 act at batch 1, DP3 dims, H100: 3.57 ms against 4.01 with the
          weights as arguments; benchmarks/README.md, "Thirty-sixth session"), at the cost of
          one compilation per agent, holding the weights (~0.5-1 GB at DP3's dims);
        - ``"arguments"``: passed to one jitted step shared by every agent of ``config``
          (``trained_step_fn``), their small leaves packed into one array per dtype
          (``packed_leaves``: ~40 arrays per call instead of ~150; 3.90 ms above): swapping
          checkpoints recompiles nothing.
        """
        from sfcrp_jax.packed_leaves import pack_leaves
        from sfcrp_jax.policy import prepared_params

        if params_as not in PARAMS_AS:
            raise ValueError(f"SFCrPAgent.from_params: params_as must be one of {PARAMS_AS}, "
                             f"got {params_as!r}")
        params = dict(sfcr=sfcr_params, norm=norm,
                      policy=prepared_params(policy_params, config.fcrp))
        dims = (config.fcrp, config.query.max_queries, config.sfcr.horizon, seed)
        if params_as == "arguments":
            return cls(None, pack_leaves(params), *dims, step_fn=trained_step_fn(config))
        return cls(lambda _: _trained_models(params, config), None, *dims)

    @classmethod
    def from_runs(cls, flow_run, policy_run, seed: int = 0, flow_step: Optional[int] = None,
                  policy_step: Optional[int] = None, params_as: str = "constants",
                  sampler: Optional[dict] = None) -> "SFCrPAgent":
        """Load a ``sfcrp train-flow`` and a ``sfcrp train-policy`` run directory (EMA params
        where kept); the flow model's ``sfcr``/``query`` sections join the policy's config
        (``run_checks.check_flow_run``: they must give the flows the policy trained on;
        flow_run may be None for a policy without flow).
        params_as: as ``from_params``. sampler: ``DiffusionConfig`` fields to change for
        deployment (``SAMPLER_FIELDS``), e.g. ``dict(solver="picard", picard_iters=4)`` for
        the batch-1 latency of the Picard solver (benchmarks/README.md, "Thirty-seventh
        session"); the schedule the policy was trained with stays."""
        from sfcrp_jax.config import replace
        from sfcrp_jax.policy_train import load_policy
        from sfcrp_jax.predict_flows import load_flow_model

        bad = sorted(set(sampler or ()) - set(SAMPLER_FIELDS))
        if bad:
            raise ValueError(f"SFCrPAgent.from_runs: sampler may set {SAMPLER_FIELDS}, not "
                             f"{bad} (the trained schedule and prediction type stay)")
        policy_cfg, policy_params, norm = load_policy(policy_run, policy_step)
        check_flow_run_given(policy_cfg, flow_run, f"SFCrPAgent.from_runs({policy_run})")
        changes = {f"diffusion.{k}": v for k, v in (sampler or {}).items()}
        sfcr_params = None
        if policy_cfg.fcrp.use_flow:
            flow_cfg, sfcr_params, step = load_flow_model(flow_run, flow_step)
            check_flow_run(policy_cfg, flow_cfg, flow_run, step)
            changes.update(sfcr=flow_cfg.sfcr, query=flow_cfg.query)
        config = replace(policy_cfg, **changes)
        return cls.from_params(sfcr_params, policy_params, norm, config, seed, params_as)

    def reset(self, obs: AgentObs, task_id: int = 0) -> None:
        self.state = init_state(obs, task_id, self.n_queries, self.flow_horizon, self.cfg)

    def act(self, obs: AgentObs) -> jax.Array:
        """(A,) absolute action for the current step."""
        if self.state is None:
            raise RuntimeError("SFCrPAgent.act called before reset(obs, task_id)")
        self.key, k = jax.random.split(self.key)
        self.state, action, self.last_info = self.step_fn(self.params, self.state, obs, k)
        return action
