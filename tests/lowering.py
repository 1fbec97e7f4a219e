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


def triton_kernels(stablehlo: str) -> list[str]:
    """The Triton modules of the Pallas kernels in ``stablehlo`` (from ``lowered_text(...,
    platform="cuda")``) as texts without locations, one per kernel: the custom calls carry
    them as MLIR bytecode in an escaped string attribute. Parsed in a context like the one
    Pallas lowers in (jax internals: upstream dialects + Triton's)."""
    import re

    from jax._src.interpreters import mlir
    from jax._src.lib.mlir import ir
    from jax._src.lib.triton import dialect as tt_dialect

    texts = []
    for raw in re.findall(r'ir = "((?:[^"\\]|\\.)*)"', stablehlo):
        # MLIR escapes a string's bytes as \\ or \XX (two hex digits)
        data = re.sub(rb"\\(\\|[0-9A-Fa-f]{2})",
                      lambda m: b"\\" if m.group(1) == b"\\" else bytes.fromhex(
                          m.group(1).decode()), raw.encode("latin-1"))
        with mlir.JaxIrContext() as ctx:
            ctx.append_dialect_registry(mlir.upstream_dialects)
            tt_dialect.register_dialect(ctx)
            ctx.load_all_available_dialects()
            texts.append(ir.Module.parse(data).operation.get_asm(enable_debug_info=False))
    return texts
