"""Per-task episode length (``sim.tasks.episode_steps``): each task's own length from its config
seconds, the ``sim.episode_steps`` override, the caller's override (``eval.episode_steps``), bad
values, and the closed-loop evaluation plan's steps per task. No compiles: config + registry."""
import math

import pytest

from sfcrp_jax.config import ConfigError, load_config, replace
from sfcrp_jax.eval_cli import eval_plan
from sfcrp_jax.sim.tasks import episode_steps, get_task, task_names

CFG = load_config(None, [])
TASKS = ("pick_bowl", "open_drawer", "fold_cloth")
# the slowest expert plan end (s) over settings and both embodiments, measured over 512 plans per
# setting (benchmarks/expert_durations.py); the lengths must hold it + the demos' end margin
SLOWEST_PLAN_S = {"pick_bowl": 9.00, "open_drawer": 5.96, "fold_cloth": 8.37}


def _dt(sim) -> float:
    return sim.substeps * sim.timestep


def test_every_task_has_its_own_length_from_config_seconds():
    sim = CFG.sim
    assert sim.episode_steps == 0 and set(task_names()) == set(TASKS)
    for name in TASKS:
        task = get_task(name)
        n = episode_steps(sim, name)
        assert isinstance(n, int) and n == episode_steps(sim, task)
        seconds = task.settings(sim).episode_time
        assert n * _dt(sim) == pytest.approx(seconds) and n % sim.length_bucket == 0
        # demos: the slowest plan + the end margin; evaluation: >= 10 % for a slower policy
        assert n * _dt(sim) >= SLOWEST_PLAN_S[name] + sim.end_margin * _dt(sim)
        assert n * _dt(sim) >= 1.1 * SLOWEST_PLAN_S[name]
    steps = {t: episode_steps(sim, t) for t in TASKS}
    assert steps["pick_bowl"] == 100 and steps["open_drawer"] < 0.8 * steps["pick_bowl"]
    assert steps["fold_cloth"] > 90  # the old global length left the cloth 0.2 s of slack


def test_seconds_follow_the_control_rate():
    sim = replace(CFG.sim, substeps=5)  # 20 Hz: twice the steps for the same seconds
    for name in TASKS:
        assert episode_steps(sim, name) == 2 * episode_steps(CFG.sim, name)
    odd = replace(CFG.sim, **{"open_drawer.episode_time": 6.55})
    assert episode_steps(odd, "open_drawer") == math.ceil(6.55 / _dt(odd)) == 66


def test_overrides_win_in_order():
    fixed = load_config(None, ["sim.episode_steps=37"]).sim
    assert {episode_steps(fixed, t) for t in TASKS} == {37}
    assert episode_steps(fixed, "open_drawer", override=6) == 6
    assert episode_steps(CFG.sim, "fold_cloth", override=6) == 6
    assert episode_steps(CFG.sim, "fold_cloth", override=-1) == episode_steps(CFG.sim, "fold_cloth")


def test_bad_lengths_name_the_key():
    with pytest.raises(ConfigError, match="sim.episode_steps=-2"):
        episode_steps(replace(CFG.sim, episode_steps=-2), "pick_bowl", override=5)
    with pytest.raises(ConfigError, match="sim.fold_cloth.episode_time=0.0"):
        episode_steps(replace(CFG.sim, **{"fold_cloth.episode_time": 0.0}), "fold_cloth")
    with pytest.raises(ValueError, match="unknown task"):
        episode_steps(CFG.sim, "stack_cups")


def test_eval_plan_uses_each_tasks_length(tmp_path):
    over = [f"data.path={tmp_path / 'no_store'}", "eval.tasks=[pick_bowl,open_drawer,fold_cloth]"]
    plan = eval_plan(load_config(None, over))
    assert [p.task for p in plan] == list(TASKS)
    assert [p.n_steps for p in plan] == [episode_steps(CFG.sim, t) for t in TASKS]
    assert plan[1].seen == get_task("open_drawer").robot_settings
    assert {p.n_steps for p in eval_plan(load_config(None, over + ["eval.episode_steps=6"]))} == {6}
    assert {p.n_steps for p in eval_plan(load_config(None, over + ["sim.episode_steps=50"]))} == {50}
    with pytest.raises(ConfigError, match="sim.episode_steps"):
        eval_plan(load_config(None, over + ["sim.episode_steps=-1"]))
