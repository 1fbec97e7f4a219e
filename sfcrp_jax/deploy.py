"""The deployed SFCrP agent: trained SFCr and FCrP params (from run directories or arrays)
around the pure agent step of ``sfcrp_jax.agent``, for one environment at a time.

    agent = SFCrPAgent.from_runs("runs/main/flow", "runs/main/policy")
    agent.reset(obs, task_id)
    action = agent.act(obs)  # each control step

The policy runs on the fast path of its config's ``infer`` section (``sfcrp_jax.infer``: the
packed UNet by default, chosen for batch 1; docs/design.md, "Deploying at batch 1").
"""
from __future__ import annotations

import functools
from typing import Any, Callable, Optional

import jax

from sfcrp_jax.agent import (AgentObs, AgentState, FlowFn, PlanFn, init_state, make_agent_step,
                             make_flow_fn, make_plan_fn)
from sfcrp_jax.config import Config, FCrPConfig, InferConfig
from sfcrp_jax.run_checks import SAMPLER_FIELDS


def _jitted_step(models: Callable, cfg: FCrPConfig,
                 infer: Optional[InferConfig] = None) -> Callable:
    """``jit(step(params, state, obs, key))``: the agent step of ``models(params)``, compiled
    with ``infer``'s compiler options (command buffers, GEMM search)."""
    from sfcrp_jax.infer import MODULE, compiler_options
    from sfcrp_jax.infer.packed_leaves import unpacked

    def step(params, state, obs, key):
        return make_agent_step(*models(unpacked(params)), cfg)(state, obs, key)

    return jax.jit(step, compiler_options=compiler_options(infer or MODULE))


PARAMS_AS = ("constants", "arguments")  # SFCrPAgent.from_params: how the step gets weights
# SAMPLER_FIELDS (run_checks): the DiffusionConfig fields a deployed policy may change
# (SFCrPAgent.from_runs(sampler=)): how the trained denoiser is sampled, never the schedule
# or prediction it was trained for


def _trained_models(p, config: Config) -> tuple[Optional[FlowFn], PlanFn]:
    """(flow_fn, plan_fn) of trained params p = {sfcr, policy (prepared for
    ``config.infer``), norm}."""
    flow = make_flow_fn(p["sfcr"], config) if config.fcrp.use_flow else None
    return flow, make_plan_fn(p["policy"], p["norm"], config, config.infer)


@functools.lru_cache(maxsize=8)
def trained_step_fn(config: Config) -> Callable:
    """The jitted step of ``SFCrPAgent.from_params(..., params_as="arguments")`` agents of
    ``config``, shared by all of them: params {sfcr, policy, norm} (packed or not) are its
    first argument."""
    return _jitted_step(lambda p: _trained_models(p, config), config.fcrp, config.infer)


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
                 step_fn: Optional[Callable] = None, infer: Optional[InferConfig] = None):
        """step_fn: the jitted step of these models, if one exists already (``from_params``
        shares one per config); by default it is jitted here, with ``infer``'s compiler
        options."""
        self.cfg = cfg
        self.n_queries, self.flow_horizon = n_queries, flow_horizon
        self.params = params
        self.step_fn = step_fn or _jitted_step(models, cfg, infer)
        self.key = jax.random.PRNGKey(seed)
        self.state: Optional[AgentState] = None
        self.last_info: dict[str, Any] = {}

    @classmethod
    def from_params(cls, sfcr_params, policy_params, norm, config: Config, seed: int = 0,
                    params_as: str = "constants"):
        """From trained params (sfcr_params may be None without flow); the policy's are
        prepared once, here, for the fast path of ``config.infer``. params_as:

        - ``"constants"``: compiled into this agent's step (jax embeds closed-over arrays in
          the program), so a call passes only the state, observation and key: the fastest
          control step (benchmarks/RESULTS.md, "FCrP"), at the cost of one compilation per
          agent, holding the weights (~0.5-1 GB at DP3's dims);
        - ``"arguments"``: passed to one jitted step shared by every agent of ``config``
          (``trained_step_fn``), their small leaves packed into one array per dtype
          (``infer.packed_leaves``: ~40 arrays per call instead of ~150): swapping
          checkpoints recompiles nothing.
        """
        from sfcrp_jax.infer import prepared_params
        from sfcrp_jax.infer.packed_leaves import pack_leaves

        if params_as not in PARAMS_AS:
            raise ValueError(f"SFCrPAgent.from_params: params_as must be one of {PARAMS_AS}, "
                             f"got {params_as!r}")
        params = dict(sfcr=sfcr_params, norm=norm,
                      policy=prepared_params(policy_params, config.fcrp, config.infer))
        dims = (config.fcrp, config.query.max_queries, config.sfcr.horizon, seed)
        if params_as == "arguments":
            return cls(None, pack_leaves(params), *dims, step_fn=trained_step_fn(config))
        return cls(lambda _: _trained_models(params, config), None, *dims,
                   infer=config.infer)

    @classmethod
    def from_runs(cls, flow_run, policy_run, seed: int = 0, flow_step: Optional[int] = None,
                  policy_step: Optional[int] = None, params_as: str = "constants",
                  sampler: Optional[dict] = None,
                  infer: Optional[dict] = None) -> "SFCrPAgent":
        """Load a ``sfcrp train-flow`` and a ``sfcrp train-policy`` run directory (EMA params
        where kept); the flow model's ``sfcr``/``query`` sections join the policy's config
        (``run_checks.check_flow_run``: they must give the flows the policy trained on;
        flow_run may be None for a policy without flow).
        params_as: as ``from_params``. sampler: ``DiffusionConfig`` fields to change for
        deployment (``SAMPLER_FIELDS``), e.g. ``dict(solver="picard", picard_iters=4)`` for
        the batch-1 latency of the Picard solver (docs/design.md); the schedule the policy was
        trained with stays. infer: ``InferConfig`` fields to change (how the policy is
        computed, e.g. ``dict(unet="module")``); by default the run's ``infer`` section."""
        from sfcrp_jax.config import replace
        from sfcrp_jax.runs import join_flow_run, load_params

        bad = sorted(set(sampler or ()) - set(SAMPLER_FIELDS))
        if bad:
            raise ValueError(f"SFCrPAgent.from_runs: sampler may set {SAMPLER_FIELDS}, not "
                             f"{bad} (the trained schedule and prediction type stay)")
        policy = load_params(policy_run, policy_step, kind="policy")
        config, sfcr_params = join_flow_run(policy.config, flow_run,
                                            f"SFCrPAgent.from_runs({policy_run})", flow_step)
        config = replace(config, **{f"diffusion.{k}": v for k, v in (sampler or {}).items()},
                         **{f"infer.{k}": v for k, v in (infer or {}).items()})
        policy_params, norm = policy.params, policy.norm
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
