"""MJX simulation suite: scenes, embodiments, tasks, batched env, experts, camera, demos.

See README.md in this folder for the env API."""
import contextlib as _contextlib
import sys as _sys

# mujoco.mjx prints "Failed to import warp" to stdout when the optional warp backend is absent;
# commands print JSON to stdout, so the notice goes to stderr (imported once, here, for all).
with _contextlib.redirect_stdout(_sys.stderr):
    from mujoco import mjx as _mjx  # noqa: F401
