"""Gaussian product kernel on state-action points x = [s, a].

Conventions: states are ``(..., ds)`` arrays, action codes ``(..., da)`` arrays (the environment's
``action_codes`` rows). The kernel on the concatenated point is

    k([s, a], [s', a']) = exp(-|s - s'|^2 / (2 l_s^2)) * exp(-|a - a'|^2 / (2 l_a^2))
                        = k_s(s, s') * k_a(a, a'),

with separate state and action length scales and unit amplitude, so k(x, x) = 1. The product form is
what makes the all-action preferences cheap (:mod:`kdpp_jax.preferences`).

Squared distances go through the matmul identity |x|^2 + |y|^2 - 2 x.y with an explicit matmul
precision: on GPUs the default float32 matmul runs in TF32 (about 1e-3 relative error), which is far
above the ALD threshold of 1e-4, so Gram matrices default to ``Precision.HIGHEST``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

HIGHEST = jax.lax.Precision.HIGHEST


class KernelParams(NamedTuple):
    """Length scales of the product kernel (a pytree, so it can be vmapped or differentiated)."""

    state_length_scale: jax.Array | float
    action_length_scale: jax.Array | float


def squared_distances(x: jax.Array, y: jax.Array, precision=HIGHEST) -> jax.Array:
    """Pairwise squared Euclidean distances, ``(n, d), (m, d) -> (n, m)``, clipped at 0."""
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"expected (n, d) and (m, d) arrays, got {x.shape} and {y.shape}")
    cross = jnp.matmul(x, y.T, precision=precision)
    sq = jnp.sum(x * x, axis=1)[:, None] + jnp.sum(y * y, axis=1)[None, :] - 2.0 * cross
    return jnp.maximum(sq, 0.0)


def rbf_gram(x: jax.Array, y: jax.Array, length_scale, precision=HIGHEST) -> jax.Array:
    """Gaussian (RBF) cross-Gram matrix ``exp(-|x_i - y_j|^2 / (2 l^2))``, ``(n, m)``."""
    return jnp.exp(-0.5 * squared_distances(x, y, precision) / jnp.square(length_scale))


def state_gram(s: jax.Array, s_dict: jax.Array, params: KernelParams, precision=HIGHEST):
    """State factor k_s of the product kernel, ``(n, ds), (m, ds) -> (n, m)``."""
    return rbf_gram(s, s_dict, params.state_length_scale, precision)


def action_gram(a: jax.Array, a_dict: jax.Array, params: KernelParams, precision=HIGHEST):
    """Action factor k_a of the product kernel, ``(n, da), (m, da) -> (n, m)``."""
    return rbf_gram(a, a_dict, params.action_length_scale, precision)


def product_gram(s, a, s_dict, a_dict, params: KernelParams, precision=HIGHEST) -> jax.Array:
    """Cross-Gram matrix of state-action points, ``K[i, j] = k([s_i, a_i], [s'_j, a'_j])``."""
    return state_gram(s, s_dict, params, precision) * action_gram(a, a_dict, params, precision)


def product_kernel(s, a, s2, a2, params: KernelParams) -> jax.Array:
    """The kernel on one pair of points (reference form, no matmul identity)."""
    ds = jnp.sum(jnp.square(s - s2)) / jnp.square(params.state_length_scale)
    da = jnp.sum(jnp.square(a - a2)) / jnp.square(params.action_length_scale)
    return jnp.exp(-0.5 * (ds + da))
