"""The fault guard alone at configs/arm4.toml's sizes (gram_inverse, float64), whole-state select
against row windows, the new state donated, ten seeds vmapped and one; median of 20 calls."""
import sys, time
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from kdpp_jax.config import load_config
from kdpp_jax.train import build_learner

cfg = load_config("configs/arm4.toml", ["run.gram_inverse=true"])
learner = build_learner(cfg)
offered = cfg.kdpp.num_trajectories * cfg.kdpp.steps_per_trajectory if hasattr(cfg, "kdpp") else 1000
one = learner.init()
print(jax.devices()[0].device_kind, "offered", offered, flush=True)

def old_guard(good, new, old):
    return jax.tree_util.tree_map(lambda n, o: jnp.where(good, n, o), new,
                                  old._replace(iteration=old.iteration + 1))

def rows_where(good, new, old, start, rows):  # the select on rows start .. start + rows only
    c = new.shape[0]
    if rows >= c:
        return jnp.where(good, new, old)
    start = jnp.clip(start, 0, c - rows)
    window = jnp.where(good, jax.lax.dynamic_slice_in_dim(new, start, rows),
                       jax.lax.dynamic_slice_in_dim(old, start, rows))
    return jax.lax.dynamic_update_slice_in_dim(new, window, start, axis=0)


def new_guard(good, new, old):  # the tried form: factor and inverse by row windows
    start = old.dictionary.count
    skip = lambda s: s._replace(dictionary=s.dictionary._replace(chol=None), inv=None)
    kept = jax.tree_util.tree_map(lambda n, o: jnp.where(good, n, o), skip(new),
                                  skip(old._replace(iteration=old.iteration + 1)))
    chol = rows_where(good, new.dictionary.chol, old.dictionary.chol, start, offered)
    inv = rows_where(good, new.inv, old.inv, start, offered + learner.gram_block)
    return kept._replace(dictionary=kept.dictionary._replace(chol=chol), inv=inv)

for seeds in (1, 10):
    st = one if seeds == 1 else jax.tree_util.tree_map(lambda x: jnp.stack([x] * seeds), one)
    good = jnp.asarray(True) if seeds == 1 else jnp.ones((seeds,), bool)
    for name, g in (("whole-state select", old_guard), ("row windows", new_guard)):
        f = g if seeds == 1 else jax.vmap(g)
        f = jax.jit(f, donate_argnums=1)
        times = []
        for i in range(22):
            new = jax.block_until_ready(jax.tree_util.tree_map(lambda x: x + 0, st))
            t0 = time.perf_counter()
            jax.block_until_ready(f(good, new, st))
            times.append(time.perf_counter() - t0)
        print(f"{seeds} seeds, {name}: {np.median(times[2:]) * 1e3:.3f} ms", flush=True)
