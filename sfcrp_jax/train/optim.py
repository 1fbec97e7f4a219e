"""Optimiser: AdamW with linear warm-up + cosine decay and global-norm gradient clipping."""
from __future__ import annotations

import optax

from sfcrp_jax.config import OptimConfig


def lr_schedule(cfg: OptimConfig, total_steps: int) -> optax.Schedule:
    """0 -> ``cfg.lr`` linearly over ``warmup_steps``, then cosine to 0 at ``total_steps``."""
    warmup = min(cfg.warmup_steps, max(total_steps - 1, 0))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=cfg.lr, warmup_steps=warmup,
        decay_steps=max(total_steps, warmup + 1), end_value=0.0)


def make_optimizer(cfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
    """``clip_by_global_norm(grad_clip)`` then AdamW(lr_schedule, b1, b2, weight_decay)."""
    clip = optax.clip_by_global_norm(cfg.grad_clip) if cfg.grad_clip > 0 else optax.identity()
    return optax.chain(
        clip,
        optax.adamw(lr_schedule(cfg, total_steps), b1=cfg.b1, b2=cfg.b2,
                    weight_decay=cfg.weight_decay),
    )
