"""``sfcrp preprocess RECORDINGS_DIR OUT [--masks DIR] [--tracks DIR] [PRESET] [key=value ...]``."""
from __future__ import annotations

import sys
from pathlib import Path

from sfcrp_jax.commands.args import add_config_args
from sfcrp_jax.config import load_config


def _run(args) -> int:
    from data_pipeline.preprocess import preprocess_directory
    from data_pipeline.recording import RecordingError
    from sfcrp_jax.data.errors import StoreError

    overrides = list(args.overrides)
    preset = args.preset
    if preset is not None and "=" in preset:  # no preset given: the first word is an override
        overrides.insert(0, preset)
        preset = None
    if args.workers is not None:
        overrides.append(f"pipeline.workers={args.workers}")
    cfg = load_config(preset, overrides).pipeline
    try:
        summary = preprocess_directory(args.recordings, args.out, cfg, masks_dir=args.masks,
                                       tracks_dir=args.tracks, progress=not args.quiet)
    except (RecordingError, StoreError, ValueError) as e:
        print(f"sfcrp preprocess: {e}", file=sys.stderr)
        return 1
    for name, ep in sorted(summary.written.items()):
        print(f"wrote {name} -> {ep}")
    if summary.skipped:
        print(f"skipped {len(summary.skipped)} recording(s) already in {args.out}")
    for name, msg in sorted(summary.failed.items()):
        print(f"FAILED {name}: {msg}", file=sys.stderr)
    return 1 if summary.failed else 0


def register(sub) -> None:
    p = sub.add_parser(
        "preprocess", help="turn RGBD recordings into dataset-store episodes (clouds, masks, tracks)",
        description="Preprocess a directory of recordings (or one recording) into the dataset store "
                    "OUT; recordings already in OUT are skipped. Layout: data_pipeline/README.md.")
    p.add_argument("recordings", type=Path, help="a recording directory or a directory of them")
    p.add_argument("out", type=Path, help="dataset store directory (created if missing)")
    p.add_argument("--masks", type=Path, default=None,
                   help="folder with one sub-folder of robot/hand mask PNGs per recording")
    p.add_argument("--tracks", type=Path, default=None,
                   help="folder with CoTracker-style tracks per recording (NAME.npz or NAME/*.npy)")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (pipeline.workers)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_args(p, preset_required=False)
    p.set_defaults(func=_run)
    _options_anywhere(p)


def _options_anywhere(parser) -> None:
    """Let options follow the positionals (``RECORDINGS OUT --masks DIR key=value``).

    argparse fills the optional PRESET and the override list with nothing as soon as it meets
    the first option, so later words would be "unrecognized"; moving the options (with their
    values) to the front before parsing keeps every order working.
    """
    takes_value = {s for a in parser._actions if a.option_strings and a.nargs != 0 for s in a.option_strings}
    parse = parser.parse_known_args

    def options_first(args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        opts, rest = [], []
        i = 0
        while i < len(args):
            a = args[i]
            if a in takes_value and i + 1 == len(args):
                rest.append(a)  # value missing: left last, argparse then says so
            elif a.startswith("-") and a != "-":
                opts.append(a)
                if a in takes_value:
                    opts.append(args[i + 1])
                    i += 1
            else:
                rest.append(a)
            i += 1
        return parse(opts + rest, namespace)

    parser.parse_known_args = options_first
