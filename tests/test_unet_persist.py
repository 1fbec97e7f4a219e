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

from sfcrp_jax.nn.unet1d_persist import apply_persist
from sfcrp_jax.nn.unet1d_stream import pack_stream


def test_persistent_unet_is_the_flax_unet():
    """(Under vmap, one kernel per element: the sampler test in test_unet_packed.py maps it
    over two observations.)"""
    u = _unet((16, 32), "pallas")
    r = np.random.default_rng(12)
    x = jnp.asarray(r.normal(size=(2, 12, 5)), jnp.float32)
    t, g = jnp.array([3, 50]), jnp.asarray(r.normal(size=(2, 12)), jnp.float32)
    params = random_params(u, x, t, g, seed=2)
    films, want = flax_reference(u, params, x, t, g)
    packed = pack_stream(params, u)
    got = jax.jit(lambda pk, x_, f: apply_persist(pk, u, x_, f))(packed, x, films)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5, atol=2e-5)


def test_lowered_for_cuda_one_kernel_with_a_barrier_per_conv():
    u, cuda, cpu = lowered_unet(pack_stream, functools.partial(apply_persist, resident=132))
    convs = 2 * len(u.block_features()) + 1 + 2 * (len(u.down_dims) - 1)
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
