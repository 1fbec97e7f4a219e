"""1-D convolutions as im2col + one matmul, interchangeable with flax's ``nn.Conv`` /
``nn.ConvTranspose`` (same parameter names and shapes: ``kernel`` (K, Cin, Cout), ``bias`` (Cout,)).

Why: at small batch and short sequences (the UNet1D runs on H <= 48 actions) a convolution
is a skinny GEMM whose cost is reading the kernel; a matmul routes it to the GEMM library
instead of the convolution library. ``conv_impl`` picks the implementation:
"xla" = ``lax.conv_general_dilated`` / ``lax.conv_transpose``; "matmul" = the functions here;
"shift" = as "matmul", but a stride-1 convolution multiplies the unshifted input by every tap
at once (one GEMM batched over the K taps, x broadcast) and sums the K shifted products
(``conv1d_shift``): no im2col copy of the input, and the shifted sum is elementwise work XLA
may fuse into the consumer (the GroupNorm statistics), where im2col is a pad plus a concat
after the producer. Backend-dependent: XLA's CPU HLO keeps the broadcast and the pad as
kernels of their own (one kernel fewer per DDIM step than "matmul"). Strided and transposed
convolutions stay im2col in both.

Layout is channel-last, (B, L, C), as flax uses it.
"""
from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

CONV_IMPLS = ("xla", "matmul", "shift")


def check_conv_impl(impl: str) -> str:
    """``impl`` if it is one of ``CONV_IMPLS``, else a ValueError naming the config field."""
    if impl not in CONV_IMPLS:
        raise ValueError(f"infer.conv_impl={impl!r}: expected one of {CONV_IMPLS}")
    return impl


def same_padding(length: int, kernel_size: int, stride: int = 1) -> tuple[int, int]:
    """(lo, hi) padding of lax's 'SAME' rule: output length ceil(length / stride)."""
    out = -(-length // stride)
    total = max((out - 1) * stride + kernel_size - length, 0)
    return total // 2, total - total // 2


def conv_transpose_padding(kernel_size: int, stride: int, padding) -> tuple[int, int]:
    """(lo, hi) padding of the lhs-dilated convolution that ``lax.conv_transpose`` runs
    (``transpose_kernel=False``, flax's default): 'SAME' and 'VALID' name the forward
    convolution ('SAME' gives output length stride * input length); an explicit
    ((lo, hi),) is the transposed convolution's own padding, as lax reads it."""
    k, s = kernel_size, stride
    if padding == "SAME":
        total = k + s - 2
        lo = k - 1 if s > k - 1 else math.ceil(total / 2)
    elif padding == "VALID":
        total = k + s - 2 + max(k - s, 0)
        lo = k - 1
    else:
        (lo, hi), = padding
        return lo, hi
    return lo, total - lo


def _im2col_matmul(x, kernel, stride: int, lo: int, hi: int, precision, out_dtype):
    """Strided conv of x (B, L, Cin) with kernel (K, Cin, Cout), padding (lo, hi) (may be
    negative): K shifted slices stacked to (B, Lo, K*Cin), one matmul with (K*Cin, Cout)."""
    k, cin, cout = kernel.shape
    xp = lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (lo, hi, 0), (0, 0, 0)))
    n_out = (xp.shape[1] - k) // stride + 1
    if k == 1:
        cols = xp[:, : (n_out - 1) * stride + 1 : stride]
    else:
        cols = jnp.stack([lax.slice_in_dim(xp, j, j + (n_out - 1) * stride + 1, stride, axis=1)
                          for j in range(k)], axis=2).reshape(x.shape[0], n_out, k * cin)
    return lax.dot_general(cols, kernel.reshape(k * cin, cout), (((2,), (0,)), ((), ())),
                           precision=precision, preferred_element_type=out_dtype)


def conv1d_shift(x: jax.Array, kernel: jax.Array, padding=(0, 0), precision=None,
                 preferred_element_type=None) -> jax.Array:
    """Stride-1 cross-correlation of x (B, L, Cin) with kernel (K, Cin, Cout), padding
    (lo, hi) ints >= 0 -> (B, L + lo + hi - K + 1, Cout), as ``conv1d_matmul``.

    y[l] = sum_k (x @ kernel[k])[l + k - lo]: the products of all taps are one dot_general
    batched over k (each tap's (Cin, Cout) slice is contiguous, so the kernel is read in
    place), then K shifted slices of the zero-padded products are summed.
    """
    lo, hi = padding
    if min(lo, hi) < 0:
        raise ValueError(f"conv1d_shift: padding must be >= 0, got {padding}")
    k, b, length = kernel.shape[0], x.shape[0], x.shape[1]
    n_out = length + lo + hi - k + 1
    out_dtype = preferred_element_type or jnp.result_type(x.dtype, kernel.dtype)
    # the K products are summed in float32 (as the GEMM of im2col accumulates), then cast
    acc = jnp.promote_types(out_dtype, jnp.float32)
    xb = jnp.broadcast_to(x[None], (k,) + x.shape).reshape(k, b * length, x.shape[2])
    taps = lax.dot_general(xb, kernel, (((2,), (1,)), ((0,), (0,))), precision=precision,
                           preferred_element_type=acc)
    taps = lax.pad(taps.reshape(k, b, length, -1), jnp.zeros((), acc),
                   ((0, 0, 0), (0, 0, 0), (lo, hi, 0), (0, 0, 0)))
    return sum(taps[j, :, j:j + n_out] for j in range(k)).astype(out_dtype)


def conv1d_matmul(x: jax.Array, kernel: jax.Array, stride: int = 1, padding=(0, 0),
                  lhs_dilation: int = 1, precision=None, preferred_element_type=None) -> jax.Array:
    """Cross-correlation of x (B, L, Cin) with kernel (K, Cin, Cout) -> (B, Lo, Cout), the
    result of ``lax.conv_general_dilated`` with channel-last dimension numbers.

    padding: (lo, hi) ints (negative crops) applied after the lhs dilation. lhs_dilation d > 1
    (the transposed convolution; needs stride 1) runs as d polyphase matmuls instead of a
    conv over the zero-interleaved input: output position d*i + r only meets the kernel taps
    k = (lo - r) mod d, (lo - r) mod d + d, ... so no multiply touches an inserted zero.
    """
    lo, hi = padding
    if lhs_dilation == 1:
        return _im2col_matmul(x, kernel, stride, lo, hi, precision, preferred_element_type)
    if stride != 1:
        raise ValueError(f"conv1d_matmul: lhs_dilation={lhs_dilation} needs stride 1, "
                         f"got {stride}")
    d, (b, length, _), (k, _, cout) = lhs_dilation, x.shape, kernel.shape
    n_out = lo + (length - 1) * d + 1 + hi - k + 1
    n_phase = -(-n_out // d)
    out_dtype = preferred_element_type or jnp.result_type(x.dtype, kernel.dtype)
    phases = []
    for r in range(d):
        k0 = (lo - r) % d
        taps = kernel[k0::d]
        if taps.shape[0] == 0:
            phases.append(jnp.zeros((b, n_phase, cout), out_dtype))
            continue
        # output i of phase r reads x[i + first + j] for tap j of this phase
        first = (r + k0 - lo) // d
        p_hi = n_phase + first + taps.shape[0] - 1 - length
        phases.append(_im2col_matmul(x, taps, 1, -first, p_hi, precision, out_dtype))
    y = jnp.stack(phases, axis=2).reshape(b, n_phase * d, cout)
    return y[:, :n_out]


def _is_channel_last_1d(dimension_numbers) -> bool:
    if dimension_numbers is None:
        return False
    dn = lax.conv_dimension_numbers((1, 1, 1), (1, 1, 1), dimension_numbers)
    return (tuple(dn.lhs_spec) == (0, 2, 1) and tuple(dn.rhs_spec) == (2, 1, 0)
            and tuple(dn.out_spec) == (0, 2, 1))


def matmul_conv_general_dilated(lhs, rhs, window_strides: Sequence[int], padding,
                                lhs_dilation=None, rhs_dilation=None, dimension_numbers=None,
                                feature_group_count: int = 1, batch_group_count: int = 1,
                                precision=None, preferred_element_type=None,
                                shift: bool = False) -> jax.Array:
    """Drop-in for ``lax.conv_general_dilated`` as flax's 1-D ``nn.Conv`` calls it (pass as
    ``nn.Conv(..., conv_general_dilated=matmul_conv_general_dilated)``): lhs (B, L, Cin),
    rhs (K, Cin, Cout), channel-last dimension numbers, 'SAME'/'VALID'/((lo, hi),) padding,
    any window stride and lhs dilation; no kernel dilation or feature groups. ``shift``:
    stride-1, undilated convolutions with K > 1 and padding >= 0 run as ``conv1d_shift``."""
    if lhs.ndim != 3 or not _is_channel_last_1d(dimension_numbers):
        raise ValueError("matmul_conv_general_dilated: only 1-D channel-last convolutions "
                         f"(lhs (B, L, C), NWC/WIO), got lhs shape {lhs.shape}, "
                         f"dimension_numbers={dimension_numbers}")
    if tuple(rhs_dilation or (1,)) != (1,) or feature_group_count != 1 or batch_group_count != 1:
        raise ValueError("matmul_conv_general_dilated: kernel dilation and grouped "
                         "convolutions are not supported")
    (stride,), (d,) = tuple(window_strides), tuple(lhs_dilation or (1,))
    k, length = rhs.shape[0], (lhs.shape[1] - 1) * d + 1
    if padding == "SAME":
        pad = same_padding(length, k, stride)
    elif padding == "VALID":
        pad = (0, 0)
    else:
        (pad,) = [tuple(p) for p in padding]
    if shift and stride == 1 and d == 1 and k > 1 and min(pad) >= 0:
        return conv1d_shift(lhs, rhs, pad, precision, preferred_element_type)
    return conv1d_matmul(lhs, rhs, stride, pad, d, precision, preferred_element_type)


class MatmulConvTranspose1d(nn.Module):
    """``nn.ConvTranspose`` (1-D, ``transpose_kernel=False``) computed by ``conv1d_matmul``;
    same parameters (``kernel`` (K, Cin, features), ``bias``), initialisers and dtype rules."""

    features: int
    kernel_size: Sequence[int]
    strides: Sequence[int] = (1,)
    padding: Any = "SAME"
    dtype: Any = None
    param_dtype: Any = jnp.float32
    precision: Any = None
    kernel_init: Any = nn.initializers.lecun_normal()
    bias_init: Any = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x):
        """x (B, L, Cin) -> (B, L', features); L' = strides * L for 'SAME'."""
        (k,), (s,) = tuple(self.kernel_size), tuple(self.strides)
        kernel = self.param("kernel", self.kernel_init, (k, x.shape[-1], self.features),
                            self.param_dtype)
        bias = self.param("bias", self.bias_init, (self.features,), self.param_dtype)
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        pad = self.padding if isinstance(self.padding, str) else tuple(map(tuple, self.padding))
        y = conv1d_matmul(x, kernel, 1, conv_transpose_padding(k, s, pad), s, self.precision)
        return y + bias


def conv(impl: str, features: int, kernel_size: int, strides: int = 1, padding="SAME",
         dtype=jnp.float32, name: str | None = None) -> nn.Module:
    """``nn.Conv`` computed by XLA's convolution ("xla"), by im2col + matmul ("matmul") or by
    shifted per-tap products ("shift")."""
    fn = {"xla": None, "matmul": matmul_conv_general_dilated,
          "shift": functools.partial(matmul_conv_general_dilated, shift=True)}[
              check_conv_impl(impl)]
    return nn.Conv(features, (kernel_size,), strides=(strides,), padding=padding, dtype=dtype,
                   conv_general_dilated=fn, name=name)


def conv_transpose(impl: str, features: int, kernel_size: int, strides: int,
                   padding="SAME", dtype=jnp.float32, name: str | None = None) -> nn.Module:
    """``nn.ConvTranspose`` ("xla") or ``MatmulConvTranspose1d`` ("matmul", "shift"); pass
    ``name`` so every impl gives the same parameter tree."""
    cls = nn.ConvTranspose if check_conv_impl(impl) == "xla" else MatmulConvTranspose1d
    return cls(features, (kernel_size,), strides=(strides,), padding=padding, dtype=dtype,
               name=name)
