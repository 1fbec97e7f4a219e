"""FCrP network: DP3 point encoder per state + proprio MLP + flow encoder -> FiLM condition of a
conditional UNet1D that denoises the action sequence (docs/design.md, "FCrP").

``encode(obs) -> cond`` runs once per observation; ``denoise(x, t, cond, exec_mask)`` runs once
per diffusion step; ``__call__`` chains both (used for init and training).
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from sfcrp_jax.config import FCrPConfig
from sfcrp_jax.nn.conv1d import check_conv_impl
from sfcrp_jax.nn.fused_norm import check_norm_impl
from sfcrp_jax.nn.dp3 import MLP, DP3PointEncoder, FlowEncoder
from sfcrp_jax.nn.unet1d import ConditionalUnet1D


def unet_from_config(c: FCrPConfig, conv_impl: str = "matmul",
                     norm_impl: str = "xla") -> ConditionalUnet1D:
    """The UNet of ``FCrPNet(c, conv_impl, norm_impl)`` (unbound: for
    ``infer.unet_packed``, which reads its fields)."""
    dtype = jnp.bfloat16 if c.bf16 else jnp.float32
    return ConditionalUnet1D(c.action_dim, c.down_dims, c.kernel_size, c.n_groups,
                             c.step_embed_dim, dtype, conv_impl, norm_impl)


def denoiser_input(c: FCrPConfig, x, exec_mask):
    """x (B, H, A) noisy actions -> the UNet's input: + the execution-mask channel if used."""
    if c.use_exec_mask:
        x = jnp.concatenate([x, exec_mask[..., None].astype(x.dtype)], axis=-1)
    return x


class FCrPNet(nn.Module):
    """Flow- and cropped-point-cloud-conditioned denoiser; switches from ``FCrPConfig``:
    ``use_point_cloud`` (w/o PC drops the point encoder), ``use_flow`` (DP3 baseline drops the
    flow encoder), ``use_exec_mask`` (extra input channel), ``bf16`` (bfloat16 compute).
    ``conv_impl`` / ``norm_impl``: how the UNet's convolutions and GroupNorm-Mish epilogues
    are computed, not what (same params either way); training uses the defaults, acting
    ``InferConfig``'s (``infer.acting_model``).
    """

    cfg: FCrPConfig
    conv_impl: str = "matmul"
    norm_impl: str = "xla"

    def setup(self):
        c = self.cfg
        check_conv_impl(self.conv_impl)
        check_norm_impl(self.norm_impl)
        dtype = jnp.bfloat16 if c.bf16 else jnp.float32
        if c.use_point_cloud:
            self.point_encoder = DP3PointEncoder(c.point_dims, c.point_out_dim, dtype)
        self.proprio_encoder = MLP((c.proprio_dim, c.proprio_dim), dtype)
        if c.use_flow:
            self.flow_encoder = FlowEncoder(c.flow_dim, dtype)
        self.unet = unet_from_config(c, self.conv_impl, self.norm_impl)

    def encode(self, obs):
        """PolicyObs with a batch axis -> (B, D) FiLM condition (float32).

        D = S * (point_out_dim * use_point_cloud + proprio_dim) + flow_dim * use_flow.
        """
        b = obs.proprio.shape[0]
        parts = [self.proprio_encoder(obs.proprio)]  # (B, S, proprio_dim)
        if self.cfg.use_point_cloud:
            parts.insert(0, self.point_encoder(obs.points, obs.points_mask))
        cond = jnp.concatenate(parts, axis=-1).reshape(b, -1)
        if self.cfg.use_flow:
            cond = jnp.concatenate([cond, self.flow_encoder(obs.flow, obs.flow_mask)], axis=-1)
        return cond.astype(jnp.float32)

    def films(self, timesteps, cond):
        """timesteps (B,) int, cond (B, D) -> the UNet's FiLM projections: a tuple with one
        (B, 2 * C_block) array per residual block (``ConditionalUnet1D`` with x None)."""
        return self.unet(None, timesteps, cond)

    def denoise(self, x, timesteps, cond, exec_mask, films=None):
        """x (B, H, A) noisy normalised actions, timesteps (B,) or (), cond (B, D),
        exec_mask (B, H) -> model output (B, H, A) (the clean sample or the noise).
        films: ``films(timesteps, cond)`` when precomputed (then timesteps/cond are unused)."""
        return self.unet(denoiser_input(self.cfg, x, exec_mask), timesteps, cond, films)

    def __call__(self, x, timesteps, obs):
        return self.denoise(x, timesteps, self.encode(obs), obs.exec_mask)
