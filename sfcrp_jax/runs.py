"""Params-only loading of trained run directories (``sfcrp train-flow`` / ``train-policy``).

A run directory holds ``config.yaml``, ``checkpoints/`` (orbax, one TrainState per saved step)
and, for a policy, ``normalizer.npz``. ``load_params`` restores just the evaluation params (the
EMA params where the run kept them) into a target built from the model init's shapes
(``jax.eval_shape``: nothing is computed): no optimiser state, no jitted train step.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple, Optional

import jax
import numpy as np

from sfcrp_jax.config import Config, load_config

NORMALIZER_FILE = "normalizer.npz"  # a policy run's action / observation normaliser
KINDS = ("flow", "policy")


class RunParams(NamedTuple):
    """config: the run's config; params: evaluation params; step: the checkpoint's step;
    norm: the policy's normaliser (None for a flow run)."""

    config: Config
    params: Any
    step: int
    norm: Any = None


def run_kind(run_dir: str | Path) -> str:
    """"policy" when ``run_dir`` holds a normaliser, else "flow"."""
    return "policy" if (Path(run_dir) / NORMALIZER_FILE).exists() else "flow"


def flow_params_shape(cfg: Config):
    """ShapeDtypeStructs of the SFCr params of ``cfg`` (as ``flow_loss.build_flow_training``
    initialises them)."""
    from sfcrp_jax.nn.sfcr import init_sfcr

    return jax.eval_shape(lambda k: init_sfcr(k, cfg.sfcr, cfg.data.n_points,
                                              cfg.data.n_queries), jax.random.PRNGKey(0))


def policy_params_shape(cfg: Config, norm):
    """ShapeDtypeStructs of the FCrP params of ``cfg`` (``policy.init_params`` on a one-sample
    batch of the run's sizes)."""
    from sfcrp_jax.nn.fcrp import FCrPNet
    from sfcrp_jax.policy import init_params

    f = cfg.fcrp
    q, t, n = cfg.query.max_queries, cfg.data.horizon, f.n_crop_points
    example = {"points": np.zeros((1, 3, n, 7), np.float32),
               "points_mask": np.ones((1, 3, n), bool),
               "proprio": np.zeros((1, 3, 3, 3), np.float32),
               "flow_start": np.zeros((1, q, 3), np.float32),
               "flow": np.zeros((1, q, t, 3), np.float32),
               "flow_mask": np.ones((1, q), bool), "offset": np.zeros((1,), np.int32)}
    return jax.eval_shape(lambda k: init_params(FCrPNet(f), example, k, norm),
                          jax.random.PRNGKey(0))


def load_params(run_dir: str | Path, step: Optional[int] = None,
                kind: Optional[str] = None) -> RunParams:
    """The evaluation params of a run directory at ``step`` (default: its latest checkpoint).
    kind: "flow" or "policy" (default ``run_kind``). Raises FileNotFoundError naming what is
    missing (the config, the normaliser, a checkpoint)."""
    from sfcrp_jax import normalizer as nz
    from sfcrp_jax.train.checkpoint import restore_params

    run_dir = Path(run_dir)
    kind = kind or run_kind(run_dir)
    if kind not in KINDS:
        raise ValueError(f"load_params: kind must be one of {KINDS}, got {kind!r}")
    if not (run_dir / "config.yaml").exists():
        hint = "; pass the workdir of `sfcrp train-flow`" if kind == "flow" else ""
        raise FileNotFoundError(f"{run_dir}: not a {kind} run directory (no config.yaml){hint}")
    cfg = load_config(str(run_dir / "config.yaml"))
    if kind == "flow":
        norm, shape, ema = None, flow_params_shape(cfg), cfg.flow_train.ema
    else:
        norm = nz.load(run_dir / NORMALIZER_FILE)
        shape, ema = policy_params_shape(cfg, norm), cfg.policy_train.ema
    params, step = restore_params(run_dir / "checkpoints", shape, step, ema)
    return RunParams(cfg, params, step, norm)


def join_flow_run(policy_cfg: Config, flow_run: Optional[str | Path], where: str,
                  step: Optional[int] = None) -> tuple[Config, Any]:
    """(``policy_cfg`` with the flow run's ``sfcr`` / ``query`` sections, SFCr params) for
    deploying a policy: the flow run is checked against the policy first
    (``run_checks.check_flow_run_given`` / ``check_flow_run``: it must give the flows the
    policy trained on); ``(policy_cfg, None)`` for a policy without flow. ``where`` names the
    caller in errors."""
    from sfcrp_jax.config import replace
    from sfcrp_jax.run_checks import check_flow_run, check_flow_run_given

    check_flow_run_given(policy_cfg, flow_run, where)
    if not policy_cfg.fcrp.use_flow:
        return policy_cfg, None
    flow = load_params(flow_run, step, kind="flow")
    check_flow_run(policy_cfg, flow.config, flow_run, flow.step)
    return replace(policy_cfg, sfcr=flow.config.sfcr, query=flow.config.query), flow.params
