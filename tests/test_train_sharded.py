"""Data-parallel training on 4 (forced) CPU devices gives the same result as on one device.

The run is a subprocess so that ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` applies
before jax starts. Inside it the same code path (mesh, replicated state, sharded batches,
``jit_step``) trains once on a 1-device mesh and once on the 4-device mesh from the same state.
"""
import os
import subprocess
import sys
import textwrap

import numpy as np

SCRIPT = textwrap.dedent("""
    import sys, jax, numpy as np
    from sfcrp_jax.config import load_config
    from sfcrp_jax.data.synthetic_flow import grain_batches, synthetic_flow_scenes, training_samples
    from sfcrp_jax.flow_loss import build_flow_training
    from sfcrp_jax.train import sharding
    assert jax.device_count() == 4, jax.devices()
    cfg = load_config(None, [
        "sfcr.n_groups=8", "sfcr.group_size=8", "sfcr.pointnet_dims=[16,32]", "sfcr.d_model=32",
        "sfcr.n_heads=4", "sfcr.n_layers=1", "sfcr.mlp_ratio=2", "sfcr.horizon=3",
        "data.horizon=3", "data.n_points=64", "data.n_queries=8", "data.batch_size=8",
        "sfcr.n_tasks=2", "flow_train.steps=3", "flow_train.optim.warmup_steps=1",
        "flow_train.optim.lr=1e-3"])
    scenes = synthetic_flow_scenes(16, 64, 3, 2, seed=2)
    samples = training_samples(scenes, 8, 0.01, seed=0)
    arrays = {}
    for n_dev in (1, 4):
        mesh = sharding.make_mesh(jax.devices()[:n_dev])
        state, step = build_flow_training(cfg, mesh)
        state = sharding.replicate(state, mesh)
        batches = grain_batches(samples, 8, seed=0)
        for _ in range(3):
            batch = sharding.shard_batch(next(batches), mesh)
            assert len(batch["points"].sharding.device_set) == n_dev
            state, metrics = step(state, batch)
        leaf = jax.tree.leaves(state.params)[0]
        assert len(leaf.sharding.device_set) == n_dev and leaf.sharding.is_fully_replicated
        flat = jax.tree_util.tree_flatten_with_path(jax.device_get(state))[0]
        arrays.update({f"{n_dev}{jax.tree_util.keystr(p)}": np.asarray(x) for p, x in flat})
        arrays[f"{n_dev}loss"] = np.asarray(metrics["loss"])
    np.savez(sys.argv[1], **arrays)
""")


def test_four_cpu_devices_match_one(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    out = tmp_path / "params.npz"
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(out)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    arrays = np.load(out, allow_pickle=False)
    one = {k[1:]: arrays[k] for k in arrays.files if k.startswith("1")}
    four = {k[1:]: arrays[k] for k in arrays.files if k.startswith("4")}
    assert one.keys() == four.keys() and len(one) > 10 and int(one[".step"]) == 3
    for k in one:
        if "['key']['bias']" in k:
            # Attention key biases shift every logit of a row equally: their exact gradient is
            # zero, Adam amplifies the float noise, and they cannot change any output.
            continue
        np.testing.assert_allclose(four[k], one[k], rtol=1e-5, atol=1e-6, err_msg=k)
