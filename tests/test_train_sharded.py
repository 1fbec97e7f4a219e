"""Data-parallel training on 4 (forced) CPU devices gives the same result as on one device.

Each run is a subprocess so that ``XLA_FLAGS=--xla_force_host_platform_device_count`` applies
before jax starts; both runs execute the same code path (mesh, sharded batch, replicated state).
"""
import os
import subprocess
import sys
import textwrap

import numpy as np

SCRIPT = textwrap.dedent("""
    import sys, jax, numpy as np
    from sfcrp_jax import flow_train as ft
    from sfcrp_jax.config import load_config
    out, n_dev = sys.argv[1], int(sys.argv[2])
    assert jax.device_count() == n_dev, jax.devices()
    cfg = load_config(None, [
        "sfcr.n_groups=8", "sfcr.group_size=8", "sfcr.pointnet_dims=[16,32]", "sfcr.d_model=32",
        "sfcr.n_heads=4", "sfcr.n_layers=1", "sfcr.mlp_ratio=2", "sfcr.horizon=3",
        "data.horizon=3", "data.n_points=64", "data.n_queries=8", "data.batch_size=8",
        "sfcr.n_tasks=2", "flow_train.steps=3", "flow_train.log_every=1",
        "flow_train.ckpt_every=3", "flow_train.progress=false",
        "flow_train.optim.warmup_steps=1", "flow_train.optim.lr=1e-3"])
    scenes = ft.synthetic_flow_scenes(16, 64, 3, 2, seed=2)
    samples = ft.training_samples(scenes, 8, 0.01, seed=0)
    state = ft.train_flow(cfg, ft.grain_batches(samples, 8, seed=0), workdir=out + "_run")
    shard = jax.tree.leaves(state.params)[0].sharding
    assert len(shard.device_set) == n_dev and shard.is_fully_replicated
    flat = jax.tree_util.tree_flatten_with_path(jax.device_get(state))[0]
    arrays = {jax.tree_util.keystr(p): np.asarray(x) for p, x in flat}
    np.savez(out, **arrays)
""")


def run(tmp_path, n_dev):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_dev}",
               JAX_PLATFORMS="cpu")
    out = tmp_path / f"dev{n_dev}.npz"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(out).removesuffix(".npz"),
                             str(n_dev)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    return proc, out


def test_four_cpu_devices_match_one(tmp_path):
    runs = [run(tmp_path, n) for n in (1, 4)]
    for proc, _ in runs:
        log, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, log[-3000:]
    one, four = (np.load(out, allow_pickle=False) for _, out in runs)
    assert len(one.files) == len(four.files) > 10
    assert one.files == four.files and int(one[".step"]) == 3
    for k in one.files:
        if "['key']['bias']" in k:
            # Attention key biases shift every logit of a row equally: their exact gradient is
            # zero, Adam amplifies the float noise, and they cannot change any output.
            continue
        np.testing.assert_allclose(four[k], one[k], rtol=1e-5, atol=1e-6, err_msg=k)
