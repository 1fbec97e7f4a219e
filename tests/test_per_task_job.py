"""``main.per_task``: the split of a config into one main job per task, and the merged
closed-loop table and flow record (a per-task run end to end: tests/test_main_job.py)."""
import numpy as np
import pytest

from sfcrp_jax.config import ConfigError, load_config
from sfcrp_jax.per_task_job import merge_flow_records, merge_tables, task_configs


def test_reproduce_splits_into_one_job_per_task():
    cfg = load_config("reproduce")
    assert cfg.main.per_task  # the preset's layout
    assert not load_config("reproduce_pick_bowl").main.per_task  # one task: not nested
    subs = task_configs(cfg)
    assert [t for t, _ in subs] == ["pick_bowl", "open_drawer", "fold_cloth"]
    jobs = []
    for task, sub in subs:
        assert sub.sim.demo_jobs and all(j.startswith(task + ":") for j in sub.sim.demo_jobs)
        assert sub.data.tasks == (task,) and sub.eval.tasks == (task,)
        assert not sub.main.per_task  # no recursion
        assert sub.sfcr == cfg.sfcr and sub.main.methods == cfg.main.methods
        jobs += sub.sim.demo_jobs
    assert sorted(jobs) == sorted(cfg.sim.demo_jobs)  # every job once, none lost


def test_data_tasks_selects_the_tasks_to_run():
    subs = task_configs(load_config("reproduce", ["data.tasks=[fold_cloth,pick_bowl]"]))
    assert [t for t, _ in subs] == ["pick_bowl", "fold_cloth"]  # the demo jobs' order
    assert all(j.startswith("fold_cloth:") for j in subs[1][1].sim.demo_jobs)
    same = task_configs(load_config("reproduce", ["data.tasks=[open_drawer]",
                                                  "eval.tasks=[open_drawer]"]))
    assert [t for t, _ in same] == ["open_drawer"]


@pytest.mark.parametrize("override,key", [
    ("data.tasks=[pour_tea]", "data.tasks"), ("eval.tasks=[open_drawer]", "eval.tasks"),
    ("sim.demo_jobs=[]", "sim.demo_jobs")])
def test_undefined_splits_are_refused(override, key):
    cfg = load_config("reproduce", ["main.per_task=true", override])
    with pytest.raises(ConfigError, match=key):
        task_configs(cfg)


def _row(task, setting, seen, successes, trials=20, **extra):
    return {"task": task, "setting": setting, "seen": seen, "trials": trials,
            "successes": successes, "first_stage_failures": 0,
            "success_rate": successes / trials, **extra}


def test_merged_table_averages_every_tasks_rows():
    bowl = {"rows": [_row("pick_bowl", 0, True, 20), _row("pick_bowl", 4, False, 5)]}
    drawer = {"rows": [_row("open_drawer", 0, True, 10, first_try_successes=8,
                            retry_successes=2, first_try_rate=0.4, retry_rate=2 / 12),
                       _row("open_drawer", 3, False, 15, first_try_successes=12,
                            retry_successes=1, first_try_rate=0.6, retry_rate=1 / 8)]}
    t = merge_tables([bowl, drawer])
    assert [r["task"] for r in t["rows"]] == ["pick_bowl", "pick_bowl", "open_drawer",
                                              "open_drawer"]
    assert t["seen_success_rate"] == pytest.approx(np.mean([1.0, 0.5]))
    assert t["unseen_success_rate"] == pytest.approx(np.mean([0.25, 0.75]))
    (tries,) = t["first_stage_tries"]
    assert (tries["task"], tries["trials"], tries["first_try_successes"],
            tries["retry_successes"]) == ("open_drawer", 40, 20, 3)


def test_merged_flow_record_keeps_settings_and_names_each_tasks_overall():
    rec = merge_flow_records({
        "pick_bowl": {"split": "eval", "step": 40, "box_moving_ade_cm": 3.0,
                      "pick_bowl#0/box_moving_ade_cm": 2.5},
        "open_drawer": {"split": "eval", "step": 40, "box_moving_ade_cm": 5.0,
                        "open_drawer#1/box_moving_ade_cm": 4.5}})
    assert rec == {"step": 40, "pick_bowl/box_moving_ade_cm": 3.0,
                   "pick_bowl#0/box_moving_ade_cm": 2.5, "open_drawer/box_moving_ade_cm": 5.0,
                   "open_drawer#1/box_moving_ade_cm": 4.5}
