"""Suite-wide settings that keep ``python -m pytest -n 2 --dist loadfile`` short on 2 CPU cores.

1. Compile fast. Most test files spend far more time compiling than running (tiny models, a few
   steps), so every test module runs with ``jax_disable_most_optimizations``: XLA's CPU backend
   at optimisation level 0 without the expensive LLVM passes (the same programs, the same HLO
   passes; the code XLA emits is just less optimised). Subprocesses started by a test inherit it
   through ``JAX_DISABLE_MOST_OPTIMIZATIONS=1``. Explicit per-compile ``compiler_options`` (e.g.
   ``sim_helpers.FAST_COMPILE``) still win. Modules whose long MJX rollouts run longer than they
   compile mark themselves ``pytestmark = pytest.mark.xla_optimized`` and keep XLA's defaults.
2. Balance the two workers. ``--dist loadfile`` hands whole files to the workers in queue order;
   pytest-xdist would order that queue by the number of tests per file, which sends the slowest
   files (few tests each) last, to one worker, while the other idles. Here the queue is ordered
   slowest file first (``SLOW_FIRST``, measured; the other files follow in collection order), so
   the long files overlap and the short ones fill in at the end. A stale list only costs balance.
3. Compile each program once per run. Both workers and the CLI subprocesses (``sfcrp main``,
   ``train-flow``, ...) build many of the same programs (an MJX step of a scene, a train step of
   a tiny config); JAX's persistent compilation cache in one directory per pytest run, named by
   ``JAX_COMPILATION_CACHE_DIR`` for every process, turns their repeats into cache reads. It
   starts empty each run (a fresh temporary directory, removed at the end), so nothing carries
   over between runs; a ``JAX_COMPILATION_CACHE_DIR`` set by the caller is used as it is.
"""
import os
import shutil
import tempfile

import jax
import pytest

# slowest first (seconds per file with the settings above, 2 workers on 2 cores)
SLOW_FIRST = [
    "test_closed_loop_overfit.py",
    "test_main_job.py",
    "test_sim_env.py",
    "test_sim_cloth.py",
    "test_closed_loop_presets.py",
    "test_unet_packed.py",
    "test_sim_drawer.py",
    "test_policy_train.py",
    "test_closed_loop.py",
    "test_flow_train.py",
    "test_fcrp.py",
    "test_drawer_attempts.py",
    "test_sfcr_model.py",
    "test_train_sharded.py",
    "test_bench_fcrp.py",
    "test_fused_norm.py",
    "test_device_frames.py",
    "test_conv1d.py",
    "test_sim_camera.py",
    "test_diffusion.py",
    "test_policy_flows.py",
    "test_geometry.py",
    "test_train_loop.py",
]
FAST_COMPILE_ENV = "JAX_DISABLE_MOST_OPTIMIZATIONS"
CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"


def pytest_configure(config):
    # the controller creates the directory before xdist starts the workers, which inherit it
    if CACHE_ENV not in os.environ:
        os.environ[CACHE_ENV] = config._sfcrp_cache_dir = tempfile.mkdtemp(prefix="sfcrp-jit-")
    jax.config.update("jax_compilation_cache_dir", os.environ[CACHE_ENV])
    config.addinivalue_line(
        "markers", "xla_optimized: the module compiles with XLA's default CPU optimisation "
        "(its rollouts run longer than they compile; tests/conftest.py)")
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep our file order
        config.option.loadscopereorder = False


def pytest_unconfigure(config):
    made = getattr(config, "_sfcrp_cache_dir", None)
    if made is not None:
        shutil.rmtree(made, ignore_errors=True)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    index = {id(item): i for i, item in enumerate(items)}
    items.sort(key=lambda item: (rank.get(item.path.name, len(rank)), index[id(item)]))


@pytest.fixture(scope="module", autouse=True)
def _xla_compile_effort(request):
    fast = request.node.get_closest_marker("xla_optimized") is None
    flag = jax.config.read("jax_disable_most_optimizations")
    env = os.environ.get(FAST_COMPILE_ENV)
    jax.config.update("jax_disable_most_optimizations", fast)
    os.environ[FAST_COMPILE_ENV] = "1" if fast else "0"
    yield
    jax.config.update("jax_disable_most_optimizations", flag)
    if env is None:
        os.environ.pop(FAST_COMPILE_ENV, None)
    else:
        os.environ[FAST_COMPILE_ENV] = env
