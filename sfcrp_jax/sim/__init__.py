"""MJX simulation suite: scenes, embodiments, tasks, batched env, experts, camera, demos.

See README.md in this folder for the env API."""
