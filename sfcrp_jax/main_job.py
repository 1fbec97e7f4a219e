"""``sfcrp main PRESET [key=value ...]``: the whole SFCrP pipeline on simulated data, one command.

Stages, each the same code path as its own command and each with its own run directory under
``RUN_DIR`` (default ``main.workdir``):

1. ``demos/``   scripted MJX demonstrations (robot + human) -> dataset store (``gen-demos``)
2. ``flow/``    SFCr trained on robot + human episodes, ADE/FDE on held-out robot ones (``train-flow``)
3. predicted flows of the trained SFCr stored in the dataset (``predict-flows``; PF)
4. ``policy/``  FCrP trained on the robot episodes with those flows (``train-policy``)
5. ``eval/``    closed-loop success rates of the trained agent in MJX (``eval-policy``)

Stages 4-5 run once per method of ``main.methods`` (``sfcrp_jax.methods``: Ours, the DP3
baseline, the ablations w/o PC and w/o PF&MP), on the same demonstrations and SFCr, in
``policy_<method>/`` and ``eval_<method>/`` (Ours: ``policy/`` and ``eval/``). After each
method's evaluation ``report.md`` (``sfcrp_jax.report``: Table II / III of the methods so far,
Figure 3's flow errors, the demonstrations' success rates) and ``table2_<card>.json`` are
rewritten, so an interrupted job already reports what it finished.

A stage whose output is already complete is skipped, so an interrupted run continues where it
stopped (training stages resume from their last checkpoint). ``RUN_DIR/summary.json`` collects
the last evaluation metrics of every stage and the closed-loop success table.
"""
from __future__ import annotations

import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

from sfcrp_jax.atomic import write_text
from sfcrp_jax.config import Config, save_config


def _log(msg: str) -> None:
    print(f"[sfcrp main] {msg}", file=sys.stderr, flush=True)


def _write_json(path: Path, obj) -> None:
    """``path`` holds ``obj`` as JSON or is left as it was (``atomic.write_text``)."""
    write_text(path, json.dumps(obj, indent=1))


@contextmanager
def _timed(run_dir: Path, stage: str):
    """Adds the wall seconds of the block to ``RUN_DIR/stage_seconds.json`` under ``stage``
    (summed over the calls of an interrupted and continued run) and logs them."""
    path = run_dir / "stage_seconds.json"
    t0 = time.perf_counter()
    try:
        yield
    finally:  # an interrupted stage (SIGINT, a failure) still counts the time it ran
        dt = time.perf_counter() - t0
        times = json.loads(path.read_text()) if path.exists() else {}
        times[stage] = round(times.get(stage, 0.0) + dt, 1)
        _write_json(path, times)
        _log(f"{stage}: {dt:.1f} s this call, {times[stage]:.1f} s in all")


def _last(records: list[dict], split: str) -> dict:
    """The newest metrics record of ``split`` ("train" or "eval"), or {} if there is none."""
    return next((r for r in reversed(records) if r.get("split") == split), {})


def _latest_checkpoint(workdir: Path, keep: int) -> Optional[int]:
    from sfcrp_jax.train.checkpoint import Checkpointer

    if not (workdir / "checkpoints").exists():
        return None
    ckpt = Checkpointer(workdir / "checkpoints", keep, False)
    try:
        return ckpt.latest_step()
    finally:
        ckpt.close()


def _stage_train(command: str, section: str, cfg: Config, config_path: Path, workdir: Path,
                 overrides: list[str]) -> Path:
    """Run a training command on the saved config; skipped once its final checkpoint exists,
    resumed from the latest checkpoint otherwise."""
    from sfcrp_jax import cli

    tc = getattr(cfg, section)
    latest = _latest_checkpoint(workdir, tc.keep_checkpoints)
    if latest is not None and latest >= tc.steps:
        _log(f"{command}: {workdir} trained ({latest} steps), skipping")
        return workdir
    argv = [command, str(config_path), *overrides, "--workdir", str(workdir)]
    if latest is not None:
        argv.append("--resume")
    rc = cli.main(argv)
    if rc != 0:
        raise SystemExit(f"sfcrp main: {command} failed (exit {rc})")
    return workdir


def _stage_demos(cfg: Config, run_dir: Path) -> Path:
    from sfcrp_jax.data.store import DatasetReader, StoreError

    out = run_dir / "demos"
    done = run_dir / "demos.done.json"
    if done.exists():
        _log(f"demos: {out} complete, skipping")
        return out
    from sfcrp_jax.sim.demos import generate, job_fingerprint, jobs_from_config

    jobs = jobs_from_config(cfg)
    if out.exists():
        try:
            reader = DatasetReader(out)
        except StoreError:
            raise SystemExit(f"sfcrp main: {out} exists but is not a dataset store; remove it")
        # an interrupted generation left complete episodes only (atomic appends); each job
        # writes just the ones it is missing (sim.demos: jobs continue where they stopped)
        tags = {int(job_fingerprint(cfg, j)[0]) for j in jobs}
        other = [e.name for e in reader.episodes if "demo_job" not in e.extras
                 or int(reader.read(e, "extras/demo_job")[0]) not in tags]
        if other:
            raise SystemExit(f"sfcrp main: {out} holds {len(other)} episodes of other "
                             "demonstration jobs (a changed sim config?); remove it or use "
                             "another run directory")
        _log(f"demos: {out} is incomplete, continuing")
    stats = generate(cfg, jobs, str(out), progress=cfg.main.progress)
    if not all(s["complete"] for s in stats):
        raise SystemExit(f"sfcrp main: demonstration generation incomplete: {stats}")
    _write_json(done, stats)
    return out


def _stage_predict(cfg: Config, flow_run: Path, demos: Path) -> str:
    """Predicted flows of the latest SFCr checkpoint; ``predict_flows`` skips the episodes whose
    flows these params already wrote."""
    from sfcrp_jax.predict_flows import predict_flows

    step = _latest_checkpoint(flow_run, cfg.flow_train.keep_checkpoints)
    return predict_flows(flow_run, demos, batch_size=cfg.main.predict_batch_size, step=step,
                         progress=cfg.main.progress)


def _stage_eval(cfg: Config, out: Path, flow_run: Optional[Path], policy_run: Path,
                label: str) -> dict:
    """Closed-loop evaluation of one trained agent (``cfg.eval``) into ``out/eval.json``;
    skipped once that exists."""
    from sfcrp_jax.eval_cli import evaluate_runs
    from sfcrp_jax.evaluate import format_table

    if (out / "eval.json").exists():
        _log(f"eval {label}: {out / 'eval.json'} exists, skipping")
        table = json.loads((out / "eval.json").read_text())["table"]
    else:
        table = evaluate_runs(policy_run, flow_run, out, progress=cfg.main.progress)["table"]
    _log(f"closed-loop success, {label}\n" + format_table(table))
    return table


def _report(run_dir: Path, flow_run: Path, tables: dict) -> dict:
    import jax

    from sfcrp_jax.report import write_report
    from sfcrp_jax.train.metrics import read_metrics

    return write_report(run_dir, tables, _last(read_metrics(flow_run), "eval"),
                        json.loads((run_dir / "demos.done.json").read_text()),
                        json.loads((run_dir / "stage_seconds.json").read_text()),
                        jax.devices()[0].device_kind)


def check_job_config(cfg: Config) -> None:
    """ConfigError for a job that would fail after its demonstrations: its methods and each
    method's policy config (run before the demonstrations, not after the flow model)."""
    from sfcrp_jax.methods import check_methods, method_config
    from sfcrp_jax.policy_train import check_policy_config

    check_methods(cfg)
    for method in cfg.main.methods:
        check_policy_config(method_config(cfg, method))


def run_main(cfg: Config, run_dir: Optional[str] = None) -> dict:
    """Run every stage for ``cfg`` under ``run_dir``; returns (and writes) the summary.
    ``main.per_task``: once per task instead (``sfcrp_jax.per_task_job``)."""
    if cfg.main.per_task:
        from sfcrp_jax.per_task_job import run_per_task

        return run_per_task(cfg, run_dir)
    from sfcrp_jax.methods import method_overrides, run_names, uses_flow, uses_predicted_flow
    from sfcrp_jax.train.metrics import read_metrics

    check_job_config(cfg)
    run_dir = Path(run_dir or cfg.main.workdir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path = save_config(cfg, run_dir)
    _log(f"run directory {run_dir}")
    _log("stage 1/5: demonstrations")
    with _timed(run_dir, "demos"):
        demos = _stage_demos(cfg, run_dir)
    _log("stage 2/5: SFCr flow model")
    with _timed(run_dir, "flow"):
        flow_run = _stage_train("train-flow", "flow_train", cfg, config_path, run_dir / "flow",
                                [f"data.path={demos}"])
    flow_id = ""
    if any(uses_predicted_flow(cfg, m) for m in cfg.main.methods):
        _log("stage 3/5: predicted flows")
        with _timed(run_dir, "predict_flows"):
            flow_id = _stage_predict(cfg, flow_run, demos)
    else:
        _log("stage 3/5: skipped (policy trains on ground-truth flow)")
    tables, runs = {}, {}
    for n, method in enumerate(cfg.main.methods, 1):
        label = f"{method} ({n}/{len(cfg.main.methods)})"
        policy_dir, eval_dir = run_names(method)
        overrides = [f"data.path={demos}",
                     # '' = an empty string (a bare "key=" reads as null)
                     f"fcrp.flow_id={flow_id if uses_predicted_flow(cfg, method) else repr('')}",
                     *method_overrides(cfg, method)]
        _log(f"stage 4/5: FCrP policy, {label}")
        with _timed(run_dir, policy_dir):
            runs[method] = _stage_train("train-policy", "policy_train", cfg, config_path,
                                        run_dir / policy_dir, overrides)
        _log(f"stage 5/5: closed-loop evaluation, {label}")
        with _timed(run_dir, eval_dir):
            tables[method] = _stage_eval(cfg, run_dir / eval_dir,
                                         flow_run if uses_flow(cfg, method) else None, runs[method],
                                         label)
        paths = _report(run_dir, flow_run, tables)
        _log(f"report: {paths['report']}")

    demo_stats = json.loads((run_dir / "demos.done.json").read_text())
    flow_m = read_metrics(flow_run)
    per_method = {}
    for method, run in runs.items():
        pol_m = read_metrics(run)
        per_method[method] = {"policy": {"train": _last(pol_m, "train"),
                                         "eval": _last(pol_m, "eval")},
                              "closed_loop": tables[method]}
    first = cfg.main.methods[0]
    summary = {
        "run_dir": str(run_dir),
        "demos": demo_stats,
        "flow": {"train": _last(flow_m, "train"), "eval": _last(flow_m, "eval")},
        "flow_id": flow_id,
        # the first method's policy and table (the job's own policy: ours by default)
        "policy": per_method[first]["policy"],
        "closed_loop": per_method[first]["closed_loop"],
        "methods": per_method,
        "report": paths,
        "stage_seconds": json.loads((run_dir / "stage_seconds.json").read_text()),
    }
    _write_json(run_dir / "summary.json", summary)
    return summary
