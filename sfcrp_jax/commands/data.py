"""``sfcrp data info PATH``, ``sfcrp data verify PATH`` and ``sfcrp data import-dp3 ZARR OUT``
(no jax import). Errors go to stderr as one line; ``info`` and ``verify`` exit 1 on a damaged
store."""
from __future__ import annotations

import sys

from sfcrp_jax.config import DataConfig
from sfcrp_jax.data.errors import StoreError
from sfcrp_jax.data.info import info_text
from sfcrp_jax.data.store import DatasetReader


def _info(args) -> int:
    try:
        reader = DatasetReader(args.path)
        print(info_text(reader))
    except StoreError as e:
        print(f"sfcrp data info: {e}", file=sys.stderr)
        return 1
    missing = reader.missing_episodes()
    if missing:
        shown = ", ".join(missing[:10]) + (", ..." if len(missing) > 10 else "")
        print(f"sfcrp data info: {len(missing)} of {len(reader)} episodes listed in the index "
              f"are missing on disk ({shown}); check the rest with `sfcrp data verify "
              f"{args.path}`", file=sys.stderr)
        return 1
    return 0


def _verify(args) -> int:
    from tqdm import tqdm

    from sfcrp_jax.data.verify import verify_store

    try:
        reader = DatasetReader(args.path)
    except StoreError as e:
        print(f"sfcrp data verify: {e}", file=sys.stderr)
        return 1
    bad = verify_store(reader, progress=lambda it, n: tqdm(
        it, total=n, desc="verify", unit="ep", disable=args.quiet, file=sys.stderr))
    for name, problems in bad.items():
        for p in problems:
            print(f"{name}: {p}")
    n = len(reader)
    if bad:
        print(f"{reader.root}: {len(bad)} of {n} episodes damaged")
        return 1
    print(f"{reader.root}: all {n} episodes read back whole (shapes match the index, values "
          "finite and valid)")
    return 0


def _import_dp3(args) -> int:
    from tqdm import tqdm

    from sfcrp_jax.data.dp3_import import import_dp3

    cols = None
    if args.gripper_columns:
        try:
            cols = [int(c) for c in args.gripper_columns.split(",")]
        except ValueError:
            print(f"sfcrp data import-dp3: --gripper-columns {args.gripper_columns!r} is not "
                  "three comma-separated integers", file=sys.stderr)
            return 2
    try:
        names = import_dp3(args.zarr, args.out, args.task, args.task_id, args.setting,
                           args.fps, cols,
                           progress=lambda it, n: tqdm(it, total=n, desc="import", unit="ep"))
    except StoreError as e:
        print(f"sfcrp data import-dp3: {e}", file=sys.stderr)
        return 1
    note = "" if cols else " (proprio unknown: zeros, extras['proprio_known'] = False)"
    print(f"imported {len(names)} episodes into {args.out}{note}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("data", help="inspect and import datasets (the episode store)")
    dsub = p.add_subparsers(dest="data_command", metavar="ACTION")
    dsub.required = True
    s = dsub.add_parser("info", help="summary table of a dataset store")
    s.add_argument("path", help="dataset store directory")
    s.set_defaults(func=_info)
    v = dsub.add_parser("verify", help="read every array of a store; name each damaged episode")
    v.add_argument("path", help="dataset store directory")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_verify)
    d = dsub.add_parser("import-dp3", help="convert a DP3-style zarr into a dataset store")
    d.add_argument("zarr", help="DP3 zarr directory (data/point_cloud, data/state, "
                   "data/action, meta/episode_ends)")
    d.add_argument("out", help="dataset store directory (created or appended to)")
    d.add_argument("--task", required=True, help="task name of the episodes")
    d.add_argument("--task-id", type=int, default=0)
    d.add_argument("--setting", type=int, default=0)
    d.add_argument("--fps", type=float, default=DataConfig().dp3_fps)
    d.add_argument("--gripper-columns", default="",
                   help="three state columns i,j,k holding the gripper centre xyz")
    d.set_defaults(func=_import_dp3)
