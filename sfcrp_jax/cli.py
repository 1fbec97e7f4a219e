"""The ``sfcrp`` command.

Each command lives next to the code it drives: a module listed in ``COMMAND_MODULES`` defines
``register(subparsers)``, adding its sub-commands with ``set_defaults(func=...)``; ``func(args)``
returns an exit code. Modules are imported lazily only for the command that runs, so
``sfcrp data info`` never pays for importing jax.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

# (command name, module defining register()). Add a line here for a new command.
COMMAND_MODULES: list[tuple[str, str]] = [
    ("config", "sfcrp_jax.config_cli"),
    ("data", "sfcrp_jax.data.commands"),
    ("preprocess", "data_pipeline.commands"),
    ("train-flow", "sfcrp_jax.flow_train"),
    ("train-policy", "sfcrp_jax.policy_cli"),
    ("predict-flows", "sfcrp_jax.predict_flows"),
    ("gen-demos", "sfcrp_jax.sim.demos"),
    ("main", "sfcrp_jax.main_job"),
    ("eval-policy", "sfcrp_jax.eval_cli"),
    ("check-solver", "sfcrp_jax.solver_check"),
]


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


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = {n for n, _ in COMMAND_MODULES}
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(first if first in names else None)
    args = parser.parse_args(argv)
    from sfcrp_jax.config import ConfigError

    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"sfcrp: config error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
