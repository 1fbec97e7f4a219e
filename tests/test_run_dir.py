"""Run-directory checks made before a training command writes anything (no jax needed)."""
import pytest

from sfcrp_jax.config import ConfigError, load_config, save_config
from sfcrp_jax.train.run_dir import check_run_dir, checkpoint_steps


def _run_dir(tmp_path, overrides=()):
    cfg = load_config("policy_tiny", list(overrides))
    save_config(cfg, tmp_path)
    (tmp_path / "checkpoints" / "10").mkdir(parents=True)
    (tmp_path / "checkpoints" / "20.orbax-checkpoint-tmp-3").mkdir()  # an unfinished save
    return cfg


def test_fresh_run_over_checkpoints_is_refused(tmp_path):
    cfg = _run_dir(tmp_path)
    assert checkpoint_steps(tmp_path) == [10]
    with pytest.raises(FileExistsError, match=r"latest step 10\); resume it \(--resume\)"):
        check_run_dir(tmp_path, cfg, "policy_train", resume=False)
    check_run_dir(tmp_path / "new", cfg, "policy_train", resume=False)
    check_run_dir(tmp_path, cfg, "policy_train", resume=True)


def test_resume_names_changed_keys_and_refuses_breaking_ones(tmp_path, capsys):
    _run_dir(tmp_path, ["policy_train.steps=10"])
    changed = load_config("policy_tiny", ["policy_train.steps=20", "policy_train.optim.lr=1e-3",
                                          "policy_train.log_every=7", "sfcr.d_model=8"])
    with pytest.raises(ConfigError) as e:
        check_run_dir(tmp_path, changed, "policy_train", resume=True)
    msg = str(e.value)
    assert "policy_train.steps: 10 -> 20" in msg and "policy_train.optim.lr" in msg
    assert "policy_train.steps, policy_train.optim.lr break exact resume" in msg
    assert "--allow-config-change" in msg and "\n" not in msg
    check_run_dir(tmp_path, changed, "policy_train", resume=True, allow_changes=True)
    assert "policy_train.steps: 10 -> 20" in capsys.readouterr().err
    # logging cadence and sections the policy does not use only get a notice
    safe = load_config("policy_tiny", ["policy_train.steps=10", "policy_train.log_every=7",
                                       "sfcr.d_model=8"])
    check_run_dir(tmp_path, safe, "policy_train", resume=True)
    err = capsys.readouterr().err
    assert "policy_train.log_every: " in err and "sfcr.d_model" in err
