"""``InferConfig`` checks and the jit compiler options of the act function / agent step."""
from __future__ import annotations

from sfcrp_jax.config import ConfigError, InferConfig
from sfcrp_jax.nn.conv1d import CONV_IMPLS
from sfcrp_jax.nn.fused_norm import NORM_IMPLS

# acting as trained: the flax module with the training impls (large batches, where it is
# faster than the packed UNet; training evaluation and the batched closed-loop evaluator)
MODULE = InferConfig(unet="module", norm_impl="xla", conv_impl="matmul")

UNETS = ("module", "packed")
SPLIT_KS = (1, 2, 4, 8)
WARPS = (1, 2, 4, 8, 16)  # Triton warps per program

# XLA command buffers (CUDA graphs) as jit compiler_options (ignored off the GPU): "xla" =
# XLA's default set, "off" = none, "all" = every op kind including the DDIM while loop and the
# agent's conds, any sequence length (with DiffusionConfig.step_inputs = "select" the whole act
# is then one graph: the per-step rows' dynamic slices are what keeps the loop out of it)
COMMAND_BUFFERS = {
    "xla": {},
    "off": {"xla_gpu_enable_command_buffer": ""},
    "all": {"xla_gpu_enable_command_buffer":
            "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL",
            "xla_gpu_graph_min_graph_size": 1},
}

# XLA's Triton GEMM tiling search (ignored off the GPU): "exhaustive" times every tiling, not a
# pruned set; at batch 1 the UNet's GEMMs are skinny (M = horizon)
GEMM_SEARCHES = {
    "default": {},
    "exhaustive": {"xla_gpu_exhaustive_tiling_search": True},
}


def check_infer(icfg: InferConfig) -> InferConfig:
    """``icfg`` if every field is one of its allowed values, else a ConfigError naming the key."""
    for name, allowed in (("unet", UNETS), ("norm_impl", NORM_IMPLS), ("conv_impl", CONV_IMPLS),
                          ("packed_split_k", SPLIT_KS), ("epilogue_warps", WARPS),
                          ("command_buffers", tuple(COMMAND_BUFFERS)),
                          ("gemm_search", tuple(GEMM_SEARCHES))):
        value = getattr(icfg, name)
        if value not in allowed:
            raise ConfigError(f"infer.{name}={value!r}: expected one of {allowed}")
    return icfg


def compiler_options(icfg: InferConfig) -> dict | None:
    """The jit ``compiler_options`` of ``icfg.command_buffers`` and ``icfg.gemm_search`` (None
    for XLA's defaults)."""
    check_infer(icfg)
    return {**COMMAND_BUFFERS[icfg.command_buffers], **GEMM_SEARCHES[icfg.gemm_search]} or None
