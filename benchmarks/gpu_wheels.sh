#!/usr/bin/env bash
# Wheels (Linux x86-64, CPython 3.12) of the packages a GPU image with only jax, flax, optax, orbax
# and opencv lacks, into .whl/ of this checkout (git-ignored), for benchmarks/main_job_gpu.sh and
# benchmarks/device_run.sh to install there. No dependencies are resolved: the list names every
# one (zarr is pinned to 3.1.6: later releases also need msgspec; grain needs portpicker).
#   bash benchmarks/gpu_wheels.sh [extra-package ...]
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
pkgs=(mujoco-core mujoco-mjx trimesh omegaconf zarr==3.1.6 numcodecs donfig google-crc32c
      grain array-record portpicker tensorboardX tqdm cloudpickle "$@")
plats=()
for n in 17 24 27 28 31 34 35; do plats+=(--platform "manylinux_2_${n}_x86_64"); done
mkdir -p .whl
for p in "${pkgs[@]}"; do
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp "${plats[@]}" --platform manylinux2014_x86_64 -d .whl "$p"
done
du -sh .whl
