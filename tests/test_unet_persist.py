"""The persistent UNet (``nn/unet1d_persist.py``): the whole evaluation in one Pallas kernel.
On CPU Pallas' interpreter runs it with one program (every barrier passes at once); lowered
for CUDA it must be ONE Triton kernel of the resident grid with a counting barrier per conv."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lowering import TRITON, triton_kernels
from test_fcrp import random_params
from test_unet_packed import _unet, flax_reference, lowered_unet

from sfcrp_jax.nn.unet1d_persist import apply_persist, persist_ops
from sfcrp_jax.nn.unet1d_stream import pack_stream


def n_convs(u) -> int:
    """The UNet's convs: two per residual block, the final conv block, the resamplings."""
    return 2 * len(u.block_features()) + 1 + 2 * (len(u.down_dims) - 1)


def test_persistent_unet_is_the_flax_unet():
    """With the timeline (its times are the GPU timer's: zeros in the interpreter), one row
    per conv of ``persist_ops``. (Without it, and under vmap, one kernel per element: the
    sampler test in test_unet_packed.py maps it over two observations.)"""
    u = _unet((16, 32), "pallas")
    r = np.random.default_rng(12)
    x = jnp.asarray(r.normal(size=(2, 12, 5)), jnp.float32)
    t, g = jnp.array([3, 50]), jnp.asarray(r.normal(size=(2, 12)), jnp.float32)
    params = random_params(u, x, t, g, seed=2)
    films, want = flax_reference(u, params, x, t, g)
    packed = pack_stream(params, u)
    got, times = jax.jit(lambda pk, x_, f: apply_persist(pk, u, x_, f, timeline=True))(
        packed, x, films)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5, atol=2e-5)
    # the barrier's other spin, and each conv's first weights loaded before its barrier
    # (the first observation: the kernel runs once per element)
    other = jax.jit(lambda pk, x_, f: apply_persist(pk, u, x_, f, poll="load", prefetch=True))(
        packed, x[:1], jax.tree.map(lambda a: a[:1], films))
    np.testing.assert_allclose(np.asarray(other), np.asarray(want[:1]), rtol=2e-5, atol=2e-5)
    ops = persist_ops(packed, u, x, films)
    convs = n_convs(u)
    assert times.shape == (len(ops), 2) == (convs, 2) and not np.asarray(times).any()
    assert [o["kind"] for o in ops].count("resample") == 2 * (len(u.down_dims) - 1)
    first = ops[0]  # 5 taps + the residual 1x1 conv of the 5 (padded to 16) input channels
    assert first["w_shape"][1:3] == (6, 16) and first["w_bytes"] == 4 * 6 * 16 * 16


def test_lowered_for_cuda_one_kernel_with_a_barrier_per_conv():
    u, cuda, cpu = lowered_unet(pack_stream, functools.partial(apply_persist, resident=132))
    convs = n_convs(u)
    assert cuda.count(f"custom_call @{TRITON}") == 1 and TRITON not in cpu
    assert "grid_x = 132 : i32, grid_y = 1" in cuda  # one program per SM, all resident
    (kernel,) = triton_kernels(cuda)
    ops = [line.strip() for line in kernel.splitlines()]
    atomics = [op for op in ops if "tt.atomic_rmw" in op]
    # per conv: a unit counter bump, the barrier's bump, its spin (a scalar atomic in a loop)
    # and the bump of the timeout counter should the spin give up
    assert len(atomics) == 4 * convs
    assert all("add, acq_rel, gpu," in op and op.endswith("(!tt.ptr<i32>, i32) -> i32")
               for op in atomics)
    assert sum(op.startswith("scf.while") or " scf.while" in op for op in ops) == convs
    assert "globaltimer" not in kernel


def test_load_poll_spins_on_volatile_loads_then_acquires_once():
    u, cuda, _ = lowered_unet(pack_stream, functools.partial(apply_persist, resident=132,
                                                             poll="load", prefetch=True),
                              dims=(16, 32))  # two levels: every kind of conv, half the lowering
    convs = n_convs(u)
    (kernel,) = triton_kernels(cuda)
    lines = kernel.splitlines()
    # per conv: the unit counter bump, the barrier's bump, ONE acquire after the spin and the
    # timeout bump; the spin itself (kept: its count is used) reads with a volatile load
    assert sum("tt.atomic_rmw" in line for line in lines) == 4 * convs
    assert sum(" scf.while" in line for line in lines) == convs
    assert sum("tt.load" in line and "isVolatile = true" in line and "ptr<i32>" in line
               for line in lines) == convs
    with pytest.raises(ValueError, match=r"poll='spin': expected one of \('atomic', 'load'\)"):
        lowered_unet(pack_stream, functools.partial(apply_persist, poll="spin"))


def test_timeline_lowers_to_timer_reads_and_an_atomic_max_per_conv():
    u, cuda, _ = lowered_unet(pack_stream, functools.partial(apply_persist, resident=132,
                                                             timeline=True))
    convs = n_convs(u)
    (kernel,) = triton_kernels(cuda)
    # the start, then per conv the arrival (every program) and program 0's exit
    assert kernel.count("mov.u32 $0, %globaltimer_lo;") == 1 + 2 * convs
    assert sum("tt.atomic_rmw max" in line for line in kernel.splitlines()) == convs


def test_a_barrier_that_never_opens_gives_nans_not_a_hang():
    """Programs that are not all resident (here: the kernel counts on 2, the interpreter
    runs 1): every barrier gives up after SPIN_LIMIT polls and the output is NaN."""
    u = _unet((16, 32), "pallas")
    x = jnp.ones((1, 8, 5))
    params = random_params(u, x, jnp.array([3]), jnp.zeros((1, 12)), seed=1)
    films, _ = flax_reference(u, params, x, jnp.array([3]), jnp.zeros((1, 12)))
    got = jax.jit(lambda pk, f: apply_persist(pk, u, x, f, interpret_programs=2))(
        pack_stream(params, u), films)
    assert np.isnan(np.asarray(got)).all()


def test_needs_the_pallas_norm():
    u = _unet((16, 32), "xla")
    x = jnp.zeros((1, 12, 5))
    params = random_params(u, x, jnp.array([3]), jnp.zeros((1, 12)), seed=0)
    films, _ = flax_reference(u, params, x, jnp.array([3]), jnp.zeros((1, 12)))
    with pytest.raises(ValueError, match="needs norm_impl='pallas'"):
        apply_persist(pack_stream(params, u), u, x, films)
