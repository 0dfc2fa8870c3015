"""The forms before 2026-12-24 (evening), to patch in for side-by-side runs."""
import jax, jax.numpy as jnp
import kdpp_jax.gram as gram_mod
import kdpp_jax.learner as learner_mod
from kdpp_jax.regression import cholesky_with_jitter

HIGHEST = jax.lax.Precision.HIGHEST
new_cross = gram_mod.cross_and_own_gram
new_factor_system = learner_mod.factor_system


def merged_form(k, z, precision=HIGHEST):
    return (jnp.matmul(k, z.T, precision=precision), jnp.matmul(z, z.T, precision=precision))


def old_factor_system(gram, sigma, method="xla", precision=HIGHEST, slots=None):
    c = gram.shape[0]
    system = gram + jnp.square(sigma) * jnp.eye(c, dtype=gram.dtype)
    scale = None
    if slots is not None:
        scale = (jnp.trace(gram) + slots * jnp.square(sigma)) / slots
    return cholesky_with_jitter(system, method=method, precision=precision, scale=scale)


def use(merge: bool, oldsys: bool):
    gram_mod.cross_and_own_gram = merged_form if merge else new_cross
    learner_mod.factor_system = old_factor_system if oldsys else new_factor_system
