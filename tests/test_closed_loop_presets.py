"""Every FCrP preset (full, w/o MP, w/o PF, w/o PF&MP, w/o PC and the DP3 baseline) through the
batched MJX closed loop (``ClosedLoop`` + ``agent_policy`` with ``random_agent_params``).

The presets come through the real preset loader with tiny-model overrides. They share ONE
compiled loop: each group of two environments is driven by its own preset's ``agent_policy``
(a static slice of the batch), so the scene (MJX step + camera) compiles once. Three extra
groups run a preset with its planner's input clouds altered (``scrambled_policy``: the agent of
``agent_policy`` with the FCrP's raw clouds changed and the SFCr's left alone) to show what each
preset's FCrP looks at. Every group resets the same two scenes with the same keys.

What would break if a preset were mis-wired in the loop:
- actions finite; the gripper target in the frame the preset's normaliser maps onto (a
  limits normaliser over the workspace box for DP3's world frame, over a +-R box around the s_f
  gripper for FCrP's local frame), the command in [0, 1];
- flow presets: SFCr at its cadence, re-plans every n_action steps, offset t - f;
  DP3: no flow prediction ever, f = t - 1, re-plans every 8;
- training-only switches (MP, PF) change nothing at deployment: full = w/o MP = w/o PF =
  w/o PF&MP under the same params and keys;
- w/o PC ignores the clouds (all points moved: same actions); FCrP crops around the grippers
  (points outside every state's box moved away: same actions); DP3 sees the whole world-frame
  scene (the same far points moved: other actions);
- the same keys give the same trials; a second param set reuses the compiled loop.
"""
import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax import evaluate as ev
from sfcrp_jax import normalizer as nz
from sfcrp_jax.agent import make_batched_agent_step, make_flow_fn, make_plan_fn
from sfcrp_jax.config import load_config
from sfcrp_jax.sim.demos import DemoGenerator
from sfcrp_jax.sim.tasks import get_task
from sim_helpers import FAST_COMPILE

SMALL = ["sim.camera.width=20", "sim.camera.height=15", "data.n_points=128"]
TINY = ["sfcr.n_groups=8", "sfcr.group_size=8", "sfcr.pointnet_dims=[16,32]", "sfcr.d_model=32",
        "sfcr.n_heads=2", "sfcr.n_layers=1", "sfcr.mlp_ratio=2", "sfcr.horizon=8",
        "data.horizon=8", "query.max_queries=16", "fcrp.n_crop_points=32",
        "fcrp.down_dims=[16,32]", "fcrp.n_groups=4", "fcrp.point_dims=[16,16]",
        "fcrp.point_out_dim=16", "fcrp.proprio_dim=16", "fcrp.flow_dim=16",
        "fcrp.step_embed_dim=16", "diffusion.num_inference_steps=2"]
FLOW_CADENCE = ["fcrp.flow_every=4", "fcrp.n_action=2"]  # DP3 keeps its own 8 of 16
PRESETS = {"full": "policy_full", "wo_mp": "policy_wo_mp", "wo_pf": "policy_wo_pf",
           "wo_pf_mp": "policy_wo_pf_mp", "wo_pc": "policy_wo_pc", "dp3": "policy_dp3"}
# (group, preset, scramble of the FCrP's raw clouds)
GROUPS = [(name, name, None) for name in PRESETS] + [
    ("full|far", "full", "far"), ("wo_pc|all", "wo_pc", "all"), ("dp3|far", "dp3", "far")]
PER_GROUP = 2
SETTINGS = (0, 4)
N_STEPS = 9  # DP3 re-plans at 0 and 8; the flow presets predict at 0, 4, 8
R = 0.05  # m: FCrP targets within R of the s_f gripper (the local presets' action limits)
TASK = "pick_bowl"


def preset_config(name: str):
    cadence = [] if name == "dp3" else FLOW_CADENCE
    return load_config(PRESETS[name], SMALL + TINY + cadence)


CFGS = {name: preset_config(name) for name in PRESETS}


def action_norm(cfg):
    """Limits normaliser whose [-1, 1] actions are the workspace box (world frame) or the
    +-R box around the s_f gripper (local frame); gripper command in [0, 1]."""
    if cfg.fcrp.local_frame:
        lo, hi = [-R] * 3, [R] * 3
    else:
        lo, hi = list(cfg.sim.effector_min), list(cfg.sim.effector_max)
    lim = nz.fit_limits(np.array(lo + [0.0]), np.array(hi + [1.0]))
    ident = nz.identity({"points": 3, "proprio": 3, "flow": 3})
    return nz.to_jax({**ident, "action": lim})


# full, w/o MP, w/o PF and w/o PF&MP differ only in how they are trained: one network
TRAINING_ONLY = ("mask_point_cloud_p", "use_predicted_flow")
NETWORKS = {"full": "full", "wo_mp": "full", "wo_pf": "full", "wo_pf_mp": "full",
            "wo_pc": "wo_pc", "dp3": "dp3"}


def preset_params(key):
    """Random agent params (``random_agent_params``) of each preset's network, with
    ``action_norm``; presets of one network (``NETWORKS``) share them."""
    nets = {net: ev.random_agent_params(CFGS[net], key, compiler_options=FAST_COMPILE)
            for net in dict.fromkeys(NETWORKS.values())}
    return {name: ev.agent_params(nets[net]["sfcr"], nets[net]["policy"], action_norm(CFGS[name]))
            for name, net in NETWORKS.items()}


def perturbed(params, seed):
    """Another param set of the same structure: every float leaf + 0.1 N(0, 1) (numpy: no
    compile)."""
    rng = np.random.default_rng(seed)

    def leaf(x):
        x = np.asarray(x)
        if not np.issubdtype(x.dtype, np.floating):
            return x
        return jnp.asarray((x + 0.1 * rng.standard_normal(x.shape)).astype(x.dtype))

    return jax.tree.map(leaf, params)


def far_points_moved(raw, half):
    """Points of every state's cloud outside the crop box of all three grippers (s_f, s_t-1,
    s_t) moved 10 m up (still outside every box)."""
    grippers = raw["proprio"][:, 0]
    d = jnp.max(jnp.abs(raw["points"][..., None, :3] - grippers[None, None]), axis=-1)
    far = jnp.all(d > half + 1e-3, axis=-1)
    return dict(raw, points=raw["points"].at[..., 2].add(jnp.where(far, 10.0, 0.0)))


def all_points_moved(raw):
    return dict(raw, points=raw["points"].at[..., :3].multiply(0.5).at[..., :3].add(0.07))


def scrambled_policy(cfg, task_id, scramble) -> ev.LoopPolicy:
    """``agent_policy`` whose FCrP sees altered raw clouds (the SFCr sees the real ones)."""
    f = cfg.fcrp
    base = ev.agent_policy(cfg, task_id)
    change = ((lambda raw: far_points_moved(raw, f.crop_half_extent)) if scramble == "far"
              else all_points_moved)

    def step(params, carry, obs, keys):
        flow_fn = make_flow_fn(params["sfcr"], cfg) if f.use_flow else None
        plan = make_plan_fn(params["policy"], params["norm"], cfg)
        return make_batched_agent_step(flow_fn, lambda raw, k: plan(change(raw), k), f)(
            carry, obs, keys)

    return ev.LoopPolicy(base.init, step)


def side_by_side(policies: dict) -> ev.LoopPolicy:
    """One LoopPolicy over len(policies) * PER_GROUP environments: group i (environments
    [i * PER_GROUP, (i + 1) * PER_GROUP)), keyed (group, preset), is driven by the i-th policy
    with params[preset]. Its info per group adds the observed gripper (E_g, 3) of each step."""
    names = list(policies)

    def part(x, i):
        return jax.tree.map(lambda a: a[i * PER_GROUP:(i + 1) * PER_GROUP], x)

    def init(params, states, obs, keys):
        return {n: policies[(n, g)].init(params[g], part(states, i), part(obs, i),
                                         part(keys, i))
                for i, (n, g) in enumerate(names)}

    def step(params, carry, obs, keys):
        new, acts, info = {}, [], {}
        for i, (n, g) in enumerate(names):
            o = part(obs, i)
            new[n], a, inf = policies[(n, g)].step(params[g], carry[n], o, part(keys, i))
            acts.append(a)
            info[n] = dict(inf, gripper=o.proprio[:, 0])
        return new, jnp.concatenate(acts), info

    return ev.LoopPolicy(init, step)


@pytest.fixture(scope="module")
def loop():
    gen_cfg = CFGS["full"]
    for name, cfg in CFGS.items():  # one scene serves every preset
        assert cfg.sim == gen_cfg.sim and cfg.data.n_points == gen_cfg.data.n_points, name
    task_id = get_task(TASK).task_id
    policies = {}
    for group, preset, scramble in GROUPS:
        cfg = CFGS[preset]
        policies[(group, preset)] = (ev.agent_policy(cfg, task_id) if scramble is None
                                     else scrambled_policy(cfg, task_id, scramble))
    gen = DemoGenerator(gen_cfg, TASK, "robot")
    return ev.ClosedLoop(gen, side_by_side(policies), compiler_options=FAST_COMPILE)


@pytest.fixture(scope="module")
def runs(loop):
    """Runs a, again (params a, same keys), b (other params); the compiled fn; params a; run."""
    fn = loop.compiled(N_STEPS, record=True)
    keys = jax.random.split(jax.random.PRNGKey(7), PER_GROUP)
    keys = jnp.tile(keys, (len(GROUPS), 1))
    settings = jnp.array(SETTINGS * len(GROUPS), jnp.int32)
    pa = preset_params(jax.random.PRNGKey(0))
    pb = dict(pa)
    for name in PRESETS:  # new network params, the same normalisers
        new = perturbed({k: pa[name][k] for k in ("sfcr", "policy")}, 1)
        pb[name] = dict(pa[name], **new)

    def run(params):
        return jax.tree.map(np.asarray, fn(params, keys, settings)._asdict())

    return SimpleNamespace(a=run(pa), again=run(pa), b=run(pb), fn=fn, params=pa, run=run)


def group(r, name, field):
    i = [g for g, _, _ in GROUPS].index(name)
    return r[field][i * PER_GROUP:(i + 1) * PER_GROUP]


def test_actions_finite_and_in_the_preset_frame(runs):
    r = runs.a
    assert r["actions"].shape == (len(GROUPS) * PER_GROUP, N_STEPS, 4)
    assert np.isfinite(r["actions"]).all() and np.isfinite(r["proprio"]).all()
    cmd = r["actions"][..., 3]
    assert (cmd >= -1e-5).all() and (cmd <= 1 + 1e-5).all()
    t = np.arange(N_STEPS)
    for g, preset, _ in GROUPS:
        cfg, info = CFGS[preset], r["info"][g]
        xyz = group(r, g, "actions")[..., :3]
        if cfg.fcrp.local_frame:
            # the action of step t comes from the plan of the last re-plan r, made at s_f with
            # f = r - offset[r]: within R of the gripper observed at f
            rep = t - t % cfg.fcrp.n_action
            f = rep - info["offset"][:, rep]
            ref = np.take_along_axis(info["gripper"], f[..., None], axis=1)
            np.testing.assert_array_less(np.abs(xyz - ref), R + 1e-5, err_msg=g)
        else:  # world frame: the workspace box the normaliser was fitted to
            lo, hi = np.array(cfg.sim.effector_min), np.array(cfg.sim.effector_max)
            assert np.all((xyz >= lo - 1e-5) & (xyz <= hi + 1e-5)), g
            # the agent's targets are not gripper-relative: they leave R of the gripper
            assert np.abs(xyz - info["gripper"]).max() > 2 * R, g
    # the effector follows the targets (clipped, speed-limited)
    moved = np.linalg.norm(r["proprio"][:, -1, 0] - r["proprio"][:, 0, 0], axis=-1)
    assert np.all(moved > 1e-3)


def test_flow_presets_cadence(runs):
    r = runs.a
    t = np.arange(N_STEPS)
    for g, preset, _ in GROUPS:
        f = CFGS[preset].fcrp
        if not f.use_flow:
            continue
        info = r["info"][g]
        due = t % f.flow_every == 0
        assert info["predicted_flow"][:, 0].all(), g
        np.testing.assert_array_equal(info["predicted_flow"] | info["skipped_flow"],
                                      np.broadcast_to(due, info["predicted_flow"].shape), g)
        np.testing.assert_array_equal(info["replanned"],
                                      np.broadcast_to(t % f.n_action == 0, (PER_GROUP, N_STEPS)))
        last = np.maximum.accumulate(np.where(info["predicted_flow"], t, 0), axis=1)
        np.testing.assert_array_equal(info["offset"], t - last, err_msg=g)


def test_dp3_never_predicts_flow_and_plans_from_the_previous_state(runs):
    f = CFGS["dp3"].fcrp
    assert not f.use_flow and not f.local_frame and f.n_obs_states == 2 and f.fixed_offset == 1
    for g in ("dp3", "dp3|far"):
        info = runs.a["info"][g]
        assert not info["predicted_flow"].any() and not info["skipped_flow"].any()
        t = np.arange(N_STEPS)
        np.testing.assert_array_equal(info["offset"],
                                      np.broadcast_to(np.minimum(t, 1), (PER_GROUP, N_STEPS)))
        np.testing.assert_array_equal(info["replanned"],
                                      np.broadcast_to(t % f.n_action == 0, (PER_GROUP, N_STEPS)))
    assert N_STEPS > f.n_action  # a second DP3 plan is executed
    assert runs.params["dp3"]["sfcr"] is None  # random_agent_params builds no SFCr for it


def test_training_only_switches_do_not_change_deployment(runs):
    full = CFGS["full"].fcrp
    assert full.mask_point_cloud_p > 0 and full.use_predicted_flow
    for g in ("wo_mp", "wo_pf", "wo_pf_mp"):
        f = CFGS[g].fcrp
        assert f != full and dataclasses.replace(
            f, **{k: getattr(full, k) for k in TRAINING_ONLY}) == full, g
    r = runs.a
    ref = group(r, "full", "actions")
    for g in ("wo_mp", "wo_pf", "wo_pf_mp"):
        np.testing.assert_allclose(group(r, g, "actions"), ref, rtol=0, atol=1e-6, err_msg=g)
    # the two scenes and the other presets' networks do differ
    assert not np.allclose(ref[0], ref[1])
    assert not np.allclose(group(r, "wo_pc", "actions"), ref)
    assert not np.allclose(group(r, "dp3", "actions"), ref)


def test_what_each_preset_sees_of_the_cloud(runs):
    r = runs.a
    a = lambda g: group(r, g, "actions")  # noqa: E731
    # w/o PC: no cloud input at all (all points moved: the same trials)
    np.testing.assert_allclose(a("wo_pc|all"), a("wo_pc"), rtol=0, atol=1e-5)
    # FCrP: only the points in the boxes around its states' grippers
    np.testing.assert_allclose(a("full|far"), a("full"), rtol=0, atol=1e-5)
    # DP3: the whole scene in the world frame (the same far points moved: other actions)
    assert np.abs(a("dp3|far") - a("dp3")).max() > 1e-3


def test_same_keys_same_trials_and_params_reuse_the_compiled_loop(runs):
    a, again, b, fn = runs.a, runs.again, runs.b, runs.fn
    for k in a:
        if k != "info":
            np.testing.assert_array_equal(a[k], again[k], err_msg=k)
    jax.tree.map(np.testing.assert_array_equal, a["info"], again["info"])
    for g, _, _ in GROUPS:  # new params, new actions, same compilation
        assert not np.allclose(group(a, g, "actions"), group(b, g, "actions")), g
    assert fn._cache_size() == 1


def test_dp3_run_loads_without_a_flow_run_into_the_same_loop(runs, tmp_path):
    """``sfcrp eval-policy``'s loading (``eval_cli.load_agent``) of a DP3 run (its config, a
    checkpoint of the fixture's DP3 params, its normaliser) needs no --flow-run, and the loaded
    agent runs in the compiled loop (no recompile) exactly as the params it was saved from."""
    from sfcrp_jax.config import save_config
    from sfcrp_jax.eval_cli import load_agent, run_config
    from sfcrp_jax.policy_train import NORMALIZER_FILE
    from sfcrp_jax.train.checkpoint import Checkpointer
    from sfcrp_jax.train.optim import make_optimizer
    from sfcrp_jax.train.state import create_train_state

    cfg, saved = CFGS["dp3"], runs.params["dp3"]
    run = tmp_path / "dp3"
    save_config(cfg, run)
    nz.save(jax.tree.map(np.asarray, saved["norm"]), run / NORMALIZER_FILE)
    tc = cfg.policy_train
    state = create_train_state(saved["policy"], make_optimizer(tc.optim, tc.steps), 0,
                               use_ema=tc.ema)
    ckpt = Checkpointer(run / "checkpoints", 1, async_save=False)
    ckpt.save(3, state)
    ckpt.close()
    loaded_cfg, loaded = load_agent(run, None, run_config(run))
    assert loaded["sfcr"] is None and loaded_cfg.sfcr == cfg.sfcr  # no flow model joined
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(saved)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # restored arrays are committed to their device and the normaliser is numpy: jit keys those
    # apart from the fixture's arrays (one more compile); as uncommitted arrays they match
    loaded = jax.tree.map(jnp.asarray, jax.device_get(loaded))
    r = runs.run(dict(runs.params, dp3=loaded))
    np.testing.assert_array_equal(group(r, "dp3", "actions"), group(runs.a, "dp3", "actions"))
    assert runs.fn._cache_size() == 1
