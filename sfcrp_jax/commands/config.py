"""``sfcrp config show PRESET [key=value ...]`` and ``sfcrp config list``."""
from __future__ import annotations

from sfcrp_jax.commands.args import add_config_args
from sfcrp_jax.config import list_presets, load_config, to_yaml


def _show(args) -> int:
    print(to_yaml(load_config(args.preset, args.overrides)), end="")
    return 0


def _list(args) -> int:
    for name in list_presets():
        print(name)
    return 0


def register(sub) -> None:
    p = sub.add_parser("config", help="show resolved configs and list presets")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION")
    csub.required = True
    s = csub.add_parser("show", help="print the resolved config as YAML")
    add_config_args(s)
    s.set_defaults(func=_show)
    ls = csub.add_parser("list", help="list the presets in configs/")
    ls.set_defaults(func=_list)
