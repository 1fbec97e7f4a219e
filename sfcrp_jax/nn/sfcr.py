"""SFCr: the cross-embodiment scene-flow Transformer (docs/design.md, "SFCr defaults").

One scene cloud ``(N, 7)`` (xyz m, rgb in [0,1], seg flag) becomes ``G`` group tokens: FPS centres,
``K`` nearest neighbours each (xyz relative to the centre), a PointNet with a masked max-pool plus a
spatial encoding of the centre. A learned task token joins them as the memory of a pre-LN
Transformer decoder whose queries are the spatial encodings of the flow query start points.
A shared MLP head maps each query to ``T x 3`` offsets from its start point.

Everything is single-instance (no batch axis); batch with ``jax.vmap``. Padded points, padded
queries and dropped groups are masked out of pooling and attention, so they never change the
output of a valid query.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfcrp_jax import geometry
from sfcrp_jax.config import ConfigError, SFCrConfig
from sfcrp_jax.nn.pointnet import PointNet

ROBOT_COLOUR = (1.0, 0.0, 1.0)  # the paper's recolouring of robot/hand points


def compute_dtype(config: SFCrConfig) -> Any:
    return jnp.bfloat16 if config.bf16 else jnp.float32


ATTENTION_IMPLS = ("flax", "xla", "cudnn")


def attention_fn(config: SFCrConfig) -> Callable:
    """The decoder's ``attention_fn`` for ``sfcr.attention_impl``: flax's own, or
    ``jax.nn.dot_product_attention`` (fp32 logits and softmax either way) with the xla or the
    fused cuDNN kernel. Masks are boolean (..., 1, Q, K), True = attend, in both forms."""
    impl = config.attention_impl
    if impl not in ATTENTION_IMPLS:
        raise ConfigError(f"sfcr.attention_impl={impl!r}: expected one of {ATTENTION_IMPLS}")
    if impl == "flax":
        return nn.dot_product_attention
    if impl == "cudnn" and not config.bf16:
        raise ConfigError("sfcr.attention_impl='cudnn' needs sfcr.bf16=true (cuDNN flash "
                          "attention runs in half precision only)")

    def fused(query, key, value, mask=None, dtype=None):
        """query (Q, heads, head_dim), key/value (K, heads, head_dim) -> (Q, heads, head_dim)."""
        if dtype is not None:
            query, key, value = (jnp.asarray(t, dtype) for t in (query, key, value))
        return jax.nn.dot_product_attention(query, key, value, mask=mask, implementation=impl)

    return fused


def segment_cloud(cloud: jnp.ndarray, config: SFCrConfig) -> jnp.ndarray:
    """Apply the segmentation input convention to ``cloud (N, 7)``.

    With ``seg_recolour`` robot/hand points (flag > 0.5) get rgb (1, 0, 1) and keep the flag;
    without it ("w/o SG") the flag channel is zeroed, so the model sees raw colours only.
    """
    flag = cloud[:, 6:7] > 0.5
    if config.seg_recolour:
        rgb = jnp.where(flag, jnp.asarray(ROBOT_COLOUR, cloud.dtype), cloud[:, 3:6])
        return jnp.concatenate([cloud[:, :3], rgb, cloud[:, 6:]], axis=-1)
    return cloud.at[:, 6].set(0.0)


class GroupIndices(NamedTuple):
    """Which points form the group tokens of one cloud (FPS + kNN; integer, no gradient).

    centre_idx (G,) int32 and centre_valid (G,) bool (FPS); nbr_idx (G, K) int32 and
    nbr_valid (G, K) bool (kNN of each centre, false for invalid centres).
    """

    centre_idx: jnp.ndarray
    centre_valid: jnp.ndarray
    nbr_idx: jnp.ndarray
    nbr_valid: jnp.ndarray


def group_indices(cloud: jnp.ndarray, mask: jnp.ndarray, config: SFCrConfig) -> GroupIndices:
    """FPS centres and their kNN groups of ``cloud (N, C)`` (xyz m first), ``mask (N,)``.

    Depends on xyz and the mask only, so it can be computed once per cloud outside the
    differentiated step (``SFCr(..., indices=)``) with the same result as inside.
    """
    xyz = cloud[:, :3]
    idx, valid = geometry.farthest_point_sample(cloud, mask, config.n_groups)
    nbr, _, nbr_valid = geometry.knn(xyz[idx], xyz, mask, config.group_size,
                                     method=knn_method(config))
    return GroupIndices(idx, valid, nbr, nbr_valid & valid[:, None])


def knn_method(config: SFCrConfig) -> Optional[str]:
    """``sfcr.knn_method`` as a ``geometry.knn`` method (None = the backend's default)."""
    if config.knn_method == "auto":
        return None
    if config.knn_method not in geometry.KNN_METHODS:
        raise ConfigError(f"sfcr.knn_method={config.knn_method!r}: expected 'auto' or one of "
                          f"{', '.join(geometry.KNN_METHODS)}")
    return config.knn_method


def gather_groups(cloud: jnp.ndarray, indices: GroupIndices):
    """Group tokens' inputs from ``cloud (N, C)`` and its ``GroupIndices``.

    Returns centres (G, 3) m, groups (G, K, C) with xyz relative to the centre, neighbour mask
    (G, K), group valid (G,), robot fraction (G,) = share of valid neighbours flagged robot/hand.
    Differentiable in ``cloud``.
    """
    centres = cloud[indices.centre_idx, :3]
    groups = geometry.group(cloud, centres, indices.nbr_idx)
    nbr_valid = indices.nbr_valid
    flag = (groups[..., 6] > 0.5) & nbr_valid
    robot_frac = jnp.sum(flag, -1) / jnp.maximum(jnp.sum(nbr_valid, -1), 1)
    return centres, groups, nbr_valid, indices.centre_valid, robot_frac


def group_cloud(cloud: jnp.ndarray, mask: jnp.ndarray, config: SFCrConfig):
    """FPS + kNN grouping of one cloud: ``gather_groups(cloud, group_indices(...))``.

    Args:
      cloud: (N, C) points, xyz in metres first.
      mask: (N,) bool, valid points.
    Returns:
      centres (G, 3) m, groups (G, K, C) with xyz relative to the centre, neighbour mask (G, K),
      group valid (G,), robot fraction (G,) = share of valid neighbours flagged robot/hand.
    """
    return gather_groups(cloud, group_indices(cloud, mask, config))


def drop_robot_groups(key: jax.Array, valid: jnp.ndarray, robot_frac: jnp.ndarray,
                      config: SFCrConfig) -> jnp.ndarray:
    """Group keep-mask (G,): mostly-robot/hand groups are dropped independently with p."""
    robot = robot_frac > config.robot_group_fraction
    drop = robot & jax.random.bernoulli(key, config.group_drop_p, valid.shape)
    return valid & ~drop


def fourier_features(xyz: jnp.ndarray, n_freqs: int, max_wavelength: float) -> jnp.ndarray:
    """(..., 3) m -> (..., 3 + 6 n_freqs): xyz with sin / cos of each coordinate at wavelengths
    ``max_wavelength / 2**k`` m, k < n_freqs (NeRF's octave encoding); xyz alone for 0."""
    if n_freqs == 0:
        return xyz
    freqs = 2.0 * jnp.pi * (2.0 ** jnp.arange(n_freqs)) / max_wavelength
    ang = (xyz[..., :, None] * freqs).reshape(*xyz.shape[:-1], -1)
    return jnp.concatenate([xyz, jnp.sin(ang), jnp.cos(ang)], -1)


class SpatialEncoder(nn.Module):
    """Shared encoder of group centres and query starts with ``pos_freqs > 0``: an MLP of xyz's
    ``fourier_features``, finer-grained than the paper's MLP of three coordinates in metres
    (an option, off by default: docs/design.md, "SFCr defaults")."""

    d_model: int
    pos_freqs: int
    max_wavelength: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, xyz):
        x = fourier_features(xyz.astype(jnp.float32), self.pos_freqs, self.max_wavelength)
        return Mlp(self.d_model, self.d_model, self.dtype, name="mlp")(x)


class Mlp(nn.Module):
    hidden: int
    out: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        return nn.Dense(self.out, dtype=self.dtype, name="fc2")(x)


class DecoderLayer(nn.Module):
    """Pre-LN decoder block: masked self-attention, masked cross-attention, MLP.
    attention_fn: see ``attention_fn(config)``."""

    d_model: int
    n_heads: int
    mlp_ratio: int
    dtype: Any = jnp.float32
    attention_fn: Callable = nn.dot_product_attention

    @nn.compact
    def __call__(self, x, memory, self_mask, cross_mask):
        attn = lambda name: nn.MultiHeadDotProductAttention(
            num_heads=self.n_heads, qkv_features=self.d_model, dtype=self.dtype,
            force_fp32_for_softmax=True, deterministic=True, attention_fn=self.attention_fn,
            name=name)
        h = nn.LayerNorm(name="ln_self")(x)
        x = x + attn("self_attn")(h, h, mask=self_mask)
        h = nn.LayerNorm(name="ln_cross")(x)
        x = x + attn("cross_attn")(h, memory, mask=cross_mask)
        h = nn.LayerNorm(name="ln_mlp")(x)
        return x + Mlp(self.mlp_ratio * self.d_model, self.d_model, self.dtype, name="mlp")(h)


class SFCr(nn.Module):
    """``__call__(cloud (N,7), mask (N,), queries (Q,3), qmask (Q,), task_id (), train,
    indices)`` -> offsets (Q, T, 3) float32 in metres from each query's start; zeros for
    padded queries. ``indices``: precomputed ``group_indices(cloud, mask, config)`` (same
    output, FPS + kNN skipped); None computes them here.

    In training with ``group_drop_p > 0`` it needs the ``"group_drop"`` rng.
    """

    config: SFCrConfig

    @nn.compact
    def __call__(self, cloud, mask, queries, qmask, task_id, train: bool = False,
                 indices: Optional[GroupIndices] = None):
        cfg = self.config
        dtype = compute_dtype(cfg)
        d = cfg.d_model
        cloud = segment_cloud(cloud.astype(jnp.float32), cfg)
        if indices is None:
            indices = group_indices(cloud, mask, cfg)
        centres, groups, nbr_valid, valid, robot_frac = gather_groups(cloud, indices)
        keep = valid
        if train and cfg.group_drop_p > 0:
            keep = drop_robot_groups(self.make_rng("group_drop"), valid, robot_frac, cfg)

        if cfg.pos_freqs:
            spatial = SpatialEncoder(d, cfg.pos_freqs, cfg.pos_max_wavelength, dtype,
                                     name="spatial_encoder")
        else:  # the paper's encoder; params named as before the Fourier option existed
            spatial = Mlp(d, d, dtype, name="spatial_encoder")
        feats = PointNet(cfg.pointnet_dims, dtype, name="pointnet")(groups, nbr_valid)
        group_tokens = nn.Dense(d, dtype=dtype, name="group_proj")(feats) + spatial(centres)
        task_token = nn.Embed(cfg.n_tasks, d, name="task_embed")(task_id)
        memory = jnp.concatenate([task_token[None].astype(group_tokens.dtype), group_tokens], 0)
        memory = nn.LayerNorm(name="memory_norm")(memory)
        mem_mask = jnp.concatenate([jnp.ones((1,), bool), keep])

        x = spatial(queries.astype(jnp.float32))
        n_q = queries.shape[0]
        self_mask = jnp.broadcast_to(qmask[None, None, :], (1, n_q, n_q))
        cross_mask = jnp.broadcast_to(mem_mask[None, None, :], (1, n_q, mem_mask.shape[0]))
        attend = attention_fn(cfg)
        for i in range(cfg.n_layers):
            x = DecoderLayer(d, cfg.n_heads, cfg.mlp_ratio, dtype, attend, name=f"layer_{i}")(
                x, memory, self_mask, cross_mask)
        x = nn.LayerNorm(name="final_norm")(x)
        out = Mlp(d, cfg.horizon * 3, dtype, name="head")(x).astype(jnp.float32)
        out = out * cfg.offset_scale  # head units -> metres
        return out.reshape(n_q, cfg.horizon, 3) * qmask[:, None, None]


def init_sfcr(key: jax.Array, config: SFCrConfig, n_points: int, n_queries: int):
    """Float32 parameter pytree of an SFCr for clouds of ``n_points`` and ``n_queries`` queries."""
    cloud = jnp.zeros((n_points, config.in_channels), jnp.float32)
    init = jax.jit(lambda k: SFCr(config).init(
        k, cloud, jnp.ones((n_points,), bool), jnp.zeros((n_queries, 3)),
        jnp.ones((n_queries,), bool), jnp.zeros((), jnp.int32))["params"])
    return init(key)


def sfcr_offsets(params, cloud, mask, queries, qmask, task_id, *, config: SFCrConfig,
                 train: bool = False, key: Optional[jax.Array] = None,
                 indices: Optional[GroupIndices] = None) -> jnp.ndarray:
    """Predicted offsets ``(Q, T, 3)`` from each query start (m); zeros for padded queries.
    ``indices``: precomputed ``group_indices`` of the cloud (identical result, no FPS/kNN)."""
    rngs = {}
    if train and config.group_drop_p > 0:
        if key is None:
            raise ValueError("sfcr: train=True with group_drop_p > 0 needs an explicit PRNG key")
        rngs = {"group_drop": key}
    return SFCr(config).apply({"params": params}, cloud, mask, queries, qmask,
                              jnp.asarray(task_id, jnp.int32), train=train, indices=indices,
                              rngs=rngs)


def sfcr_apply(params, cloud, mask, queries, qmask, task_id, *, config: SFCrConfig,
               train: bool = False, key: Optional[jax.Array] = None) -> jnp.ndarray:
    """Pure SFCr forward pass for one scene: absolute future trajectories of the queries.

    Args:
      params: parameter pytree (``init_sfcr``).
      cloud: (N, 7) float32 scene cloud (xyz m world, rgb [0,1], seg flag); mask (N,) bool.
      queries: (Q, 3) float32 query start points F_0 (m); qmask (Q,) bool.
      task_id: () int task index < config.n_tasks.
      train: enables the random drop of robot/hand group tokens (needs ``key``).
    Returns:
      (Q, T, 3) float32 positions F_1..F_T in metres; zeros for padded queries.
    Jit with ``config`` static (``functools.partial``); vmap over scenes; differentiable in
    every float input.
    """
    off = sfcr_offsets(params, cloud, mask, queries, qmask, task_id, config=config,
                       train=train, key=key)
    return (queries[:, None, :] + off) * qmask[:, None, None]
