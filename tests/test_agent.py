"""Agent scheduling: flow cadence, skip-near-grasp, re-plan cadence and action alignment.

The models are stand-in pure functions that write what they were given into their outputs, so
the test reads back which state each flow came from and which plan entry each action is."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax.agent import (AgentObs, init_state, make_agent_step, make_batched_agent_step,
                             plan_closes_gripper)
from sfcrp_jax.config import FCrPConfig

Q, T, H, N = 4, 6, 48, 16


def _obs(t):
    """The step index is written into the cloud and proprio, so the models can read it."""
    t = jnp.asarray(t, jnp.float32)
    return AgentObs(cloud=jnp.full((N, 7), t), mask=jnp.ones((N,), bool),
                    proprio=jnp.full((3, 3), t))


def fake_flow(cloud, mask, proprio, task_id, key):
    return jnp.full((Q, 3), proprio[0, 0]), jnp.zeros((Q, T, 3)), jnp.ones((Q,), bool)


def make_fake_plan(grasp_step, h=H):
    def plan(raw, key):
        t = raw["proprio"][2, 0, 0]
        f = t - raw["offset"]
        steps = f + jnp.arange(h, dtype=jnp.float32)
        closed = (steps >= grasp_step).astype(jnp.float32)
        return jnp.stack([steps, jnp.full((h,), raw["flow_start"][0, 0]),
                          jnp.full((h,), raw["offset"], jnp.float32), closed], axis=-1)
    return plan


def _run(cfg, grasp_step, n_steps=64):
    """Roll the agent for n_steps in one lax.scan; per step (action, info) as numpy."""
    step = make_agent_step(fake_flow, make_fake_plan(grasp_step, cfg.horizon), cfg)

    def body(state, t):
        state, action, info = step(state, _obs(t), jax.random.fold_in(jax.random.key(0), t))
        return state, (action, info)

    _, (actions, infos) = jax.jit(lambda: jax.lax.scan(
        body, init_state(_obs(0), 0, Q, T, cfg), jnp.arange(n_steps)))()
    infos = {k: np.asarray(v).astype(int) for k, v in infos.items()}
    return [(np.asarray(actions[t]), {k: v[t] for k, v in infos.items()}) for t in range(n_steps)]


@pytest.fixture(scope="module")
def cfg():
    return FCrPConfig(horizon=H)


def test_cadence_and_alignment_without_grasp(cfg):
    rows = _run(cfg, grasp_step=10_000)
    flows = [t for t, (_, i) in enumerate(rows) if i["predicted_flow"]]
    plans = [t for t, (_, i) in enumerate(rows) if i["replanned"]]
    assert flows == [0, 16, 32, 48]
    assert plans == list(range(0, 64, 8))
    for t, (a, info) in enumerate(rows):
        assert a[0] == t  # the plan entry for this very step (alignment offset)
        assert a[1] == 16 * (t // 16)  # planned with the newest flow, predicted at s_f
        assert info["offset"] == t % 16
        assert a[2] == 8 * (t // 8) % 16  # the plan was made with offset t - f at re-plan time


def test_skip_near_grasp_keeps_the_old_flow_within_the_trained_range(cfg):
    rows = _run(cfg, grasp_step=20)
    flows = [t for t, (_, i) in enumerate(rows) if i["predicted_flow"]]
    skips = [t for t, (_, i) in enumerate(rows) if i["skipped_flow"]]
    # t=16: the plan closes at 20 (< 16 + 8) -> skip; t=32 must predict (offset would leave
    # [0, 32)); t=48: gripper already closed, nothing closes -> predict.
    assert skips == [16]
    assert flows == [0, 32, 48]
    assert max(i["offset"] for _, i in rows) == 31
    assert all(a[0] == t for t, (a, _) in enumerate(rows))
    assert rows[25][0][1] == 0  # still following the flow of s_0


def test_skip_can_be_switched_off_and_grasp_far_away_does_not_skip(cfg):
    off = FCrPConfig(horizon=H, skip_near_grasp=False)
    assert [t for t, (_, i) in enumerate(_run(off, 20)) if i["predicted_flow"]] == [0, 16, 32, 48]
    # grasp at step 30: not within the 8 steps after t=16 -> no skip there; skip at 32? it is
    # closed since 30, so nothing is closing any more.
    assert [t for t, (_, i) in enumerate(_run(cfg, 30)) if i["skipped_flow"]] == []
    assert [t for t, (_, i) in enumerate(_run(cfg, 22)) if i["skipped_flow"]] == [16]
    assert [t for t, (_, i) in enumerate(_run(cfg, 24)) if i["skipped_flow"]] == []


def test_plan_closes_gripper():
    plan = jnp.zeros((H, 4)).at[10:, 3].set(1.0)
    assert bool(plan_closes_gripper(plan, 3, 8, 0.5))
    assert not bool(plan_closes_gripper(plan, 1, 8, 0.5))
    assert not bool(plan_closes_gripper(plan, 12, 8, 0.5))  # already closed


def test_dp3_mode_plans_from_the_previous_state_without_flow():
    cfg = FCrPConfig(horizon=16, use_flow=False, fixed_offset=1, n_obs_states=2)
    rows = _run(cfg, grasp_step=10_000, n_steps=20)
    assert not any(i["predicted_flow"] for _, i in rows)
    assert [i["offset"] for _, i in rows] == [0] + [1] * 19
    assert all(a[0] == t for t, (a, _) in enumerate(rows))


def test_batched_agents_match_single_agents_and_models_run_only_when_due(cfg):
    called = []

    def counting_flow(cloud, mask, proprio, task_id, key):
        jax.debug.callback(lambda t: called.append(int(t)), proprio[0, 0])
        return fake_flow(cloud, mask, proprio, task_id, key)

    # env 0 grasps at 20 (skips the flow at 16), env 1 never grasps; env 1 sees "t + 100"
    plans = [make_fake_plan(20), make_fake_plan(jnp.inf)]

    def plan(raw, key):
        late = raw["proprio"][2, 0, 0] >= 100
        return jax.lax.cond(late, plans[1], plans[0], raw, key)

    step = jax.jit(make_batched_agent_step(counting_flow, plan, cfg))
    stack = lambda x: jax.tree.map(lambda *a: jnp.stack(a), *x)  # noqa: E731
    states = stack([init_state(_obs(0), 0, Q, T, cfg), init_state(_obs(100), 0, Q, T, cfg)])
    rows = []
    for t in range(40):
        states, actions, info = step(states, stack([_obs(t), _obs(t + 100)]),
                                     jax.random.split(jax.random.key(t), 2))
        rows.append((np.asarray(actions), {k: np.asarray(v) for k, v in info.items()}))
    single = _run(cfg, 20, n_steps=40)
    for t, (a, info) in enumerate(rows):
        np.testing.assert_array_equal(a[0], single[t][0])
        assert a[1][0] == t + 100
        assert info["predicted_flow"].tolist() == [t in (0, 32), t % 16 == 0]
    # SFCr ran (for both envs) only at steps where one of them needed a flow
    assert sorted(set(c % 100 for c in called)) == [0, 16, 32]


def test_flow_chunk_gives_the_same_flows_in_chunks(cfg):
    """fcrp.flow_chunk = 2 over 5 environments (chunks 2, 2, 1): the same states and actions
    as one vmap; a negative chunk is an error."""
    import dataclasses

    def flow(cloud, mask, proprio, task_id, key):  # depends on the env and the key
        return (jnp.full((Q, 3), proprio[0, 0]) + jax.random.normal(key, (Q, 3)),
                jnp.zeros((Q, T, 3)), jnp.ones((Q,), bool))

    stack = lambda x: jax.tree.map(lambda *a: jnp.stack(a), *x)  # noqa: E731
    e = 5
    states = stack([init_state(_obs(i), 0, Q, T, cfg) for i in range(e)])
    obs = stack([_obs(10 * i) for i in range(e)])
    keys = jax.random.split(jax.random.key(3), e)
    outs = [jax.jit(make_batched_agent_step(flow, make_fake_plan(jnp.inf), c))(states, obs, keys)
            for c in (dataclasses.replace(cfg, flow_chunk=0),
                      dataclasses.replace(cfg, flow_chunk=2))]
    for a, b in zip(*[jax.tree.leaves(o) for o in outs]):
        np.testing.assert_array_equal(a, b)
    assert len(set(np.asarray(outs[0][0].flow_start)[:, 0, 0].round(4))) == e  # per env
    with pytest.raises(ValueError, match="flow_chunk=-1"):
        make_batched_agent_step(flow, make_fake_plan(jnp.inf), dataclasses.replace(
            cfg, flow_chunk=-1))


def test_from_runs_sampler_may_only_change_how_the_policy_is_sampled(tmp_path):
    from sfcrp_jax.deploy import SAMPLER_FIELDS, SFCrPAgent
    from sfcrp_jax.config import DiffusionConfig

    assert set(SAMPLER_FIELDS) < set(DiffusionConfig.__dataclass_fields__)
    with pytest.raises(ValueError, match="prediction_type"):  # checked before any loading
        SFCrPAgent.from_runs(tmp_path, tmp_path, sampler=dict(solver="picard",
                                                              prediction_type="epsilon"))


def test_kept_flows_replan_only_at_trained_offsets_for_any_cadence():
    """flow every 6, plans every 4 (offsets 0, 4, 2): skip-near-grasp keeps a flow only while
    every re-plan until the next check stays below max_offset."""
    cfg = FCrPConfig(horizon=H, flow_every=6, n_action=4, max_offset=16)
    for grasp in (8, 14, 15):
        rows = _run(cfg, grasp_step=grasp, n_steps=40)
        replans = [i["offset"] for _, i in rows if i["replanned"]]
        assert max(replans) < cfg.max_offset and max(replans) >= 6, (grasp, replans)
        assert any(i["skipped_flow"] for _, i in rows)
        assert all(a[0] == t for t, (a, _) in enumerate(rows))
