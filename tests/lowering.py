"""Lowering a function for another platform than this machine's (no device needed)."""
import jax

TRITON = "__gpu$xla.gpu.triton"  # the custom call of a Pallas kernel lowered through Triton


def lowered_text(fn, *args, platform: str) -> str:
    """StableHLO of jit(fn)(*args) lowered for ``platform``. "cuda" works on a CPU-only
    machine: the Pallas -> Triton lowering runs in Python; only compiling needs a GPU. args may
    be ``jax.ShapeDtypeStruct``s."""
    check = jax.export.DisabledSafetyCheck.custom_call(TRITON)
    return jax.export.export(jax.jit(fn), platforms=(platform,), disabled_checks=[check])(
        *args).mlir_module()
