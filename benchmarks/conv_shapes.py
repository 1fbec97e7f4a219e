"""The DP3 UNet's conv shapes at batch 1, shared by the GEMM benchmarks (skinny_gemm.py)."""
from __future__ import annotations

import argparse

import numpy as np

K = 5
# (Cin, Cout, residual 1x1 conv, L, convs of this shape per UNet evaluation) of the DP3 UNet
# (down dims 512, 1024, 2048) at horizon 16
DP3_SHAPES = [(512, 512, False, 16, 6), (512, 1024, True, 8, 1), (1024, 1024, False, 8, 5),
              (1024, 2048, True, 4, 1), (2048, 2048, False, 4, 7), (4096, 1024, True, 8, 1),
              (2048, 512, True, 16, 1)]
SMALL_SHAPES = [(32, 32, False, 16, 1), (32, 64, True, 8, 1)]
L2_BYTES = 50 * 2 ** 20


def select_shapes(parser: argparse.ArgumentParser, names, small: bool) -> list[tuple]:
    """The conv shapes named CINxCOUT in ``names`` (all of them if None), in that order, from
    SMALL_SHAPES or DP3_SHAPES; a name not among them is a parser error listing those."""
    shapes = SMALL_SHAPES if small else DP3_SHAPES
    if not names:
        return shapes
    known = {f"{sh[0]}x{sh[1]}": sh for sh in shapes}
    unknown = sorted(set(names) - set(known))
    if unknown:
        parser.error(f"--shapes {' '.join(unknown)}: not among {' '.join(known)}")
    return [known[name] for name in names]


def copies(cin, cout, t, itemsize, small) -> int:
    """Weight copies of a Cin x (t Cout) conv timed in one call: together > 4x the L2, so
    every call reads its weights from HBM."""
    if small:
        return 2
    return int(min(64, max(4, np.ceil(4 * L2_BYTES / (cin * cout * t * itemsize)))))
