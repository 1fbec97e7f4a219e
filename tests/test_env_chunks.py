"""``sim.env.vmap_envs``: a vmap over environments, chunked on CPU, with the same results; and
the batched-Cholesky deadlock of jaxlib's CPU runtime that the chunks avoid (MJX's Newton solver
factorises every environment's constraint Hessian)."""
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax.sim.env import CPU_ENV_CHUNK, vmap_envs


def _step(x, k, empty):
    m = x @ x.T + 3.0 * jnp.eye(x.shape[0])
    return jnp.linalg.cholesky(m) * k, jnp.sum(x) + k, empty  # a zero-size leaf, as in MJX data


def test_chunks_give_the_vmapped_results():
    n = 2 * CPU_ENV_CHUNK + 7  # not a multiple of the chunk
    x = jax.random.normal(jax.random.PRNGKey(0), (n, 5, 5))
    k = jnp.arange(n, dtype=jnp.float32)
    e = jnp.zeros((n, 0))
    got = jax.jit(vmap_envs(_step))(x, k, e)
    ref = jax.jit(jax.vmap(_step))(x, k, e)
    for g, r in zip(got, ref):
        assert g.shape == r.shape
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=1e-6, atol=1e-6)
    assert "scan" in str(jax.make_jaxpr(vmap_envs(_step))(x, k, e))  # chunked on this CPU
    c = CPU_ENV_CHUNK
    small = jax.make_jaxpr(vmap_envs(_step))(x[:c], k[:c], e[:c])
    assert "scan" not in str(small)  # one vmap up to a chunk


_DEADLOCK = """
import sys
import jax, jax.numpy as jnp
from sfcrp_jax.sim.env import vmap_envs

def solve(c):  # per environment (2, 24, 24): two factorisations in one loop body, as in MJX
    def body(i, c):
        fs = [jnp.linalg.cholesky(c[j] @ c[j].T + 24.0 * jnp.eye(24)) for j in range(2)]
        return c + 0.1 * jnp.stack(fs)
    return jax.lax.fori_loop(0, 3, body, c)

batched = jax.vmap(solve) if sys.argv[1] == "vmap" else vmap_envs(solve)
a = jax.random.normal(jax.random.PRNGKey(0), (256, 2, 24, 24))
run = jax.jit(lambda c: jax.lax.scan(lambda c, _: (batched(c), None), c, None, length=10)[0])
for _ in range(5):  # each run may deadlock; five nearly always do with a plain vmap
    a = jax.block_until_ready(run(a))
print("done")
"""


def test_256_environments_do_not_deadlock_the_cpu_runtime(tmp_path):
    """256 environments' factorisations through ``vmap_envs`` finish (a plain vmap of them hangs
    on a 2-core CPU: every thread waits in jaxlib's ParallelBatchMap)."""
    script = tmp_path / "cholesky.py"
    script.write_text(_DEADLOCK)
    proc = subprocess.run([sys.executable, str(script), "chunked"], capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0 and "done" in proc.stdout, proc.stderr[-2000:]
