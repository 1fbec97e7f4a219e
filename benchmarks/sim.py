"""Simulation throughput: MJX physics with and without the camera, camera frames/s, C MuJoCo.

    python benchmarks/sim.py --small                       # CPU check, well under a minute
    python benchmarks/sim.py                               # CPU: batch 1 and 64
    python benchmarks/sim.py --batch 1024 4096 8192        # GPU

One JSON line per case (``emit`` adds the device):

- ``mjx_physics``: expert episodes (reset + plan outside the timing), ``--steps`` control steps
  of ``sim.substeps`` physics steps each, vmapped over the batch in one jitted lax.scan;
- ``mjx_physics_camera``: the same with the camera rendering every control step (render +
  voxel cloud to ``data.n_points``, reduced to a checksum so nothing is stored);
- ``mjx_camera`` / ``mjx_camera_cloud``: camera alone on a batch of states, frames/s;
- ``c_physics``: C MuJoCo ``mujoco.rollout`` on all CPU threads replaying the same episodes
  open loop (the MJX run's effector path, interpolated per physics step as ``Env.step`` does,
  and its finger commands);
- ``c_camera``: C ``mj_multiRay`` of the same pixel rays, one thread, frames/s.

``physics_steps_per_s`` counts env x physics steps (the issue's "env-steps/s");
``control_steps_per_s`` env x control steps.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

sys.path.insert(0, os.path.dirname(__file__))
from common import emit, time_fn  # noqa: E402

from sfcrp_jax.config import load_config  # noqa: E402
from sfcrp_jax.sim import camera as camlib  # noqa: E402
from sfcrp_jax.sim.cloud import frame_to_cloud  # noqa: E402
from sfcrp_jax.sim.env import Env  # noqa: E402

CASES = ("mjx_physics", "mjx_physics_camera", "mjx_camera", "mjx_camera_cloud", "c_physics",
         "c_camera")


def frame_checksum(cam, model, data, n_points, with_cloud, chunk):
    """Scalar depending on every output of the camera (and cloud) for a batch of data."""
    fr = camlib.render_batch(cam, model, data, chunk=chunk)
    if with_cloud:
        c = jax.vmap(lambda f: frame_to_cloud(cam, f, n_points))(fr)
        leaves = [c.points, c.mask, c.body, c.local]
    else:
        leaves = list(fr)
    return sum(jnp.sum(x.astype(jnp.float32)) for x in leaves)


def start(env, cfg, batch, seed):
    """Reset states and expert plans of ``batch`` environments cycling over the settings."""
    settings = jnp.asarray(np.resize(np.asarray(cfg.sim.settings), batch), jnp.int32)
    k_reset, k_plan = jax.random.split(jax.random.key(seed))

    @jax.jit
    def init(k_reset, k_plan):
        states = jax.vmap(env.reset)(jax.random.split(k_reset, batch), settings)
        plans = jax.vmap(env.expert_plan)(jax.random.split(k_plan, batch), states)
        return states, plans

    return init(k_reset, k_plan)


def make_rollout(env, cam, cfg, n_steps):
    """Jitted (states, plans, camera_on) -> (effector path (T, B, 3), command (T, B), checksum).

    ``camera_on`` is a traced flag (lax.cond): one compilation serves both variants, which
    halves the benchmark's compile time; the branch not taken costs nothing at run time.
    """
    policy = jax.vmap(env.expert_policy())
    step = jax.vmap(env.step)
    eff = env.scene.body("effector")

    def camera(data):
        return frame_checksum(cam, env.model, data, cfg.data.n_points, True,
                              cfg.sim.camera.render_chunk)

    def run(states, plans, camera_on):
        def body(carry, _):
            states, acc = carry
            _, action = policy(plans, states)
            states = step(states, action)
            acc = acc + jax.lax.cond(camera_on, camera, lambda d: jnp.zeros(()), states.data)
            return (states, acc), (states.data.xpos[:, eff], action[:, 3])

        (_, acc), (path, cmd) = jax.lax.scan(body, (states, jnp.zeros(())), None, length=n_steps)
        return path, cmd, acc

    return jax.jit(run)


def timed_compile(fn, *args):
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def c_episodes(env, cfg, states, path, cmd):
    """Initial states (B, nstate) and per-physics-step controls (B, T*S, nu + 3) replaying the
    MJX episodes in C MuJoCo."""
    m = env.mj_model
    d = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    qpos, qvel = np.asarray(states.data.qpos), np.asarray(states.data.qvel)
    mocap0 = np.asarray(states.data.mocap_pos)[:, 0]
    init = np.empty((qpos.shape[0], mujoco.mj_stateSize(m, spec)))
    for b in range(qpos.shape[0]):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.mocap_pos[0] = qpos[b], qvel[b], mocap0[b]
        mujoco.mj_getState(m, d, init[b], spec)
    s = cfg.sim.substeps
    path = np.swapaxes(np.asarray(path, np.float64), 0, 1)  # (B, T, 3)
    prev = np.concatenate([mocap0[:, None], path[:, :-1]], axis=1)
    frac = (np.arange(s) + 1.0) / s
    mocap = prev[:, :, None] + frac[None, None, :, None] * (path - prev)[:, :, None]
    target = np.asarray(env.embodiment.finger_target(np.clip(np.asarray(cmd).T, 0.0, 1.0)))
    ctrl = np.broadcast_to(target[:, :, None, None], mocap.shape[:3] + (m.nu,))
    control = np.concatenate([ctrl, mocap], axis=-1).reshape(qpos.shape[0], -1, m.nu + 3)
    return init, control


def run_c_physics(env, init, control, reps):
    m = env.mj_model
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS
    times = []
    with rollout.Rollout(nthread=nthread) as r:
        for _ in range(reps + 1):
            t0 = time.perf_counter()
            r.rollout(m, datas, init, control, control_spec=spec)
            times.append(time.perf_counter() - t0)
    return float(np.median(times[1:])), nthread


def run_c_camera(env, cam, states, n_frames):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[0] = np.asarray(states.data.qpos[0]), np.asarray(states.data.mocap_pos[0, 0])
    mujoco.mj_kinematics(m, d)
    dirs = np.asarray(cam.dirs, np.float64)
    vec = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).ravel()
    n = dirs.shape[0]
    geomid, dist = np.zeros(n, np.int32), np.zeros(n)
    group = np.asarray(cam.geomgroup, np.uint8)
    origin = np.asarray(cam.origin, np.float64)
    t0 = time.perf_counter()
    for _ in range(n_frames):
        mujoco.mj_multiRay(m, d, origin, vec, group, 1, -1, geomid, dist, None, n, 1e6)
    return n_frames / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--small", action="store_true", help="quick CPU check (batch 2, 5 steps)")
    ap.add_argument("--batch", type=int, nargs="+", help="batch sizes (default: 1 64)")
    ap.add_argument("--steps", type=int, help="control steps per episode (default 40)")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions (median)")
    ap.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--preset", default=None, help="config preset")
    ap.add_argument("overrides", nargs="*", help="key.sub=value config overrides")
    a = ap.parse_args()
    cfg = load_config(a.preset, a.overrides)
    batches = a.batch or ([2] if a.small else [1, 64])
    n_steps = a.steps or (5 if a.small else 40)
    reps = 1 if a.small else a.reps

    env = Env(cfg.sim)
    cam = camlib.make_camera(cfg.sim.camera, env.mj_model, env.seg)
    common = dict(task=cfg.sim.task, embodiment=cfg.sim.embodiment, steps=n_steps,
                  substeps=cfg.sim.substeps, ngeom=env.mj_model.ngeom, n_pairs=env.scene.n_pairs,
                  resolution=[cam.width, cam.height], n_points=cfg.data.n_points,
                  device_kind=jax.devices()[0].device_kind)
    for batch in batches:
        states, plans = start(env, cfg, batch, cfg.sim.seed)
        rollout_fn, compile_s = timed_compile(make_rollout(env, cam, cfg, n_steps), states, plans,
                                              jnp.bool_(False))
        for camera in (False, True):
            case = "mjx_physics_camera" if camera else "mjx_physics"
            if case not in a.cases:
                continue
            on = jnp.bool_(camera)
            ms = time_fn(rollout_fn, states, plans, on, warmup=1, iters=reps)
            row = dict(case=case, batch=batch, seconds=ms / 1e3, compile_s=compile_s,
                       physics_steps_per_s=batch * n_steps * cfg.sim.substeps / (ms / 1e3),
                       control_steps_per_s=batch * n_steps / (ms / 1e3))
            if camera:
                row["frames_per_s"] = batch * n_steps / (ms / 1e3)
            emit(**row, **common)
        for cloud in (False, True):
            case = "mjx_camera_cloud" if cloud else "mjx_camera"
            if case not in a.cases:
                continue
            fn = jax.jit(lambda d, c=cloud: frame_checksum(cam, env.model, d, cfg.data.n_points, c,
                                                          cfg.sim.camera.render_chunk))
            fn, compile_s = timed_compile(fn, states.data)
            ms = time_fn(fn, states.data, warmup=1, iters=max(reps, 3))
            emit(case=case, batch=batch, seconds=ms / 1e3, compile_s=compile_s,
                 frames_per_s=batch / (ms / 1e3), **common)
        if "c_physics" in a.cases:
            path, cmd, _ = rollout_fn(states, plans, jnp.bool_(False))
            init, control = c_episodes(env, cfg, states, path, cmd)
            sec, nthread = run_c_physics(env, init, control, reps)
            emit(case="c_physics", batch=batch, seconds=sec, threads=nthread,
                 physics_steps_per_s=batch * control.shape[1] / sec,
                 control_steps_per_s=batch * n_steps / sec, **common)
    if "c_camera" in a.cases:
        states, _ = start(env, cfg, 1, cfg.sim.seed)
        emit(case="c_camera", batch=1, threads=1,
             frames_per_s=run_c_camera(env, cam, states, 20 if a.small else 200), **common)


if __name__ == "__main__":
    main()
