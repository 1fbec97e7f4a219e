"""MJX simulation suite: scenes, embodiments, tasks, batched env, experts, camera, demos.

See README.md in this folder for the env API. The package import itself stays light (no jax):
``task_configs`` is read by the jax-free config module."""
