"""Typed configs: presets, overrides, errors naming the key, the CLI printing them."""
import dataclasses
import subprocess
import sys

import pytest
import yaml

from sfcrp_jax import config as C


def test_defaults_follow_design():
    cfg = C.load_config()
    assert (cfg.sfcr.n_groups, cfg.sfcr.group_size, cfg.sfcr.d_model) == (256, 32, 256)
    assert cfg.fcrp.horizon == 48 and cfg.diffusion.num_inference_steps == 10
    assert dataclasses.is_dataclass(cfg) and isinstance(cfg.fcrp.down_dims, tuple)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.data.seed = 3


def test_overrides_and_types():
    cfg = C.load_config("default", ["sfcr.n_layers=2", "fcrp.down_dims=[8,16]", "data.static_threshold=0.02"])
    assert cfg.sfcr.n_layers == 2 and cfg.fcrp.down_dims == (8, 16)
    assert cfg.data.static_threshold == 0.02


@pytest.mark.parametrize(
    "override, needle",
    [("sfcr.nope=1", "sfcr.nope"), ("sfcr.n_layers=six", "sfcr.n_layers"), ("nokey", "key.sub=value"),
     ("bogus.x=1", "bogus")],
)
def test_bad_overrides_name_the_key(override, needle):
    with pytest.raises(C.ConfigError, match=needle.replace(".", r"\.")):
        C.load_config("default", [override])


def test_preset_inheritance_and_unknown_key_in_file(tmp_path):
    base = tmp_path / "b.yaml"
    base.write_text("sfcr:\n  n_layers: 3\n")
    child = tmp_path / "c.yaml"
    child.write_text(f"_base_: {base}\nsfcr:\n  d_model: 64\n")
    cfg = C.load_config(str(child))
    assert (cfg.sfcr.n_layers, cfg.sfcr.d_model) == (3, 64)
    bad = tmp_path / "bad.yaml"
    bad.write_text("fcrp:\n  horizonn: 3\n")
    with pytest.raises(C.ConfigError, match=r"fcrp\.horizonn"):
        C.load_config(str(bad))
    with pytest.raises(C.ConfigError, match="unknown preset"):
        C.load_config("no_such_preset")


def test_every_shipped_preset_resolves():
    names = C.list_presets()
    assert "default" in names
    for name in names:
        C.load_config(name)


def test_save_config_round_trips(tmp_path):
    cfg = C.load_config("default", ["sfcr.n_layers=2"])
    path = C.save_config(cfg, tmp_path / "run")
    again = C.load_config(str(path))
    assert again == cfg
    assert C.replace(cfg, **{"sfcr.n_layers": 4}).sfcr.n_layers == 4


def test_cli_config_show():
    out = subprocess.run([sys.executable, "-m", "sfcrp_jax.cli", "config", "show", "default", "fcrp.horizon=16"],
                         capture_output=True, text=True, check=True).stdout
    assert yaml.safe_load(out)["fcrp"]["horizon"] == 16
    bad = subprocess.run([sys.executable, "-m", "sfcrp_jax.cli", "config", "show", "default", "fcrp.x=1"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "fcrp.x" in bad.stderr


@pytest.mark.parametrize("override, message", [
    ("flow_train.log_every=0", "flow_train.log_every=0: must be >= 1"),
    ("data.batch_size=0", "data.batch_size=0: must be >= 1"),
    ("policy_train.steps=-5", "policy_train.steps=-5: must be >= 1"),
    ("fcrp.mask_point_cloud_p=1.5", "fcrp.mask_point_cloud_p=1.5: must lie in [0,1]"),
    ("policy_train.optim.lr=0", "policy_train.optim.lr=0.0: must be > 0"),
    ("sim.settings=[0,-1]", "sim.settings=[0, -1]: must be >= 0"),
    ("data.device_frames=sometimes", "data.device_frames=sometimes: must be one of auto, on, off"),
])
def test_out_of_range_values_name_the_key(override, message):
    with pytest.raises(C.ConfigError) as e:
        C.load_config("default", [override])
    assert str(e.value) == message


def test_range_rules_name_real_fields_and_words_stay_words():
    classes = {c.__name__: c for c in vars(C).values() if dataclasses.is_dataclass(c)}
    for name, rules in C._RANGES.items():
        assert set(rules) <= {f.name for f in dataclasses.fields(classes[name])}, name
    cfg = C.load_config("default", ["data.device_frames=off", "policy_train.ema=off"])
    assert cfg.data.device_frames == "off" and cfg.policy_train.ema is False


def test_run_configs_written_before_a_key_moved_still_load(tmp_path):
    """A saved run config with the fast-path keys under ``fcrp`` (and the removed stream /
    persist fields) reads them from their new section; an override with an old key is an
    error naming it."""
    old = tmp_path / "config.yaml"
    old.write_text(yaml.safe_dump({"fcrp": {"horizon": 32, "unet_infer": "module",
                                            "norm_impl": "xla", "epilogue_warps": 4,
                                            "stream_cols": 32, "persist_warps": 4}}))
    cfg = C.load_config(str(old))
    assert cfg.fcrp.horizon == 32
    assert (cfg.infer.unet, cfg.infer.norm_impl, cfg.infer.epilogue_warps) == ("module", "xla", 4)
    assert C.load_config().infer == C.InferConfig()  # batch-1 defaults: packed, pallas
    assert (C.InferConfig().unet, C.InferConfig().norm_impl) == ("packed", "pallas")
    with pytest.raises(C.ConfigError, match="unet_infer"):
        C.load_config(None, ["fcrp.unet_infer=packed"])


def test_task_settings_live_in_their_own_sections():
    """sim.<task>.*: each task's dataclass (sim/task_configs.py), importable without jax; a saved
    config with the old flat sim.drawer_* / cloth_* / bowl_* keys reads them from there."""
    from sfcrp_jax.sim.tasks import open_drawer

    cfg = C.load_config(None, ["sim.open_drawer.engage_radius=0.05", "sim.fold_cloth.panels=6"])
    assert cfg.sim.open_drawer.engage_radius == 0.05 and cfg.sim.fold_cloth.panels == 6
    assert open_drawer.default_config() == C.SimConfig().open_drawer
    with pytest.raises(C.ConfigError, match="drawer_engage_radius"):
        C.load_config(None, ["sim.drawer_engage_radius=0.05"])
    up = C.upgrade_keys({"sim": {"drawer_engage_radius": 0.05, "cloth_hem_thickness": 0.02,
                                 "bowl_episode_time": 9.0}})
    assert up == {"sim": {"open_drawer": {"engage_radius": 0.05},
                          "fold_cloth": {"hem_thickness": 0.02},
                          "pick_bowl": {"episode_time": 9.0}}}
    code = ("import sys, sfcrp_jax.config, sfcrp_jax.sim.task_configs; "
            "assert 'jax' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
