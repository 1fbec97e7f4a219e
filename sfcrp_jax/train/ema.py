"""Exponential moving average of parameters with diffusers' warm-up decay schedule."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def ema_decay(step: jnp.ndarray, power: float, max_decay: float) -> jnp.ndarray:
    """Decay after ``step`` optimiser updates: ``1 - (1 + step)^-power`` clipped to
    ``[0, max_decay]``; 0 at step 0 (the EMA starts as a copy of the parameters)."""
    step = jnp.asarray(step, jnp.float32)
    decay = 1.0 - (1.0 + step) ** (-power)
    return jnp.where(step <= 0, 0.0, jnp.clip(decay, 0.0, max_decay))


def ema_update(ema_params, params, decay: jnp.ndarray):
    """``decay * ema + (1 - decay) * params`` leaf by leaf."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema_params, params)
