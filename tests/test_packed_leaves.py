import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax.infer.packed_leaves import PackedLeaves, pack_leaves, unpacked


def _tree():
    return {"w": jnp.arange(12.0).reshape(3, 4), "b": jnp.arange(3.0) + 0.5,
            "s": jnp.full((2, 2), 2, jnp.bfloat16), "i": jnp.arange(5, dtype=jnp.int32),
            "n": {"lo": jnp.zeros(4), "hi": jnp.ones((1, 4), jnp.bfloat16)}, "none": None}


def test_small_leaves_packed_per_dtype_and_round_trip():
    tree = _tree()
    packed = pack_leaves(tree, small=10)
    assert len(packed.big) == 1 and packed.big[0] is tree["w"]  # large leaves are not copied
    assert {d: f.shape for d, f in packed.flats.items()} == {
        "float32": (7,), "bfloat16": (8,), "int32": (5,)}
    # a call sees the few arrays, not the leaves
    assert len(jax.tree.leaves(packed)) == 4 < len(jax.tree.leaves(tree)) == 6
    for back in (packed.unpack(), jax.jit(unpacked)(packed)):
        assert jax.tree.structure(back) == jax.tree.structure(tree)
        for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(tree)):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))


def test_jit_sees_packed_arrays_and_keeps_values():
    tree = _tree()
    packed = pack_leaves(tree, small=10)
    f = jax.jit(lambda p: jax.tree.map(lambda x: x * 2, unpacked(p)))
    main = next(ln for ln in f.lower(packed).as_text().splitlines() if "@main(" in ln)
    assert main.count("%arg") == 4  # one per array of the packed form
    out = f(packed)
    np.testing.assert_array_equal(out["b"], (jnp.arange(3.0) + 0.5) * 2)
    np.testing.assert_array_equal(out["n"]["hi"].astype(jnp.float32), 2.0)


def test_passthrough_and_errors():
    tree = _tree()
    packed = pack_leaves(tree)
    assert pack_leaves(packed) is packed and unpacked(tree) is tree
    assert not packed.big  # all under the default threshold
    with pytest.raises(ValueError, match="small"):
        pack_leaves(tree, small=0)
    with pytest.raises(TypeError, match="array"):
        pack_leaves({"a": jnp.ones(2), "b": "text"})
    # a packed tree rebuilt from its children (what jit does) is the same tree
    leaves, treedef = jax.tree.flatten(packed)
    again = jax.tree.unflatten(treedef, leaves)
    assert isinstance(again, PackedLeaves)
    np.testing.assert_array_equal(again.unpack()["i"], tree["i"])
