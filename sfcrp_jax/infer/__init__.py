"""The deploy-time fast path of the policy's sampler, configured by ``InferConfig``
(``config.infer``): how a trained FCrP computes its actions, never what it computes.

- ``unet_packed`` + ``conv_epilogue``: the UNet on weights repacked once at deploy time, one
  GEMM and one fused GroupNorm-Mish-FiLM-residual epilogue per conv block;
- ``params``: ``inference_params`` / ``prepared_params`` (bf16 cast, repacking, once per
  deployment) and ``unet_fns``, the sampler's UNet under an ``InferConfig``;
- ``options``: the config check and the jit compiler options (command buffers, GEMM search);
- ``packed_leaves``: a params pytree's small leaves as one array per dtype (fewer call args).

Training never comes here: it runs the flax module (``nn.fcrp.FCrPNet``). Why the defaults
are what they are: docs/design.md, "Deploying at batch 1".
"""
from sfcrp_jax.infer.options import (COMMAND_BUFFERS, GEMM_SEARCHES, MODULE, check_infer,
                                     compiler_options)
from sfcrp_jax.infer.params import acting_model, inference_params, prepared_params, unet_fns

__all__ = ["COMMAND_BUFFERS", "GEMM_SEARCHES", "MODULE", "acting_model", "check_infer",
           "compiler_options", "inference_params", "prepared_params", "unet_fns"]
