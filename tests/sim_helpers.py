"""Shared pieces of the MJX task tests: the record of one batched expert run, the compiled
expert rollout over every setting of a task, and success/first-stage rates."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax.config import load_config, replace
from sfcrp_jax.sim.env import Env
from sfcrp_jax.sim.tasks import episode_steps

CFG = load_config(None, []).sim
# XLA CPU compiles MJX rollouts 2x faster at backend optimisation level 0 (runs 2x slower,
# but a test batch runs for seconds while it compiles for tens of seconds)
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@dataclasses.dataclass
class Run:
    env: Env
    settings: np.ndarray
    states: object  # reset States (batched)
    final: object
    frames: object
    plans: object
    n_good: int  # the first n_good envs follow the real expert; the rest faulty plans



def expert_rollouts(task: str, embodiment: str, seed: int, n_per_setting: int,
                    bad_overrides: dict | None = None, n_bad: int = 0,
                    compiler_options: dict | None = FAST_COMPILE, n_steps: int = 0) -> Run:
    """Batched expert episodes over every setting of ``task``: reset, plan and rollout in one
    compiled function, ``n_steps`` control steps (0: the task's episode length). The last
    ``n_bad`` envs follow the plans of an expert built with ``bad_overrides`` (same physics, same
    reset states)."""
    env = Env(CFG, task=task, embodiment=embodiment)
    bad_env = Env(replace(CFG, **bad_overrides), task=task, embodiment=embodiment) if n_bad else env
    n = env.task.n_settings
    settings = np.concatenate([np.repeat(np.arange(n), n_per_setting),
                               np.arange(n_bad) % n]).astype(np.int32)
    is_bad = np.arange(len(settings)) >= len(settings) - n_bad
    keys = jax.random.split(jax.random.PRNGKey(seed), len(settings))
    task_steps = episode_steps(CFG, task)
    n_steps = n_steps or task_steps

    def episode(key, setting, bad):
        k_reset, k_plan = jax.random.split(key)
        state = env.reset(k_reset, setting)
        plan = jax.tree.map(lambda g, b: jnp.where(bad, b, g), env.expert_plan(k_plan, state),
                            bad_env.expert_plan(k_plan, state))
        final, frames = env.rollout(env.expert_policy(), plan, state, n_steps)
        return state, final, frames, plan

    args = (keys, jnp.asarray(settings), jnp.asarray(is_bad))
    compiled = jax.jit(jax.vmap(episode)).lower(*args).compile(compiler_options=compiler_options)
    states, final, frames, plans = compiled(*args)
    # every plan ends (+ the demos' end margin) within the rollout and the task's episode length
    end = float(jnp.max(plans.duration)) + CFG.end_margin * env.dt
    assert end < min(n_steps, task_steps) * env.dt, (end, n_steps, task_steps)
    return Run(env, settings, states, final, frames, plans, len(settings) - n_bad)



def expert_rates(r: Run) -> tuple:
    """(success rate, first-stage rate) of the envs that follow the real expert."""
    good = slice(0, r.n_good)
    return (float(np.asarray(r.final.success)[good].mean()),
            float(np.asarray(r.final.lifted)[good].mean()))


def any_faulty_succeeds(r: Run) -> bool:
    """Whether any env of the faulty plans reached the first stage or success."""
    bad = slice(r.n_good, None)
    return bool(np.any(np.asarray(r.final.success)[bad]) or np.any(np.asarray(r.final.lifted)[bad]))

