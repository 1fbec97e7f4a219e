"""Scripted-expert plan durations per (task, embodiment) against the task's episode length.

    python benchmarks/expert_durations.py --small          # CPU check, 16 plans per setting
    python benchmarks/expert_durations.py                  # CPU, 512 plans per setting (~1 min)

Plans only (``Env.batched_expert_start``: reset + ``expert_plan``), no physics: a plan's end
time (``Plan.duration``, s) is fixed when it is drawn. One JSON line per (task, embodiment) over
every setting of the task: ``max_s``, ``p99_s``, ``mean_s`` of the plan end times, the slowest
setting's ``max_s`` per setting, and ``episode_steps`` / ``episode_s`` (``sim.tasks.episode_steps``)
with ``slack_s`` = episode_s - max_s - ``sim.end_margin`` control steps (what a policy slower
than the slowest expert has left). The task lengths ``sim.*_episode_time`` are chosen from these
rows: the slowest plan over settings and embodiments + 10 %, rounded up to whole seconds.
"""
from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import emit  # noqa: E402

from sfcrp_jax.config import load_config  # noqa: E402
from sfcrp_jax.sim.embodiments import EMBODIMENTS  # noqa: E402
from sfcrp_jax.sim.env import Env  # noqa: E402
from sfcrp_jax.sim.tasks import episode_steps, task_names  # noqa: E402


def plan_durations(env: Env, n_per_setting: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(settings (S*n,), plan end times (S*n,) s) of ``n_per_setting`` plans per setting."""
    settings = np.repeat(np.arange(env.task.n_settings), n_per_setting).astype(np.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(settings))
    _, plans = env.batched_expert_start()(keys, jnp.asarray(settings))
    return settings, np.asarray(plans.duration)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--small", action="store_true", help="16 plans per setting")
    ap.add_argument("--per-setting", type=int, default=512, help="plans per setting")
    ap.add_argument("--tasks", nargs="+", default=None, help="default: every task")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--preset", default=None)
    ap.add_argument("overrides", nargs="*", help="key.sub=value config overrides")
    a = ap.parse_args()
    cfg = load_config(a.preset, a.overrides).sim
    n = 16 if a.small else a.per_setting
    for task in a.tasks or task_names():
        for emb in EMBODIMENTS:
            env = Env(cfg, task=task, embodiment=emb)
            settings, d = plan_durations(env, n, a.seed)
            steps = episode_steps(cfg, env.task)
            ms = lambda x: round(float(x), 3)  # noqa: E731
            emit(task=task, embodiment=emb, plans=len(d), max_s=ms(d.max()),
                 p99_s=ms(np.percentile(d, 99)), mean_s=ms(d.mean()),
                 setting_max_s={int(s): ms(d[settings == s].max()) for s in np.unique(settings)},
                 episode_steps=steps, episode_s=ms(steps * env.dt),
                 slack_s=ms(steps * env.dt - d.max() - cfg.end_margin * env.dt),
                 device_kind=jax.devices()[0].device_kind)


if __name__ == "__main__":
    main()
