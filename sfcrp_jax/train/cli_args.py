"""Command-line arguments every training command shares (``--resume``, ``--workdir``,
``--allow-config-change``)."""
from __future__ import annotations


def add_run_args(p, section: str) -> None:
    """Add ``--resume``, ``--allow-config-change`` and ``--workdir DIR`` (default
    ``SECTION.workdir`` of the config)."""
    p.add_argument("--resume", action="store_true",
                   help="continue from the latest checkpoint in the run directory")
    p.add_argument("--allow-config-change", action="store_true",
                   help="with --resume: accept config changes that break exact resume "
                        "(e.g. steps, learning rate); they are listed either way")
    p.add_argument("--workdir", default=None, help=f"run directory (default {section}.workdir)")
