"""Closed-loop evaluation throughput: E MJX environments, camera -> cloud -> policy -> step, one jit.

    python benchmarks/closed_loop.py --small                  # CPU check (quickstart models, E=2)
    python benchmarks/closed_loop.py --batch 256 1024 4096    # GPU, the design's model sizes

One JSON line per (case, batch); each times ``evaluate.ClosedLoop.compiled(steps)`` (vmapped
reset + one ``lax.scan`` of ``--steps`` control steps) after an ahead-of-time compile:

- ``physics_camera``: the scripted expert as the policy (``evaluate.expert_policy``): physics
  (``sim.substeps`` physics steps per control step) + camera + voxel cloud of every environment
  at every step, no model;
- ``agent``: the SFCrP agent (``evaluate.agent_policy``) with RANDOMLY INITIALISED SFCr and FCrP
  parameters at the config's sizes (speed does not depend on the values): SFCr every
  ``fcrp.flow_every`` steps, FCrP (DDIM, ``diffusion.num_inference_steps``) every
  ``fcrp.n_action`` steps, batched over all E environments (``agent.make_batched_agent_step``).
  ``--no-flow`` times the DP3 baseline's loop instead (same agent, no SFCr).

``env_steps_per_s`` = E x control steps / s, ``physics_steps_per_s`` = that x ``sim.substeps``,
``episodes_per_s`` = E / s per ``--steps``-step episode. A case that fails (e.g. out of device
memory) prints a row with ``error`` and the run goes on.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(__file__))
from common import emit, time_fn  # noqa: E402

from sfcrp_jax import evaluate as ev  # noqa: E402
from sfcrp_jax.config import load_config  # noqa: E402
from sfcrp_jax.sim.demos import DemoGenerator  # noqa: E402
from sfcrp_jax.sim.tasks import episode_steps, get_task  # noqa: E402

CASES = ("physics_camera", "agent")


def bench_case(loop, params, batch: int, n_steps: int, settings, seed: int, reps: int) -> dict:
    keys, s, _ = ev.trial_keys(seed, loop.env.task.task_id, settings, -(-batch // len(settings)))
    keys, s = keys[:batch], jnp.asarray(s[:batch])
    fn = loop.compiled(n_steps)
    t0 = time.perf_counter()
    compiled = fn.lower(params, keys, s).compile()
    compile_s = time.perf_counter() - t0
    ms = time_fn(compiled, params, keys, s, warmup=1, iters=reps)
    out = compiled(params, keys, s)
    sec = ms / 1e3
    return dict(seconds=sec, compile_s=compile_s, env_steps_per_s=batch * n_steps / sec,
                physics_steps_per_s=batch * n_steps * loop.env.cfg.substeps / sec,
                episodes_per_s=batch / sec, success_rate=float(jnp.mean(out.success)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--small", action="store_true",
                    help="CPU check: quickstart model sizes, batch 2, 8 steps, 1 rep")
    ap.add_argument("--batch", type=int, nargs="+", help="environments per call (default 256 "
                    "1024 4096)")
    ap.add_argument("--steps", type=int, help="control steps per episode (default: the task's "
                    "episode length, sim.tasks.episode_steps)")
    ap.add_argument("--reps", type=int, default=2, help="timed repetitions (median)")
    ap.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--no-flow", action="store_true", help="agent without SFCr (DP3 baseline)")
    ap.add_argument("--preset", default=None, help="config preset (default: the design's sizes)")
    ap.add_argument("overrides", nargs="*", help="key.sub=value config overrides")
    a = ap.parse_args()
    preset = a.preset or ("quickstart" if a.small else None)
    overrides = list(a.overrides) + (["fcrp.use_flow=false"] if a.no_flow else [])
    cfg = load_config(preset, overrides)
    batches = a.batch or ([2] if a.small else [256, 1024, 4096])
    reps = 1 if a.small else a.reps

    task = get_task(cfg.sim.task)
    n_steps = episode_steps(cfg.sim, task, override=a.steps or (8 if a.small else 0))
    gen = DemoGenerator(cfg, task.name, "robot")
    settings = list(cfg.eval.settings or range(task.n_settings))
    f, s = cfg.fcrp, cfg.sfcr
    common = dict(task=task.name, steps=n_steps, substeps=cfg.sim.substeps,
                  camera=[cfg.sim.camera.width, cfg.sim.camera.height],
                  n_points=cfg.data.n_points, render_chunk=cfg.sim.camera.render_chunk,
                  device_kind=jax.devices()[0].device_kind, preset=preset or "default")
    policies = {"physics_camera": (ev.expert_policy(gen.env), None)}
    if "agent" in a.cases:
        params = ev.random_agent_params(cfg, jax.random.PRNGKey(0))
        policies["agent"] = (ev.agent_policy(cfg, task.task_id), params)
    model = dict(params="random_init", use_flow=f.use_flow, flow_every=f.flow_every,
                 n_action=f.n_action, ddim_steps=cfg.diffusion.num_inference_steps,
                 fcrp_down_dims=list(f.down_dims), fcrp_horizon=f.horizon,
                 sfcr_layers=s.n_layers, sfcr_d_model=s.d_model, sfcr_groups=s.n_groups,
                 max_queries=cfg.query.max_queries, bf16=[s.bf16, f.bf16],
                 flow_chunk=f.flow_chunk)
    for case in a.cases:
        policy, params = policies[case]
        loop = ev.ClosedLoop(gen, policy)
        for batch in batches:
            row = dict(case=case, batch=batch, **common, **(model if case == "agent" else {}))
            try:
                row.update(bench_case(loop, params, batch, n_steps, settings, cfg.eval.seed, reps))
            except Exception as e:  # noqa: BLE001 - one failed size must not lose the others
                row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
            emit(**row)


if __name__ == "__main__":
    main()
