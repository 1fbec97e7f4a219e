"""Batched closed-loop evaluation in MJX: E environments, camera -> cloud -> policy -> step, one jit.

``ClosedLoop(gen, policy).compiled(n_steps)`` is one jitted function of ``(params, keys (E,),
settings (E,))``: a vmapped reset, then ONE ``lax.scan`` over control steps of

1. observe: each environment's cloud through ``DemoGenerator.clouds`` (the code path the stored
   demonstrations went through, so a policy sees at evaluation what it was trained on) and its
   proprio;
2. act: a batched ``LoopPolicy`` over all E environments at once (the SFCrP agent of
   ``agent.make_batched_agent_step`` runs its models only on their cadence, over the whole batch);
3. ``sim.env.vmap_envs(env.step)`` (a vmap; chunked on CPU).

It returns an ``Outcome`` per environment (success, first stage, the steps they were first
reached, the policy's per-step info, optionally actions and proprio). ``run_trials`` feeds any
number of trials through the same compiled function in fixed-size batches (the last one padded,
padded rows dropped); ``success_table`` turns the per-trial flags into the paper's Table II
counts on the host (numpy).

Attempts (the paper's Table III, Open Drawer: first-try / retry hooks of the handle): for a task
that defines ``Task.engaging`` (the effector at the first stage's target, e.g. within
``sim.open_drawer.engage_radius`` of the handle bar) the scan also carries a small counter
(``attempt_step``): an attempt is a maximal run of engaging control steps, and the first stage
counts for the attempt during which it first holds, or the last one before it (a policy that
leaves the target and comes back has started a new attempt; a first stage without any engaging
step counts as attempt 1). ``Outcome.attempts`` / ``first_stage_attempt`` (0: never reached)
give first-try successes (attempt 1) and retry successes (attempt >= 2); ``count_attempts`` is
the same counter over recorded (..., T) flags.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax.agent import AgentObs, init_state, make_batched_agent_step, make_flow_fn, make_plan_fn
from sfcrp_jax.config import Config, ConfigError, FCrPConfig
from sfcrp_jax.sim import experts
from sfcrp_jax.sim.tasks import get_task
from sfcrp_jax.sim.env import ACTION_DIM, vmap_envs


class LoopPolicy(NamedTuple):
    """A batched policy over E environments. ``params`` (any pytree) is an argument of the
    compiled loop, not a constant baked into it, so new checkpoints reuse the compilation.

    init(params, states, obs, keys (E,)) -> carry (the reset env ``State`` batch and its
    ``AgentObs`` batch); step(params, carry, obs, keys (E,)) -> (carry, actions (E, 4) absolute
    effector target (m) + gripper command, info: dict of (E, ...) arrays, recorded per step).
    """

    init: Callable
    step: Callable


class Outcome(NamedTuple):
    """Per environment (leading axis E; per-step fields (E, T, ...)).

    success: the trial's outcome by ``eval.success`` (default "any_step": solved at some step,
    as a real-world trial ends once the task is done; "episode_end": solved after the last
    step); ever_success: solved at some step; final_success: solved after the last step;
    first_stage: first
    stage reached at some step (``State.lifted``); success_step / first_stage_step: control steps
    taken when first reached (int32, -1 = never); info: the policy's per-step info; actions
    (E, T, 4) and proprio (E, T, 3, 3) (m) of each step when recorded, else None.
    Tasks with attempts (``Task.counts_attempts``; else None): attempts (E,) int32 attempts at
    the first stage (maximal runs of engaging steps); first_stage_attempt (E,) int32 the attempt
    the first stage was reached in (1 = first try, >= 2 = retry, 0 = never); engaging (E, T)
    bool after each step, when recorded.
    Phases (``Task.phase_names``, P of them): phases (E, P) bool, reached in order (a phase
    counts once it holds at a step by which every earlier one was reached; the last, the task
    solved, is ``success``); phase_step (E, P) int32 the control steps taken when each was first
    reached (-1 = never).
    """

    success: jax.Array
    ever_success: jax.Array
    final_success: jax.Array
    first_stage: jax.Array
    success_step: jax.Array
    first_stage_step: jax.Array
    info: dict
    actions: Optional[jax.Array] = None
    proprio: Optional[jax.Array] = None
    attempts: Optional[jax.Array] = None
    first_stage_attempt: Optional[jax.Array] = None
    engaging: Optional[jax.Array] = None
    phases: Optional[jax.Array] = None
    phase_step: Optional[jax.Array] = None


# ----------------------------------------------------------------------------- attempts
class Attempts(NamedTuple):
    """Carry of the attempt counter (any leading shape, e.g. (E,)): engaged: the last step was
    engaging; attempts: attempts started so far (int32); first_stage_attempt: the attempt the
    first stage was first reached in (int32, 0 = not yet)."""

    engaged: jax.Array
    attempts: jax.Array
    first_stage_attempt: jax.Array


def attempts_init(shape=()) -> Attempts:
    """The counter before the first step: not engaged, no attempt, first stage not reached."""
    zero = jnp.zeros(shape, jnp.int32)
    return Attempts(jnp.zeros(shape, bool), zero, zero)


def attempt_step(c: Attempts, engaging: jax.Array, reached: jax.Array) -> Attempts:
    """One control step of the counter. engaging: the effector is at the first stage's target
    after this step; reached: the first stage holds (or has held) after it. A step that engages
    after one that did not starts an attempt; the first step with ``reached`` records the
    attempts started so far (at least 1)."""
    engaging, reached = jnp.asarray(engaging, bool), jnp.asarray(reached, bool)
    attempts = c.attempts + (engaging & ~c.engaged).astype(jnp.int32)
    new = reached & (c.first_stage_attempt == 0)
    first = jnp.where(new, jnp.maximum(attempts, 1), c.first_stage_attempt)
    return Attempts(engaging, attempts, first)


def count_attempts(engaging, reached) -> tuple[jax.Array, jax.Array]:
    """(attempts, first_stage_attempt), int32 of shape (...), of per-step flags engaging /
    reached (..., T) bool (e.g. a recorded ``Outcome.engaging`` and ``t + 1 >=
    first_stage_step``): the counter of the closed loop, as one ``lax.scan`` over T."""
    engaging, reached = jnp.asarray(engaging, bool), jnp.asarray(reached, bool)
    if engaging.shape != reached.shape or engaging.ndim < 1:
        raise ValueError(f"count_attempts: engaging {engaging.shape} and reached {reached.shape} "
                         "must be (..., T) of one shape")
    c, _ = jax.lax.scan(lambda c, x: (attempt_step(c, *x), None),
                        attempts_init(engaging.shape[:-1]),
                        (jnp.moveaxis(engaging, -1, 0), jnp.moveaxis(reached, -1, 0)))
    return c.attempts, c.first_stage_attempt


# ----------------------------------------------------------------------------- phases
def latch_phases(phase_step: jax.Array, now: jax.Array, t: jax.Array) -> jax.Array:
    """One control step of the phase record. phase_step (..., P) int32 steps at which each phase
    was first reached (-1 = not yet); now (..., P) bool the phases' conditions after this step;
    t (...) steps taken. Phase p is reached at the first step where it holds and phase p - 1
    has been reached (this step included), so a trial's phases are a prefix of the task's. The
    second phase (grasped / hooked) also counts as reaching the first: "reached" is a radius
    around the expert's grasp point, and a grasp a little off that point still reached the
    object."""
    if now.shape[-1] > 1:
        now = now.at[..., 0].set(now[..., 0] | now[..., 1])
    out, before = [], jnp.ones(now.shape[:-1], bool)
    for p in range(now.shape[-1]):
        old = phase_step[..., p]
        new = jnp.where((old < 0) & now[..., p] & before, t, old)
        out.append(new)
        before = new >= 0
    return jnp.stack(out, axis=-1)


def furthest_phase(phases: np.ndarray) -> np.ndarray:
    """(...,) int: the number of phases reached in order (0 = none) of phases (..., P) bool."""
    return np.cumprod(np.asarray(phases, bool), axis=-1).sum(axis=-1)


def phase_counts(names: Sequence[str], phases: np.ndarray, success: np.ndarray) -> dict:
    """{"phases": {name: trials that reached it}, "failures_by_phase": {"none" | name: failed
    trials whose furthest phase it is}} of phases (n, P) bool, success (n,) bool."""
    names = list(names)
    far = furthest_phase(phases)
    fail = far[~np.asarray(success, bool)]
    return {"phases": {n: int((far > i).sum()) for i, n in enumerate(names)},
            "failures_by_phase": {n: int((fail == i).sum())
                                  for i, n in enumerate(["none"] + names[:-1])}}


# ----------------------------------------------------------------------------- policies
def agent_policy(config: Config, task_id: int) -> LoopPolicy:
    """The SFCrP agent (or the DP3 baseline: ``fcrp.use_flow=False``) as a ``LoopPolicy``;
    params = ``agent_params(...)``. ``config``: the policy's config with the flow model's
    ``sfcr``/``query`` sections (as ``SFCrPAgent.from_runs`` joins them)."""
    f = config.fcrp

    def init(params, states, obs, keys):
        return jax.vmap(lambda o: init_state(o, task_id, config.query.max_queries,
                                             config.sfcr.horizon, f))(obs)

    def step(params, carry, obs, keys):
        flow_fn = make_flow_fn(params["sfcr"], config) if f.use_flow else None
        plan_fn = make_plan_fn(params["policy"], params["norm"], config)
        return make_batched_agent_step(flow_fn, plan_fn, f)(carry, obs, keys)

    return LoopPolicy(init, step)


REPLAY = 1  # demo_flow_policy's mode of an environment that replays its demo's actions


def demo_tables(reader, config: Config) -> dict:
    """What ``demo_flow_policy`` replays of the robot demos of ``reader`` (numpy, demos padded
    to the longest by their last frame): actions (D, n, 4) stored; flows {flow_start (D, n, Q,
    3), flow (D, n, Q, T, 3), flow_mask (D, n, Q)} the ground-truth flow at every frame f as
    the policy trains on it (``data.samples.policy_sample`` at f with its rng seeded by f, so
    every (f, t) sample of f carries this flow)."""
    from sfcrp_jax.data.samples import policy_sample

    eps = [e for e in reader.episodes if e.embodiment == "robot"]
    n = max(e.n_frames for e in eps)
    flows, actions = [], []
    # any t training draws for f carries f's flow; the DP3 baseline draws only f + fixed_offset
    fixed = config.fcrp.fixed_offset >= 0
    for info in eps:
        rows = [policy_sample(reader, info, f, np.random.default_rng(f), config.data,
                              config.fcrp, config.query, t=None if fixed else max(f, 1))
                for f in range(info.n_frames)]
        rows += rows[-1:] * (n - len(rows))
        flows.append({k: np.stack([r[k] for r in rows]) for k in ("flow_start", "flow",
                                                                   "flow_mask")})
        act = reader.read(info, "action")
        actions.append(np.concatenate([act, np.repeat(act[-1:], n - len(act), axis=0)]))
    return {"actions": np.stack(actions),
            "flows": {k: np.stack([o[k] for o in flows]) for k in flows[0]}}


def demo_flow_policy(config: Config, plan_hook: Optional[Callable] = None) -> LoopPolicy:
    """The SFCrP agent with ground-truth flow: the flow predicted at step t is the flow of a
    demonstration at frame t (``demo_tables``), so from a demo's initial state the agent sees
    the flow its training samples of that demo carried. params: policy (prepared) and norm;
    demo (E,) int each environment's demo (also the agent's task id, which the policy does not
    read); mode (E,) int: 0 the agent acts, ``REPLAY`` the demo's stored action at step t is
    executed instead (the agent still observes and plans); actions, flows: ``demo_tables``.
    Steps past a demo's length use its last frame. The environments must run in step (one
    ``ClosedLoop``). plan_hook(t, raw): a host callback with every raw policy input the agent
    builds (an ordered ``jax.debug.callback``), in environment order per re-plan."""
    f = config.fcrp
    q, horizon = config.query.max_queries, config.data.horizon

    def init(params, states, obs, keys):
        return jax.vmap(lambda o, d: init_state(o, d, q, horizon, f))(obs, params["demo"])

    def step(params, carry, obs, keys):
        t = carry.t[0]
        i = jnp.minimum(t, params["actions"].shape[1] - 1)
        tab = params["flows"]

        def flow_fn(cloud, mask, proprio, demo, key):
            return tab["flow_start"][demo, i], tab["flow"][demo, i], tab["flow_mask"][demo, i]

        act = make_plan_fn(params["policy"], params["norm"], config)

        def plan_fn(raw, key):
            if plan_hook is not None:
                jax.debug.callback(plan_hook, t, raw, ordered=True)  # vmap: env order
            return act(raw, key)

        carry, actions, info = make_batched_agent_step(flow_fn, plan_fn, f)(carry, obs, keys)
        replay = params["actions"][params["demo"], i]
        actions = jnp.where((params["mode"] == REPLAY)[:, None], replay, actions)
        return carry, actions, info

    return LoopPolicy(init, step)


def agent_params(sfcr_params, policy_params, norm, fcrp: Optional[FCrPConfig] = None) -> dict:
    """The ``params`` of ``agent_policy`` (sfcr_params may be None without flow). With the
    policy's ``fcrp`` config its params are prepared for inference once, here
    (``infer.prepared_params``: bf16 cast), not in every jitted loop step."""
    if fcrp is not None:
        from sfcrp_jax.infer import prepared_params

        policy_params = prepared_params(policy_params, fcrp)
    return {"sfcr": sfcr_params, "policy": policy_params, "norm": norm}


def expert_policy(env) -> LoopPolicy:
    """The scripted expert of ``env`` in the loop (reference row, tests, benchmarks): carry =
    (its plan from each reset state, steps taken); params unused (pass None)."""
    profile = experts.expert_config(env.cfg, env.embodiment.name).profile

    def init(params, states, obs, keys):
        return jax.vmap(env.expert_plan)(keys, states), jnp.zeros_like(states.t)

    def step(params, carry, obs, keys):
        plans, t = carry
        act = jax.vmap(lambda p, s: experts.plan_action(p, (s + 1) * env.dt, profile))(plans, t)
        return (plans, t + 1), act, {}

    return LoopPolicy(init, step)


# ----------------------------------------------------------------------------- the loop
SUCCESS_RULES = ("any_step", "episode_end")  # EvalConfig.success


class ClosedLoop:
    """Closed-loop episodes of one (task, embodiment) scene under one ``LoopPolicy``.

    gen: the ``sim.demos.DemoGenerator`` of the scene (its env, camera and ``data.n_points``:
    the observation demos were stored with). render_chunk: environments observed at once
    (``lax.map``; 0 = all E in one vmap) to bound the per-pixel ray buffers at large E.
    """

    def __init__(self, gen, policy: LoopPolicy, render_chunk: Optional[int] = None,
                 compiler_options: Optional[dict] = None):
        """compiler_options: XLA options of the compiled loop (e.g. a low optimisation level
        where compiling costs more than running, as in CPU tests)."""
        self.gen, self.env, self.policy = gen, gen.env, policy
        chunk = gen.cfg.sim.camera.render_chunk if render_chunk is None else render_chunk
        self.render_chunk = int(chunk)
        self.success_rule = gen.cfg.eval.success
        if self.success_rule not in SUCCESS_RULES:
            raise ConfigError(f"eval.success={self.success_rule!r}: expected one of "
                              f"{SUCCESS_RULES}")
        self.reach_radius = float(gen.cfg.eval.reach_radius)
        if not self.reach_radius > 0:
            raise ConfigError(f"eval.reach_radius={self.reach_radius}: expected a distance > 0 (m)")
        self.compiler_options = compiler_options

    def observe(self, states, keys: jax.Array) -> AgentObs:
        """(E,) AgentObs: clouds (E, N, 7) world, masks (E, N), proprio (E, 3, 3) of ``states``.
        keys (E,): each environment's cloud key (depth noise and subsampling)."""
        env, gen = self.env, self.gen

        def one(args):
            state, key = args
            frames = jax.tree.map(lambda x: x[None], env.frame(state, jnp.zeros((ACTION_DIM,))))
            c = gen.clouds(key, frames, state.data)
            return c.points[0], c.mask[0]

        xs = (states, keys)
        if self.render_chunk > 0:
            points, mask = jax.lax.map(one, xs, batch_size=self.render_chunk)
        else:
            points, mask = jax.vmap(one)(xs)
        return AgentObs(cloud=points, mask=mask, proprio=states.proprio)

    def episodes(self, params, keys: jax.Array, settings: jax.Array, n_steps: int,
                 record: bool = False) -> Outcome:
        """Reset E environments (keys (E,), settings (E,) int32) and run ``n_steps`` control
        steps of observe -> policy -> step. Pure; jit via ``compiled``."""
        env, policy = self.env, self.policy
        split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
        k_reset, k_init, k_loop = split[:, 0], split[:, 1], split[:, 2]
        states = vmap_envs(env.reset)(k_reset, settings)
        step_keys = jax.vmap(lambda k, t: jax.random.split(jax.random.fold_in(k, t)),
                             in_axes=(0, None))  # (E, 2): observation, policy keys of step t
        # the policy's init sees the observation of step 0 (same state, same key)
        carry = policy.init(params, states, self.observe(states, step_keys(k_loop, 0)[:, 0]),
                            k_init)
        never = jnp.full(settings.shape, -1, jnp.int32)
        task, counts = env.task, env.task.counts_attempts
        n_phases = len(task.phase_names)
        phase0 = jnp.full(settings.shape + (n_phases,), -1, jnp.int32)
        rec0 = (states.success, never, never, attempts_init(settings.shape) if counts else None,
                phase0)
        radius = self.reach_radius

        def body(c, t):
            states, carry, (ever, s_step, f_step, att, p_step) = c
            k = step_keys(k_loop, t)
            obs = self.observe(states, k[:, 0])
            carry, actions, info = policy.step(params, carry, obs, k[:, 1])
            states = vmap_envs(env.step)(states, actions)
            s_step = jnp.where((s_step < 0) & states.success, states.t, s_step)
            f_step = jnp.where((f_step < 0) & states.lifted, states.t, f_step)
            now = jax.vmap(lambda s: task.phases(s.data, s.setting, env.ids, env.cfg, radius))(
                states)
            p_step = latch_phases(p_step, now, states.t)
            eng = None
            if counts:
                eng = jax.vmap(lambda s: task.engaging(s.data, s.setting, env.ids, env.cfg))(states)
                att = attempt_step(att, eng, states.lifted)
            out = (info, actions, states.proprio, eng) if record else (info,)
            return (states, carry, (ever | states.success, s_step, f_step, att, p_step)), out

        (states, _, (ever, s_step, f_step, att, p_step)), out = jax.lax.scan(
            body, (states, carry, rec0), jnp.arange(n_steps))
        per_env = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), out)
        success = ever if self.success_rule == "any_step" else states.success
        # the last phase is the outcome itself, whichever earlier phase a check missed
        p_step = p_step.at[:, -1].set(jnp.where(success, s_step, -1))
        return Outcome(success=success, ever_success=ever, final_success=states.success,
                       first_stage=states.lifted,
                       success_step=s_step, first_stage_step=f_step, info=per_env[0],
                       actions=per_env[1] if record else None,
                       proprio=per_env[2] if record else None,
                       attempts=att.attempts if counts else None,
                       first_stage_attempt=att.first_stage_attempt if counts else None,
                       engaging=per_env[3] if record else None,
                       phases=p_step >= 0, phase_step=p_step)

    def compiled(self, n_steps: int, record: bool = False) -> Callable:
        """jit(episodes): (params, keys (E,), settings (E,)) -> Outcome; compiled once per
        (E, n_steps, record) and shared by every caller of this ClosedLoop."""
        return self._jitted(int(n_steps), bool(record))

    @functools.lru_cache(maxsize=None)
    def _jitted(self, n_steps: int, record: bool) -> Callable:
        return jax.jit(functools.partial(self.episodes, n_steps=n_steps, record=record),
                       compiler_options=self.compiler_options)


# ----------------------------------------------------------------------------- trials
def trial_keys(seed: int, task_id: int, settings: Sequence[int], trials: int):
    """(keys (S*trials,), settings (S*trials,) int32, trial index (S*trials,)): trial j of
    setting s has the key fold_in(fold_in(fold_in(PRNGKey(seed), task_id), s), j), so its
    result does not depend on which other trials share its batch."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), task_id)
    s = np.repeat(np.asarray(settings, np.int32), trials)
    j = np.tile(np.arange(trials, dtype=np.int32), len(settings))
    keys = jax.vmap(lambda a, b: jax.random.fold_in(jax.random.fold_in(base, a), b))(s, j)
    return keys, s, j


def run_trials(loop: ClosedLoop, params, keys: jax.Array, settings: np.ndarray, n_steps: int,
               batch: int, record: bool = False, progress=None) -> dict:
    """Every trial (keys (n,), settings (n,)) through ``loop.compiled(n_steps, record)`` in
    ceil(n / batch) calls of batch ``min(batch, n)`` (the last call padded by repeating its
    first trial); returns the ``Outcome`` fields as numpy arrays of the n real trials.
    progress: optional callable(done_trials) after each call."""
    n = len(settings)
    if n == 0:
        raise ValueError("run_trials: no trials")
    b = max(1, min(int(batch), n))
    fn = loop.compiled(n_steps, record)
    parts = []
    for lo in range(0, n, b):
        idx = np.arange(lo, lo + b)
        real = idx < n
        idx = np.where(real, idx, lo)
        out = fn(params, keys[idx], jnp.asarray(np.asarray(settings)[idx], jnp.int32))
        host = jax.tree.map(np.asarray, out._asdict())
        parts.append(jax.tree.map(lambda x: x[real], host))
        if progress is not None:
            progress(int(real.sum()))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def first_try_counts(trials: int, first_try: int, retry: int) -> dict:
    """The paper's Table III numbers: first_try_successes, retry_successes, first_try_rate
    (first-try successes / trials) and retry_rate (retry successes / trials that failed the
    first try, None when none did), e.g. DP3's 11 and 4 of 20: 55.0 % and 4/9 = 44.4 %."""
    failed = trials - first_try
    return {"first_try_successes": int(first_try), "retry_successes": int(retry),
            "first_try_rate": float(first_try / trials) if trials else None,
            "retry_rate": float(retry / failed) if failed else None}


def success_table(task: str, settings: np.ndarray, results: dict,
                  seen_settings: Sequence[int]) -> list[dict]:
    """Rows per setting of one task (numpy, host): trials, successes, success_rate, the paper's
    parenthesised count (first stage reached but the task not solved), first_stage and its rate
    (Open Drawer: handle hooked), ever_successes, mean_success_step over successes (or None).
    Tasks with attempts (``results["first_stage_attempt"]`` not None) add Table III's
    ``first_try_counts`` and mean_attempts; results with ``phases`` add ``phase_counts`` (trials
    per phase reached, failures per furthest phase)."""
    settings = np.asarray(settings)
    tries = results.get("first_stage_attempt")
    rows = []
    for s in np.unique(settings):
        m = settings == s
        ok, first = results["success"][m], results["first_stage"][m]
        steps = results["success_step"][m][results["ever_success"][m]]
        n = int(m.sum())
        row = {
            "task": task, "setting": int(s), "seen": int(s) in set(seen_settings), "trials": n,
            "successes": int(ok.sum()), "success_rate": float(ok.mean()),
            "first_stage_failures": int((first & ~ok).sum()),
            "first_stage": int(first.sum()), "first_stage_rate": float(first.mean()),
            "ever_successes": int(results["ever_success"][m].sum()),
            "mean_success_step": float(steps.mean()) if steps.size else None,
        }
        if tries is not None:
            k = np.asarray(tries)[m]
            row.update(first_try_counts(n, int((k == 1).sum()), int((k >= 2).sum())),
                       mean_attempts=float(np.asarray(results["attempts"])[m].mean()))
        if results.get("phases") is not None:
            row.update(phase_counts(get_task(task).phase_names, np.asarray(results["phases"])[m],
                                    ok))
        rows.append(row)
    return rows


def summarize(rows: list[dict]) -> dict:
    """{"rows", "seen_success_rate", "unseen_success_rate", "first_stage_tries"}: the averages
    of the rows' success rates over settings with robot demonstrations and over the others (None
    where empty); per task with attempts, Table III over all its rows ({"task", "trials",
    **first_try_counts}; empty list when no task counts attempts)."""
    def mean(sel):
        rates = [r["success_rate"] for r in rows if r["seen"] == sel]
        return float(np.mean(rates)) if rates else None

    tries = []
    for task in dict.fromkeys(r["task"] for r in rows if "first_try_successes" in r):
        mine = [r for r in rows if r["task"] == task and "first_try_successes" in r]
        n = sum(r["trials"] for r in mine)
        tries.append({"task": task, "trials": n, **first_try_counts(
            n, sum(r["first_try_successes"] for r in mine),
            sum(r["retry_successes"] for r in mine))})
    return {"rows": rows, "seen_success_rate": mean(True), "unseen_success_rate": mean(False),
            "first_stage_tries": tries}


def _count_rate(count: int, rate: Optional[float]) -> str:
    return f"{count} (" + ("-" if rate is None else f"{100 * rate:.1f}") + ")"


def format_table(table: dict) -> str:
    """The table as text: ``successes/trials (+first-stage failures)`` per setting; when a task
    counts attempts, the first-stage first-try and retry successes (their %) per setting (``-``
    for other tasks) and Table III per task; per setting with phases, one line of its failures
    per furthest phase reached ("none": not even the first)."""
    tries = any("first_try_successes" in r for r in table["rows"])
    head = (f"{'task':<12} {'setting':>7} {'seen':>5} {'success':>14} {'rate %':>7} "
            f"{'1st stage %':>11}")
    lines = [head + (f" {'first-try (%)':>14} {'retry (%)':>11}" if tries else "")]
    for r in table["rows"]:
        cell = f"{r['successes']}/{r['trials']}"
        if r["first_stage_failures"]:
            cell += f" (+{r['first_stage_failures']})"
        first, retry = "-", "-"
        if "first_try_successes" in r:
            first = _count_rate(r["first_try_successes"], r["first_try_rate"])
            retry = _count_rate(r["retry_successes"], r["retry_rate"])
        lines.append(f"{r['task']:<12} {r['setting']:>7} {'yes' if r['seen'] else 'no':>5} "
                     f"{cell:>14} {100 * r['success_rate']:>7.2f} "
                     f"{100 * r['first_stage_rate']:>11.2f}"
                     + (f" {first:>14} {retry:>11}" if tries else ""))
    for r in table["rows"]:
        fails = r.get("failures_by_phase")
        if fails is not None:
            n = sum(fails.values())
            where = ", ".join(f"{k} {v}" for k, v in fails.items()) if n else "-"
            lines.append(f"{r['task']} #{r['setting']}: {n} failures stopped after: {where}")
    for name in ("seen", "unseen"):
        v = table[f"{name}_success_rate"]
        lines.append(f"{name} average success: " + ("-" if v is None else f"{100 * v:.2f} %"))
    for t in table.get("first_stage_tries", []):
        failed = t["trials"] - t["first_try_successes"]
        pct = lambda v: "-" if v is None else f"{100 * v:.1f} %"  # noqa: E731
        lines.append(f"{t['task']} first stage (Table III): first-try {t['first_try_successes']}/"
                     f"{t['trials']} = {pct(t['first_try_rate'])}, retry "
                     f"{t['retry_successes']}/{failed} = {pct(t['retry_rate'])}")
    return "\n".join(lines)


def random_agent_params(config: Config, key: jax.Array,
                        compiler_options: Optional[dict] = None) -> dict:
    """``agent_params`` of randomly initialised SFCr and FCrP at ``config``'s sizes with an
    identity normaliser: the closed loop's cost without a trained model (benchmarks, tests).
    compiler_options: XLA options of the jitted FCrP init (CPU tests: a low optimisation level
    compiles it in a quarter of the time)."""
    from sfcrp_jax import normalizer as nz
    from sfcrp_jax.nn.fcrp import FCrPNet
    from sfcrp_jax.nn.sfcr import init_sfcr
    from sfcrp_jax.policy import init_params

    f, q = config.fcrp, config.query.max_queries
    k_sfcr, k_fcrp = jax.random.split(key)
    norm = nz.to_jax(nz.identity({"action": f.action_dim, "points": 3, "proprio": 3, "flow": 3}))
    raw = {"points": jnp.zeros((1, 3, f.n_crop_points, 7)),
           "points_mask": jnp.ones((1, 3, f.n_crop_points), bool),
           "proprio": jnp.zeros((1, 3, 3, 3)), "flow_start": jnp.zeros((1, q, 3)),
           "flow": jnp.zeros((1, q, config.sfcr.horizon, 3)), "flow_mask": jnp.ones((1, q), bool),
           "offset": jnp.zeros((1,), jnp.int32)}
    sfcr = init_sfcr(k_sfcr, config.sfcr, config.data.n_points, q) if f.use_flow else None
    fcrp = jax.jit(lambda k: init_params(FCrPNet(f), raw, k, norm),
                   compiler_options=compiler_options)(k_fcrp)
    return agent_params(sfcr, fcrp, norm, f)
