"""``mjx``, imported with its "Failed to import warp" notice (printed to stdout when the
optional warp backend is absent) sent to stderr: commands print JSON to stdout. Every sim
module imports mjx from here."""
import contextlib
import sys

with contextlib.redirect_stdout(sys.stderr):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
