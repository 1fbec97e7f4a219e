"""``main.per_task``: the main job once per task, each with its own demonstrations, SFCr and
policies (``RUN_DIR/<task>/``, a whole ``sfcrp main`` run), merged into one report in RUN_DIR.

The default main job trains one SFCr (with a task token) and one policy per method over every
task. One model per task is the other reading of the paper (its Table I marks only Pick Bowl as
multi-task) and keeps the tasks from interfering: at quickstart sizes one SFCr of three tasks
is 2x off on Pick Bowl's in-box moving points (docs/design.md, "SFCr defaults", "Tasks").
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

from sfcrp_jax.config import Config, ConfigError, replace


def task_configs(cfg: Config) -> list[tuple[str, Config]]:
    """(task, config of that task's own main job) per task of ``sim.demo_jobs``, in their
    order (only those of ``data.tasks`` when it names some): the task's demo jobs only,
    ``data.tasks`` and ``eval.tasks`` = (task,).

    ConfigError naming the key when the split is not defined: no ``sim.demo_jobs``, a
    ``data.tasks`` entry with no demo job, or ``eval.tasks`` other than the run's tasks (each
    task's job evaluates that task)."""
    from sfcrp_jax.sim.demos import parse_job

    if not cfg.sim.demo_jobs:
        raise ConfigError("main.per_task=true needs sim.demo_jobs (the tasks to split)")
    job_tasks = [parse_job(j).task for j in cfg.sim.demo_jobs]
    tasks = list(dict.fromkeys(job_tasks))
    if cfg.data.tasks:
        missing = [t for t in cfg.data.tasks if t not in tasks]
        if missing:
            raise ConfigError(f"main.per_task=true with data.tasks={list(cfg.data.tasks)}: "
                              f"{missing} has no job in sim.demo_jobs")
        tasks = [t for t in tasks if t in cfg.data.tasks]
    if cfg.eval.tasks and set(cfg.eval.tasks) != set(tasks):
        raise ConfigError(f"main.per_task=true with eval.tasks={list(cfg.eval.tasks)}: each "
                          f"task's job evaluates its own task ({tasks}); leave eval.tasks empty")
    out = []
    for task in tasks:
        jobs = tuple(j for j, t in zip(cfg.sim.demo_jobs, job_tasks) if t == task)
        out.append((task, replace(cfg, **{"sim.demo_jobs": jobs, "data.tasks": (task,),
                                          "eval.tasks": (task,), "main.per_task": False})))
    return out


def merge_tables(tables: list[dict]) -> dict:
    """One closed-loop table (``evaluate.summarize``'s format) of several tasks' tables."""
    from sfcrp_jax.evaluate import summarize

    return summarize([r for t in tables for r in t["rows"]])


def merge_flow_records(records: dict[str, dict]) -> dict:
    """One flow evaluation record of several tasks' SFCr records (task -> record): the
    per-setting keys ("task#s/metric") as they are, each record's overall metrics under
    "task/metric" (that task's own SFCr over its settings)."""
    merged: dict = {}
    for task, rec in records.items():
        for k, v in rec.items():
            if "/" in k:
                merged[k] = v
            elif isinstance(v, (int, float)) and k != "step":
                merged[f"{task}/{k}"] = v
        merged["step"] = rec.get("step", merged.get("step"))
    return merged


def run_per_task(cfg: Config, run_dir: Optional[str] = None) -> dict:
    """Run the main job of each task in ``RUN_DIR/<task>/`` (each resumes as ``sfcrp main``
    does), then write the merged ``report.md``, ``table2_<card>.json``, ``stage_seconds.json``
    and ``summary.json`` in RUN_DIR; returns the summary."""
    import jax

    from sfcrp_jax.main_job import _log, _write_json, check_job_config, run_main
    from sfcrp_jax.report import write_report

    subs = task_configs(cfg)
    for _, sub in subs:  # every task's config before the first task's demonstrations
        check_job_config(sub)
    run_dir = Path(run_dir or cfg.main.workdir)
    run_dir.mkdir(parents=True, exist_ok=True)
    summaries, tables, flows, demos, seconds = {}, {}, {}, [], {}
    for n, (task, sub) in enumerate(subs, 1):
        _log(f"per task {n}/{len(subs)}: {task} in {run_dir / task}")
        s = run_main(sub, str(run_dir / task))
        summaries[task] = s
        for method, m in s["methods"].items():
            tables.setdefault(method, []).append(m["closed_loop"])
        flows[task] = s["flow"]["eval"]  # the sub-run's summary holds its SFCr's last eval
        demos += s["demos"]
        for stage, v in s["stage_seconds"].items():
            seconds[f"{task}/{stage}"] = v
        merged = {m: merge_tables(ts) for m, ts in tables.items()}
        paths = write_report(run_dir, merged, merge_flow_records(flows), demos,
                             {**seconds, "total": round(sum(seconds.values()), 1)},
                             jax.devices()[0].device_kind)
        _log(f"report: {paths['report']}")
    _write_json(run_dir / "stage_seconds.json", seconds)
    first = cfg.main.methods[0]
    summary = {"run_dir": str(run_dir), "per_task": summaries, "demos": demos,
               "closed_loop": merged[first],
               "methods": {m: {"closed_loop": t} for m, t in merged.items()},
               "report": paths, "stage_seconds": seconds}
    _write_json(run_dir / "summary.json", summary)
    return summary
