"""Noise schedules and DDPM/DDIM samplers against closed forms and analytic toy targets."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax import diffusion as D
from sfcrp_jax.config import DiffusionConfig


def _alpha_bar(t):
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


def test_linear_and_scaled_linear_schedules():
    s = D.make_schedule(50, "linear", 1e-4, 2e-2)
    np.testing.assert_allclose(s.betas, np.linspace(1e-4, 2e-2, 50), rtol=1e-6)
    np.testing.assert_allclose(s.alphas, 1.0 - np.asarray(s.betas), rtol=1e-6)
    np.testing.assert_allclose(s.alphas_cumprod, np.cumprod(1.0 - np.linspace(1e-4, 2e-2, 50)),
                               rtol=1e-5)
    sl = D.make_schedule(50, "scaled_linear", 1e-4, 2e-2)
    root = np.sqrt(np.asarray(sl.betas, np.float64))
    np.testing.assert_allclose(np.diff(root), (np.sqrt(2e-2) - 1e-2) / 49, rtol=1e-4)
    assert root[0] == pytest.approx(1e-2, rel=1e-5) and root[-1] == pytest.approx(2e-2 ** 0.5)


def test_cosine_cumprod_telescopes_to_alpha_bar():
    T = 100
    s = D.make_schedule(T, "squaredcos_cap_v2")
    betas = np.asarray(s.betas)
    assert np.all(betas > 0) and np.all(betas <= 0.999 + 1e-7)
    uncapped = betas < 0.999 - 1e-6
    expected = np.array([_alpha_bar((i + 1) / T) / _alpha_bar(0.0) for i in range(T)])
    # cumprod(1 - beta_i) telescopes while no beta was capped.
    first_cap = np.argmin(uncapped) if not uncapped.all() else T
    np.testing.assert_allclose(np.asarray(s.alphas_cumprod)[:first_cap], expected[:first_cap],
                               rtol=1e-4, atol=1e-7)
    assert s.num_train_timesteps == T


def test_bad_schedule_names_raise():
    with pytest.raises(ValueError, match="beta_schedule"):
        D.make_schedule(10, "cosine_typo")
    with pytest.raises(ValueError, match="num_inference_steps"):
        D.ddim_timesteps(100, 0)
    with pytest.raises(ValueError, match="timestep_spacing"):
        D.ddim_timesteps(100, 10, "middle")


def test_leading_timesteps_match_diffusers_convention():
    np.testing.assert_array_equal(D.ddim_timesteps(100, 10), np.arange(90, -1, -10))
    np.testing.assert_array_equal(D.ddim_timesteps(1000, 3), [666, 333, 0])
    np.testing.assert_array_equal(D.ddim_timesteps(100, 10, steps_offset=1), np.arange(91, 0, -10))
    np.testing.assert_array_equal(D.ddim_timesteps(100, 4, "trailing"), [99, 74, 49, 24])


def test_q_sample_closed_form():
    s = D.make_schedule(100)
    x0 = jnp.arange(6.0).reshape(2, 3)
    noise = jnp.ones((2, 3))
    t = jnp.array([0, 57])
    a = np.asarray(s.alphas_cumprod)[[0, 57]][:, None]
    np.testing.assert_allclose(D.q_sample(s, x0, t, noise),
                               np.sqrt(a) * np.asarray(x0) + np.sqrt(1 - a), rtol=1e-6)


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
def test_ddim_step_with_oracle_stays_on_the_forward_path(prediction_type):
    s = D.make_schedule(100)
    key0, key1 = jax.random.split(jax.random.key(1))
    x0 = jax.random.uniform(key0, (4, 5), minval=-0.9, maxval=0.9)
    eps = jax.random.normal(key1, (4, 5))
    t, prev_t = 70, 60
    xt = D.q_sample(s, x0, jnp.full((4,), t), eps)
    out = x0 if prediction_type == "sample" else eps
    prev = D.ddim_step(s, out, t, prev_t, xt, prediction_type=prediction_type)
    np.testing.assert_allclose(prev, D.q_sample(s, x0, jnp.full((4,), prev_t), eps), atol=2e-5)


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
def test_ddim_with_true_clean_sample_recovers_it_exactly(prediction_type):
    s = D.make_schedule(100)
    x0 = jnp.linspace(-0.95, 0.95, 48 * 4).reshape(48, 4)

    def oracle(x, t, cond):
        if prediction_type == "sample":
            return cond
        a = s.alphas_cumprod[t]
        return (x - jnp.sqrt(a) * cond) / jnp.sqrt(1 - a)

    out = D.sample(oracle, x0, jax.random.key(3), x0.shape, s, D.ddim_timesteps(100, 10),
                   prediction_type=prediction_type)
    np.testing.assert_allclose(out, x0, atol=1e-5)


def test_clipping_bounds_the_prediction():
    s = D.make_schedule(100)
    far = jnp.full((8, 2), 5.0)
    out = D.sample(lambda x, t, c: c, far, jax.random.key(0), far.shape, s,
                   D.ddim_timesteps(100, 10), clip_sample=True, clip_sample_range=1.0)
    np.testing.assert_allclose(out, 1.0, atol=1e-5)


GAUSS_MU, GAUSS_STD, GAUSS_T = 0.3, 0.2, 1000


def _gaussian_denoiser(schedule, prediction_type):
    """Posterior mean E[x0 | x_t] for x0 ~ N(mu, std^2): the optimal denoiser."""
    mu, var = GAUSS_MU, GAUSS_STD ** 2

    def fn(x, t, cond):
        a = schedule.alphas_cumprod[t]
        x0 = mu + jnp.sqrt(a) * var / (a * var + 1 - a) * (x - jnp.sqrt(a) * mu)
        return x0 if prediction_type == "sample" else (x - jnp.sqrt(a) * x0) / jnp.sqrt(1 - a)
    return fn


@pytest.mark.parametrize("sampler,prediction_type", [("ddpm", "sample"), ("ddpm", "epsilon"),
                                                     ("ddim", "sample"), ("ddim", "epsilon")])
def test_gaussian_toy_target_mean_and_std(sampler, prediction_type):
    s = D.make_schedule(GAUSS_T, "squaredcos_cap_v2")
    fn = _gaussian_denoiser(s, prediction_type)
    x = D.sample(fn, None, jax.random.key(0), (20000,), s, D.ddim_timesteps(GAUSS_T, GAUSS_T),
                 sampler=sampler, prediction_type=prediction_type, clip_sample=False)
    assert float(x.mean()) == pytest.approx(GAUSS_MU, abs=0.01)
    assert float(x.std()) == pytest.approx(GAUSS_STD, rel=0.03)


def test_ddim_eta_one_gaussian_target_is_stochastic_and_right():
    s = D.make_schedule(GAUSS_T, "squaredcos_cap_v2")
    fn = _gaussian_denoiser(s, "sample")
    x = D.sample(fn, None, jax.random.key(5), (20000,), s, D.ddim_timesteps(GAUSS_T, GAUSS_T),
                 sampler="ddim", eta=1.0, clip_sample=False)
    assert float(x.mean()) == pytest.approx(GAUSS_MU, abs=0.01)
    assert float(x.std()) == pytest.approx(GAUSS_STD, rel=0.03)


@pytest.fixture(scope="module")
def batched_sampler():
    cfg = DiffusionConfig(sampler="ddpm", num_inference_steps=10)
    s = D.schedule_from_config(cfg)

    def pull_towards(x, t, cond):  # a denoiser that depends on x, t and cond
        a = s.alphas_cumprod[t]
        return 0.5 * cond + 0.5 * jnp.tanh(x) * (1 - a)

    def one(cond, key):
        return D.sample_from_config(pull_towards, cond, key, (6, 2), cfg, s)
    return jax.jit(one), jax.jit(jax.vmap(one)), jax.jit(jax.vmap(one, in_axes=(None, 0)))


def test_same_key_same_result_and_keys_matter(batched_sampler):
    one, _, _ = batched_sampler
    cond = jnp.full((6, 2), 0.4)
    a = one(cond, jax.random.key(7))
    np.testing.assert_array_equal(a, one(cond, jax.random.key(7)))
    assert not np.allclose(a, one(cond, jax.random.key(8)))


def test_batch_of_conditions_each_gets_its_own_result(batched_sampler):
    one, batched, per_cond = batched_sampler
    conds = jnp.stack([jnp.full((6, 2), v) for v in (-0.8, 0.0, 0.8)])
    keys = jax.random.split(jax.random.key(2), 3)
    out = batched(conds, keys)
    for i in range(3):
        np.testing.assert_allclose(out[i], one(conds[i], keys[i]), atol=1e-6)
    assert out[0].mean() < out[1].mean() < out[2].mean()
    many = per_cond(conds[2], jax.random.split(jax.random.key(4), 5))
    assert many.shape == (5, 6, 2)
    assert not np.allclose(many[0], many[1])


@pytest.mark.parametrize("sampler,eta,typed", [("ddim", 0.5, True), ("ddpm", 0.0, False)])
def test_step_inputs_select_matches_slice(sampler, eta, typed):
    """Carrying the step index and picking each row (select) is the same sampler as
    scanning over the rows (slice): same timesteps, keys and step conditions, same result,
    under vmap too; each step's row reaches its own step."""
    s = D.make_schedule(100, "squaredcos_cap_v2")
    ts = D.ddim_timesteps(100, 5)
    rows = jnp.arange(5 * 3, dtype=jnp.float32).reshape(5, 3) / 7.0  # one row per step

    def fn(x, t, cond):
        c, row = cond
        return jnp.tanh(x) * c + row.sum() / (1.0 + t)

    def run(mode, cond, key):
        return D.sample(fn, cond, key, (4, 3), s, ts, sampler=sampler, eta=eta,
                        step_cond=rows, step_inputs=mode)

    keys = (jax.random.split(jax.random.key(3), 2) if typed
            else jax.random.split(jax.random.PRNGKey(3), 2))
    conds = jnp.array([0.5, -0.25])
    outs = {m: jax.jit(jax.vmap(lambda c, k, m=m: run(m, c, k)))(conds, keys)
            for m in D.STEP_INPUTS}
    np.testing.assert_array_equal(outs["select"], outs["slice"])
    shuffled = D.sample(fn, conds[0], keys[0], (4, 3), s, ts, sampler=sampler, eta=eta,
                        step_cond=rows[::-1], step_inputs="select")
    assert not np.allclose(shuffled, outs["select"][0])
    picked = D.select_row((rows, jnp.asarray(ts)), jnp.int32(3))
    np.testing.assert_array_equal(picked[0], rows[3])
    assert int(picked[1]) == int(ts[3])
    with pytest.raises(ValueError, match="step_inputs"):
        D.sample(fn, conds[0], keys[0], (4, 3), s, ts, step_cond=rows, step_inputs="gather")


def _picard_case():
    s = D.make_schedule(100, "squaredcos_cap_v2")
    ts = D.ddim_timesteps(100, 6)
    rows = jnp.linspace(-0.5, 0.5, 6 * 3, dtype=jnp.float32).reshape(6, 3)
    w = jax.random.normal(jax.random.key(5), (3, 3)) * 0.4

    def fn(x, t, cond):  # depends on x, t, the condition and the step's own row
        c, row = cond
        return jnp.tanh(x @ w) * c + row / (1.0 + 0.01 * t)
    return s, ts, rows, fn


@pytest.mark.parametrize("sampler,eta,pred", [("ddim", 0.0, "sample"), ("ddim", 0.5, "epsilon"),
                                              ("ddpm", 0.0, "sample")])
def test_picard_with_a_sweep_per_step_is_the_sequential_sampler(sampler, eta, pred):
    """S sweeps solve the S-step recurrence exactly (the inputs of steps 0..i are exact after
    sweep i), with the same noise, under vmap over conditions and keys; fewer sweeps move
    towards it (the error shrinks with each sweep) and a tolerance stops it early."""
    s, ts, rows, fn = _picard_case()
    conds = jnp.array([0.7, -0.3])
    keys = jax.random.split(jax.random.key(9), 2)

    def run(solver, iters=0, tol=0.0):
        f = lambda c, k: D.sample(fn, c, k, (5, 3), s, ts, sampler=sampler, eta=eta,  # noqa
                                  prediction_type=pred, step_cond=rows, solver=solver,
                                  picard_iters=iters, picard_tol=tol)
        return np.asarray(jax.jit(jax.vmap(f))(conds, keys))

    seq = run("sequential")
    np.testing.assert_allclose(run("picard"), seq, atol=2e-5)
    errs = [np.abs(run("picard", k) - seq).max() for k in (1, 3, 5)]
    assert errs[0] > errs[1] > errs[2] and errs[0] > 1e-2, errs
    stopped = run("picard", 6, tol=1e-3)
    assert np.abs(stopped - seq).max() < 1e-2
    np.testing.assert_array_equal(run("picard", 6, tol=1e9), run("picard", 1))


def test_picard_converges_in_one_sweep_when_the_prediction_ignores_x():
    """A clean-sample prediction that does not depend on x_t makes every sweep's predictions
    the sequential ones: one sweep is exact (the updates themselves run in order)."""
    s, ts, rows, _ = _picard_case()

    def fn(x, t, cond):
        return jnp.broadcast_to(jnp.sin(cond[1] + 0.01 * t), x.shape)

    args = dict(sampler="ddim", step_cond=rows, prediction_type="sample")
    seq = D.sample(fn, 0.0, jax.random.key(1), (5, 3), s, ts, **args)
    one = D.sample(fn, 0.0, jax.random.key(1), (5, 3), s, ts, solver="picard", picard_iters=1,
                   **args)
    np.testing.assert_allclose(one, seq, atol=1e-6)


def test_bad_solver_settings_raise():
    s, ts, rows, fn = _picard_case()
    k = jax.random.key(0)
    with pytest.raises(ValueError, match="solver"):
        D.sample(fn, 0.5, k, (5, 3), s, ts, step_cond=rows, solver="jacobi")
    with pytest.raises(ValueError, match="picard_tol"):
        D.sample(fn, 0.5, k, (5, 3), s, ts, step_cond=rows, solver="picard", picard_tol=-1.0)
