"""Closed-loop MJX evaluation (sfcrp_jax.evaluate, sfcrp eval-policy): the scripted expert through
the generic policy interface succeeds, holding still and lifting without placing fail in their
own table columns, the observation is the one demos store, padding never changes or adds
trials, and the real SFCrP agent (tiny random SFCr + FCrP) runs at its cadence, reproducibly.

Small camera and clouds keep compiles short; the scripted policies share ONE compiled loop (the
policy variant is a per-environment mode in the params, an argument of the compiled function).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax import cli
from sfcrp_jax import evaluate as ev
from sfcrp_jax.config import ConfigError, load_config, replace, save_config
from sfcrp_jax.sim import experts
from sfcrp_jax.sim.demos import DemoGenerator
from sim_helpers import FAST_COMPILE

SMALL = ["sim.camera.width=20", "sim.camera.height=15", "data.n_points=128"]
# the oracle's plans of these keys end within 90 steps; Pick Bowl's own 100 would only add run time
CFG = load_config(None, SMALL + ["sim.episode_steps=90"])
N_STEPS = CFG.sim.episode_steps
ORACLE, HOLD, LIFT_ONLY, REGRASP = 0, 1, 2, 3
MODES = [ORACLE] * 3 + [REGRASP, HOLD, LIFT_ONLY]  # the scripted fixture's batch


def scripted_policy(env) -> ev.LoopPolicy:
    """params = mode (E,) int: ORACLE follows the expert's plan (``ev.expert_policy``), HOLD keeps
    the effector at its start with the gripper open, LIFT_ONLY follows the plan until the bowl is
    lifted (the first closed-gripper keyframe) and holds it there, REGRASP places the bowl as
    the expert does and, once the fingers have opened, closes them on the bowl again."""
    expert = ev.expert_policy(env)
    profile = experts.expert_config(env.cfg, env.embodiment.name).profile

    def step(mode, carry, obs, keys):
        (plans, t), oracle, info = expert.step(None, carry, obs, keys)
        hold = jnp.concatenate([plans.pos[:, 0], jnp.zeros((len(t), 1))], axis=-1)
        lift_k = jnp.argmax(plans.cmd > 0.5, axis=-1)
        stop = jnp.take_along_axis(plans.times, lift_k[:, None], axis=-1)[:, 0]
        lift = jax.vmap(lambda p, s: experts.plan_action(p, s, profile))(
            plans, jnp.minimum(t * env.dt, stop))
        place = plans.pos.shape[1] - 2  # the place keyframe; the fingers open in its dwell
        opened = plans.times[:, place] + plans.dwell[:, place + 1]
        back = jnp.concatenate([plans.pos[:, place], jnp.ones((len(t), 1))], axis=-1)
        regrasp = jnp.where(((t + 1) * env.dt > opened)[:, None], back, oracle)
        pick = lambda m, a: (mode == m)[:, None]  # noqa: E731
        act = jnp.where(pick(HOLD, hold), hold, jnp.where(pick(LIFT_ONLY, lift), lift, oracle))
        act = jnp.where(pick(REGRASP, regrasp), regrasp, act)
        return (plans, t), act, info

    return ev.LoopPolicy(expert.init, step)


@pytest.fixture(scope="module")
def gen():
    return DemoGenerator(CFG, "pick_bowl", "robot")


@pytest.fixture(scope="module")
def loop(gen):
    return ev.ClosedLoop(gen, scripted_policy(gen.env))


@pytest.fixture(scope="module")
def scripted(loop):
    settings = np.array([0, 1, 2, 3, 0, 1], np.int32)
    keys = jax.random.split(jax.random.PRNGKey(3), len(settings))
    out = loop.compiled(N_STEPS)(jnp.array(MODES), keys, jnp.asarray(settings))
    return settings, jax.tree.map(np.asarray, out._asdict())


def test_oracle_succeeds_and_table_counts_match_flags(scripted):
    settings, r = scripted
    assert r["success"][:4].all() and r["first_stage"][:4].all() and r["ever_success"][:4].all()
    # first reached at real steps, the bowl lifted before it was placed
    assert np.all((0 < r["first_stage_step"][:4]) & (r["first_stage_step"][:4] < r["success_step"][:4]))
    assert np.all(r["success_step"][:4] <= N_STEPS)
    rows = ev.success_table("pick_bowl", settings, r, seen_settings=(0, 1, 2, 3))
    for row in rows:
        m = settings == row["setting"]
        assert row["trials"] == m.sum()
        assert row["successes"] == r["success"][m].sum()
        assert row["first_stage_failures"] == (r["first_stage"][m] & ~r["success"][m]).sum()
        assert row["first_stage"] == r["first_stage"][m].sum()
    # Pick Bowl counts no attempts (Table III is Open Drawer's: tests/test_drawer_attempts.py)
    assert r["attempts"] is None and r["first_stage_attempt"] is None
    assert "first_try_successes" not in rows[0]
    table = ev.summarize(rows)
    assert table["first_stage_tries"] == []
    rates = {row["setting"]: row["success_rate"] for row in rows}
    assert table["seen_success_rate"] == pytest.approx(np.mean(list(rates.values())))
    assert table["unseen_success_rate"] is None


def test_success_is_reached_at_some_step_as_in_the_papers_trials(scripted, gen):
    """eval.success = "any_step" (default): a trial is a success once the task is solved, as a
    real-world trial ends there; closing the fingers on the placed bowl again (REGRASP) loses
    the final state's success but not the trial's."""
    _, r = scripted
    assert gen.cfg.eval.success == "any_step"
    assert r["final_success"][:3].all() and r["success"][:4].all()
    assert r["ever_success"][3] and not r["final_success"][3]  # solved, then grasped again
    np.testing.assert_array_equal(r["success"], r["ever_success"])
    assert ev.furthest_phase(r["phases"][3]) == 5
    bad = replace(CFG, **{"eval.success": "last"})
    with pytest.raises(ConfigError, match="eval.success='last'"):
        ev.ClosedLoop(DemoGenerator(bad, "pick_bowl", "robot", env=gen.env),
                      scripted_policy(gen.env))


def test_holding_still_fails_before_the_first_stage(scripted):
    _, r = scripted
    assert not r["success"][4] and not r["first_stage"][4] and not r["ever_success"][4]
    assert r["success_step"][4] == -1 and r["first_stage_step"][4] == -1


def test_lifting_without_placing_counts_as_first_stage_failure(scripted):
    settings, r = scripted
    assert r["first_stage"][5] and not r["ever_success"][5] and r["first_stage_step"][5] > 0
    sub = {k: v[4:] for k, v in r.items()
           if v is not None and k not in ("info", "actions", "proprio")}
    rows = ev.success_table("pick_bowl", settings[4:], sub, seen_settings=(0, 1, 2, 3))
    by = {row["setting"]: row for row in rows}
    assert by[1]["first_stage_failures"] == 1 and by[1]["successes"] == 0  # lift only
    assert by[0]["first_stage_failures"] == 0 and by[0]["first_stage"] == 0  # held still
    assert "(+1)" in ev.format_table(ev.summarize(rows))


def test_phases_say_where_each_trial_stopped(scripted):
    """The expert goes through every phase in order; holding still reaches none; lifting
    without placing stops after "lifted". The table counts failures per furthest phase."""
    settings, r = scripted
    names = ("reached", "grasped", "lifted", "released", "succeeded")
    assert ev.get_task("pick_bowl").phase_names == names
    assert r["phases"].shape == (6, 5) and r["phases"][:4].all()
    steps = r["phase_step"][:4]
    assert (np.diff(steps, axis=1) >= 0).all() and (steps[:, 0] > 0).all()
    np.testing.assert_array_equal(steps[:, 2], r["first_stage_step"][:4])  # lifted
    np.testing.assert_array_equal(steps[:, 4], r["success_step"][:4])
    assert steps[:, 2].min() > steps[:, 1].max() - 40  # grasped shortly before the lift
    assert not r["phases"][4].any() and (r["phase_step"][4] == -1).all()  # held still
    np.testing.assert_array_equal(r["phases"][5], [True, True, True, False, False])
    np.testing.assert_array_equal(ev.furthest_phase(r["phases"]), [5, 5, 5, 5, 0, 3])
    rows = ev.success_table("pick_bowl", settings, r, seen_settings=(0, 1, 2, 3))
    by = {row["setting"]: row for row in rows}
    assert by[0]["phases"] == {"reached": 1, "grasped": 1, "lifted": 1, "released": 1,
                               "succeeded": 1}
    assert by[0]["failures_by_phase"] == {"none": 1, "reached": 0, "grasped": 0, "lifted": 0,
                                          "released": 0}
    assert by[1]["failures_by_phase"]["lifted"] == 1 and by[2]["failures_by_phase"]["none"] == 0
    text = ev.format_table(ev.summarize(rows))
    assert ("pick_bowl #1: 1 failures stopped after: none 0, reached 0, grasped 0, lifted 1, "
            "released 0") in text
    assert "pick_bowl #2: 0 failures stopped after: -" in text


def test_phases_latch_in_order():
    p = jnp.full((3, 3), -1, jnp.int32)
    # env 0: phase 2 holds before phases 0 and 1 (not counted), then 0, then 1; env 1: all at
    # once; env 2: phase 1 (a grasp) without phase 0's radius: the grasp reached the object
    p = ev.latch_phases(p, jnp.array([[False, False, True], [True, True, True],
                                      [False, True, False]]), jnp.array([1, 1, 1]))
    p = ev.latch_phases(p, jnp.array([[True, False, False], [False, False, False],
                                      [False, False, False]]), jnp.array([2, 2, 2]))
    p = ev.latch_phases(p, jnp.array([[False, True, False], [False, False, False],
                                      [False, False, False]]), jnp.array([3, 3, 3]))
    np.testing.assert_array_equal(np.asarray(p), [[2, 3, -1], [1, 1, 1], [1, 1, -1]])


def test_padding_keeps_per_trial_results_and_counts_only_real_trials(loop, scripted):
    """The scripted fixture's 6 trials again, as 7 trials in batches of 6 (one full call, one
    padded with 5 copies): the oracle trials in reversed positions and trial 0 once more in the
    padded call. The mode is per position, so each trial keeps its mode."""
    settings, ref = scripted
    keys = jax.random.split(jax.random.PRNGKey(3), len(settings))
    order = np.array([2, 1, 0, 3, 4, 5, 0])
    out = ev.run_trials(loop, jnp.array(MODES), keys[order], settings[order], N_STEPS, batch=6)
    assert out["success"].shape == (7,)
    for k in ("success", "ever_success", "final_success", "first_stage", "success_step",
              "first_stage_step", "phase_step"):
        np.testing.assert_array_equal(out[k], ref[k][order], err_msg=k)
    rows = ev.success_table("pick_bowl", settings[order], out, seen_settings=(0, 1, 2, 3))
    assert [r["trials"] for r in rows] == [3, 2, 1, 1]
    assert [r["successes"] for r in rows] == [2, 1, 1, 1]  # held still in #0, lifted only in #1


def test_observation_is_the_stored_demo_cloud(gen, loop):
    keys = jax.random.split(jax.random.PRNGKey(11), 2)
    obs_keys = jax.random.split(jax.random.PRNGKey(12), 2)

    @jax.jit
    def both(keys, obs_keys):
        states = jax.vmap(gen.env.reset)(keys, jnp.array([0, 2]))
        frames = jax.vmap(lambda s: jax.tree.map(lambda x: x[None], gen.env.frame(s, jnp.zeros(4))))(states)
        demo = jax.vmap(gen.clouds)(obs_keys, frames, states.data)  # as gen-demos stores them
        chunked = ev.ClosedLoop(gen, loop.policy, render_chunk=1).observe(states, obs_keys)
        return loop.observe(states, obs_keys), demo, frames.proprio, chunked

    obs, demo, proprio, chunked = both(keys, obs_keys)
    for a, b in zip(obs, chunked):  # lax.map over chunks of environments: the same clouds
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert obs.cloud.shape == (2, CFG.data.n_points, 7) and obs.mask.any(axis=1).all()
    np.testing.assert_array_equal(np.asarray(obs.cloud), np.asarray(demo.points[:, 0]))
    np.testing.assert_array_equal(np.asarray(obs.mask), np.asarray(demo.mask[:, 0]))
    np.testing.assert_array_equal(np.asarray(obs.proprio), np.asarray(proprio[:, 0]))


# ----------------------------------------------------------------------------- the real agent
AGENT_CFG = load_config("policy_tiny", SMALL + [
    "sfcr.n_groups=8", "sfcr.group_size=8", "sfcr.pointnet_dims=[16,32]", "sfcr.d_model=32",
    "sfcr.n_heads=2", "sfcr.n_layers=1", "sfcr.mlp_ratio=2", "sfcr.horizon=8",
    "fcrp.flow_every=4", "fcrp.n_action=2", "fcrp.skip_near_grasp=false",
    "diffusion.num_inference_steps=2"])
AGENT_STEPS = 9


@pytest.fixture(scope="module")
def agent_runs(gen):
    params = ev.random_agent_params(AGENT_CFG, jax.random.PRNGKey(0))
    agent_loop = ev.ClosedLoop(DemoGenerator(AGENT_CFG, "pick_bowl", "robot", env=gen.env),
                               ev.agent_policy(AGENT_CFG, 0), compiler_options=FAST_COMPILE)
    fn = agent_loop.compiled(AGENT_STEPS, record=True)
    a, b = jax.random.split(jax.random.PRNGKey(4), 2)

    def run(keys, settings):
        return jax.tree.map(np.asarray, fn(params, jnp.stack(keys), jnp.array(settings))._asdict())

    return run([a, b], [0, 0]), run([a, b], [0, 0]), run([b, a], [5, 0])


def test_agent_acts_at_its_cadence(agent_runs):
    r, _, _ = agent_runs
    assert r["actions"].shape == (2, AGENT_STEPS, 4) and np.isfinite(r["actions"]).all()
    assert r["proprio"].shape == (2, AGENT_STEPS, 3, 3) and np.isfinite(r["proprio"]).all()
    t = np.arange(AGENT_STEPS)
    f = AGENT_CFG.fcrp
    for e in range(2):
        np.testing.assert_array_equal(r["info"]["predicted_flow"][e], t % f.flow_every == 0)
        np.testing.assert_array_equal(r["info"]["replanned"][e], t % f.n_action == 0)
        np.testing.assert_array_equal(r["info"]["offset"][e], t % f.flow_every)
    # the effector follows the agent's targets (clipped to the reachable box, speed-limited)
    moved = np.linalg.norm(r["proprio"][:, -1, 0] - r["proprio"][:, 0, 0], axis=-1)
    assert np.all(moved > 1e-3)


def test_agent_same_key_same_trial_other_key_other_trial(agent_runs):
    r, again, swapped = agent_runs
    for k in r:
        if k != "info":
            np.testing.assert_array_equal(r[k], again[k], err_msg=k)
    assert not np.allclose(r["actions"][0], r["actions"][1])  # same setting, other key
    # a trial depends only on its key and setting, not on its batch position or neighbours
    np.testing.assert_allclose(swapped["actions"][1], r["actions"][0], rtol=0, atol=1e-5)
    assert not np.allclose(swapped["actions"][0], r["actions"][1])  # same key, other setting


# ----------------------------------------------------------------------------- the CLI
def _eval(argv, capsys):
    rc = cli.main(["eval-policy", *map(str, argv)])
    return rc, capsys.readouterr().err


def test_cli_errors_name_the_bad_input(tmp_path, capsys):
    rc, err = _eval([tmp_path / "nope"], capsys)
    assert rc == 2 and "nope" in err and "config.yaml" in err
    run = tmp_path / "policy"
    save_config(replace(load_config("policy_tiny"), **{"data.path": str(tmp_path / "store")}), run)
    rc, err = _eval([run], capsys)
    assert rc == 2 and "checkpoints" in err and "no checkpoint" in err
    rc, err = _eval([run, "eval.settings=[9]"], capsys)
    assert rc == 2 and "eval.settings" in err and "0-6" in err
    rc, err = _eval([run, "eval.tasks=[cook]"], capsys)
    assert rc == 2 and "cook" in err
    other = tmp_path / "drawer_policy"
    save_config(replace(load_config("policy_tiny"), **{"data.tasks": ("open_drawer",)}), other)
    rc, err = _eval([other, "eval.tasks=[pick_bowl]"], capsys)
    assert rc == 2 and "pick_bowl" in err and "open_drawer" in err
    (run / "checkpoints" / "10").mkdir(parents=True)  # policy_tiny conditions on flow
    rc, err = _eval([run], capsys)
    assert rc == 2 and "--flow-run" in err
