"""A pytree's many small leaves as one flat array per dtype, for calls whose dispatch cost is
per argument.

Why: a jitted call pays host time for every array it is passed (jax's argument checks, PjRt's
buffer handling). A deployed policy's params are ~140 leaves at DP3's dims, 110 of them under
64 k elements (biases, norm affines), a large part of a batch-1 act call's host time.
``pack_leaves`` keeps the large leaves as they are (unpacking a slice of a packed weight would
cost a copy on the GPU) and ravels the small ones side by side; the result is a pytree of
those few arrays, and ``unpacked`` inside the jitted function gives the original tree back
with static slices (a little more GPU work for much less dispatch). Weights compiled in as
constants (``deploy.SFCrPAgent``'s default) need no arguments at all.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

SMALL = 1 << 16  # leaves with fewer elements are packed


class _Slot(NamedTuple):
    """Where one packed leaf lives: flats[dtype][start:start + size].reshape(shape)."""
    dtype: str
    start: int
    size: int
    shape: tuple


@jax.tree_util.register_pytree_node_class
class PackedLeaves:
    """``pack_leaves``'s result: children = (the large leaves in tree order, {dtype: flat}).
    Flattens to those arrays, so a jitted function is passed only them."""

    def __init__(self, big: list, flats: dict, slots: tuple, treedef):
        self.big, self.flats, self.slots, self.treedef = list(big), dict(flats), slots, treedef

    def tree_flatten(self):
        return (self.big, self.flats), (self.slots, self.treedef)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children[0], children[1], *aux)

    def unpack(self):
        """The original pytree (inside jit: static slices of the flat arrays)."""
        big, out = iter(self.big), []
        for slot in self.slots:
            if slot is None:
                out.append(next(big))
            else:
                flat = self.flats[slot.dtype]
                out.append(flat[slot.start:slot.start + slot.size].reshape(slot.shape))
        return jax.tree.unflatten(self.treedef, out)


def pack_leaves(tree, small: int = SMALL) -> PackedLeaves:
    """``tree`` with every array leaf of fewer than ``small`` elements raveled into one flat
    array per dtype (in tree order); larger leaves are kept as they are (not copied). Run it
    once, outside the jitted function (it concatenates on the device). A tree that is already
    packed is returned as it is."""
    if isinstance(tree, PackedLeaves):
        return tree
    if small < 1:
        raise ValueError(f"pack_leaves: small must be >= 1, got {small}")
    leaves, treedef = jax.tree.flatten(tree)
    parts: dict[str, list] = {}
    ends: dict[str, int] = {}
    big, slots = [], []
    for x in leaves:
        if not hasattr(x, "dtype") or not hasattr(x, "shape"):
            raise TypeError(f"pack_leaves: every leaf must be an array, got {type(x).__name__}")
        if x.size >= small:
            big.append(x)
            slots.append(None)
            continue
        d = str(x.dtype)
        parts.setdefault(d, []).append(jnp.ravel(jnp.asarray(x)))
        slots.append(_Slot(d, ends.get(d, 0), int(x.size), tuple(x.shape)))
        ends[d] = ends.get(d, 0) + int(x.size)
    flats = {d: jnp.concatenate(group) for d, group in parts.items()}
    return PackedLeaves(big, flats, tuple(slots), treedef)


def unpacked(tree: Any):
    """``tree.unpack()`` for a ``PackedLeaves``, anything else as it is: functions that take
    params accept both forms."""
    return tree.unpack() if isinstance(tree, PackedLeaves) else tree
