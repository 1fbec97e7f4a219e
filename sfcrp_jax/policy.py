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
from sfcrp_jax.config import DiffusionConfig, FCrPConfig
from sfcrp_jax.nn.fcrp import FCrPNet, denoiser_input, unet_from_config
from sfcrp_jax.nn.unet1d_packed import apply_packed, pack_films, pack_unet, packed_films
from sfcrp_jax.packed_leaves import unpacked
from sfcrp_jax.policy_obs import PolicyObs, absolute_actions, build_batch, relative_actions


def observe(batch: dict, key: jax.Array, cfg: FCrPConfig, norm, train: bool) -> PolicyObs:
    """Batched ``PolicyObs`` from a raw batch (see module docstring)."""
    return build_batch(batch, key, cfg, norm, train)


def normalized_actions(batch: dict, cfg: FCrPConfig, norm) -> jax.Array:
    """(B, H, A) demonstration actions, s_f-relative and normalised to [-1, 1]."""
    rel = jax.vmap(lambda a, p: relative_actions(a, p, cfg))(batch["action"], batch["proprio"])
    return nz.normalize(norm, "action", rel)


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


# the inference UNets on repacked weights: FCrPConfig.unet_infer -> (pack, apply); the packed
# weights live under "unet_<unet_infer>"
REPACKED = {"packed": (pack_unet, apply_packed)}


def repacked(cfg: FCrPConfig) -> tuple:
    """(pack, apply) of ``cfg.unet_infer`` (a key of REPACKED) with the config's knobs
    bound: ``pack(unet_params, unet)``, ``apply(packed, unet, x, films)``."""
    pack, apply = REPACKED[cfg.unet_infer]
    return pack, functools.partial(apply, split_k=cfg.packed_split_k, warps=cfg.epilogue_warps)


def inference_params(params, cfg: FCrPConfig):
    """The params the sampler computes with, prepared once (call it outside the jitted act
    function, as a deployed agent does, so no call re-does it):

    - with ``cfg.bf16`` every floating leaf as bfloat16 (bfloat16 leaves pass through), so
      the act function reads 2-byte weights;
    - with ``cfg.unet_infer = "packed"`` the UNet's conv weights repacked for
      ``nn.unet1d_packed`` under ``"unet_packed"``, and the FiLM projections' Dense layers, every block's
      side by side, under ``"unet_film"`` (``nn.unet1d_packed.pack_films``) in place of
      ``"unet"``. Params already repacked pass through.
    Without either, ``params`` unchanged. Params packed for calls (``packed_leaves``) are
    unpacked first."""
    params = unpacked(params)
    if any(f"unet_{k}" in params for k in REPACKED):
        return params
    if cfg.bf16:
        def cast(p):
            if p.dtype == jnp.bfloat16 or not jnp.issubdtype(p.dtype, jnp.floating):
                return p
            return p.astype(jnp.bfloat16)

        params = jax.tree.map(cast, params)
    unet = unet_from_config(cfg)  # validates cfg.unet_infer
    if cfg.unet_infer in REPACKED:
        p = {k: v for k, v in params.items() if k != "unet"}
        pack = repacked(cfg)[0]
        params = dict(p, unet_film=pack_films(params["unet"], unet),
                      **{f"unet_{cfg.unet_infer}": pack(params["unet"], unet)})
    return params


@functools.partial(jax.jit, static_argnums=1)
def prepared_params(params, cfg: FCrPConfig):
    """``inference_params`` as one jitted call: what a deployed policy does once with its
    trained params (the agent, the evaluator, the benchmark)."""
    return inference_params(params, cfg)


def sample_actions(params, model: FCrPNet, obs: PolicyObs, key: jax.Array,
                   schedule: diffusion.Schedule, dcfg: DiffusionConfig) -> jax.Array:
    """(B, H, A) normalised actions: the condition is encoded once, then the sampler of
    ``dcfg`` runs per observation (vmapped; observation i uses ``split(key, B)[i]``, so its
    actions depend only on itself and that key, never on the other observations). With
    ``cfg.film_precompute`` the UNet's FiLM projections of all inference steps are computed
    before the sampling loop and scanned with it. With ``cfg.bf16`` float32 params are cast to
    bfloat16 once per call, not inside every denoising step (inference only; training keeps
    float32 master weights); params already cast by ``inference_params`` pass through. With
    ``cfg.unet_infer = "packed"`` the UNet runs on repacked weights (``nn.unet1d_packed``)."""
    cfg = model.cfg
    params = inference_params(params, cfg)
    variables = {"params": params}
    packed = unet_from_config(cfg) if cfg.unet_infer in REPACKED else None
    apply = repacked(cfg)[1] if packed is not None else None
    cond = model.apply(variables, obs, method=FCrPNet.encode)
    shape = (cfg.horizon, cfg.action_dim)
    ts = jnp.asarray(diffusion.timesteps_from_config(dcfg))

    def one(c, exec_mask, k):
        def denoise(x, t, c_):
            films = None
            if cfg.film_precompute:
                c_, films = c_
                films = jax.tree.map(lambda f: f[None], films)
            if packed is None:
                return model.apply(variables, x[None], t[None], c_[None], exec_mask[None],
                                   films, method=FCrPNet.denoise)[0]
            if films is None:
                films = packed_films(params["unet_film"], packed, t[None], c_[None])
            x = denoiser_input(cfg, x[None], exec_mask[None])
            return apply(params[f"unet_{cfg.unet_infer}"], packed, x, films)[0]

        step_films = None
        if cfg.film_precompute:  # (S, 2 C_block) per block (repacked: side by side), S steps
            cs = jnp.broadcast_to(c, (ts.shape[0],) + c.shape)
            step_films = (model.apply(variables, ts, cs, method=FCrPNet.films)
                          if packed is None else packed_films(params["unet_film"], packed, ts, cs))
        return diffusion.sample_from_config(denoise, c, k, shape, dcfg, schedule,
                                            step_cond=step_films)

    keys = jax.random.split(key, cond.shape[0])
    return jax.vmap(one)(cond, obs.exec_mask, keys)


def make_act_fn(model: FCrPNet, dcfg: DiffusionConfig) -> Callable[..., jax.Array]:
    """``act(params, norm, batch, key) -> (B, H, A)`` absolute actions (world gripper targets +
    command) from a raw batch: crop, centre, encode, sample, unnormalise, un-centre. Not jitted
    (jit it once; ``norm`` is a pytree argument). params / norm may be ``PackedLeaves``
    (``packed_leaves.pack_leaves``: fewer arguments per call)."""
    schedule = diffusion.schedule_from_config(dcfg)
    cfg = model.cfg

    def act(params, norm, batch: dict, key: jax.Array) -> jax.Array:
        params, norm = unpacked(params), unpacked(norm)
        k_obs, k_sample = jax.random.split(key)
        obs = observe(batch, k_obs, cfg, norm, train=False)
        rel = nz.unnormalize(norm, "action", sample_actions(params, model, obs, k_sample,
                                                            schedule, dcfg))
        return jax.vmap(lambda a, p: absolute_actions(a, p, cfg))(rel, batch["proprio"])

    return act


# XLA command buffers (CUDA graphs) of a jitted act / agent step, as jit compiler_options
# (FCrPConfig.command_buffers; ignored off the GPU): "xla" = XLA's default set, "off" = none,
# "all" = every op kind including the DDIM while loop and the agent's conds, any sequence length
# (with DiffusionConfig.step_inputs = "select" the whole act is then one graph: the per-step
# rows' dynamic slices are what keeps the loop out of it; benchmarks/README.md, "FCrP")
COMMAND_BUFFERS = {
    "xla": {},
    "off": {"xla_gpu_enable_command_buffer": ""},
    "all": {"xla_gpu_enable_command_buffer":
            "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL",
            "xla_gpu_graph_min_graph_size": 1},
}


# XLA's Triton GEMM tiling search (FCrPConfig.gemm_search; ignored off the GPU): "exhaustive"
# times every tiling, not a pruned set; at batch 1 the UNet's GEMMs are skinny (M = horizon)
GEMM_SEARCHES = {
    "default": {},
    "exhaustive": {"xla_gpu_exhaustive_tiling_search": True},
}


def act_compiler_options(cfg: FCrPConfig) -> dict | None:
    """The jit ``compiler_options`` of ``cfg.command_buffers`` and ``cfg.gemm_search`` (None
    for XLA's defaults)."""
    for key, table in (("command_buffers", COMMAND_BUFFERS), ("gemm_search", GEMM_SEARCHES)):
        if getattr(cfg, key) not in table:
            raise ValueError(f"FCrPConfig.{key}={getattr(cfg, key)!r}: expected one of "
                             f"{tuple(table)}")
    return {**COMMAND_BUFFERS[cfg.command_buffers], **GEMM_SEARCHES[cfg.gemm_search]} or None


@functools.lru_cache(maxsize=16)
def jitted_act_fn(cfg: FCrPConfig, dcfg: DiffusionConfig) -> Callable[..., jax.Array]:
    """``jax.jit(make_act_fn(...))`` shared by everything that acts with the same configs, so
    training evaluation, the agent and tests reuse one compilation per input shape."""
    return jax.jit(make_act_fn(FCrPNet(cfg), dcfg), compiler_options=act_compiler_options(cfg))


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
