"""Closed-loop regression on one Pick Bowl demonstration (setting #0) with ground-truth flow:

1. a tiny FCrP trained by ``sfcrp train-policy`` on just this demo succeeds closed loop from
   its initial state (the reset key the demo came from);
2. replaying a demo's stored actions through the agent, its observation at EVERY re-plan
   (clouds of s_f, s_{t-1}, s_t, proprio, flow, offset and the network input built from them,
   execution mask included) equals the training sample ``data.samples.policy_sample`` gives
   for the same (f, t).

The ground-truth flow at deployment is the demo's own: the agent's flow at step t is the
training sample's flow at f = t (``evaluate.demo_flow_policy``). Clouds are as large as the
camera has pixels, so they do not depend on the subsampling key and the stored and the
observed clouds can be compared point for point (the replay's physics is another XLA program
than the demo's, so positions agree to ~1e-6 m and a rare point may fall on the other side of a
voxel or box boundary). ONE compiled loop runs both environments (the demo under the policy and
replayed), the modes being arguments of the compiled function.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax import evaluate as ev
from sfcrp_jax.cli import main
from sfcrp_jax.config import load_config
from sfcrp_jax.data.store import DatasetReader, DatasetWriter
from sfcrp_jax.data.samples import policy_sample
from sfcrp_jax.policy_obs import build_observation
from sfcrp_jax.policy_train import load_policy
from sfcrp_jax.sim.demos import DemoGenerator
from sfcrp_jax.sim.tasks import episode_steps
from sim_helpers import FAST_COMPILE

# 20 x 15 pixels: a cloud of 320 points keeps every occupied voxel (no random subset)
SMALL = ["sim.camera.width=20", "sim.camera.height=15", "data.n_points=320"]
STEPS = 1000
EXTRA = ["data.heldout_robot_episodes=0", "data.batch_size=32", f"policy_train.steps={STEPS}",
         f"policy_train.eval_every={STEPS}", f"policy_train.ckpt_every={STEPS}",
         "policy_train.log_every=500", "policy_train.eval_samples=0",
         "diffusion.num_inference_steps=4"]
CFG = load_config("policy_tiny", SMALL + EXTRA)
SETTINGS = (0,)
RECORDED = []  # (t, raw) of every re-plan, in environment order (host callback)


def _record(t, raw):
    RECORDED.append((int(t), jax.tree.map(np.asarray, raw)))


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Expert demos of ``SETTINGS`` written to a store as gen-demos writes them, and their loop
    keys: the closed loop resets with split(key, 3)[0], so the demos start from that state."""
    gen = DemoGenerator(CFG, "pick_bowl", "robot")
    env = gen.env
    keys = jax.random.split(jax.random.PRNGKey(7), len(SETTINGS))
    settings = jnp.asarray(SETTINGS, jnp.int32)
    k = jax.vmap(lambda key: jax.random.split(key, 3))(keys)
    states = jax.vmap(env.reset)(k[:, 0], settings)
    plans = jax.vmap(env.expert_plan)(k[:, 1], states)
    _, frames = env.batched_plan_rollout(gen.episode_steps)(states, plans)
    n = int(gen.demo_length(np.asarray(plans.duration)).max())  # one length: one compile
    assert np.asarray(frames.success)[:, n - 1].all()
    store = tmp_path_factory.mktemp("overfit") / "store"
    with DatasetWriter(store) as w:
        for i, s in enumerate(SETTINGS):
            ep = jax.tree.map(lambda x: x[i, :n], frames)
            w.append(gen.episode(jax.random.fold_in(keys[i], 1), ep, s))
    return gen, keys, store, n


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
    _, _, store, _ = demos
    workdir = tmp_path_factory.mktemp("overfit_run")
    assert main(["train-policy", "policy_tiny", *SMALL, *EXTRA, f"data.path={store}",
                 f"policy_train.workdir={workdir}"]) == 0
    return load_policy(workdir)


@pytest.fixture(scope="module")
def runs(demos, trained):
    gen, keys, store, n = demos
    _, policy, norm = trained
    reader = DatasetReader(store)
    params = {"policy": ev.agent_params(None, policy, norm, CFG.fcrp)["policy"], "norm": norm,
              "demo": jnp.arange(2 * len(SETTINGS)) % len(SETTINGS),
              "mode": jnp.repeat(jnp.array([0, ev.REPLAY]), len(SETTINGS)),
              **jax.tree.map(jnp.asarray, ev.demo_tables(reader, CFG))}
    loop = ev.ClosedLoop(DemoGenerator(CFG, "pick_bowl", "robot", env=gen.env),
                         ev.demo_flow_policy(CFG, _record), compiler_options=FAST_COMPILE)
    RECORDED.clear()  # the task's whole episode: a policy may be slower than its demos
    out = loop.compiled(gen.episode_steps)(params, jnp.concatenate([keys, keys]),
                                           jnp.asarray(SETTINGS * 2, jnp.int32))
    out = jax.tree.map(np.asarray, out._asdict())
    jax.effects_barrier()
    return reader, out, list(RECORDED), params


def test_overfit_policy_succeeds_from_its_demos_initial_states(runs):
    _, out, _, _ = runs
    d = len(SETTINGS)
    assert out["success"][d:].all()  # the replayed demos: the loop reproduces them
    assert out["success"][:d].all(), (out["success"], ev.furthest_phase(out["phases"]))


def _close_points(a, a_mask, b, b_mask, tol=1e-4):
    """Fraction of the valid points of a (P, 3) within tol (m) of a valid point of b."""
    a, b = a[a_mask], b[b_mask]
    if len(a) == 0:
        return float(len(b) == 0)
    d = np.abs(a[:, None, :] - b[None, :, :]).max(-1).min(1)
    return float((d < tol).mean())


def test_observation_equals_the_training_sample_at_every_replan(runs):
    reader, out, recorded, params = runs
    f_cfg = CFG.fcrp
    d = len(SETTINGS)
    n_env = 2 * d
    assert len(recorded) % n_env == 0
    by_t = {}
    for j in range(0, len(recorded), n_env):
        t = recorded[j][0]
        assert all(r[0] == t for r in recorded[j:j + n_env])
        by_t[t] = [r[1] for r in recorded[j:j + n_env]]
    n = reader.episodes[0].n_frames
    steps = episode_steps(CFG.sim, "pick_bowl")
    assert sorted(by_t) == list(range(0, steps, f_cfg.n_action))  # every re-plan
    key = jax.random.PRNGKey(0)
    obs = jax.jit(lambda r, k: build_observation(
        r["points"], r["points_mask"], r["proprio"], r["flow_start"], r["flow"], r["flow_mask"],
        r["offset"], k, f_cfg, params["norm"]))
    fields = ("points", "points_mask", "proprio", "flow_start", "flow", "flow_mask", "offset")
    checked = 0
    for t, raws in by_t.items():
        for e, demo in ((d + i, i) for i in range(d)):
            raw = raws[e]
            info = reader.episodes[demo]
            if t >= n:  # past the demo's end: no training sample
                continue
            if t == 0:  # no s_{t-1} yet: the agent uses s_0 three times
                first = reader.read_frames(info, "points", [0])[0]
                for s in range(3):
                    np.testing.assert_allclose(raw["points"][s], first, rtol=0, atol=1e-5)
                continue
            f = t - int(raw["offset"])
            assert f == t - t % f_cfg.flow_every, (t, f)
            smp = policy_sample(reader, info, f, np.random.default_rng(f), CFG.data, f_cfg,
                                CFG.query, t=t)
            where = f"at t={t}, demo {demo}"
            for k in ("proprio", "flow_start", "flow", "flow_mask", "offset"):  # 0.1 mm
                np.testing.assert_allclose(raw[k], smp[k], rtol=0, atol=1e-4,
                                           err_msg=f"{k} {where}")
            same = np.all(np.abs(raw["points"] - smp["points"]) < 1e-4, axis=-1)
            same &= raw["points_mask"] == smp["points_mask"]
            assert same.mean(axis=1).min() > 0.99, (where, same.mean(axis=1))
            a, b = obs(raw, key), obs({k: smp[k] for k in fields}, key)
            for k in ("proprio", "flow", "flow_mask", "exec_mask"):
                np.testing.assert_allclose(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)),
                                           rtol=0, atol=1e-3, err_msg=f"network input {k} {where}")
            for s in range(f_cfg.n_obs_states):  # the crops: the same points up to boundaries
                got = _close_points(*(np.asarray(x[s]) for x in (a.points, a.points_mask,
                                                                  b.points, b.points_mask)),
                                    tol=1e-3)
                assert got > 0.9, (where, s, got)
            checked += 1
    assert checked == d * (len(range(0, n, f_cfg.n_action)) - 1)
