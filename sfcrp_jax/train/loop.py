"""One linear, resumable training loop shared by the flow model and the policy.

The caller builds the jitted step (``state.make_train_step`` + ``sharding.jit_step``), the
initial state and a data iterator with grain's ``get_state()/set_state()``; this loop adds
resume, periodic metrics, evaluation, checkpoints, the non-finite guard and a progress bar.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import jax
import numpy as np
from jax.sharding import Mesh
from tqdm import tqdm

from sfcrp_jax.config import TrainConfig, save_config
from sfcrp_jax.train.checkpoint import Checkpointer
from sfcrp_jax.train.metrics import MetricsWriter, mean_metrics, to_scalars
from sfcrp_jax.train.run_dir import check_run_dir
from sfcrp_jax.train.sharding import replicate, shard_batch
from sfcrp_jax.train.state import TrainState
from sfcrp_jax.train.stop import deferred_sigint

EvalFn = Callable[[TrainState, int], dict]


class NonFiniteLossError(RuntimeError):
    """Training stopped on a NaN/inf loss or gradient; the last checkpoint is left intact."""


def _check_finite(history: list[dict], first_step: int, ckpt: Checkpointer) -> None:
    for i, m in enumerate(history):
        if not bool(m["finite"]):
            good = ckpt.latest_step()
            where = f"step {good} in {ckpt.directory}" if good is not None else "none saved yet"
            raise NonFiniteLossError(
                f"non-finite loss/gradient at step {first_step + i + 1} (loss={float(m['loss'])}, "
                f"grad_norm={float(m['grad_norm'])}); training stopped, the update was not "
                f"applied. Last good checkpoint: {where}")


def run_training(*, cfg: TrainConfig, workdir: str | Path, state: TrainState, step_fn: Callable,
                 batches: Iterator, mesh: Mesh, resume: bool = False,
                 eval_fn: Optional[EvalFn] = None, config: Any = None,
                 desc: str = "train", section: Optional[str] = None,
                 allow_config_change: bool = False) -> TrainState:
    """Train to ``cfg.steps`` optimiser steps; returns the final state.

    Args:
      cfg: cadence (log_every, eval_every, ckpt_every, keep_checkpoints, steps).
      workdir: run directory: config.yaml, metrics.jsonl, tb/, checkpoints/.
      state: initial TrainState (used as the restore template when resuming).
      step_fn: jitted ``(state, sharded batch) -> (state, metrics)``.
      batches: yields host-local numpy batches; needs ``get_state``/``set_state`` (grain).
      resume: continue from the latest checkpoint in ``workdir`` if there is one.
      eval_fn: ``(state, step) -> scalar metrics`` run every ``eval_every`` steps and at the end.
      config: the full config, written to ``workdir/config.yaml``; section: its training
        section (``flow_train``/``policy_train``) whose changes a resume checks
        (``run_dir.check_run_dir``; ``allow_config_change`` accepts those that break exactness).
    Raises:
      NonFiniteLossError on a NaN/inf loss (no checkpoint is written after it).
      FileExistsError (a fresh run over checkpoints) or ConfigError (a refused config change
      on resume) before anything is written.
    """
    workdir = Path(workdir)
    # nothing is written before the directory is known to be fresh or resumable
    check_run_dir(workdir, config, section, resume, allow_config_change)
    ckpt = Checkpointer(workdir / "checkpoints", cfg.keep_checkpoints, cfg.async_checkpoint)
    try:
        ckpt.check_fresh(resume)
    except FileExistsError:
        ckpt.close()
        raise
    if config is not None and jax.process_index() == 0:
        save_config(config, workdir)
    state = replicate(state, mesh)
    if resume and ckpt.latest_step() is not None:
        try:
            state, data_state = ckpt.restore(state, move_aside=True)
        except BaseException:
            ckpt.close()
            raise
        batches.set_state(data_state)
    start = int(jax.device_get(state.step))
    writer = MetricsWriter(workdir, resume_step=start)
    pending: list[dict] = []
    pending_from = start
    t_log = time.perf_counter()
    bar = tqdm(total=cfg.steps, initial=start, desc=desc, disable=not cfg.progress,
               dynamic_ncols=True)

    def flush(step: int) -> None:
        nonlocal pending, pending_from, t_log
        if not pending:
            return
        history = [to_scalars(m) for m in jax.device_get(pending)]
        _check_finite(history, pending_from, ckpt)
        now = time.perf_counter()
        means = mean_metrics(history)
        means.pop("finite")
        means["steps_per_s"] = len(history) / max(now - t_log, 1e-9)
        writer.write(step, means, "train")
        bar.set_postfix(loss=f"{means['loss']:.4g}", steps_s=f"{means['steps_per_s']:.2f}")
        pending, pending_from, t_log = [], step, now

    with deferred_sigint() as stop:
        try:
            for step in range(start + 1, cfg.steps + 1):
                state, metrics = step_fn(state, shard_batch(next(batches), mesh))
                pending.append(metrics)
                bar.update(1)
                stopping = stop.requested  # read once: a later signal waits for the next step
                last = step == cfg.steps
                save = step % cfg.ckpt_every == 0 or last or stopping
                if step % cfg.log_every == 0 or save:
                    flush(step)  # never checkpoint past an unchecked step
                # evaluate before checkpointing: a kill after the checkpoint then cannot lose
                # the evaluation of its step (a resume redoes everything after the checkpoint)
                if eval_fn is not None and (step % cfg.eval_every == 0 or last):
                    writer.write(step, to_scalars(eval_fn(state, step)), "eval")
                if save:
                    ckpt.save(step, state, batches.get_state())
                if stopping:  # Ctrl-C: the next run resumes at this step
                    print(f"{desc}: stopped at step {step}, checkpoint saved in "
                          f"{ckpt.directory}", file=sys.stderr, flush=True)
                    raise KeyboardInterrupt
            return state
        finally:
            bar.close()
            writer.close()
            ckpt.close()
