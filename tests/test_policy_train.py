"""End to end on CPU: `sfcrp train-policy` overfits a tiny dataset; the agent runs the result."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax.agent import AgentObs
from sfcrp_jax.deploy import SFCrPAgent
from sfcrp_jax.cli import main
from sfcrp_jax.config import ConfigError, load_config
from sfcrp_jax.data.loader import policy_loader
from sfcrp_jax.data.store import DatasetReader, DatasetWriter
from sfcrp_jax.data.synthetic import synthetic_episode
from sfcrp_jax.nn.sfcr import init_sfcr
from sfcrp_jax.policy import jitted_act_fn, normalized_actions
from sfcrp_jax.policy_train import action_errors, check_policy_config, flow_key, load_policy
from sfcrp_jax.solver_check import recommended_sweeps
from sfcrp_jax.train.metrics import read_metrics

STEPS = 400
SFCR_TINY = ["sfcr.n_groups=16", "sfcr.group_size=8", "sfcr.pointnet_dims=[16,32]",
             "sfcr.d_model=32", "sfcr.n_heads=4", "sfcr.n_layers=1", "sfcr.mlp_ratio=2",
             "sfcr.horizon=8", "sfcr.n_tasks=2"]


def make_store(path, n_episodes=3, seed=0):
    rng = np.random.default_rng(seed)
    with DatasetWriter(path) as w:
        for _ in range(n_episodes):
            w.append(synthetic_episode(rng, n_frames=20, n_points=256, n_tracks=64))
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy")
    store = make_store(root / "store")
    workdir = root / "run"
    overrides = [f"data.path={store}", f"policy_train.workdir={workdir}",
                 f"policy_train.steps={STEPS}", "policy_train.log_every=10",
                 f"policy_train.eval_every={STEPS}", f"policy_train.ckpt_every={STEPS}"]
    assert main(["train-policy", "policy_tiny", *overrides]) == 0
    return load_config("policy_tiny", overrides), store, workdir


def test_denoising_loss_drops_by_an_order_of_magnitude(trained):
    _, _, workdir = trained
    rows = [r for r in read_metrics(workdir) if r["split"] == "train"]
    assert rows[-1]["step"] == STEPS
    assert rows[0]["loss"] / rows[-1]["loss"] > 10, (rows[0]["loss"], rows[-1]["loss"])
    evals = [r for r in read_metrics(workdir) if r["split"] == "eval"]
    assert evals and np.isfinite(evals[-1]["pos_err_cm"])


def test_sampled_actions_land_within_a_centimetre_on_training_observations(trained):
    cfg, store, workdir = trained
    run_cfg, params, norm = load_policy(workdir)
    assert run_cfg.fcrp == cfg.fcrp and (workdir / "normalizer.npz").exists()
    batch = next(iter(policy_loader(store, cfg.data, cfg.fcrp, cfg.query, flow_key="",
                                    batch_size=cfg.policy_train.eval_samples, seed=11,
                                    shard=(0, 1))))
    batch = {k: jnp.asarray(v) for k, v in batch.items()}
    act = jitted_act_fn(cfg.fcrp, cfg.diffusion)  # compiled once by the training evaluation
    pred = act(params, norm, batch, jax.random.PRNGKey(0))
    err = {k: float(v) for k, v in action_errors(pred, batch, cfg).items()}
    assert err["pos_err_cm"] < 1.0, err
    assert err["grip_acc"] > 0.95, err
    # the limits were fitted on every training window: demo actions normalise into [-1, 1]
    assert float(jnp.abs(normalized_actions(batch, cfg.fcrp, norm)).max()) <= 1.0 + 1e-5
    # same key -> same actions; another observation in the batch does not change this one's
    np.testing.assert_array_equal(act(params, norm, batch, jax.random.PRNGKey(0)), pred)
    other = dict(batch, points=batch["points"].at[1:].set(batch["points"][0]),
                 proprio=batch["proprio"].at[1:].add(0.05))
    np.testing.assert_allclose(act(params, norm, other, jax.random.PRNGKey(0))[0], pred[0],
                               atol=1e-5)


def test_check_solver_finds_the_sweeps_the_trained_policy_needs(trained, tmp_path, capsys):
    """The trained policy's clean-sample prediction barely depends on the noisy input, so the
    Picard solver (all 10 steps per sweep) reaches the sequential sampler's actions in 4
    sweeps (measured: 0.01 mm in position, 4e-5 in the gripper command; one sweep is off by
    cm); `sfcrp check-solver` measures that on the run and recommends the count."""
    _, _, workdir = trained
    out = tmp_path / "solver.json"
    assert main(["check-solver", str(workdir), "--samples", "4", "--sweeps", "1", "4",
                 "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    one, four = report["rows"]
    assert (one["sweeps"], four["sweeps"]) == (1, 4) and report["source"] == "held-out"
    assert four["max_pos_gap_mm"] < 0.5 and four["max_grip_gap"] < 1e-3, four
    assert one["max_pos_gap_mm"] > 2.0, one
    assert four["mean_pos_gap_mm"] <= four["max_pos_gap_mm"]
    # the yardstick: two sequential samples from different noise differ, by the same for all K
    assert one["reseed_max_pos_gap_mm"] == four["reseed_max_pos_gap_mm"] > 0
    assert abs(four["pos_err_cm"] - four["sequential_pos_err_cm"]) < 0.01
    assert report["recommended_sweeps"] == 4
    assert "recommended: diffusion.picard_iters=4" in capsys.readouterr().out
    # bad input is named before anything loads
    assert main(["check-solver", str(workdir), "--sweeps", "0", "4"]) == 2
    assert "--sweeps [0, 4]: each must be 1..10" in capsys.readouterr().err
    assert main(["check-solver", str(tmp_path / "nope")]) == 2
    assert "not a policy run directory" in capsys.readouterr().err
    untrained = tmp_path / "untrained"
    untrained.mkdir()
    (untrained / "config.yaml").write_text((workdir / "config.yaml").read_text())
    assert main(["check-solver", str(untrained)]) == 2
    assert "no checkpoint (train the policy first)" in capsys.readouterr().err
    assert recommended_sweeps([{"sweeps": 3, "max_pos_gap_mm": 2.0}], 1.0) is None


def test_refused_rerun_leaves_the_run_untouched(trained, capsys):
    _, store, workdir = trained
    files = [workdir / "normalizer.npz", workdir / "config.yaml", workdir / "metrics.jsonl"]
    before = [(f.read_bytes(), f.stat().st_mtime_ns) for f in files]
    argv = ["train-policy", "policy_tiny", f"data.path={store}", "--workdir", str(workdir),
            "policy_train.log_every=7", "fcrp.normalizer_samples=8"]
    assert main(argv) == 1  # an existing run without --resume
    assert "already holds checkpoints" in capsys.readouterr().err
    assert [(f.read_bytes(), f.stat().st_mtime_ns) for f in files] == before


def test_policy_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="fcrp.flow_id"):
        flow_key(load_config("policy_full"))
    assert flow_key(load_config("policy_full", ["fcrp.flow_id=sfcr.step5"])) == "sfcr.step5"
    assert flow_key(load_config("policy_wo_pf")) == ""
    with pytest.raises(ConfigError, match="fcrp.horizon"):
        check_policy_config(load_config("policy_tiny", ["fcrp.horizon=15"]))
    with pytest.raises(ConfigError, match="max_offset"):
        check_policy_config(load_config("policy_tiny", ["fcrp.max_offset=16"]))
    with pytest.raises(ConfigError, match="fcrp.action_anchor='flow' needs fcrp.use_flow=true"):
        check_policy_config(load_config("policy_tiny", ["fcrp.action_anchor=flow",
                                                        "fcrp.use_flow=false"]))
    with pytest.raises(ConfigError, match="fcrp.action_anchor"):
        load_config("policy_tiny", ["fcrp.action_anchor=gripper"])


def test_agent_runs_the_trained_policy_with_sfcr_in_the_loop(trained):
    cfg, store, workdir = trained
    _, params, norm = load_policy(workdir)
    cfg = load_config("policy_tiny", SFCR_TINY)
    sfcr_params = jax.jit(lambda k: init_sfcr(k, cfg.sfcr, cfg.data.n_points,
                                              cfg.query.max_queries))(jax.random.PRNGKey(0))
    agent = SFCrPAgent.from_params(sfcr_params, params, norm, cfg)
    reader = DatasetReader(store)
    info = reader.episodes[0]
    pts, mask, proprio = (reader.read(info, k) for k in ("points", "points_mask", "proprio"))

    def obs(t):
        return AgentObs(jnp.asarray(pts[t]), jnp.asarray(mask[t]), jnp.asarray(proprio[t]))

    agent.reset(obs(0), info.task_id)
    log, actions = [], []
    for t in range(10):
        action = np.asarray(agent.act(obs(t)))
        actions.append(action)
        log.append({k: bool(v) for k, v in agent.last_info.items() if k != "offset"})
        assert action.shape == (4,) and np.isfinite(action).all()
        assert np.linalg.norm(action[:3] - proprio[t, 0]) < 0.15  # an absolute target nearby
    assert [t for t, i in enumerate(log) if i["predicted_flow"]] == [0, 8]
    assert [t for t, i in enumerate(log) if i["replanned"]] == [0, 4, 8]
    # params_as="arguments": the weights are arguments of one jitted step (packed: few
    # arrays), not constants of it, so agents of other params reuse the compiled step; the
    # actions are the embedded agent's
    n_leaves = len(jax.tree.leaves((sfcr_params, params, norm)))
    param_bytes = sum(x.nbytes for x in jax.tree.leaves((sfcr_params, params)))

    def const_bytes(a):
        traced = a.step_fn.trace(a.params, a.state, obs(0), jax.random.PRNGKey(0))
        return sum(np.asarray(c).nbytes for c in traced.jaxpr.consts)

    agent.reset(obs(0), info.task_id)
    assert agent.params is None and const_bytes(agent) > param_bytes / 2  # embedded
    args = SFCrPAgent.from_params(sfcr_params, params, norm, cfg, params_as="arguments")
    assert len(jax.tree.leaves(args.params)) < n_leaves // 2
    args.reset(obs(0), info.task_id)
    assert const_bytes(args) < param_bytes / 100
    for t in range(5):
        np.testing.assert_allclose(np.asarray(args.act(obs(t))), actions[t], atol=1e-4)
    other = SFCrPAgent.from_params(sfcr_params, jax.tree.map(lambda x: x * 0.5, params), norm,
                                   cfg, params_as="arguments")
    assert other.step_fn is args.step_fn
    other.reset(obs(0), info.task_id)
    assert not np.allclose(np.asarray(other.act(obs(0))), actions[0], atol=1e-4)
    with pytest.raises(ValueError, match="params_as"):
        SFCrPAgent.from_params(sfcr_params, params, norm, cfg, params_as="weights")
