"""Attempts at Open Drawer's first stage (the paper's Table III: first-try / retry hooks of the
handle): the counter against a numpy reference on hand-made and random flag sequences, and in
the closed loop (``sfcrp_jax.evaluate``) the scripted expert hooks on its first try, a hook that
misses is one failed attempt, missing -> backing off -> coming again is a retry success, holding
still is no attempt; the table's first-try / retry counts and rates (the paper's DP3 row) and
``sfcrp eval-policy``'s trial rows.

The scripted policies share ONE compiled loop (the policy variant is a per-environment mode in
the params, an argument of the compiled function), with small camera and clouds.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax import evaluate as ev
from sfcrp_jax.config import ConfigError, load_config, replace
from sfcrp_jax.sim import experts
from sfcrp_jax.sim.demos import DemoGenerator
from sfcrp_jax.sim.tasks import get_task
from sim_helpers import FAST_COMPILE

SMALL = ["sim.camera.width=20", "sim.camera.height=15", "data.n_points=128"]
CFG = load_config(None, SMALL)
# the retry policy runs a whole missing plan, then the expert again from its hover keyframe:
# at most 10.6 s over 500 reset keys, so 12 s at 10 Hz
N_STEPS = 120
MISS = 0.07  # m along the slide axis: the fingers come down in front of the handle bar
HOVER_HOLD = 0.5  # s the retry waits at the hover keyframe before coming again
ORACLE, HOLD, MISS_ONLY, MISS_RETRY = 0, 1, 2, 3
MODES = np.array([ORACLE, ORACLE, HOLD, MISS_ONLY, MISS_RETRY, MISS_RETRY])  # the loop's batch


# ----------------------------------------------------------------------------- the counter
def reference_attempts(engaging, reached):
    """numpy: attempts = maximal runs of True in ``engaging``; first_stage_attempt = runs
    started up to the first ``reached`` step (at least 1), 0 when never reached."""
    engaging, reached = np.asarray(engaging, bool), np.asarray(reached, bool)
    starts = engaging & ~np.concatenate([[False], engaging[:-1]])
    started = np.cumsum(starts)
    hit = np.flatnonzero(reached)
    first = 0 if hit.size == 0 else max(int(started[hit[0]]), 1)
    return int(starts.sum()), first


def _flags(s):
    return np.array([c == "1" for c in s])


@pytest.mark.parametrize("engaging, reached, expected", [
    ("000000", "000000", (0, 0)),  # never near the handle
    ("001110", "000000", (1, 0)),  # one attempt, missed
    ("011100", "000111", (1, 1)),  # hooked during the first attempt
    ("011000", "000011", (1, 1)),  # first stage registered just after the attempt ended
    ("011001100", "000000011", (2, 2)),  # missed, backed off, came again and hooked
    ("110110111", "000000001", (3, 3)),  # hooked on the third attempt
    ("011001100", "001111111", (2, 1)),  # hooked first, left, came back: still first try
    ("111111", "111111", (1, 1)),  # engaged from the first step
    ("000000", "000111", (0, 1)),  # first stage without an engaging step: attempt 1
])
def test_counter_matches_hand_made_sequences(engaging, reached, expected):
    e, r = _flags(engaging), _flags(reached)
    assert reference_attempts(e, r) == expected
    got = ev.count_attempts(e, r)
    assert (int(got[0]), int(got[1])) == expected


def test_counter_matches_numpy_on_random_batches():
    rng = np.random.default_rng(0)
    b, t = 64, 40
    # runs of a few steps (a coin per step would be mostly 1-step flickers)
    engaging = np.repeat(rng.random((b, t // 4)) < 0.4, 4, axis=1)
    engaging[:, 1::7] ^= rng.random((b, len(range(1, t, 7)))) < 0.3
    first = rng.integers(0, t + 8, b)  # >= t: never reached
    reached = np.arange(t)[None] >= first[:, None]
    attempts, tries = jax.jit(ev.count_attempts)(engaging, reached)
    ref = np.array([reference_attempts(e, r) for e, r in zip(engaging, reached)])
    np.testing.assert_array_equal(np.asarray(attempts), ref[:, 0])
    np.testing.assert_array_equal(np.asarray(tries), ref[:, 1])
    assert ref[:, 0].max() >= 3 and (ref[:, 1] == 0).any() and (ref[:, 1] >= 2).any()
    with pytest.raises(ValueError, match="count_attempts"):
        ev.count_attempts(engaging, reached[:, :-1])


def test_table_reproduces_the_papers_dp3_row():
    """20 trials: 11 hooked on the first try, 4 on a retry, 5 never: 55.0 % and 4/9 = 44.4 %."""
    tries = np.array([1] * 11 + [2, 3, 2, 4] + [0] * 5)
    n = len(tries)
    hooked = tries > 0
    results = {"success": hooked, "first_stage": hooked, "ever_success": hooked,
               "success_step": np.where(hooked, 50, -1), "first_stage_attempt": tries,
               "attempts": np.maximum(tries, 1)}
    settings = np.zeros(n, np.int32)
    (row,) = ev.success_table("open_drawer", settings, results, seen_settings=(0,))
    assert (row["first_try_successes"], row["retry_successes"]) == (11, 4)
    assert row["first_try_rate"] == pytest.approx(0.55)
    assert row["retry_rate"] == pytest.approx(4 / 9)
    table = ev.summarize([row])
    assert table["first_stage_tries"] == [{"task": "open_drawer", "trials": 20,
                                           **ev.first_try_counts(20, 11, 4)}]
    text = ev.format_table(table)
    assert "11 (55.0)" in text and "4 (44.4)" in text
    assert "first-try 11/20 = 55.0 %, retry 4/9 = 44.4 %" in text
    # every first try hooked: no retry rate (nothing failed the first try)
    assert ev.first_try_counts(3, 3, 0)["retry_rate"] is None
    # a task without attempts keeps the old table
    plain = {k: v for k, v in results.items() if "attempt" not in k}
    (old,) = ev.success_table("pick_bowl", settings, plain, seen_settings=(0,))
    assert "first_try_successes" not in old
    assert ev.summarize([old])["first_stage_tries"] == []
    assert "first-try" not in ev.format_table(ev.summarize([old]))


def test_only_the_drawer_counts_attempts_and_the_radius_is_checked(gen):
    assert get_task("open_drawer").counts_attempts
    assert not get_task("pick_bowl").counts_attempts and not get_task("fold_cloth").counts_attempts
    env = gen.env
    bad = replace(env.cfg, **{"open_drawer.engage_radius": 0.0})
    with pytest.raises(ConfigError, match="open_drawer.engage_radius"):
        env.task.engaging(env._data0, 0, env.ids, bad)


# ----------------------------------------------------------------------------- closed loop
def drawer_policy(env) -> ev.LoopPolicy:
    """params = mode (E,) int: ORACLE follows the expert's plan; HOLD keeps the effector at its
    start; MISS_ONLY follows the plan of an expert whose hook point lies ``MISS`` in front of
    the bar (comes down, pulls nothing, retreats); MISS_RETRY does that, then waits
    ``HOVER_HOLD`` s at the real plan's hover keyframe and follows the real plan from there."""
    expert = ev.expert_policy(env)
    miss_cfg = replace(env.cfg, **{"open_drawer.hook_offset": MISS})
    miss_plan = lambda k, s: env.task.expert_waypoints(  # noqa: E731 (as env.expert_plan)
        k, s.data, s.setting, env.ids, env.embodiment.name, miss_cfg)
    profile = experts.expert_config(env.cfg, env.embodiment.name).profile
    act = jax.vmap(lambda p, s: experts.plan_action(p, s, profile))

    def init(mode, states, obs, keys):
        plans, t = expert.init(None, states, obs, keys)
        return plans, jax.vmap(miss_plan)(keys, states), t

    def step(mode, carry, obs, keys):
        plans, miss, t = carry
        s = (t + 1) * env.dt
        hold = jnp.concatenate([plans.pos[:, 0], jnp.zeros((len(t), 1))], axis=-1)
        again = plans.times[:, 1] + jnp.maximum(s - miss.duration - HOVER_HOLD, 0.0)
        retry = jnp.where((s < miss.duration)[:, None], act(miss, s), act(plans, again))
        out = jnp.select([(mode == m)[:, None] for m in (ORACLE, HOLD, MISS_ONLY)],
                         [act(plans, s), hold, act(miss, s)], retry)
        return (plans, miss, t + 1), out, {}

    return ev.LoopPolicy(init, step)


@pytest.fixture(scope="module")
def gen():
    return DemoGenerator(CFG, "open_drawer", "robot")


@pytest.fixture(scope="module")
def loop(gen):
    return ev.ClosedLoop(gen, drawer_policy(gen.env), compiler_options=FAST_COMPILE)


@pytest.fixture(scope="module")
def drawer(loop):
    settings = np.array([0, 3, 1, 2, 1, 4], np.int32)
    keys = jax.random.split(jax.random.PRNGKey(5), len(settings))
    out = loop.compiled(N_STEPS, record=True)(jnp.asarray(MODES), keys, jnp.asarray(settings))
    return settings, MODES, jax.tree.map(np.asarray, out._asdict())


def test_expert_hooks_on_its_first_try(drawer):
    _, modes, r = drawer
    o = modes == ORACLE
    assert r["success"][o].all() and r["first_stage"][o].all()
    np.testing.assert_array_equal(r["attempts"][o], 1)
    np.testing.assert_array_equal(r["first_stage_attempt"][o], 1)
    # engaging when the hook first holds (step first_stage_step, recorded at index - 1)
    e = np.flatnonzero(o)
    assert r["engaging"][e, r["first_stage_step"][e] - 1].all()


def test_holding_still_and_missing_are_no_first_stage(drawer):
    _, modes, r = drawer
    h, m = modes == HOLD, modes == MISS_ONLY
    assert not r["engaging"][h].any() and (r["attempts"][h] == 0).all()
    # the missing hook came down at the handle once, hooked nothing
    np.testing.assert_array_equal(r["attempts"][m], 1)
    assert not r["first_stage"][h | m].any() and (r["first_stage_attempt"][h | m] == 0).all()


def test_missing_then_coming_again_is_a_retry_success(drawer):
    _, modes, r = drawer
    x = modes == MISS_RETRY
    np.testing.assert_array_equal(r["attempts"][x], 2)
    assert r["first_stage"][x].all()
    np.testing.assert_array_equal(r["first_stage_attempt"][x], 2)
    assert r["success"][x].all()  # and opened the drawer


def test_phases_of_the_drawer(drawer):
    """reached the hook point, hooked, pulled, succeeded: the expert and the retry all four in
    order; holding still and the hook that comes down in front of the bar none."""
    _, modes, r = drawer
    assert ev.get_task("open_drawer").phase_names == ("reached", "hooked", "pulled", "succeeded")
    done = (modes == ORACLE) | (modes == MISS_RETRY)
    assert r["phases"][done].all() and not r["phases"][~done].any()
    steps = r["phase_step"][done]
    assert (np.diff(steps, axis=1) >= 0).all()
    np.testing.assert_array_equal(steps[:, 2], r["first_stage_step"][done])  # pulled


def test_loop_counter_equals_the_counter_over_recorded_flags(drawer):
    _, _, r = drawer
    assert r["engaging"].shape == (len(r["success"]), N_STEPS)
    step = np.arange(1, N_STEPS + 1)  # states.t after each recorded step
    reached = (r["first_stage_step"][:, None] >= 0) & (step[None] >= r["first_stage_step"][:, None])
    attempts, tries = ev.count_attempts(r["engaging"], reached)
    np.testing.assert_array_equal(np.asarray(attempts), r["attempts"])
    np.testing.assert_array_equal(np.asarray(tries), r["first_stage_attempt"])


def test_table_counts_first_try_and_retry(drawer):
    settings, modes, r = drawer
    rows = ev.success_table("open_drawer", settings, r, seen_settings=(0, 1, 2))
    by = {row["setting"]: row for row in rows}
    assert by[0]["first_try_successes"] == 1 and by[0]["retry_successes"] == 0
    assert by[0]["retry_rate"] is None  # its one trial hooked on the first try
    # setting 1: held still + missed-then-retried: 0 first-try, 1 retry of 2 that failed it
    assert (by[1]["first_try_successes"], by[1]["retry_successes"]) == (0, 1)
    assert by[1]["retry_rate"] == pytest.approx(0.5) and by[1]["mean_attempts"] == 1.0
    table = ev.summarize(rows)
    (t,) = table["first_stage_tries"]
    assert (t["trials"], t["first_try_successes"], t["retry_successes"]) == (6, 2, 2)
    assert t["first_try_rate"] == pytest.approx(2 / 6) and t["retry_rate"] == pytest.approx(2 / 4)
    assert "first-try 2/6 = 33.3 %, retry 2/4 = 50.0 %" in ev.format_table(table)



# ----------------------------------------------------------------------------- eval-policy
def test_eval_policy_rows_and_table_carry_attempts(loop, monkeypatch):
    """``sfcrp eval-policy``'s evaluation (``eval_cli.evaluate_agent``) of Open Drawer with the
    scripted modes in place of the agent (the fixture's compiled loop: same E, steps, record):
    every trial row has its attempts, first-stage attempt and engaging flags, the table its
    per-setting and per-task first-try / retry counts."""
    from sfcrp_jax.eval_cli import EvalTask, evaluate_agent

    monkeypatch.setattr(ev, "ClosedLoop", lambda gen, policy: loop)
    cfg = replace(CFG, **{"eval.trials": len(MODES), "eval.batch_size": len(MODES),
                          "eval.record": True})
    plan = [EvalTask("open_drawer", (0,), (0,), N_STEPS)]
    out = evaluate_agent(cfg, jnp.asarray(MODES), plan, progress=False)
    rows = out["trials"]
    assert [r["attempts"] for r in rows] == [1, 1, 0, 1, 2, 2]
    assert [r["first_stage_attempt"] for r in rows] == [1, 1, 0, 0, 2, 2]
    assert [r["furthest_phase"] for r in rows] == ["succeeded"] * 2 + ["none"] * 2 + [
        "succeeded"] * 2
    assert rows[0]["phase_steps"]["pulled"] == rows[0]["first_stage_step"]
    for r in rows:
        e = np.asarray(r["engaging"])
        assert e.shape == (N_STEPS,) and r["attempts"] == (e & ~np.r_[False, e[:-1]]).sum()
    (setting0,) = out["table"]["rows"]
    assert (setting0["first_try_successes"], setting0["retry_successes"]) == (2, 2)
    (tries,) = out["table"]["first_stage_tries"]
    assert tries == {"task": "open_drawer", "trials": 6, **ev.first_try_counts(6, 2, 2)}
    assert tries["retry_rate"] == pytest.approx(0.5)
