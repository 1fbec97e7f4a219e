"""Inference params and the sampler's UNet under an ``InferConfig``."""
from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp

from sfcrp_jax.config import FCrPConfig, InferConfig
from sfcrp_jax.infer.options import MODULE, check_infer
from sfcrp_jax.infer.packed_leaves import unpacked
from sfcrp_jax.infer.unet_packed import apply_packed, pack_films, pack_unet, packed_films
from sfcrp_jax.nn.fcrp import FCrPNet, denoiser_input, unet_from_config

PACKED_KEY = "unet_packed"  # the packed UNet's weights; its FiLM projections: "unet_film"


def acting_model(model: FCrPNet, icfg: InferConfig) -> FCrPNet:
    """``model`` with ``icfg``'s convolution / norm impls (the same params)."""
    return model.clone(conv_impl=icfg.conv_impl, norm_impl=icfg.norm_impl)


def inference_params(params, cfg: FCrPConfig, icfg: InferConfig = MODULE):
    """The params the sampler computes with, prepared once (call it outside the jitted act
    function, as a deployed agent does, so no call re-does it):

    - with ``cfg.bf16`` every floating leaf as bfloat16 (bfloat16 leaves pass through), so
      the act function reads 2-byte weights;
    - with ``icfg.unet = "packed"`` the UNet's conv weights repacked for ``unet_packed`` under
      ``"unet_packed"``, and the FiLM projections' Dense layers, every block's side by side,
      under ``"unet_film"`` (``unet_packed.pack_films``) in place of ``"unet"``. Params
      already repacked pass through.
    Without either, ``params`` unchanged. Params packed for calls (``packed_leaves``) are
    unpacked first."""
    check_infer(icfg)
    params = unpacked(params)
    if PACKED_KEY in params:
        return params
    if cfg.bf16:
        def cast(p):
            if p.dtype == jnp.bfloat16 or not jnp.issubdtype(p.dtype, jnp.floating):
                return p
            return p.astype(jnp.bfloat16)

        params = jax.tree.map(cast, params)
    if icfg.unet == "packed":
        unet = unet_from_config(cfg, icfg.conv_impl, icfg.norm_impl)
        rest = {k: v for k, v in params.items() if k != "unet"}
        params = dict(rest, unet_film=pack_films(params["unet"], unet),
                      **{PACKED_KEY: pack_unet(params["unet"], unet)})
    return params


@functools.partial(jax.jit, static_argnums=(1, 2))
def prepared_params(params, cfg: FCrPConfig, icfg: InferConfig = MODULE):
    """``inference_params`` as one jitted call: what a deployed policy does once with its
    trained params (the agent, the evaluator, the benchmark)."""
    return inference_params(params, cfg, icfg)


def unet_fns(params, model: FCrPNet, icfg: InferConfig) -> tuple[Callable, Callable]:
    """(films, denoise) of the sampler's UNet on ``params`` = ``inference_params(...)``:
    ``films(timesteps (B,), cond (B, D))`` -> the FiLM projections of every block, and
    ``denoise(x (B, H, A), timesteps (B,), cond (B, D), exec_mask (B, H), films or None)`` ->
    (B, H, A) model output: the flax module's (``FCrPNet.films`` / ``denoise``) or, with
    ``icfg.unet = "packed"``, the packed UNet's on the same params."""
    variables = {"params": params}
    if icfg.unet == "module":
        m = acting_model(model, icfg)

        def films(ts, cs):
            return m.apply(variables, ts, cs, method=FCrPNet.films)

        def denoise(x, t, c, exec_mask, f):
            return m.apply(variables, x, t, c, exec_mask, f, method=FCrPNet.denoise)

        return films, denoise
    unet = unet_from_config(model.cfg, icfg.conv_impl, icfg.norm_impl)

    def films(ts, cs):
        return packed_films(params["unet_film"], unet, ts, cs)

    def denoise(x, t, c, exec_mask, f):
        f = films(t, c) if f is None else f
        return apply_packed(params[PACKED_KEY], unet, denoiser_input(model.cfg, x, exec_mask),
                            f, split_k=icfg.packed_split_k, warps=icfg.epilogue_warps)

    return films, denoise
