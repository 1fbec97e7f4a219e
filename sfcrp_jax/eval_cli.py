"""``sfcrp eval-policy POLICY_RUN [key=value ...] [--flow-run FLOW_RUN] [--out DIR]``.

Closed-loop success rates of a trained agent in MJX (``sfcrp_jax.evaluate``): ``eval.trials``
trials of every (task, setting), ``eval.batch_size`` environments per jitted call, the table of
the paper's Table II (successes, first stage reached but failed, seen / unseen averages) printed
and written with every trial's row and the resolved config to ``OUT/eval.json`` (atomically).
Tasks that count attempts (Open Drawer) add Table III: first-stage first-try and retry successes
per setting and per task (``table.first_stage_tries``), attempts per trial. Every row and trial
says how far it got through the task's phases (``Task.phase_names``, e.g. Pick Bowl: reached,
grasped, lifted, released, succeeded): per setting the trials per phase reached and the failures
per furthest phase, per trial its furthest phase and the step each phase was first reached.
The config is the policy run's ``config.yaml`` plus the overrides (e.g. ``eval.trials=5``); with
flow, the flow run's ``sfcr``/``query`` sections join it as in ``SFCrPAgent.from_runs``.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import NamedTuple, Optional, Sequence

from sfcrp_jax.atomic import write_text
from sfcrp_jax.config import Config, ConfigError, load_config, to_dict


def eval_tasks(cfg: Config) -> list[str]:
    """``eval.tasks``, else the tasks of the robot demo jobs, else ``sim.task``."""
    if cfg.eval.tasks:
        return list(cfg.eval.tasks)
    from sfcrp_jax.sim.demos import jobs_from_config

    tasks = [j.task for j in jobs_from_config(cfg) if j.embodiment == "robot"]
    return list(dict.fromkeys(tasks)) or [cfg.sim.task]


def eval_settings(cfg: Config, task: str) -> tuple[int, ...]:
    """``eval.settings`` (checked against the task) or every setting of ``task``."""
    from sfcrp_jax.sim.tasks import get_task

    try:
        n = get_task(task).n_settings
    except ValueError as e:
        raise ConfigError(f"eval.tasks: {e}") from None
    settings = tuple(cfg.eval.settings) or tuple(range(n))
    bad = [s for s in settings if not 0 <= s < n]
    if bad:
        raise ConfigError(f"eval.settings {list(settings)}: task {task!r} has settings 0-{n - 1}")
    return settings


def _robot_episodes(cfg: Config):
    """Robot episodes of the training store (``data.path``), or None when it is not readable."""
    from sfcrp_jax.data.store import DatasetReader, StoreError

    try:
        return [e for e in DatasetReader(cfg.data.path).episodes if e.embodiment == "robot"]
    except (StoreError, FileNotFoundError, OSError):
        return None


def seen_settings(cfg: Config, task: str, episodes) -> tuple[int, ...]:
    """Settings of ``task`` the policy saw robot demonstrations of (its store's "train" split;
    held-out "test" demos of other settings do not make them seen; the task's robot-demo
    settings when the store is gone). Raises ConfigError when it saw none: the policy was
    trained on another task."""
    from sfcrp_jax.sim.tasks import get_task

    if cfg.data.tasks and task not in cfg.data.tasks:
        raise ConfigError(f"eval task {task!r}: the policy was trained on data.tasks="
                          f"{list(cfg.data.tasks)}")
    if episodes is None:
        return tuple(get_task(task).robot_settings)
    seen = {e.setting for e in episodes if e.task_name == task and e.split == "train"}
    if cfg.data.robot_settings:
        seen &= set(cfg.data.robot_settings)
    if not seen:
        trained = sorted({e.task_name for e in episodes})
        raise ConfigError(f"eval task {task!r}: the policy's store {cfg.data.path} has no robot "
                          f"episodes of it (trained on {trained})")
    return tuple(sorted(seen))


def run_config(policy_run: str | Path, overrides: Sequence[str] = ()) -> Config:
    """The policy run's ``config.yaml`` with ``overrides``, which may change how the policy is
    deployed and evaluated but nothing it was trained with (``run_checks.check_overrides``)."""
    from sfcrp_jax.run_checks import check_overrides

    policy_run = Path(policy_run)
    if not (policy_run / "config.yaml").exists():
        raise FileNotFoundError(f"{policy_run}: not a policy run directory (no config.yaml); "
                                "pass the workdir of `sfcrp train-policy`")
    trained = load_config(str(policy_run / "config.yaml"))
    cfg = load_config(str(policy_run / "config.yaml"), overrides)
    check_overrides(trained, cfg)
    return cfg


class EvalTask(NamedTuple):
    """One task of an evaluation: its settings to evaluate, the seen ones, control steps per trial."""

    task: str
    settings: tuple[int, ...]
    seen: tuple[int, ...]
    n_steps: int


def eval_plan(cfg: Config) -> list[EvalTask]:
    """One ``EvalTask`` per task; checks them before any loading. Steps per trial:
    ``eval.episode_steps`` when > 0, else ``sim.tasks.episode_steps`` (each task's own length
    unless ``sim.episode_steps`` sets one for all)."""
    from sfcrp_jax.sim.tasks import episode_steps

    episodes = _robot_episodes(cfg)
    return [EvalTask(t, eval_settings(cfg, t), seen_settings(cfg, t, episodes),
                     episode_steps(cfg.sim, t, override=cfg.eval.episode_steps))
            for t in eval_tasks(cfg)]


def load_agent(policy_run: str | Path, flow_run: Optional[str | Path], cfg: Config):
    """(config with the flow model's sfcr/query sections, agent params) of a ``train-policy``
    run (+ the ``train-flow`` run when the policy uses flow); ``cfg``: ``run_config(...)``."""
    from sfcrp_jax.evaluate import agent_params
    from sfcrp_jax.policy_train import require_checkpoint
    from sfcrp_jax.runs import join_flow_run, load_params

    policy_run = Path(policy_run)
    require_checkpoint(policy_run)
    cfg, sfcr_params = join_flow_run(cfg, flow_run, str(policy_run))
    policy = load_params(policy_run, kind="policy")
    policy_params, norm = policy.params, policy.norm
    return cfg, agent_params(sfcr_params, policy_params, norm, cfg.fcrp)


def evaluate_agent(cfg: Config, params, plan=None, progress: bool = True) -> dict:
    """Closed-loop trials of the agent for every task of ``plan`` (default ``eval_plan(cfg)``):
    {"table": summarize(rows), "trials": per-trial rows, "episode_steps": {task: steps}}."""
    import numpy as np
    from tqdm import tqdm

    from sfcrp_jax import evaluate as ev
    from sfcrp_jax.sim.demos import DemoGenerator
    from sfcrp_jax.sim.tasks import get_task

    e = cfg.eval
    plan = eval_plan(cfg) if plan is None else plan
    rows, trials = [], []
    bar = tqdm(total=sum(len(p.settings) for p in plan) * e.trials, desc="eval-policy",
               disable=not progress, file=sys.stderr)
    task_seconds = {}
    for task, settings, seen, n_steps in plan:
        t_task = time.perf_counter()
        task_id = get_task(task).task_id
        loop = ev.ClosedLoop(DemoGenerator(cfg, task, "robot"), ev.agent_policy(cfg, task_id))
        keys, s, j = ev.trial_keys(e.seed, task_id, settings, e.trials)
        res = ev.run_trials(loop, params, keys, s, n_steps, e.batch_size, e.record, bar.update)
        rows += ev.success_table(task, s, res, seen)
        counts = {k: np.asarray(v).sum(axis=1) for k, v in res["info"].items()
                  if np.asarray(v).dtype == bool}
        for i in range(len(s)):
            row = {"task": task, "setting": int(s[i]), "trial": int(j[i])}
            row.update({k: res[k][i].item() for k in ("success", "ever_success", "final_success",
                                                       "first_stage", "success_step",
                                                       "first_stage_step")})
            names = get_task(task).phase_names
            reached = int(ev.furthest_phase(res["phases"][i]))
            row.update(furthest_phase=(["none"] + list(names))[reached],
                       phase_steps={n: int(v) for n, v in zip(names, res["phase_step"][i])})
            if res.get("attempts") is not None:  # tasks with attempts (Table III)
                row.update(attempts=int(res["attempts"][i]),
                           first_stage_attempt=int(res["first_stage_attempt"][i]))
            row.update({f"n_{k}": int(v[i]) for k, v in counts.items()})
            if e.record:
                row.update(actions=res["actions"][i].tolist(), proprio=res["proprio"][i].tolist())
                if res.get("engaging") is not None:
                    row.update(engaging=res["engaging"][i].tolist())
            trials.append(row)
        task_seconds[task] = round(time.perf_counter() - t_task, 1)  # compiles included
        print(f"eval-policy {task}: {len(s)} trials of {n_steps} steps in "
              f"{task_seconds[task]:.1f} s", file=sys.stderr, flush=True)
    bar.close()
    return {"table": ev.summarize(rows), "trials": trials,
            "episode_steps": {p.task: p.n_steps for p in plan}, "task_seconds": task_seconds}


def evaluate_runs(policy_run, flow_run, out: Optional[str | Path] = None,
                  overrides: Sequence[str] = (), progress: bool = True) -> dict:
    """Load the runs, evaluate, write ``out/eval.json`` (default ``eval.workdir``; tmp +
    rename); returns its content (with ``"path"``)."""
    cfg = run_config(policy_run, overrides)
    plan = eval_plan(cfg)
    cfg, params = load_agent(policy_run, flow_run, cfg)
    result = evaluate_agent(cfg, params, plan, progress)
    result.update(policy_run=str(policy_run), flow_run=None if flow_run is None else str(flow_run),
                  config=to_dict(cfg))
    out = Path(out or cfg.eval.workdir)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "eval.json", json.dumps(result, indent=1))
    return {**result, "path": str(out / "eval.json")}
