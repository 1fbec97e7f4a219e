"""Command-line arguments several commands share: ``PRESET [key=value ...]`` and, for the
training commands, ``--resume``, ``--workdir``, ``--allow-config-change``."""
from __future__ import annotations


def add_config_args(p, preset_required: bool = True) -> None:
    """The ``PRESET [key=value ...]`` arguments every config-driven command takes."""
    p.add_argument("preset", nargs=None if preset_required else "?", default=None,
                   help="preset name in configs/ or a YAML path")
    p.add_argument("overrides", nargs="*", metavar="key.sub=value", help="config overrides")


def add_run_args(p, section: str) -> None:
    """Add ``--resume``, ``--allow-config-change`` and ``--workdir DIR`` (default
    ``SECTION.workdir`` of the config)."""
    p.add_argument("--resume", action="store_true",
                   help="continue from the latest checkpoint in the run directory")
    p.add_argument("--allow-config-change", action="store_true",
                   help="with --resume: accept config changes that break exact resume "
                        "(e.g. steps, learning rate); they are listed either way")
    p.add_argument("--workdir", default=None, help=f"run directory (default {section}.workdir)")
