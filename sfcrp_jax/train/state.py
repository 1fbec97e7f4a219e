"""Train state pytree and the generic jitted train step (guarded against non-finite losses)."""
from __future__ import annotations

from typing import Any, Callable, Optional

import flax.struct
import jax
import jax.numpy as jnp
import optax

from sfcrp_jax.config import OptimConfig
from sfcrp_jax.train.ema import ema_decay, ema_update

# loss_fn(params, batch, key) -> (scalar loss, dict of scalar metrics)
LossFn = Callable[[Any, Any, jax.Array], tuple[jnp.ndarray, dict]]


@flax.struct.dataclass
class TrainState:
    """Everything a resumed run needs besides the data iterator.

    step: () int32 optimiser updates done; params / ema_params: pytrees (ema_params is an empty
    dict when EMA is off); opt_state: optax state; rng: (2,) uint32 base key, the key of step s is
    ``fold_in(rng, s)`` so a resumed run draws the same randomness.
    """

    step: jnp.ndarray
    params: Any
    opt_state: Any
    ema_params: Any
    rng: jnp.ndarray


def create_train_state(params, tx: optax.GradientTransformation, seed: int,
                       use_ema: bool = False) -> TrainState:
    # one jit instead of an eager op (and a compile) per parameter shape
    opt_state, ema_params = jax.jit(
        lambda p: (tx.init(p), jax.tree.map(jnp.copy, p) if use_ema else {}))(params)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state,
                      ema_params=ema_params, rng=jax.random.PRNGKey(seed))


def make_train_step(loss_fn: LossFn, tx: optax.GradientTransformation,
                    schedule: Optional[optax.Schedule] = None,
                    ema: Optional[OptimConfig] = None) -> Callable:
    """``step(state, batch) -> (state, metrics)``, not yet jitted (see ``sharding.jit_step``).

    metrics: the loss_fn metrics plus ``loss``, ``grad_norm``, ``lr`` and ``finite``. When the
    loss or gradient is not finite the state is returned unchanged (``finite`` = False), so a
    poisoned update never reaches the parameters or a checkpoint.
    """

    def step(state: TrainState, batch):
        key = jax.random.fold_in(state.rng, state.step)
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
        gnorm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema_params = state.ema_params
        if ema is not None and state.ema_params:
            decay = ema_decay(state.step + 1, ema.ema_power, ema.ema_max_decay)
            ema_params = ema_update(state.ema_params, params, decay)
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                            ema_params=ema_params)
        new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, state)
        metrics = dict(aux, loss=loss, grad_norm=gnorm, finite=finite)
        if schedule is not None:
            metrics["lr"] = schedule(state.step)
        return new, metrics

    return step
