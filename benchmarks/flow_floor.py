"""How well can any flow model predict the scripted expert's effector motion? (CPU-sized)

SFCr sees one frame and predicts the next ``--horizon`` frames of motion. The scripted experts
draw a speed factor, a pause at every waypoint and the hover / approach points per episode
(``sim.experts``), and none of that is visible in one frame. This script rolls ``--plans``
expert plans out of each of ``--resets`` reset states per setting, all with the same scene, and
asks what a predictor that knew the state exactly could still not know:

- ``start``: at the reset frame the rollouts of one reset share their observation exactly; the
  spread of their effector displacements over the horizon is the floor of any prediction from
  that frame.
- ``matched``: at evenly spaced flow-state frames of each rollout, the frame of every other
  rollout of the same reset whose body poses are nearest stands for "the same observation".

For each it prints the mean effector ADE (cm) of the L2-optimal predictor, estimated as the
mean pairwise displacement distance over sqrt(2), beside ``still`` (the ADE of predicting no
motion) and the number of pairs. Compare with SFCr's held-out ``box_effector_ade_cm``.

    python benchmarks/flow_floor.py --preset main --settings 0,4 --resets 2 --plans 6
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from sfcrp_jax.config import load_config
from sfcrp_jax.sim.demos import DemoGenerator
from sfcrp_jax.sim.env import Env, vmap_envs


def rollouts(env: Env, gen: DemoGenerator, setting: int, resets: int, plans: int, seed: int):
    """Effector tracks (R, K, T, 3) m, body poses (R, K, T, nbody*3) and demo lengths (R, K)
    of K plans from each of R reset states of ``setting``."""
    k_reset, k_plan = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), setting))
    reset_keys = np.repeat(np.asarray(jax.random.split(k_reset, resets)), plans, axis=0)
    plan_keys = jax.random.split(k_plan, resets * plans)

    def start(kr, kp):
        state = env.reset(kr, jax.numpy.int32(setting))
        return state, env.expert_plan(kp, state)

    states, plan = jax.jit(vmap_envs(start))(jax.numpy.asarray(reset_keys), plan_keys)
    _, frames = env.batched_plan_rollout(gen.episode_steps)(states, plan)
    lengths = gen.demo_length(np.asarray(jax.device_get(plan.duration)))
    eff = np.asarray(frames.proprio[:, :, 0, :])
    body = np.asarray(frames.xpos).reshape(eff.shape[0], eff.shape[1], -1)
    shape = (resets, plans)
    return (eff.reshape(*shape, *eff.shape[1:]), body.reshape(*shape, *body.shape[1:]),
            np.asarray(lengths).reshape(shape))


def future(x: np.ndarray, f: int, length: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Displacements (H, 3) of track ``x`` from frame f over the horizon and their validity
    (frames before ``length``)."""
    t = f + np.arange(1, horizon + 1)
    valid = t < length
    return x[np.minimum(t, length - 1)] - x[f], valid


def floors(eff, body, lengths, horizon: int, per_episode: int,
           ranges: tuple = ((0, 10_000),)) -> dict:
    """Pairwise estimates of the effector ADE floor (see the module docstring), over all
    flow-state frames and per range of them (``ranges``: [lo, hi) frame pairs, the matched floor
    and no motion only)."""
    out = {"start": [], "matched": [], "still": []}
    by_range = {r: {"matched": [], "still": []} for r in ranges}
    resets, plans = lengths.shape
    for r in range(resets):
        for k in range(plans):
            lk = int(lengths[r, k])
            frames = np.linspace(0, lk - 2, per_episode).round().astype(int)
            for f in frames:
                dk, vk = future(eff[r, k], f, lk, horizon)
                mine = [by_range[x] for x in ranges if x[0] <= f < x[1]]
                if vk.any():
                    out["still"].append(np.linalg.norm(dk[vk], axis=-1).mean())
                    for acc in mine:
                        acc["still"].append(out["still"][-1])
                for j in range(plans):
                    if j == k:
                        continue
                    lj = int(lengths[r, j])
                    if f == 0:
                        dj, vj = future(eff[r, j], 0, lj, horizon)
                        v = vk & vj
                        if v.any():
                            out["start"].append(np.linalg.norm(dk[v] - dj[v], axis=-1).mean())
                    g = int(np.argmin(np.linalg.norm(body[r, j, :lj - 1] - body[r, k, f],
                                                     axis=-1)))
                    dj, vj = future(eff[r, j], g, lj, horizon)
                    v = vk & vj
                    if v.any():
                        out["matched"].append(np.linalg.norm(dk[v] - dj[v], axis=-1).mean())
                        for acc in mine:
                            acc["matched"].append(out["matched"][-1])
    res = {"still_ade_cm": round(100 * float(np.mean(out["still"])), 2)}
    for name in ("start", "matched"):
        res[f"{name}_floor_ade_cm"] = round(100 * float(np.mean(out[name])) / np.sqrt(2), 2)
        res[f"{name}_pairs"] = len(out[name])
    if len(ranges) > 1:
        res["ranges"] = {f"{lo}-{hi if hi < 10_000 else 'end'}": {
            "matched_floor_ade_cm": round(100 * float(np.mean(a["matched"])) / np.sqrt(2), 2)
            if a["matched"] else None,
            "still_ade_cm": round(100 * float(np.mean(a["still"])), 2) if a["still"] else None}
            for (lo, hi), a in by_range.items()}
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="main")
    p.add_argument("--task", default="pick_bowl")
    p.add_argument("--embodiment", default="robot")
    p.add_argument("--settings", default="0,1,2,3,4,5,6")
    p.add_argument("--resets", type=int, default=2)
    p.add_argument("--plans", type=int, default=6)
    p.add_argument("--horizon", type=int, default=0, help="frames (0 = sfcr.horizon)")
    p.add_argument("--per-episode", type=int, default=16, help="flow-state frames per rollout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ranges", default="", help="flow-state frame ranges, e.g. 0-8,8-24,24-48,48-")
    a = p.parse_args()
    ranges = tuple((int(lo), int(hi) if hi else 10_000) for lo, hi in
                   (r.split("-") for r in a.ranges.split(",") if r)) or ((0, 10_000),)
    cfg = load_config(a.preset)
    horizon = a.horizon or cfg.sfcr.horizon
    env = Env(cfg.sim, task=a.task, embodiment=a.embodiment)
    gen = DemoGenerator(cfg, a.task, a.embodiment, env)
    for s in (int(x) for x in a.settings.split(",")):
        t0 = time.perf_counter()
        eff, body, lengths = rollouts(env, gen, s, a.resets, a.plans, a.seed)
        row = {"task": a.task, "embodiment": a.embodiment, "setting": s, "horizon": horizon,
               "resets": a.resets, "plans": a.plans,
               **floors(eff, body, lengths, horizon, a.per_episode, ranges),
               "seconds": round(time.perf_counter() - t0, 1)}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
