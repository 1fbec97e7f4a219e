"""Noise schedules, forward noising and DDPM/DDIM samplers as pure JAX functions.

Names and conventions follow Hugging Face diffusers' ``DDPMScheduler`` / ``DDIMScheduler`` (the
schedulers Diffusion Policy and DP3 use), so the pieces read the same:

- ``beta_schedule`` in {"linear", "scaled_linear", "squaredcos_cap_v2"}, ``beta_start``,
  ``beta_end``;
- ``alphas = 1 - betas``, ``alphas_cumprod = cumprod(alphas)`` (diffusers' ``alpha_prod_t``);
- ``prediction_type`` in {"epsilon", "sample"}; ``clip_sample`` / ``clip_sample_range`` clip the
  predicted clean sample (``pred_original_sample``);
- DDIM: ``eta``, ``set_alpha_to_one`` (``final_alpha_cumprod``), ``timestep_spacing="leading"``;
- DDPM: ``variance_type="fixed_small"`` (the posterior variance, beta-tilde).

Every function is pure in its array arguments. The samplers run the reverse process as one
``lax.scan`` over the (static) timestep list, take the denoiser as a function
``denoise_fn(x, t, cond) -> model_output`` and draw all noise from an explicit key, so they can be
``jit``-ed, ``vmap``-ed over a batch of conditions, and ``vmap``-ed over keys to draw several
samples per condition.
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
PREDICTION_TYPES = ("epsilon", "sample")
SAMPLERS = ("ddim", "ddpm")
STEP_INPUTS = ("slice", "select")
SOLVERS = ("sequential", "picard")

DenoiseFn = Callable[[jax.Array, jax.Array, Any], jax.Array]


class Schedule(NamedTuple):
    """Noise schedule arrays, each (num_train_timesteps,) float32, indexed by integer timestep."""

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array

    @property
    def num_train_timesteps(self) -> int:
        return int(self.betas.shape[0])


def betas_for_alpha_bar(num_train_timesteps: int, max_beta: float = 0.999) -> np.ndarray:
    """Cosine betas (Nichol & Dhariwal 2021), diffusers' ``betas_for_alpha_bar`` ("cosine").

    ``alpha_bar(t) = cos((t + 0.008) / 1.008 * pi / 2) ** 2`` and
    ``beta_i = min(1 - alpha_bar((i + 1) / T) / alpha_bar(i / T), max_beta)``. Returns (T,) float64.
    """
    def alpha_bar(t):
        return np.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    i = np.arange(num_train_timesteps, dtype=np.float64)
    ratio = alpha_bar((i + 1) / num_train_timesteps) / alpha_bar(i / num_train_timesteps)
    return np.minimum(1.0 - ratio, max_beta)


def make_schedule(num_train_timesteps: int, beta_schedule: str = "squaredcos_cap_v2",
                  beta_start: float = 1e-4, beta_end: float = 2e-2) -> Schedule:
    """Build betas, alphas and their cumulative product (diffusers' scheduler ``__init__``).

    ``linear``: ``linspace(beta_start, beta_end, T)``; ``scaled_linear``:
    ``linspace(sqrt(beta_start), sqrt(beta_end), T) ** 2``; ``squaredcos_cap_v2``: cosine schedule
    (``beta_start``/``beta_end`` unused). Computed in float64 then cast to float32.
    """
    if num_train_timesteps < 1:
        raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
    if beta_schedule == "linear":
        betas = np.linspace(beta_start, beta_end, num_train_timesteps, dtype=np.float64)
    elif beta_schedule == "scaled_linear":
        betas = np.linspace(beta_start ** 0.5, beta_end ** 0.5, num_train_timesteps,
                            dtype=np.float64) ** 2
    elif beta_schedule == "squaredcos_cap_v2":
        betas = betas_for_alpha_bar(num_train_timesteps)
    else:
        raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {beta_schedule!r}")
    alphas = 1.0 - betas
    return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(alphas, jnp.float32),
                    jnp.asarray(np.cumprod(alphas), jnp.float32))


def schedule_from_config(cfg) -> Schedule:
    """``make_schedule`` from a ``DiffusionConfig``."""
    return make_schedule(cfg.num_train_timesteps, cfg.beta_schedule, cfg.beta_start, cfg.beta_end)


def ddim_timesteps(num_train_timesteps: int, num_inference_steps: int,
                   timestep_spacing: str = "leading", steps_offset: int = 0) -> np.ndarray:
    """Inference timesteps, descending, as diffusers' ``set_timesteps`` (int32 numpy, static).

    "leading": ``arange(n) * (T // n)`` reversed (+ ``steps_offset``); "trailing":
    ``round(arange(T, 0, -T / n)) - 1``; "linspace": ``round(linspace(0, T - 1, n))`` reversed.
    Used by both samplers; the previous timestep of ``t`` is ``t - T // n`` (diffusers'
    ``prev_timestep``), negative meaning "the clean sample".
    """
    T, n = num_train_timesteps, num_inference_steps
    if not 1 <= n <= T:
        raise ValueError(f"num_inference_steps must be in [1, {T}], got {n}")
    if timestep_spacing == "leading":
        ts = (np.arange(n) * (T // n)).round()[::-1] + steps_offset
    elif timestep_spacing == "trailing":
        ts = np.round(np.arange(T, 0, -T / n)) - 1
    elif timestep_spacing == "linspace":
        ts = np.linspace(0, T - 1, n).round()[::-1]
    else:
        raise ValueError("timestep_spacing must be leading|trailing|linspace, "
                         f"got {timestep_spacing!r}")
    return ts.astype(np.int32).copy()


def q_sample(schedule: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward noising ``sqrt(a_t) x0 + sqrt(1 - a_t) noise`` (diffusers' ``add_noise``).

    x0, noise: (B, ...); t: (B,) int timesteps (or a scalar). Returns x_t like x0.
    """
    a = schedule.alphas_cumprod[t]
    a = jnp.reshape(a, jnp.shape(a) + (1,) * (x0.ndim - jnp.ndim(a)))
    return jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * noise


def _alpha_prod_prev(schedule: Schedule, prev_t: jax.Array, final_alpha_cumprod) -> jax.Array:
    return jnp.where(prev_t >= 0, schedule.alphas_cumprod[jnp.maximum(prev_t, 0)],
                     final_alpha_cumprod)


def _x0_and_eps(model_output, sample, alpha_prod_t, prediction_type):
    if prediction_type == "epsilon":
        eps = model_output
        x0 = (sample - jnp.sqrt(1.0 - alpha_prod_t) * eps) / jnp.sqrt(alpha_prod_t)
    elif prediction_type == "sample":
        x0 = model_output
        eps = (sample - jnp.sqrt(alpha_prod_t) * x0) / jnp.sqrt(1.0 - alpha_prod_t)
    else:
        raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, "
                         f"got {prediction_type!r}")
    return x0, eps


def ddim_step(schedule: Schedule, model_output: jax.Array, t: jax.Array, prev_t: jax.Array,
              sample: jax.Array, noise: jax.Array | None = None, *, eta: float = 0.0,
              prediction_type: str = "sample", clip_sample: bool = True,
              clip_sample_range: float = 1.0, set_alpha_to_one: bool = True) -> jax.Array:
    """One DDIM update x_t -> x_{prev_t} (diffusers' ``DDIMScheduler.step``, eq. 12 of Song et al.).

    model_output, sample, noise: same shape; t, prev_t: int scalars (prev_t < 0 = final step,
    where ``alpha_prod_t_prev`` is 1 if ``set_alpha_to_one`` else ``alphas_cumprod[0]``).
    The noise term (``eta > 0``) needs ``noise``. As in diffusers, the epsilon used for the
    direction comes from the unclipped prediction.
    """
    final = 1.0 if set_alpha_to_one else schedule.alphas_cumprod[0]
    a_t = schedule.alphas_cumprod[t]
    a_prev = _alpha_prod_prev(schedule, prev_t, final)
    x0, eps = _x0_and_eps(model_output, sample, a_t, prediction_type)
    if clip_sample:
        x0 = jnp.clip(x0, -clip_sample_range, clip_sample_range)
    variance = (1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev)
    std = eta * jnp.sqrt(variance)
    direction = jnp.sqrt(jnp.maximum(1.0 - a_prev - std ** 2, 0.0)) * eps
    prev = jnp.sqrt(a_prev) * x0 + direction
    if eta > 0:
        if noise is None:
            raise ValueError("ddim_step with eta > 0 needs noise")
        prev = prev + std * noise
    return prev


def ddpm_step(schedule: Schedule, model_output: jax.Array, t: jax.Array, prev_t: jax.Array,
              sample: jax.Array, noise: jax.Array, *, prediction_type: str = "sample",
              clip_sample: bool = True, clip_sample_range: float = 1.0) -> jax.Array:
    """One ancestral DDPM update (diffusers' ``DDPMScheduler.step``, "fixed_small" variance).

    Posterior mean of q(x_{prev_t} | x_t, x0_hat) plus ``sqrt(beta_tilde) * noise``, no noise on
    the final step (prev_t < 0, where ``alpha_prod_t_prev = 1``). Shapes as ``ddim_step``.
    """
    a_t = schedule.alphas_cumprod[t]
    a_prev = _alpha_prod_prev(schedule, prev_t, 1.0)
    beta_prod_t, beta_prod_prev = 1.0 - a_t, 1.0 - a_prev
    current_alpha_t = a_t / a_prev
    current_beta_t = 1.0 - current_alpha_t
    x0, _ = _x0_and_eps(model_output, sample, a_t, prediction_type)
    if clip_sample:
        x0 = jnp.clip(x0, -clip_sample_range, clip_sample_range)
    mean = (jnp.sqrt(a_prev) * current_beta_t / beta_prod_t) * x0 \
        + (jnp.sqrt(current_alpha_t) * beta_prod_prev / beta_prod_t) * sample
    variance = jnp.maximum(beta_prod_prev / beta_prod_t * current_beta_t, 1e-20)
    return mean + jnp.where(t > 0, jnp.sqrt(variance), 0.0) * noise


def select_row(tree: Any, i: jax.Array) -> Any:
    """Row ``i`` (int32 scalar) of every leaf of ``tree`` (leading axis S), as a masked sum
    over S: exact (one row is kept, the rest add zeros) and a plain fusion, where the dynamic
    slice of a scan's inputs feeding a custom call becomes a device-to-device copy that XLA's
    CUDA graphs do not take. PRNG key leaves are picked through their key data."""
    def row(a):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(row(jax.random.key_data(a)),
                                            impl=jax.random.key_impl(a))
        keep = (jnp.arange(a.shape[0]) == i).reshape((-1,) + (1,) * (a.ndim - 1))
        return jnp.sum(jnp.where(keep, a, jnp.zeros((), a.dtype)), axis=0, dtype=a.dtype)
    return jax.tree.map(row, tree)


def sample(denoise_fn: DenoiseFn, cond: Any, key: jax.Array, shape: tuple[int, ...],
           schedule: Schedule, timesteps: np.ndarray, *, sampler: str = "ddim",
           prediction_type: str = "sample", clip_sample: bool = True,
           clip_sample_range: float = 1.0, eta: float = 0.0, set_alpha_to_one: bool = True,
           dtype=jnp.float32, unroll: int | bool = 1, step_cond: Any = None,
           step_inputs: str = "slice", solver: str = "sequential", picard_tol: float = 0.0,
           picard_iters: int = 0) -> jax.Array:
    """Run the reverse process from pure noise: one ``lax.scan`` over ``timesteps``.

    denoise_fn(x (shape), t () int32, cond) -> model_output (shape); cond: any pytree passed
    through unchanged; step_cond: optional pytree whose leaves have a leading axis of
    len(timesteps), scanned along with the timesteps: step i then calls
    ``denoise_fn(x, t_i, (cond, step_cond[i]))`` (a condition precomputed for every step
    outside the loop, e.g. FiLM tables); key: PRNG key for the initial noise and every step's
    noise;
    timesteps: descending static int array (``ddim_timesteps``); unroll: ``lax.scan`` unroll
    (True = fully unrolled, no device loop); step_inputs: how step i gets its timestep, key
    and ``step_cond`` row: "slice" scans over them (XLA slices each row), "select" carries
    the step index and picks every row with ``select_row`` (same values, a loop body of
    fusions only). solver: "sequential" runs the steps one after another; "picard" solves the
    same S-step recurrence by fixed-point sweeps over all S steps at once (``picard_sample``;
    picard_tol, picard_iters are its stopping rule; unroll and step_inputs shape only the
    sequential loop). Returns the clean sample (shape).
    Vmap over (cond, key) for a batch, or over key alone for several samples per condition.
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    if step_inputs not in STEP_INPUTS:
        raise ValueError(f"step_inputs must be one of {STEP_INPUTS}, got {step_inputs!r}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    timesteps = np.asarray(timesteps, np.int32)
    step_ratio = schedule.num_train_timesteps // len(timesteps)
    prev_timesteps = timesteps - step_ratio
    key_init, key_steps = jax.random.split(key)
    x = jax.random.normal(key_init, shape, dtype)
    step_keys = jax.random.split(key_steps, len(timesteps))

    def evaluate(x, t, sc):
        return denoise_fn(x, t, cond if step_cond is None else (cond, sc)).astype(dtype)

    def update(out, t, prev_t, x, noise, pred=prediction_type):
        if sampler == "ddim":
            return ddim_step(schedule, out, t, prev_t, x, noise, eta=eta, prediction_type=pred,
                             clip_sample=clip_sample, clip_sample_range=clip_sample_range,
                             set_alpha_to_one=set_alpha_to_one)
        return ddpm_step(schedule, out, t, prev_t, x, noise, prediction_type=pred,
                         clip_sample=clip_sample, clip_sample_range=clip_sample_range)

    if solver == "picard":
        return picard_sample(evaluate, update, schedule, x, timesteps, prev_timesteps,
                             step_keys, step_cond, prediction_type, tol=picard_tol,
                             iters=picard_iters)

    def step(x, inputs):
        t, prev_t, k, sc = inputs
        return update(evaluate(x, t, sc), t, prev_t, x, jax.random.normal(k, shape, dtype))

    xs = (jnp.asarray(timesteps), jnp.asarray(prev_timesteps), step_keys, step_cond)
    if step_inputs == "slice":
        x, _ = jax.lax.scan(lambda x, inputs: (step(x, inputs), None), x, xs, unroll=unroll)
        return x

    def select_step(carry, _):
        x, i = carry
        return (step(x, select_row(xs, i)), i + 1), None

    (x, _), _ = jax.lax.scan(select_step, (x, jnp.int32(0)), None, length=len(timesteps),
                             unroll=unroll)
    return x


def picard_sample(evaluate, update, schedule: Schedule, x_init: jax.Array, timesteps,
                  prev_timesteps, step_keys, step_cond, prediction_type: str, *,
                  tol: float = 0.0, iters: int = 0) -> jax.Array:
    """The S-step reverse recurrence x_{k+1} = update(D_k(x_k), x_k) solved by Picard sweeps
    (parallel sampling, Shih et al. 2023, "ParaDiGMS"), for ``sample(solver="picard")``.

    The state is every step's input x_0..x_{S-1} (all x_init at first). One sweep evaluates
    the denoiser at all S inputs in ONE vmapped call (at batch 1 the UNet's weight reads cost
    the same for S rows as for one), turns each output into the clean-sample prediction at
    its own input, and then runs the cheap scheduler updates in order with those predictions
    held fixed (so eps is recomputed from the new x_k: the update is a contraction in x_k).
    Its fixed point is the sequential sampler's trajectory, and after sweep i the inputs of
    steps 0..i are exact: ``iters`` = S sweeps (the default, 0) give the sequential result up
    to float rounding; fewer cost fewer UNet passes (a trained policy's actions are within
    0.02 mm after 4, tests/test_policy_train.py). With tol > 0 the loop stops early once no
    step's input moved by more than ``tol`` (max |change|, the sample's units) in a sweep;
    tol = 0 runs ``iters`` sweeps, a loop of known length. evaluate(x, t, step_cond_row) ->
    model output; update(out, t, prev_t, x, noise, pred) -> the next x (``sample``'s
    closures)."""
    if tol < 0 or iters < 0:
        raise ValueError(f"picard_tol and picard_iters must be >= 0, got {tol}, {iters}")
    n = len(timesteps)
    iters = n if iters == 0 else min(int(iters), n)
    ts, prevs = jnp.asarray(timesteps), jnp.asarray(prev_timesteps)
    noises = jax.vmap(lambda k: jax.random.normal(k, x_init.shape, x_init.dtype))(step_keys)
    a_t = schedule.alphas_cumprod[ts].reshape((n,) + (1,) * x_init.ndim).astype(x_init.dtype)

    def sweep(inputs):
        outs = jax.vmap(evaluate)(inputs, ts, step_cond)
        x0, _ = _x0_and_eps(outs, inputs, a_t, prediction_type)

        def body(x, row):
            x0_k, t, prev_t, noise = row
            return update(x0_k, t, prev_t, x, noise, "sample"), x

        # unrolled: S elementwise updates of an (H, A) array, one fusion instead of a loop
        final, new_inputs = jax.lax.scan(body, x_init, (x0, ts, prevs, noises), unroll=True)
        return new_inputs, final

    inputs = jnp.broadcast_to(x_init, (n,) + x_init.shape)
    if tol == 0:  # a fixed number of sweeps: a loop of known trip count, no predicate to read
        return jax.lax.fori_loop(0, iters, lambda _, c: sweep(c[0]), (inputs, x_init))[1]

    def go_on(carry):
        i, _, _, moved = carry
        return (i < iters) & (moved > tol)

    def one_sweep(carry):
        i, inputs, _, _ = carry
        new_inputs, final = sweep(inputs)
        return i + 1, new_inputs, final, jnp.max(jnp.abs(new_inputs - inputs))

    start = (jnp.int32(0), inputs, x_init, jnp.asarray(jnp.inf, x_init.dtype))
    return jax.lax.while_loop(go_on, one_sweep, start)[2]


def timesteps_from_config(cfg) -> np.ndarray:
    """The descending inference timesteps of a ``DiffusionConfig`` (``ddim_timesteps``)."""
    return ddim_timesteps(cfg.num_train_timesteps, cfg.num_inference_steps, cfg.timestep_spacing)


def sample_from_config(denoise_fn: DenoiseFn, cond: Any, key: jax.Array, shape: tuple[int, ...],
                       cfg, schedule: Schedule | None = None, step_cond: Any = None) -> jax.Array:
    """``sample`` with every sampler setting read from a ``DiffusionConfig``; ``step_cond``
    as in ``sample`` (leading axis ``len(timesteps_from_config(cfg))``)."""
    schedule = schedule_from_config(cfg) if schedule is None else schedule
    ts = timesteps_from_config(cfg)
    return sample(denoise_fn, cond, key, shape, schedule, ts, sampler=cfg.sampler,
                  prediction_type=cfg.prediction_type, clip_sample=cfg.clip_sample,
                  clip_sample_range=cfg.clip_sample_range, eta=cfg.eta,
                  set_alpha_to_one=cfg.set_alpha_to_one, unroll=cfg.scan_unroll,
                  step_cond=step_cond, step_inputs=cfg.step_inputs, solver=cfg.solver,
                  picard_tol=cfg.picard_tol, picard_iters=cfg.picard_iters)
