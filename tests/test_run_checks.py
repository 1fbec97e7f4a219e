"""Config invariants (sfcrp_jax.run_checks): the deploy cadence against the trained offsets, the
flow run against the policy run, an evaluation's overrides against the policy run. Config-only
(no compile) except the agent check at the end."""
import dataclasses

import pytest

from sfcrp_jax import cli
from sfcrp_jax.config import (ConfigError, FCrPConfig, list_presets, load_config, replace,
                              save_config)
from sfcrp_jax.eval_cli import run_config
from sfcrp_jax.policy_train import check_policy_config
from sfcrp_jax.run_checks import (cadence_errors, check_flow_run, check_overrides,
                                  replan_offset_max)


def test_every_preset_satisfies_the_invariants():
    for name in list_presets():
        check_policy_config(load_config(name))


def test_the_old_quickstart_cadence_is_named_with_both_keys():
    """The quickstart used to inherit flow_every 16 with max_offset 8: re-plans at offsets 8 and
    12 the policy never trained on."""
    old = ["fcrp.horizon=16", "fcrp.max_offset=8", "fcrp.flow_every=16"]
    with pytest.raises(ConfigError) as e:
        check_policy_config(load_config("quickstart", old))
    assert str(e.value) == ("fcrp.flow_every=16 replans at offsets up to 12 but "
                            "fcrp.max_offset=8 trained offsets < 8")
    q = load_config("quickstart").fcrp  # the paper's proportions at half length
    assert (q.horizon, q.max_offset, q.flow_every, q.n_action, q.skip_near_grasp) == (
        24, 16, 8, 4, True)


def test_cadence_errors():
    f = FCrPConfig()
    assert cadence_errors(f) == []
    assert replan_offset_max(16, 8) == 8 and replan_offset_max(6, 4) == 4
    one = lambda **kw: cadence_errors(dataclasses.replace(f, **kw))  # noqa: E731
    # a kept flow re-plans up to flow_every + 8 = 24 < 32 by default; at 24 it never could
    assert "fcrp.skip_near_grasp=true" in one(max_offset=24)[0]
    assert "fcrp.max_offset=24" in one(max_offset=24)[0]
    assert one(max_offset=24, skip_near_grasp=False) == []
    assert "fcrp.flow_every=40" in one(flow_every=40)[0]
    # not a multiple of n_action: offsets 0, 4, 2 (gcd 2), up to 4
    assert one(flow_every=6, n_action=4, max_offset=5, skip_near_grasp=False) == []
    assert "up to 4" in one(flow_every=6, n_action=4, max_offset=4, skip_near_grasp=False)[0]
    err = one(fixed_offset=1)[0]
    assert "fcrp.flow_every=16" in err and "fcrp.fixed_offset=1" in err
    err = one(use_flow=False)[0]  # no flow plans from s_t, but offsets 0-31 were trained
    assert "fcrp.use_flow=false" in err and "fcrp.fixed_offset=-1" in err
    assert one(use_flow=False, fixed_offset=1, horizon=16) == []
    assert "fcrp.horizon=8" in one(use_flow=False, fixed_offset=1, horizon=8)[0]
    assert "fcrp.n_action=0" in one(n_action=0)[0]


def test_flow_run_must_give_the_flows_the_policy_trained_on():
    policy = load_config("policy_tiny", ["sfcr.horizon=8"])  # as one config trains both
    check_flow_run(policy, policy, "runs/flow")
    for key, value, named in [("sfcr.horizon", 4, "data.horizon=8"),
                              ("data.frame_stride", 2, "data.frame_stride=1"),
                              ("data.n_points", 512, "data.n_points=256"),
                              ("query.box_half_extent", 0.2, "query.box_half_extent=0.12"),
                              ("query.max_queries", 64, "query.max_queries=16")]:
        with pytest.raises(ConfigError) as e:
            check_flow_run(policy, replace(policy, **{key: value}), "runs/flow")
        assert f"{key}={value} of the flow run runs/flow" in str(e.value), str(e.value)
        assert named in str(e.value)
    pf = replace(policy, **{"fcrp.use_predicted_flow": True, "fcrp.flow_id": "flow.step10"})
    check_flow_run(pf, policy, "runs/flow", 10)
    with pytest.raises(ConfigError, match="fcrp.flow_id=flow.step10 .* flow.step20"):
        check_flow_run(pf, policy, "runs/flow", 20)


def test_eval_overrides_may_change_deployment_only(tmp_path, capsys):
    trained = load_config("quickstart")
    ok = load_config("quickstart", ["fcrp.skip_near_grasp=false", "eval.trials=3",
                                    "diffusion.num_inference_steps=4", "fcrp.flow_chunk=8"])
    check_overrides(trained, ok)
    for ov, named in [("fcrp.local_frame=false", "fcrp.local_frame=True"),
                      ("fcrp.max_offset=8", "fcrp.max_offset=16"),
                      ("data.horizon=4", "data.horizon=16"),
                      ("diffusion.prediction_type=epsilon", "diffusion.prediction_type=sample"),
                      ("query.max_queries=64", "query.max_queries=32"),
                      ("sfcr.n_layers=3", "the flow run's sfcr section"),
                      ("fcrp.flow_every=32", "fcrp.max_offset=16"),
                      ("fcrp.flow_every=16", "fcrp.skip_near_grasp=true"),
                      ("fcrp.action_anchor=none", "fcrp.action_anchor=flow")]:
        with pytest.raises(ConfigError) as e:
            check_overrides(trained, load_config("quickstart", [ov]))
        assert ov.split("=")[0] in str(e.value) and named in str(e.value), str(e.value)
    run = tmp_path / "policy"
    save_config(trained, run)
    assert run_config(run, ["eval.trials=1"]).eval.trials == 1
    rc = cli.main(["eval-policy", str(run), "fcrp.flow_every=32"])
    err = capsys.readouterr().err
    assert rc == 2 and "fcrp.flow_every=32 replans at offsets up to 28" in err, err


def test_agent_refuses_an_untrained_cadence():
    from sfcrp_jax.agent import make_batched_agent_step

    bad = dataclasses.replace(FCrPConfig(), flow_every=40)
    with pytest.raises(ConfigError, match="fcrp.flow_every=40"):
        make_batched_agent_step(None, None, bad)
