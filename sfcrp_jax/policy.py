"""FCrP as pure functions: parameter init, the denoising loss, action sampling and the one-call
raw-observation -> absolute-action function used by the agent, the evaluator and the benchmark.

A raw policy batch is the store's policy-sample layout (``sfcrp_jax.data.samples``) with a
leading batch axis B:
  points (B, 3, N, C) world clouds of (s_f, s_{t-1}, s_t), points_mask (B, 3, N) bool,
  proprio (B, 3, 3, 3) world gripper centre + fingertips per state,
  flow_start (B, Q, 3) world F_0 and flow (B, Q, T, 3) displacements F_i - F_0 at s_f,
  flow_mask (B, Q) bool, offset (B,) int32 t - f; for training also action (B, H, A) absolute
  (gripper target xyz, command) from f and action_mask (B, H) bool. Other keys are ignored.
"""
from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

from sfcrp_jax import diffusion, normalizer as nz
from sfcrp_jax.config import DiffusionConfig, FCrPConfig, InferConfig
from sfcrp_jax.infer import MODULE, compiler_options, inference_params, unet_fns
from sfcrp_jax.infer.packed_leaves import unpacked
from sfcrp_jax.nn.fcrp import FCrPNet
from sfcrp_jax.policy_obs import PolicyObs, absolute_actions, build_batch, relative_actions


def observe(batch: dict, key: jax.Array, cfg: FCrPConfig, norm, train: bool) -> PolicyObs:
    """Batched ``PolicyObs`` from a raw batch (see module docstring)."""
    return build_batch(batch, key, cfg, norm, train)


def normalized_actions(batch: dict, cfg: FCrPConfig, norm) -> jax.Array:
    """(B, H, A) demonstration actions, s_f-relative and normalised to [-1, 1]."""
    return nz.normalize(norm, "action", batch_relative_actions(batch, cfg))


def batch_relative_actions(batch: dict, cfg: FCrPConfig) -> jax.Array:
    """(B, H, A) demonstration actions of a raw batch, s_f-relative (``relative_actions``)."""
    return _per_sample(relative_actions, batch["action"], batch, cfg)


def _per_sample(convert: Callable, actions: jax.Array, batch: dict, cfg: FCrPConfig):
    """``convert`` (``relative_actions`` / ``absolute_actions``) vmapped over the batch, with
    each sample's flow where actions are anchored on it."""
    if cfg.action_anchor == "none":
        return jax.vmap(lambda a, p: convert(a, p, cfg))(actions, batch["proprio"])
    return jax.vmap(lambda a, p, fl, m: convert(a, p, cfg, fl, m))(
        actions, batch["proprio"], batch["flow"], batch["flow_mask"])


def init_params(model: FCrPNet, batch: dict, key: jax.Array, norm=None):
    """Initialise parameters from one raw batch (shapes only matter)."""
    k_obs, k_init = jax.random.split(key)
    obs = observe(batch, k_obs, model.cfg, norm, train=False)
    b = obs.proprio.shape[0]
    x = jnp.zeros((b, model.cfg.horizon, model.cfg.action_dim), jnp.float32)
    return model.init(k_init, x, jnp.zeros((b,), jnp.int32), obs)["params"]


def denoising_loss(params, model: FCrPNet, obs: PolicyObs, actions: jax.Array,
                   action_mask: jax.Array, key: jax.Array, schedule: diffusion.Schedule,
                   dcfg: DiffusionConfig) -> tuple[jax.Array, dict]:
    """Diffusion Policy's loss: MSE between the network output and the clean actions
    (``prediction_type="sample"``) or the noise (``"epsilon"``), at a uniform random timestep,
    averaged over valid (unpadded) actions. actions (B, H, A) normalised; action_mask (B, H)."""
    b = actions.shape[0]
    k_t, k_n = jax.random.split(key)
    t = jax.random.randint(k_t, (b,), 0, schedule.num_train_timesteps)
    noise = jax.random.normal(k_n, actions.shape, actions.dtype)
    noisy = diffusion.q_sample(schedule, actions, t, noise)
    pred = model.apply({"params": params}, noisy, t, obs)
    target = actions if dcfg.prediction_type == "sample" else noise
    w = action_mask.astype(jnp.float32)[..., None]
    loss = jnp.sum(w * (pred - target) ** 2) / jnp.maximum(jnp.sum(w) * actions.shape[-1], 1.0)
    return loss, {"denoise_mse": loss}


def sample_actions(params, model: FCrPNet, obs: PolicyObs, key: jax.Array,
                   schedule: diffusion.Schedule, dcfg: DiffusionConfig,
                   infer: InferConfig = MODULE) -> jax.Array:
    """(B, H, A) normalised actions: the condition is encoded once, then the sampler of
    ``dcfg`` runs per observation (vmapped; observation i uses ``split(key, B)[i]``, so its
    actions depend only on itself and that key, never on the other observations). ``infer``:
    how the UNet is computed (``sfcrp_jax.infer``; the flax module by default): with
    ``infer.film_precompute`` its FiLM projections of all inference steps are computed before
    the sampling loop and scanned with it; ``infer.unet = "packed"`` runs it on repacked
    weights. With ``cfg.bf16`` float32 params are cast to bfloat16 once per call, not inside
    every denoising step (inference only; training keeps float32 master weights); params
    already prepared by ``infer.inference_params`` pass through."""
    cfg = model.cfg
    params = inference_params(params, cfg, infer)
    films_fn, denoise_fn = unet_fns(params, model, infer)
    cond = model.apply({"params": params}, obs, method=FCrPNet.encode)
    shape = (cfg.horizon, cfg.action_dim)
    ts = jnp.asarray(diffusion.timesteps_from_config(dcfg))

    def one(c, exec_mask, k):
        def denoise(x, t, c_):
            films = None
            if infer.film_precompute:
                c_, films = c_
                films = jax.tree.map(lambda f: f[None], films)
            return denoise_fn(x[None], t[None], c_[None], exec_mask[None], films)[0]

        step_films = None
        if infer.film_precompute:  # (S, 2 C_block) per block (packed: side by side), S steps
            step_films = films_fn(ts, jnp.broadcast_to(c, (ts.shape[0],) + c.shape))
        return diffusion.sample_from_config(denoise, c, k, shape, dcfg, schedule,
                                            step_cond=step_films)

    keys = jax.random.split(key, cond.shape[0])
    return jax.vmap(one)(cond, obs.exec_mask, keys)


def make_act_fn(model: FCrPNet, dcfg: DiffusionConfig,
                infer: InferConfig = MODULE) -> Callable[..., jax.Array]:
    """``act(params, norm, batch, key) -> (B, H, A)`` absolute actions (world gripper targets +
    command) from a raw batch: crop, centre, encode, sample (the UNet as ``infer`` says),
    unnormalise, un-centre. Not jitted (jit it once, with ``infer.compiler_options(infer)``;
    ``norm`` is a pytree argument). params / norm may be ``PackedLeaves``
    (``infer.packed_leaves.pack_leaves``: fewer arguments per call)."""
    schedule = diffusion.schedule_from_config(dcfg)
    cfg = model.cfg

    def act(params, norm, batch: dict, key: jax.Array) -> jax.Array:
        params, norm = unpacked(params), unpacked(norm)
        k_obs, k_sample = jax.random.split(key)
        obs = observe(batch, k_obs, cfg, norm, train=False)
        rel = nz.unnormalize(norm, "action", sample_actions(params, model, obs, k_sample,
                                                            schedule, dcfg, infer))
        return _per_sample(absolute_actions, rel, batch, cfg)

    return act


@functools.lru_cache(maxsize=16)
def jitted_act_fn(cfg: FCrPConfig, dcfg: DiffusionConfig,
                  infer: InferConfig = MODULE) -> Callable[..., jax.Array]:
    """``jax.jit(make_act_fn(...))`` shared by everything that acts with the same configs, so
    training evaluation, the solver check and tests reuse one compilation per input shape."""
    return jax.jit(make_act_fn(FCrPNet(cfg), dcfg, infer),
                   compiler_options=compiler_options(infer))


def make_loss_fn(model: FCrPNet, dcfg: DiffusionConfig, norm) -> Callable[..., Any]:
    """``loss_fn(params, batch, key) -> (loss, metrics)`` for ``sfcrp_jax.train.make_train_step``:
    builds the training observation (crop keys, MP) inside the step."""
    schedule = diffusion.schedule_from_config(dcfg)
    cfg = model.cfg

    def loss_fn(params, batch, key):
        k_obs, k_loss = jax.random.split(key)
        obs = observe(batch, k_obs, cfg, norm, train=True)
        actions = normalized_actions(batch, cfg, norm)
        return denoising_loss(params, model, obs, actions, batch["action_mask"], k_loss,
                              schedule, dcfg)

    return loss_fn
