import sys, os, time
sys.path.insert(0, "benchmarks")
import jax, jax.numpy as jnp
from common import time_fn, emit
from sfcrp_jax import geometry as geo

def knn_argmin(q, p, m, k):
    d2 = geo._sqdist(q, p[:, :3]); d2 = jnp.where(m[None], d2, 1e30)
    def body(d2, _):
        i = jnp.argmin(d2, axis=1)
        v = jnp.take_along_axis(d2, i[:, None], 1)[:, 0]
        d2 = d2.at[jnp.arange(d2.shape[0]), i].set(jnp.inf)
        return d2, (i, v)
    _, (idx, val) = jax.lax.scan(body, d2, None, length=k)
    return idx.T, val.T

def knn_approx(q, p, m, k):
    d2 = geo._sqdist(q, p[:, :3]); d2 = jnp.where(m[None], d2, 1e30)
    v, i = jax.lax.approx_min_k(d2, k, recall_target=1.0)
    return i, v

def knn_top(q, p, m, k):
    return geo.knn(q, p, m, k)[:2]

for b, n, g, k in [(64, 4096, 256, 32), (256, 4096, 256, 32)]:
    key = jax.random.PRNGKey(0)
    p = jax.random.normal(key, (b, n, 3)); m = jnp.ones((b, n), bool)
    q = p[:, :g]
    for name, f in [("top_k", knn_top), ("argmin_scan", knn_argmin), ("approx_min_k", knn_approx)]:
        fn = jax.jit(jax.vmap(lambda q, p, m, f=f: f(q, p, m, k)))
        emit(bench="knn_variant", variant=name, batch=b, n_points=n, n_queries=g, k=k, ms=round(time_fn(fn, q, p, m, iters=20), 3))
