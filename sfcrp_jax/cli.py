"""The ``sfcrp`` command.

Each command's arguments live in ``sfcrp_jax.commands``: a module listed in ``COMMAND_MODULES``
defines ``register(subparsers)``, adding its sub-commands with ``set_defaults(func=...)``;
``func(args)`` returns an exit code and calls the library code the command drives. Modules are
imported lazily only for the command that runs, so ``sfcrp data info`` never pays for importing
jax.

Errors a user can cause (a bad config, a missing or damaged dataset or run directory, a refused
resume) end the command with one line on stderr, ``sfcrp COMMAND: ...``, and a non-zero exit
code (``user_error``); only a bug gives a traceback. ``key=value`` overrides may be typed
anywhere on the line, also after options.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Optional, Sequence

# (command name, module defining register()). Add a line here for a new command.
COMMAND_MODULES: list[tuple[str, str]] = [
    ("config", "sfcrp_jax.commands.config"),
    ("data", "sfcrp_jax.commands.data"),
    ("preprocess", "sfcrp_jax.commands.preprocess"),
    ("train-flow", "sfcrp_jax.commands.flow"),
    ("train-policy", "sfcrp_jax.commands.policy"),
    ("predict-flows", "sfcrp_jax.commands.predict"),
    ("gen-demos", "sfcrp_jax.commands.demos"),
    ("main", "sfcrp_jax.commands.main"),
    ("eval-policy", "sfcrp_jax.commands.eval"),
    ("check-solver", "sfcrp_jax.commands.solver"),
]

EXIT_ERROR, EXIT_CONFIG, EXIT_NONFINITE, EXIT_PIPE, EXIT_INTERRUPT = 1, 2, 3, 141, 130


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sfcrp", description="SFCrP in JAX: data, simulation, training and evaluation."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module in COMMAND_MODULES:
        if only is not None and name != only:
            sub.add_parser(name, help=f"(see: sfcrp {name} --help)", add_help=False)
            continue
        importlib.import_module(module).register(sub)
    return parser


def parse_args(parser: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace:
    """``parser.parse_args`` that also takes ``key=value`` overrides after options
    (``sfcrp train-flow PRESET --resume k=v``): words argparse leaves over join the command's
    ``overrides`` in the order typed; anything else left over is an error as usual."""
    args, extra = parser.parse_known_args(argv)
    overrides = [w for w in extra if "=" in w and not w.startswith("-")]
    rest = [w for w in extra if w not in overrides]
    if rest or (overrides and not isinstance(getattr(args, "overrides", None), list)):
        parser.error(f"unrecognized arguments: {' '.join(rest or overrides)}")
    if overrides:
        args.overrides = list(args.overrides) + overrides
    return args


def user_error(e: BaseException) -> Optional[int]:
    """The exit code of an error a user caused (printed as one line), None for a bug."""
    from sfcrp_jax.config import ConfigError
    from sfcrp_jax.data.errors import StoreError

    if isinstance(e, ConfigError):
        return EXIT_CONFIG
    # classes of modules that only a command needing them imports (jax, orbax)
    loop = sys.modules.get("sfcrp_jax.train.loop")
    if loop is not None and isinstance(e, loop.NonFiniteLossError):
        return EXIT_NONFINITE
    ckpt = sys.modules.get("sfcrp_jax.train.checkpoint")
    if ckpt is not None and isinstance(e, ckpt.CheckpointError):
        return EXIT_ERROR
    if isinstance(e, (StoreError, FileNotFoundError, FileExistsError, NotADirectoryError,
                      IsADirectoryError, PermissionError)):
        return EXIT_ERROR
    return None


def _message(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        return f"{e.filename}: {e.strerror}"
    text = str(e).strip().splitlines()
    return text[0] if len(text) == 1 else " ".join(line.strip() for line in text) or repr(e)


def _stdout_gone() -> None:
    """After EPIPE (``sfcrp data info PATH | head -1``): nothing more can reach the reader, and
    the interpreter's final flush must not fail again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = {n for n, _ in COMMAND_MODULES}
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(first if first in names else None)
    args = parse_args(parser, argv)
    try:
        rc = int(args.func(args) or 0)
        sys.stdout.flush()
        return rc
    except BrokenPipeError:
        _stdout_gone()
        return EXIT_PIPE
    except KeyboardInterrupt:
        print(f"sfcrp {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPT
    except Exception as e:
        code = user_error(e)
        if code is None:
            raise
        kind = "config error: " if code == EXIT_CONFIG else ""
        print(f"sfcrp {args.command}: {kind}{_message(e)}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
